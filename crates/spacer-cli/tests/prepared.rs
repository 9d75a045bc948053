//! `spacer serve` keeps each image's encoding: a changed context runs no encoder, gives the
//! costmap a fresh computation gives, and the kept work counts in the image store's budget and
//! goes with its image.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use serde_json::{json, Value};
use spacer_cli::{
    build_engine, CostmapMethod, Engine, EngineOptions, LatticePlanner, MethodChoice, PathPlanner,
    Progress, StoreLimits,
};
use spacer_model::Costmap;

use crate::support::{
    example_context, example_dir, example_manifest, get, post_bytes, post_json, vae_dir, wait_job,
    workspace_root, EncoderRuns, PreparingMethod, TestServer,
};

/// The costmap method `spacer` builds for `method` (and `refine`) from the repository's
/// checkpoints and frozen autoencoder.
fn shipped_method(
    method: MethodChoice,
    refine: Option<spacer_model::RefineConfig>,
) -> Arc<dyn CostmapMethod> {
    let opts = EngineOptions {
        method: Some(method),
        checkpoint: Some(workspace_root().join("data/checkpoints/spacer-default")),
        anchor: Some(workspace_root().join("data/checkpoints/spacer-anchored")),
        vae_dir: Some(vae_dir()),
        refine,
        ..EngineOptions::default()
    };
    let (engine, _notices) = build_engine(&opts).expect("the shipped checkpoint loads");
    engine.method
}

/// A costmap's size and costs to the bit: equal exactly when its `.npy` exports are.
fn bits(costmap: &Costmap) -> ((u32, u32), Vec<u32>) {
    let costs = costmap.costs().iter().map(|c| c.to_bits()).collect();
    ((costmap.width(), costmap.height()), costs)
}

/// The float32 payload of a `.npy` file (format 1.0, little-endian), to the bit.
fn npy_bits(npy: &[u8]) -> Vec<u32> {
    assert!(npy.starts_with(b"\x93NUMPY\x01\x00"), "not a .npy 1.0 file");
    let header_len = usize::from(u16::from_le_bytes([npy[8], npy[9]]));
    npy[10 + header_len..]
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn upload(server: &TestServer, bytes: &[u8]) -> u64 {
    let reply = post_bytes(&server.url("/api/images?name=t.png"), "image/png", bytes);
    assert_eq!(reply.status, 200, "{}", reply.error_text());
    reply.json()["image_id"].as_u64().expect("image id")
}

/// Runs a costmap job and returns its result.
fn costmap(server: &TestServer, image_id: u64, context: &Value) -> Value {
    let job = post_json(
        &server.url("/api/costmap"),
        &json!({ "image_id": image_id, "context": context }),
    );
    assert_eq!(job.status, 202, "{}", job.error_text());
    wait_job(server, job.json()["job_id"].as_u64().expect("job id"))
}

fn with_strength(context: &Value, pair: usize, strength: f64) -> Value {
    let mut c = context.clone();
    c["pairs"][pair]["strength"] = json!(strength);
    c
}

/// An encoder's span, made at one callsite however many threads make it.
fn encoder_span() -> tracing::Span {
    tracing::trace_span!("taesd", part = "encoder")
}

#[test]
fn the_encoder_counter_counts_a_span_another_thread_met_first() {
    let runs = EncoderRuns::default();
    let span = runs.loading(|| {
        // A thread with no subscriber meets the callsite first, as a concurrent test's
        // encoder can.
        std::thread::spawn(|| drop(encoder_span()))
            .join()
            .expect("the other thread");
        encoder_span()
    });
    span.in_scope(|| {});
    assert_eq!(runs.get(), 1, "the counter missed the encoder's run");
}

#[test]
fn a_changed_context_runs_no_encoder_and_gives_the_fresh_costmap() {
    let runs = EncoderRuns::default();
    let method = runs.loading(|| shipped_method(MethodChoice::Spacer, None));
    let engine = Engine {
        method: method.clone(),
        planner: Arc::new(LatticePlanner::default()),
    };
    let server = TestServer::start_with(engine, |_| {});
    let bytes = std::fs::read(example_dir().join("terrain.png")).expect("terrain.png");
    let image_id = upload(&server, &bytes);
    let first = example_context();
    costmap(&server, image_id, &first);
    let encoded = runs.get();
    assert!(
        encoded >= 3,
        "the first costmap encodes the image at three scales ({encoded} encoder runs)"
    );

    let second = with_strength(&first, 0, 0.2);
    let result = costmap(&server, image_id, &second);
    assert_eq!(
        runs.get(),
        encoded,
        "a changed strength ran the encoder again"
    );
    let npy = get(&server.url(&format!(
        "/api/costmaps/{}/export/map.npy",
        result["costmap_id"]
    )));
    assert_eq!(npy.status, 200);

    // Elicitation rounds on the same image reuse it too.
    let manifest = example_manifest();
    let reply = post_json(
        &server.url("/api/elicit"),
        &json!({ "image_id": image_id, "context": first, "start": manifest["start"], "goal": manifest["goal"], "candidates": 2, "rounds_per_pair": 1 }),
    );
    assert_eq!(reply.status, 202, "{}", reply.error_text());
    let round = wait_job(&server, reply.json()["job_id"].as_u64().expect("job"));
    assert_eq!(round["candidates"].as_array().map(Vec::len), Some(2));
    assert_eq!(
        runs.get(),
        encoded,
        "an elicitation round ran the encoder again"
    );

    // The same bytes as a costmap made from scratch.
    let image = image::load_from_memory(&bytes).expect("png").to_rgb8();
    let context =
        spacer_prefs::PreferenceContext::from_json_str(&second.to_string(), None).expect("context");
    let fresh = method
        .costmap(&image, &context, &Progress::new())
        .expect("fresh costmap");
    assert!(
        runs.get() > encoded,
        "the counter sees a fresh costmap's encoder"
    );
    let (_, fresh_bits) = bits(&fresh);
    assert!(
        npy_bits(&npy.body) == fresh_bits,
        "the costmap from the kept encoding differs from a fresh one"
    );
}

#[test]
fn kept_work_counts_in_the_image_budget_and_goes_with_its_image() {
    const MIB: usize = 1024 * 1024;
    let method = Arc::new(PreparingMethod::new(10 * MIB));
    let engine = Engine {
        method: method.clone(),
        planner: Arc::new(LatticePlanner::default()),
    };
    // Two example images (192 KiB each) fit; two with their 10 MiB of kept work do not.
    let server = TestServer::start_with(engine, |cfg| {
        cfg.limits.images = StoreLimits::new(16, 12 * MIB);
    });
    let bytes = std::fs::read(example_dir().join("terrain.png")).expect("terrain.png");
    let context = example_context();
    let a = upload(&server, &bytes);
    costmap(&server, a, &context);
    costmap(&server, a, &with_strength(&context, 0, 0.1));
    assert_eq!(method.prepares.load(Ordering::SeqCst), 1, "one preparation");
    assert_eq!(
        method.one_shot.load(Ordering::SeqCst),
        0,
        "no one-shot costmap"
    );

    let b = upload(&server, &bytes);
    assert_eq!(method.dropped.load(Ordering::SeqCst), 0, "both images fit");
    costmap(&server, b, &context);
    assert_eq!(method.prepares.load(Ordering::SeqCst), 2);
    // B's kept work pushed the store over its budget: A went, with its kept work.
    assert_eq!(
        method.dropped.load(Ordering::SeqCst),
        1,
        "A's work was dropped"
    );
    let gone = post_json(
        &server.url("/api/costmap"),
        &json!({ "image_id": a, "context": context }),
    );
    assert_eq!(gone.status, 404, "{}", gone.error_text());
    costmap(&server, b, &with_strength(&context, 1, 0.3));
    assert_eq!(
        method.prepares.load(Ordering::SeqCst),
        2,
        "B's work is kept"
    );
}

/// Every method's costmap from a prepared image is its one-shot costmap, to the bit.
#[test]
fn every_method_makes_the_one_shot_costmap_from_a_prepared_image() {
    let image = image::open(example_dir().join("terrain.png"))
        .expect("terrain.png")
        .to_rgb8();
    // Wider than 512 px: the paper's network tiles it at three scales.
    let wide = image::imageops::resize(&image, 520, 136, image::imageops::FilterType::Triangle);
    let refine = Some(spacer_model::RefineConfig::default());
    let methods: Vec<(Arc<dyn CostmapMethod>, &image::RgbImage)> = vec![
        (shipped_method(MethodChoice::NearestPatch, None), &image),
        (shipped_method(MethodChoice::Spacer, None), &image),
        (shipped_method(MethodChoice::SpacerPaper, refine), &image),
        (shipped_method(MethodChoice::SpacerPaper, refine), &wide),
    ];
    let progress = Progress::new();
    for (method, image) in &methods {
        let (w, h) = image.dimensions();
        let prepared = method.prepare(image, &progress).expect("prepare");
        assert_eq!(prepared.dimensions(), (w, h));
        assert!(prepared.bytes() > 0, "{} keeps its latents", method.name());
        for strength in [0.15, 0.85] {
            let context = spacer_prefs::PreferenceContext::new(vec![
                spacer_prefs::ScaledPreference::new(
                    spacer_prefs::Patch::rect(w / 10, h / 10, 16, 16),
                    spacer_prefs::Patch::rect(w / 2, h / 2, 16, 16),
                    strength,
                ),
                spacer_prefs::ScaledPreference::new(
                    spacer_prefs::Patch::rect(w / 2, h / 2, 16, 16),
                    spacer_prefs::Patch::rect(w / 10, 3 * h / 4, 16, 16),
                    0.5,
                ),
            ])
            .expect("context");
            let once = method
                .costmap(image, &context, &progress)
                .expect("one-shot");
            let again = method
                .costmap_prepared(image, &prepared, &context, &progress)
                .expect("prepared");
            assert!(
                bits(&once) == bits(&again),
                "{} at {w}x{h}: the prepared costmap differs",
                method.name()
            );
        }
        // A preparation is for its own method and image size.
        let other = image::imageops::crop_imm(*image, 0, 0, w / 2, h / 2).to_image();
        let context =
            spacer_prefs::PreferenceContext::new(vec![spacer_prefs::ScaledPreference::new(
                spacer_prefs::Patch::rect(0, 0, 8, 8),
                spacer_prefs::Patch::rect(16, 16, 8, 8),
                0.5,
            )])
            .expect("context");
        let err = method
            .costmap_prepared(&other, &prepared, &context, &progress)
            .expect_err("another image size");
        assert!(err.to_string().contains("prepare the image again"), "{err}");
    }
    let nothing = spacer_cli::PreparedImage::nothing("ramp", image.dimensions());
    let err = methods[0]
        .0
        .costmap_prepared(&image, &nothing, &example_context_parsed(), &progress)
        .expect_err("another method's preparation");
    assert!(
        err.to_string().contains("prepared by the method ramp"),
        "{err}"
    );
}

fn example_context_parsed() -> spacer_prefs::PreferenceContext {
    spacer_prefs::PreferenceContext::from_json_str(&example_context().to_string(), None)
        .expect("the example context")
}

#[test]
fn plans_are_made_on_the_planning_costmap_and_the_server_keeps_it_beside_the_costmap() {
    let method = shipped_method(MethodChoice::Spacer, None);
    let bytes = std::fs::read(example_dir().join("terrain.png")).expect("terrain.png");
    let image = image::load_from_memory(&bytes).expect("png").to_rgb8();
    let context_json = example_context();
    let context = spacer_prefs::PreferenceContext::from_json_str(&context_json.to_string(), None)
        .expect("context");
    let progress = Progress::new();
    let planning = method
        .planning_costmap(&image, &context, &progress)
        .expect("planning costmap")
        .expect("SPACER gives a planner costmaps of its own");
    let prepared = method.prepare(&image, &progress).expect("prepare");
    let kept = method
        .planning_costmap_prepared(&image, &prepared, &context, &progress)
        .expect("planning costmap")
        .expect("SPACER gives a planner costmaps of its own");
    assert_eq!(bits(&kept), bits(&planning), "kept against fresh encoding");
    let sharp = method
        .costmap(&image, &context, &progress)
        .expect("costmap");
    assert_ne!(bits(&sharp), bits(&planning));
    let (both_sharp, both_planning) = method
        .costmaps_prepared(&image, &prepared, &context, &progress)
        .expect("both costmaps");
    assert_eq!(
        bits(&both_sharp),
        bits(&sharp),
        "made together: the costmap"
    );
    let both_planning = both_planning.expect("SPACER gives a planner costmaps of its own");
    assert_eq!(
        bits(&both_planning),
        bits(&planning),
        "made together: the planner's"
    );
    let nearest = shipped_method(MethodChoice::NearestPatch, None);
    assert!(nearest
        .planning_costmap(&image, &context, &progress)
        .expect("nearest patch")
        .is_none());

    // The server exports the costmap and plans on the planning costmap.
    let planner = LatticePlanner::default();
    let engine = Engine {
        method: method.clone(),
        planner: Arc::new(LatticePlanner::default()),
    };
    let server = TestServer::start_with(engine, |cfg| cfg.cell_size_m = 0.1);
    let image_id = upload(&server, &bytes);
    let result = costmap(&server, image_id, &context_json);
    let id = result["costmap_id"].as_u64().expect("costmap id");
    let npy = get(&server.url(&format!("/api/costmaps/{id}/export/map.npy")));
    assert_eq!(npy.status, 200);
    assert!(
        npy_bits(&npy.body) == bits(&sharp).1,
        "the export is the costmap"
    );
    let npy = get(&server.url(&format!("/api/costmaps/{id}/export/map.npy?planning=1")));
    assert_eq!(npy.status, 200);
    assert!(
        npy_bits(&npy.body) == bits(&planning).1,
        "the planning export is the planner's costmap"
    );
    let manifest = example_manifest();
    let job = post_json(
        &server.url("/api/plan"),
        &json!({ "costmap_id": id, "start": manifest["start"], "goal": manifest["goal"] }),
    );
    assert_eq!(job.status, 202, "{}", job.error_text());
    let planned = wait_job(&server, job.json()["job_id"].as_u64().expect("job id"));
    let point = |v: &Value| {
        (
            v[0].as_u64().expect("x") as u32,
            v[1].as_u64().expect("y") as u32,
        )
    };
    let (start, goal) = (point(&manifest["start"]), point(&manifest["goal"]));
    let on = |raster: &Costmap| planner.plan(raster, 0.1, start, goal).expect("path").cost;
    let cost = planned["cost"].as_f64().expect("cost");
    assert_eq!(
        cost,
        on(&planning),
        "the server's path is planned on the planning costmap"
    );
    assert_ne!(cost, on(&sharp));
}
