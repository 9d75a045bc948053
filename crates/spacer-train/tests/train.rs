//! Training: exact resume after an interruption, checkpoints and logs, loss decrease on a tiny set.

use spacer_model::HeadKind;
use spacer_train::TrainJob;

use crate::fixtures::{tiny_dataset, tiny_train, vae};

fn job(
    data: &std::path::Path,
    out: &std::path::Path,
    steps: u64,
    stop_at: Option<u64>,
    resume: bool,
) -> TrainJob {
    TrainJob {
        data: data.to_path_buf(),
        val: Some(data.to_path_buf()),
        config: tiny_train(HeadKind::Decoder, steps),
        out: out.to_path_buf(),
        cache: Some(out.join("../cache")),
        resume,
        stop_at,
        progress: false,
    }
}

#[test]
fn resume_gives_the_same_losses_as_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 6, 32, 5);
    let vae = vae();

    let straight =
        spacer_train::train_on_datasets(&job(&data, &tmp.path().join("a"), 4, None, false), &vae)
            .expect("uninterrupted run");
    let first = spacer_train::train_on_datasets(
        &job(&data, &tmp.path().join("b"), 4, Some(2), false),
        &vae,
    )
    .expect("first half");
    assert_eq!(first.steps, 2);
    assert!(first.final_checkpoint.is_none());
    let resumed =
        spacer_train::train_on_datasets(&job(&data, &tmp.path().join("b"), 4, None, true), &vae)
            .expect("resumed run");
    assert_eq!(resumed.steps, 4);

    let losses = |r: &spacer_train::TrainReport| -> Vec<(String, u64, f64)> {
        r.log
            .iter()
            .map(|l| (l.kind.clone(), l.step, l.loss))
            .collect()
    };
    assert_eq!(losses(&straight), losses(&resumed));
    assert_eq!(straight.lambda, resumed.lambda);
    // The log on disk holds the whole run once.
    let text = std::fs::read_to_string(tmp.path().join("b/log.jsonl")).expect("log");
    let train_lines = text.lines().filter(|l| l.contains("\"train\"")).count();
    assert_eq!(train_lines, 4);
    for f in [
        "model.safetensors",
        "config.json",
        "optimizer.safetensors",
        "state.json",
    ] {
        assert!(tmp.path().join("b/final").join(f).is_file(), "final/{f}");
    }
    assert!(tmp.path().join("b/loss_curve.png").is_file());
}

#[test]
fn a_tiny_light_model_learns() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 8, 32, 9);
    let vae = vae();
    let mut cfg = tiny_train(HeadKind::Light, 40);
    cfg.lr = 3e-3;
    cfg.val_every = 0;
    cfg.checkpoint_every = 0;
    cfg.decode_crop = None;
    let job = TrainJob {
        data: data.clone(),
        val: None,
        config: cfg,
        out: tmp.path().join("run"),
        cache: None,
        resume: false,
        stop_at: None,
        progress: false,
    };
    let report = spacer_train::train_on_datasets(&job, &vae).expect("training");
    let train: Vec<f64> = report
        .log
        .iter()
        .filter(|l| l.kind == "train")
        .map(|l| l.loss)
        .collect();
    let head: f64 = train[..5].iter().sum::<f64>() / 5.0;
    let tail: f64 = train[train.len() - 5..].iter().sum::<f64>() / 5.0;
    assert!(
        tail < 0.7 * head,
        "loss did not fall: first {head:.4}, last {tail:.4}"
    );
}

#[test]
fn the_latent_cache_keeps_each_patch_with_its_scene_and_terrain() {
    // What the model learns from is only as good as this bookkeeping: every cached patch
    // latent must be the encoding of that scene's patch, and every pair's label ids must name
    // the terrains under its patches.
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 4, 32, 5);
    let vae = vae();
    let dev = candle_core::Device::Cpu;
    let ds = spacer_synth::Dataset::open(&data).expect("dataset");
    let set = spacer_train::load_or_build(&ds, None, 16, &vae, &tmp.path().join("cache"), &dev)
        .expect("latents");
    assert_eq!(set.scenes.len(), 4);
    let max_diff = |a: &candle_core::Tensor, b: &candle_core::Tensor| -> f32 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(0))
            .and_then(|d| d.to_scalar::<f32>())
            .expect("difference")
    };
    let mut rect_patches = 0;
    for (i, rec) in set.scenes.iter().enumerate() {
        let s = ds.get(i).expect("sample");
        let img = spacer_model::encode_images(&vae, std::slice::from_ref(&s.image), 1, &dev)
            .expect("encode image");
        let cached = set.image_latents.get(i).expect("image latent");
        assert!(max_diff(&img.squeeze(0).expect("squeeze"), &cached) < 1e-5);
        assert_eq!(rec.pairs.len(), s.context.pairs.len(), "scene {i}");
        for (j, (cp, p)) in rec.pairs.iter().zip(&s.context.pairs).enumerate() {
            assert_eq!(Some(cp.target.preferred_label), p.preferred_terrain);
            assert_eq!(Some(cp.target.other_label), p.other_terrain);
            assert_eq!(cp.target.strength, p.strength);
            for (patch, idx, terrain) in [
                (&p.preferred, cp.preferred_patch, p.preferred_terrain),
                (&p.other, cp.other_patch, p.other_terrain),
            ] {
                let crop = spacer_model::patch_image(patch, &s.image, 16).expect("patch");
                let want = spacer_model::encode_images(&vae, &[crop], 1, &dev).expect("encode");
                let got = set.patch_latents.get(idx).expect("patch latent");
                assert!(
                    max_diff(&want.squeeze(0).expect("squeeze"), &got) < 1e-5,
                    "scene {i} pair {j}: cached patch latent {idx} is not this patch"
                );
                if let spacer_prefs::Patch::Rect {
                    x,
                    y,
                    width,
                    height,
                } = patch
                {
                    rect_patches += 1;
                    let (w, _) = s.size;
                    let mut inside = 0usize;
                    let mut total = 0usize;
                    for yy in *y..y + height {
                        for xx in *x..x + width {
                            total += 1;
                            let l = s.labels[(yy * w + xx) as usize];
                            inside += usize::from(Some(u32::from(l)) == terrain);
                        }
                    }
                    assert!(
                        inside * 2 > total,
                        "scene {i} pair {j}: only {inside} of {total} patch pixels carry terrain {terrain:?}"
                    );
                }
            }
        }
    }
    assert!(rect_patches > 0, "no in-image patch was checked");
}

#[test]
fn a_warm_start_begins_from_the_checkpoint_weights_and_lambda() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 6, 32, 5);
    let vae = vae();
    let a =
        spacer_train::train_on_datasets(&job(&data, &tmp.path().join("a"), 3, None, false), &vae)
            .expect("source run");
    let source = a.final_checkpoint.expect("source final checkpoint");

    // A warm start with a vanishing learning rate ends where it began: the source weights.
    let mut warm = job(&data, &tmp.path().join("b"), 1, None, false);
    warm.config.seed = 12;
    warm.config.lr = 1e-12;
    warm.config.init_from = Some(source.clone());
    let b = spacer_train::train_on_datasets(&warm, &vae).expect("warm start");
    assert_eq!(b.lambda, a.lambda, "lambda is inherited");
    let read = |dir: &std::path::Path| {
        candle_core::safetensors::load(dir.join("model.safetensors"), &candle_core::Device::Cpu)
            .expect("weights")
    };
    let (wa, wb) = (
        read(&source),
        read(&b.final_checkpoint.expect("warm final")),
    );
    assert_eq!(wa.len(), wb.len());
    for (name, ta) in &wa {
        let as_f32 = |t: &candle_core::Tensor| {
            t.to_dtype(candle_core::DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .expect("f32 values")
        };
        let diff = as_f32(ta)
            .iter()
            .zip(as_f32(&wb[name]))
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert_eq!(diff, 0.0, "{name} moved");
    }

    // A different architecture is refused with a message that says so.
    let mut other = job(&data, &tmp.path().join("c"), 1, None, false);
    other.config.model.heads = 1;
    other.config.init_from = Some(source);
    let err = spacer_train::train_on_datasets(&other, &vae).expect_err("mismatched config");
    assert!(err.to_string().contains("model config differs"), "{err}");
}

#[test]
fn the_latent_term_pulls_the_output_towards_the_encoded_target_costmap() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 4, 32, 7);
    let vae = vae();
    let dev = candle_core::Device::Cpu;
    let ds = spacer_synth::Dataset::open(&data).expect("dataset");
    let cache = tmp.path().join("cache");
    let mut set = spacer_train::load_or_build(&ds, None, 16, &vae, &cache, &dev).expect("latents");

    // The targets are the encoder's latents of each target costmap drawn grey, and they are
    // cached: a second call reads the same values back from the file.
    spacer_train::attach_target_latents(&mut set, &vae, Some(&cache)).expect("target latents");
    let z = set.target_latents.clone().expect("filled");
    let rec = &set.scenes[2];
    let grey = spacer_train::costmap_as_grey(&rec.costmap, rec.size);
    let want = spacer_model::encode_images(&vae, &[grey], 1, &dev).expect("encode");
    let diff = (want.squeeze(0).expect("squeeze") - z.get(2).expect("scene 2"))
        .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .expect("difference");
    assert!(diff < 1e-5, "target latent of scene 2 is off by {diff}");
    let mut again = set.clone();
    again.target_latents = None;
    spacer_train::attach_target_latents(&mut again, &vae, Some(&cache)).expect("cache hit");
    let same = (again.target_latents.expect("filled") - &z)
        .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .expect("difference");
    assert_eq!(same, 0.0);

    // The decoder's floor scores the decoded targets: far better than a flat costmap, not
    // perfect (the decoder blurs and overshoots at region borders), and the same whether the
    // targets were attached or are made on the spot.
    let floor = spacer_train::decoder_floor(&set, &vae, 4).expect("floor");
    assert_eq!(floor.scenes, 4);
    assert!(floor.mae > 0.0 && floor.mae < floor.mae_flat, "{floor:?}");
    assert!(floor.pair_accuracy > 0.9, "{floor:?}");
    let mut bare = set.clone();
    bare.target_latents = None;
    assert_eq!(
        spacer_train::decoder_floor(&bare, &vae, 4).expect("floor"),
        floor
    );

    // The context-only oracle orders every pair right (its levels are the context's own
    // gaps) and beats a flat costmap; through the decoder it is scored against the truth, and
    // the decoder's blur costs it, as it costs the true costmap.
    let (oracle, decoded) =
        spacer_train::context_oracle_floor(&set, Some(&vae), 4).expect("oracle");
    assert_eq!((oracle.scenes, oracle.pairs), (4, floor.pairs));
    assert_eq!(oracle.pair_accuracy, 1.0, "{oracle:?}");
    assert!(oracle.mae < oracle.mae_flat, "{oracle:?}");
    let decoded = decoded.expect("decoder head");
    assert!(decoded.mae > oracle.mae, "{decoded:?} vs {oracle:?}");
    assert!(spacer_train::context_oracle_floor(&set, None, 4)
        .expect("oracle")
        .1
        .is_none());

    // The term is an addition to the paper's loss: total(w) - total(0) = w * latent.
    let cfg = tiny_train(HeadKind::Decoder, 1);
    let (_, net) = spacer_train::init_network(&cfg, Some(&vae), &dev).expect("network");
    let bt = spacer_prefs::BradleyTerry::new(set.beta).expect("beta");
    let loss_cfg = |w: f64| spacer_train::LossConfig {
        mode: cfg.loss,
        lambda: 1.0,
        delta: cfg.huber_delta,
        bradley_terry: bt,
        latent_weight: w,
        normalised_weight: 0.0,
    };
    let ids = [0usize, 1, 2, 3];
    let (_, paper) =
        spacer_train::batch_loss(&net, Some(&vae), &set, &ids, None, &loss_cfg(0.0)).expect("w=0");
    assert!(paper.latent.is_none(), "weight 0 is the paper's loss alone");
    let (_, with) =
        spacer_train::batch_loss(&net, Some(&vae), &set, &ids, None, &loss_cfg(0.5)).expect("w>0");
    let scalar = |t: &candle_core::Tensor| t.to_scalar::<f32>().expect("scalar");
    let lz = scalar(with.latent.as_ref().expect("latent term"));
    assert!(lz > 0.0, "an untrained network is not at its targets");
    let added = scalar(&with.total) - scalar(&paper.total);
    assert!(
        (added - 0.5 * lz).abs() < 1e-5 * (1.0 + lz.abs()),
        "added {added}, expected 0.5 x {lz}"
    );

    // Training with it logs the term, and it falls on this tiny set.
    let mut j = job(&data, &tmp.path().join("run"), 12, None, false);
    j.config.latent_weight = 1.0;
    j.config.lr = 3e-3;
    let report = spacer_train::train_on_datasets(&j, &vae).expect("train");
    let lat: Vec<f64> = report
        .log
        .iter()
        .filter(|r| r.kind == "train")
        .map(|r| r.latent.expect("train records carry the latent term"))
        .collect();
    assert_eq!(lat.len(), 12);
    assert!(
        lat[9..].iter().sum::<f64>() < lat[..3].iter().sum::<f64>(),
        "the latent term did not fall: {lat:?}"
    );

    // Without targets, training refuses rather than silently dropping the term.
    let err = spacer_train::train(
        &j.config,
        &spacer_train::load_or_build(&ds, None, 16, &vae, &cache, &dev).expect("latents"),
        None,
        Some(&vae),
        &spacer_train::TrainOptions {
            out_dir: tmp.path().join("refused"),
            resume: false,
            stop_at: None,
            progress: false,
            data_key: String::new(),
        },
    )
    .expect_err("no target latents");
    assert!(err.to_string().contains("attach_target_latents"), "{err}");
}

#[test]
fn the_normalised_term_is_logged_and_falls() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 8, 32, 9);
    let vae = vae();
    let mut cfg = tiny_train(HeadKind::Light, 30);
    cfg.lr = 3e-3;
    cfg.val_every = 0;
    cfg.checkpoint_every = 0;
    cfg.decode_crop = None;
    cfg.normalised_weight = 1.0;
    let job = TrainJob {
        data,
        val: None,
        config: cfg,
        out: tmp.path().join("run"),
        cache: None,
        resume: false,
        stop_at: None,
        progress: false,
    };
    let report = spacer_train::train_on_datasets(&job, &vae).expect("training");
    let terms: Vec<f64> = report
        .log
        .iter()
        .filter(|l| l.kind == "train")
        .map(|l| {
            l.normalised
                .expect("train records carry the normalised term")
        })
        .collect();
    assert_eq!(terms.len(), 30);
    let head: f64 = terms[..5].iter().sum::<f64>() / 5.0;
    let tail: f64 = terms[terms.len() - 5..].iter().sum::<f64>() / 5.0;
    assert!(tail < head, "the normalised MAE did not fall: {terms:?}");
    // The JSONL log on disk carries it too.
    let text = std::fs::read_to_string(tmp.path().join("run/log.jsonl")).expect("log");
    assert!(text.contains("\"normalised\""));
}

/// The `step` in a checkpoint folder's `state.json`.
fn state_step(dir: &std::path::Path) -> u64 {
    let text = std::fs::read_to_string(dir.join("state.json")).expect("state.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("state json");
    v["step"].as_u64().expect("step")
}

#[test]
fn a_real_validation_keeps_the_best_checkpoint_across_a_resume() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    tiny_dataset(&data, 6, 32, 5);
    let vae = vae();
    let out = tmp.path().join("run");
    let with_every_step = |stop_at, resume| {
        let mut j = job(&data, &out, 4, stop_at, resume);
        j.config.val_every = 1;
        j
    };

    let scores = [0.6, 0.5, 0.3, 0.4];
    let mut seen = Vec::new();
    let mut select = |dir: &std::path::Path| -> spacer_train::Result<spacer_train::Validation> {
        // Each call sees the checkpoint of the step it scores, already written.
        let step = state_step(dir);
        seen.push(step);
        let mut v = spacer_train::Validation::from(scores[seen.len() - 1]);
        v.metrics.insert("val_mae".into(), v.score);
        Ok(v)
    };
    let first = spacer_train::train_on_datasets_selected(
        &with_every_step(Some(3), false),
        &vae,
        Some(&mut select),
    )
    .expect("first part");
    assert_eq!(seen, vec![0, 1, 2, 3]);
    assert_eq!(first.best, Some((2, 0.3)));
    assert_eq!(state_step(&out.join(spacer_train::BEST_DIR)), 2);

    // Resumed: the best so far comes from the log, and a worse score leaves best/ alone.
    let mut calls = 0;
    let mut worse = |_: &std::path::Path| -> spacer_train::Result<spacer_train::Validation> {
        calls += 1;
        Ok(spacer_train::Validation::from(0.35))
    };
    let resumed = spacer_train::train_on_datasets_selected(
        &with_every_step(None, true),
        &vae,
        Some(&mut worse),
    )
    .expect("resumed run");
    assert_eq!(calls, 1);
    assert_eq!(resumed.best, Some((2, 0.3)));
    assert_eq!(state_step(&out.join(spacer_train::BEST_DIR)), 2);
    let real: Vec<(u64, f64)> = resumed
        .log
        .iter()
        .filter(|r| r.kind == spacer_train::REAL_VAL_KIND)
        .map(|r| (r.step, r.loss))
        .collect();
    assert_eq!(
        real,
        vec![(0, 0.6), (1, 0.5), (2, 0.3), (3, 0.4), (4, 0.35)]
    );
    let logged = resumed
        .log
        .iter()
        .find(|r| r.kind == spacer_train::REAL_VAL_KIND)
        .expect("a real validation record");
    assert_eq!(logged.real.get("val_mae"), Some(&0.6));
}
