//! The HTTP API of `spacer serve`, in-process on a free port.

use serde_json::json;

use crate::support::{
    example_context, example_dir, example_manifest, get, post_bytes, post_json, raw_get, wait_job,
    TestServer,
};

fn upload_example(server: &TestServer) -> u64 {
    let bytes = std::fs::read(example_dir().join("terrain.png")).expect("terrain.png");
    let reply = post_bytes(
        &server.url("/api/images?name=terrain.png"),
        "image/png",
        &bytes,
    );
    assert_eq!(
        reply.status,
        200,
        "{}",
        String::from_utf8_lossy(&reply.body)
    );
    let info = reply.json();
    assert_eq!(info["width"], 256);
    info["image_id"].as_u64().expect("image id")
}

fn assert_still_serving(server: &TestServer) {
    let reply = get(&server.url("/api/info"));
    assert_eq!(reply.status, 200, "the server stopped answering");
    assert_eq!(reply.json()["method"], "nearest-patch");
}

#[test]
fn page_costmap_plan_and_exports() {
    let server = TestServer::start(spacer_cli::MAX_UPLOAD_BYTES);
    let page = get(&server.url("/"));
    assert_eq!(page.status, 200);
    assert!(String::from_utf8_lossy(&page.body).contains("id=\"view\""));

    let files = get(&server.url("/api/files")).json();
    assert_eq!(
        files["files"],
        json!(["demo/example.json", "demo/prefs.json", "demo/terrain.png"])
    );

    let image_id = upload_example(&server);
    let job = post_json(
        &server.url("/api/costmap"),
        &json!({ "image_id": image_id, "context": example_context() }),
    );
    assert_eq!(job.status, 202, "{}", job.error_text());
    let costmap = wait_job(&server, job.json()["job_id"].as_u64().expect("job id"));
    assert_eq!(
        (costmap["width"].clone(), costmap["height"].clone()),
        (json!(256), json!(256))
    );
    // The costmap follows the context: every pair's preferred patch is cheaper.
    for pair in costmap["pairs"].as_array().expect("pairs") {
        let (a, b) = (
            pair["preferred_mean"].as_f64().expect("mean"),
            pair["other_mean"].as_f64().expect("mean"),
        );
        assert!(a < b, "preferred {a} should cost less than other {b}");
    }
    // The example's pairs share patches, so the context is linked and consistent.
    assert_eq!(costmap["warnings"], json!([]));
    let png = get(&server.url(costmap["url"].as_str().expect("url")));
    assert_eq!(png.status, 200);
    let picture = image::load_from_memory(&png.body).expect("costmap PNG decodes");
    assert_eq!((picture.width(), picture.height()), (256, 256));

    let manifest = example_manifest();
    let costmap_id = costmap["costmap_id"].as_u64().expect("costmap id");
    let job = post_json(
        &server.url("/api/plan"),
        &json!({ "costmap_id": costmap_id, "start": manifest["start"], "goal": manifest["goal"] }),
    );
    assert_eq!(job.status, 202, "{}", job.error_text());
    let plan = wait_job(&server, job.json()["job_id"].as_u64().expect("job id"));
    let path = plan["path"].as_array().expect("path");
    assert!(path.len() >= 2);
    let first = &path[0];
    let last = &path[path.len() - 1];
    let near = |p: &serde_json::Value, q: &serde_json::Value| {
        let d = |i: usize| p[i].as_f64().expect("x") - q[i].as_f64().expect("y");
        (d(0).powi(2) + d(1).powi(2)).sqrt() < 2.0
    };
    assert!(
        near(first, &manifest["start"]) && near(last, &manifest["goal"]),
        "{first} {last}"
    );
    assert!(plan["length_m"].as_f64().expect("length") > 10.0);

    // Exports for download.
    let base = format!("/api/costmaps/{costmap_id}/export");
    let pgm = get(&server.url(&format!("{base}/map.pgm")));
    assert_eq!(pgm.status, 200);
    assert!(pgm.body.starts_with(b"P5\n256 256\n255\n"));
    let yaml = get(&server.url(&format!("{base}/map.yaml")));
    assert!(String::from_utf8_lossy(&yaml.body).contains("image: map.pgm"));
    let nav2 = get(&server.url(&format!("{base}/map.pgm?nav2=1")));
    assert!(
        nav2.body[15..].iter().all(|&v| v <= 252),
        "graded Nav2 costs only"
    );
    let npy = get(&server.url(&format!("{base}/map.npy")));
    assert!(npy.body.starts_with(b"\x93NUMPY"));
    assert_eq!(get(&server.url(&format!("{base}/map.tiff"))).status, 400);
}

/// A context whose pairs share no patch still gets its costmap, with a warning that says its
/// groups' levels cannot be compared and which pairs form each group.
#[test]
fn an_unlinked_context_is_answered_with_a_warning() {
    let server = TestServer::start(spacer_cli::MAX_UPLOAD_BYTES);
    let image_id = upload_example(&server);
    let mut context = example_context();
    // Move the second pair's preferred patch (the first pair's other patch) by a few pixels.
    let x = context["pairs"][1]["preferred"]["x"].as_u64().expect("x");
    context["pairs"][1]["preferred"]["x"] = json!(x - 3);
    context["pairs"].as_array_mut().expect("pairs").truncate(2);
    let job = post_json(
        &server.url("/api/costmap"),
        &json!({ "image_id": image_id, "context": context }),
    );
    assert_eq!(job.status, 202, "{}", job.error_text());
    let costmap = wait_job(&server, job.json()["job_id"].as_u64().expect("job id"));
    let warnings = costmap["warnings"].as_array().expect("warnings");
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    let text = warnings[0].as_str().expect("text");
    assert!(
        text.starts_with("the pairs form 2 groups that no pair links (pair 0; pair 1)"),
        "{text}"
    );
}

#[test]
fn elicitation_rounds_end_in_a_full_context() {
    let server = TestServer::start(spacer_cli::MAX_UPLOAD_BYTES);
    let image_id = upload_example(&server);
    let manifest = example_manifest();
    let mut context = example_context();
    context["pairs"].as_array_mut().expect("pairs").truncate(2);
    let reply = post_json(
        &server.url("/api/elicit"),
        &json!({ "image_id": image_id, "context": context, "start": manifest["start"], "goal": manifest["goal"], "candidates": 2, "rounds_per_pair": 1 }),
    );
    assert_eq!(reply.status, 202, "{}", reply.error_text());
    let started = reply.json();
    let elicit_id = started["elicit_id"].as_u64().expect("id");
    let mut job_id = started["job_id"].as_u64().expect("job");
    let mut rounds = 0;
    let done = loop {
        let round = wait_job(&server, job_id);
        let candidates = round["candidates"].as_array().expect("candidates");
        assert_eq!(candidates.len(), 2);
        let strengths: Vec<f64> = candidates
            .iter()
            .map(|c| c["strength"].as_f64().expect("s"))
            .collect();
        assert_eq!(strengths, vec![0.25, 0.75]);
        let png = get(&server.url(candidates[1]["url"].as_str().expect("url")));
        assert!(
            image::load_from_memory(&png.body).is_ok(),
            "candidate overlay decodes"
        );
        // Before the pick, a pick out of range is refused and the round stays.
        let bad = post_json(
            &server.url(&format!("/api/elicit/{elicit_id}/choose")),
            &json!({ "index": 7 }),
        );
        assert_eq!(bad.status, 400, "{}", bad.error_text());
        let reply = post_json(
            &server.url(&format!("/api/elicit/{elicit_id}/choose")),
            &json!({ "index": 1 }),
        );
        rounds += 1;
        let body = reply.json();
        if body["done"] == json!(true) {
            break body;
        }
        job_id = body["job_id"].as_u64().expect("next job");
    };
    assert_eq!(rounds, 2);
    let pairs = done["context"]["pairs"].as_array().expect("pairs");
    assert_eq!(done["context"]["version"], 1);
    for p in pairs {
        assert_eq!(p["strength"].as_f64().expect("strength"), 0.75);
    }
    // The saved context is a valid context for the image.
    spacer_prefs::PreferenceContext::from_json_str(&done["context"].to_string(), Some((256, 256)))
        .expect("valid context");
}

/// Every kind of bad input gets a clear error, and the server keeps serving after each.
#[test]
fn bad_input_is_refused_and_the_server_keeps_serving() {
    let example_len = std::fs::metadata(example_dir().join("terrain.png"))
        .expect("png")
        .len() as usize;
    let limit = example_len + 4096;
    let server = TestServer::start(limit);
    let image_id = upload_example(&server);

    // Oversize upload.
    let big = vec![0u8; limit + 1];
    let reply = post_bytes(&server.url("/api/images"), "image/png", &big);
    assert_eq!(reply.status, 413);
    assert!(
        reply.error_text().contains("limit"),
        "{}",
        reply.error_text()
    );
    assert_still_serving(&server);

    // Not an image.
    let reply = post_bytes(
        &server.url("/api/images"),
        "image/png",
        b"this is not a picture at all",
    );
    assert_eq!(reply.status, 400, "{}", reply.error_text());
    assert!(
        reply.error_text().contains("PNG or JPEG"),
        "{}",
        reply.error_text()
    );
    // A PNG cut short.
    let png = std::fs::read(example_dir().join("terrain.png")).expect("png");
    let reply = post_bytes(
        &server.url("/api/images"),
        "image/png",
        &png[..png.len().min(2000)],
    );
    assert!(
        matches!(reply.status, 400 | 415),
        "{} {}",
        reply.status,
        reply.error_text()
    );
    assert_still_serving(&server);

    // Absurd dimensions: a tiny PNG whose header claims 100000 x 100000 pixels.
    let reply = post_bytes(
        &server.url("/api/images"),
        "image/png",
        &png_claiming(100_000, 100_000),
    );
    assert_eq!(reply.status, 413, "{}", reply.error_text());
    assert!(
        reply.error_text().contains("100000 x 100000"),
        "{}",
        reply.error_text()
    );
    assert_still_serving(&server);

    // Malformed JSON, and JSON of the wrong shape.
    let reply = post_bytes(
        &server.url("/api/costmap"),
        "application/json",
        b"{\"image_id\": 1, ",
    );
    assert_eq!(reply.status, 400);
    assert!(
        reply.error_text().contains("malformed JSON"),
        "{}",
        reply.error_text()
    );
    let reply = post_json(
        &server.url("/api/costmap"),
        &json!({ "image_id": image_id, "context": { "version": 1, "pairs": "no" } }),
    );
    assert_eq!(reply.status, 400, "{}", reply.error_text());
    let reply = post_json(
        &server.url("/api/costmap"),
        &json!({ "image_id": image_id, "context": { "version": 1, "pairs": [
        { "preferred": { "kind": "rect", "x": 250, "y": 0, "width": 16, "height": 16 }, "other": { "kind": "rect", "x": 0, "y": 0, "width": 8, "height": 8 }, "strength": 0.5 } ] } }),
    );
    assert_eq!(
        reply.status,
        400,
        "a patch outside the image: {}",
        reply.error_text()
    );
    let reply = post_json(
        &server.url("/api/costmap"),
        &json!({ "image_id": 999_999, "context": example_context() }),
    );
    assert_eq!(reply.status, 404);
    let reply = post_json(
        &server.url("/api/plan"),
        &json!({ "costmap_id": 999_999, "start": [0, 0], "goal": [1, 1] }),
    );
    assert_eq!(reply.status, 404);
    assert_still_serving(&server);

    // Paths outside the served folder, sent verbatim (no client-side normalisation).
    for path in [
        "/files/../Cargo.toml",
        "/files/demo/../../etc/passwd",
        "/files/%2e%2e/%2e%2e/etc/passwd",
        "/files//etc/passwd",
    ] {
        let (status, body) = raw_get(server.addr(), path);
        assert_eq!(status, 403, "{path}: {body}");
        assert!(body.contains("outside the served folder"), "{path}: {body}");
    }
    let (status, _) = raw_get(server.addr(), "/files/demo/terrain.png");
    assert_eq!(status, 200);
    let reply = post_json(
        &server.url("/api/images/open"),
        &json!({ "path": "../../etc/passwd" }),
    );
    assert_eq!(reply.status, 403, "{}", reply.error_text());
    let reply = post_json(
        &server.url("/api/images/open"),
        &json!({ "path": "/etc/passwd" }),
    );
    assert_eq!(reply.status, 403, "{}", reply.error_text());
    let reply = post_json(
        &server.url("/api/images/open"),
        &json!({ "path": "demo/prefs.json" }),
    );
    assert_eq!(
        reply.status,
        400,
        "a JSON file is not an image: {}",
        reply.error_text()
    );
    let reply = post_json(
        &server.url("/api/images/open"),
        &json!({ "path": "demo/terrain.png" }),
    );
    assert_eq!(reply.status, 200, "{}", reply.error_text());

    // Unknown endpoints and methods.
    assert_eq!(get(&server.url("/api/nothing")).status, 404);
    assert_eq!(get(&server.url("/api/jobs/notanumber")).status, 400);
    assert_still_serving(&server);
}

/// A valid 1 x 1 PNG whose IHDR is rewritten to claim `width x height` (CRC fixed up).
fn png_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut bytes = Vec::new();
    image::RgbImage::new(1, 1)
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .expect("encode");
    // Signature (8), length (4), "IHDR" (4), then width and height.
    bytes[16..20].copy_from_slice(&width.to_be_bytes());
    bytes[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = crc32(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    bytes
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}
