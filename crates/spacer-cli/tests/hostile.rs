//! `spacer serve` under hostile or careless clients: stalled uploads, huge request heads, job
//! floods, other sites' pages, damaged images, and the figures it reports.

use std::io::Write;
use std::net::TcpStream;
use std::time::{Duration, Instant};

use serde_json::json;

use crate::support::{
    example_context, example_dir, get, post_bytes, post_json, ramp_engine, raw_post, raw_request,
    wait_job, TestServer,
};

fn upload(server: &TestServer) -> u64 {
    let bytes = std::fs::read(example_dir().join("terrain.png")).expect("terrain.png");
    let reply = post_bytes(&server.url("/api/images?name=t.png"), "image/png", &bytes);
    assert_eq!(reply.status, 200, "{}", reply.error_text());
    reply.json()["image_id"].as_u64().expect("image id")
}

fn quick_timeouts(cfg: &mut spacer_cli::ServeConfig) {
    cfg.limits.body_idle_timeout = Duration::from_secs(1);
    cfg.limits.header_timeout = Duration::from_secs(1);
}

/// Failure 1: uploads that send their head and then nothing no longer hold up other clients,
/// and are cut off by the body timeout.
#[test]
fn stalled_uploads_do_not_block_other_clients() {
    let server = TestServer::start_with(crate::support::engine(), quick_timeouts);
    let addr = server.addr();
    let stalled: Vec<TcpStream> = (0..8)
        .map(|_| {
            let mut s = TcpStream::connect(addr).expect("connect");
            write!(
                s,
                "POST /api/images HTTP/1.1\r\nHost: {addr}\r\nContent-Type: image/png\r\nContent-Length: 10000000\r\n\r\n"
            )
            .expect("send head");
            s
        })
        .collect();
    std::thread::sleep(Duration::from_millis(100));
    let t0 = Instant::now();
    let reply = get(&server.url("/api/info"));
    assert_eq!(reply.status, 200);
    assert!(
        t0.elapsed() < Duration::from_millis(900),
        "{:?}",
        t0.elapsed()
    );
    for mut s in stalled {
        s.set_read_timeout(Some(Duration::from_secs(10)))
            .expect("timeout");
        let mut answer = String::new();
        let _ = std::io::Read::read_to_string(&mut s, &mut answer);
        assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
        assert!(answer.contains("stalled"), "{answer}");
    }
    // A client that never finishes its head is dropped too.
    let mut half = TcpStream::connect(addr).expect("connect");
    write!(half, "GET /api/info HTTP/1.1\r\nHost: {addr}\r\n").expect("send");
    half.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    let mut rest = Vec::new();
    let t0 = Instant::now();
    let _ = std::io::Read::read_to_end(&mut half, &mut rest);
    assert!(t0.elapsed() < Duration::from_secs(5), "head timeout");
    assert_eq!(get(&server.url("/api/info")).status, 200);
}

/// Failure 4: a request head beyond the limit is refused early, and memory stays bounded.
#[test]
fn oversized_request_heads_are_refused() {
    let server = TestServer::start(spacer_cli::MAX_UPLOAD_BYTES);
    let addr = server.addr();
    let mut request = format!("GET /api/info HTTP/1.1\r\nHost: {addr}\r\n").into_bytes();
    let filler = format!("X-Filler: {}\r\n", "a".repeat(1000));
    for _ in 0..2048 {
        request.extend_from_slice(filler.as_bytes());
    }
    request.extend_from_slice(b"\r\n");
    let (status, _) = raw_request(addr, &request);
    assert!(
        matches!(status, 431 | 400 | 0),
        "2 MiB of headers answered {status}"
    );
    assert_eq!(get(&server.url("/api/info")).status, 200);
}

/// Failure 2: the job queue has a depth; beyond it 503 with Retry-After; queued jobs answer
/// "queued"; jobs whose image was evicted are cancelled, not run.
#[test]
fn the_job_queue_is_bounded_and_evicted_work_is_cancelled() {
    let server = TestServer::start_with(ramp_engine(5.0, Duration::from_millis(300)), |cfg| {
        cfg.limits.job_queue_depth = 3;
        cfg.limits.images = spacer_cli::StoreLimits::new(1, 64 * 1024 * 1024);
    });
    let image_id = upload(&server);
    let body = json!({ "image_id": image_id, "context": example_context() });
    let mut accepted = Vec::new();
    let mut refused = 0;
    for _ in 0..10 {
        let reply = post_json(&server.url("/api/costmap"), &body);
        match reply.status {
            202 => accepted.push(reply.json()["job_id"].as_u64().expect("job id")),
            503 => {
                refused += 1;
                assert!(
                    reply.error_text().contains("waiting"),
                    "{}",
                    reply.error_text()
                );
            }
            other => panic!("answered {other}: {}", reply.error_text()),
        }
    }
    assert!(
        accepted.len() <= 4,
        "one running and three queued at most: {accepted:?}"
    );
    assert!(refused >= 6, "{refused}");
    let raw = raw_request(
        server.addr(),
        &raw_post(
            &server.addr().to_string(),
            "/api/costmap",
            "Content-Type: application/json\r\n",
            body.to_string().as_bytes(),
        ),
    );
    assert_eq!(raw.0, 503);
    let last = *accepted.last().expect("some job accepted");
    let queued = get(&server.url(&format!("/api/jobs/{last}")));
    assert_eq!(queued.status, 200, "a queued job is visible");
    assert_eq!(queued.json()["state"], "queued");
    // A second upload evicts the first image: the queued jobs on it are cancelled.
    upload(&server);
    let mut cancelled = 0;
    for id in &accepted {
        let deadline = Instant::now() + Duration::from_secs(30);
        let job = loop {
            let job = get(&server.url(&format!("/api/jobs/{id}"))).json();
            if job["state"] == "done" || job["state"] == "failed" {
                break job;
            }
            assert!(Instant::now() < deadline, "{job}");
            std::thread::sleep(Duration::from_millis(20));
        };
        if job["state"] == "failed" {
            assert!(
                job["error"].as_str().unwrap_or("").contains("cancelled"),
                "{job}"
            );
            cancelled += 1;
        }
    }
    assert!(cancelled >= 1, "queued jobs on the evicted image still ran");
}

/// Failure 3: the Host and Origin checks and the Content-Type of bodies.
#[test]
fn other_sites_cannot_drive_or_read_the_server() {
    let server = TestServer::start(spacer_cli::MAX_UPLOAD_BYTES);
    let addr = server.addr();
    let me = addr.to_string();
    let port = addr.port();
    let open = json!({ "path": "demo/terrain.png" }).to_string();
    let post = |host: &str, headers: &str| {
        raw_request(
            addr,
            &raw_post(host, "/api/images/open", headers, open.as_bytes()),
        )
    };
    let json_type = "Content-Type: application/json\r\n";
    // The attack from the report: another Host, another Origin, text/plain.
    let evil = format!("evil.example:{port}");
    let (status, body) = post(
        &evil,
        "Origin: http://evil.example\r\nContent-Type: text/plain\r\n",
    );
    assert_eq!(status, 403, "{body}");
    assert!(body.contains("does not name this server"), "{body}");
    // DNS rebinding: reads with a foreign Host are refused too.
    let (status, _) = raw_request(
        addr,
        format!("GET /api/files HTTP/1.1\r\nHost: {evil}\r\nConnection: close\r\n\r\n").as_bytes(),
    );
    assert_eq!(status, 403);
    // The right Host, a foreign Origin.
    let (status, body) = post(&me, &format!("Origin: http://evil.example\r\n{json_type}"));
    assert_eq!(status, 403, "{body}");
    assert!(body.contains("cross-origin"), "{body}");
    let (status, _) = post(&me, &format!("Origin: null\r\n{json_type}"));
    assert_eq!(status, 403);
    // Bodies a form or text/plain POST could send are refused.
    for content_type in [
        "text/plain",
        "application/x-www-form-urlencoded",
        "multipart/form-data; boundary=x",
    ] {
        let (status, body) = post(&me, &format!("Content-Type: {content_type}\r\n"));
        assert_eq!(status, 415, "{content_type}: {body}");
    }
    let (status, _) = post(&me, "");
    assert_eq!(status, 415, "no Content-Type");
    let png = std::fs::read(example_dir().join("terrain.png")).expect("png");
    let (status, _) = raw_request(
        addr,
        &raw_post(&me, "/api/images", "Content-Type: text/plain\r\n", &png),
    );
    assert_eq!(status, 415);
    // Same origin, and the loopback names, are fine.
    let (status, body) = post(&me, &format!("Origin: http://{me}\r\n{json_type}"));
    assert_eq!(status, 200, "{body}");
    for host in [format!("localhost:{port}"), format!("[::1]:{port}")] {
        let (status, body) = post(&host, json_type);
        assert_eq!(status, 200, "{host}: {body}");
    }
}

/// `--allow-host` adds names, for a server bound to every address.
#[test]
fn allow_host_admits_extra_names() {
    let server = TestServer::start_with(crate::support::engine(), |cfg| {
        cfg.bind = std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED);
        cfg.allow_hosts = vec!["robot.local".to_owned()];
    });
    let port = server.addr().port();
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let get_as = |host: &str| {
        raw_request(
            addr,
            format!("GET /api/info HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n")
                .as_bytes(),
        )
        .0
    };
    assert_eq!(get_as(&format!("robot.local:{port}")), 200);
    assert_eq!(get_as(&format!("127.0.0.1:{port}")), 200);
    assert_eq!(get_as(&format!("other.local:{port}")), 403);
}

fn jpeg_bytes() -> Vec<u8> {
    let image = image::open(example_dir().join("terrain.png"))
        .expect("terrain")
        .into_rgb8();
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 85)
        .encode_image(&image)
        .expect("encode");
    bytes
}

/// Failure 6: a truncated JPEG, or one whose header claims more pixels than its data holds,
/// is a 400, not a grey-padded image.
#[test]
fn damaged_jpegs_are_refused_by_the_server() {
    let server = TestServer::start(spacer_cli::MAX_UPLOAD_BYTES);
    let jpeg = jpeg_bytes();
    let whole = post_bytes(&server.url("/api/images"), "image/jpeg", &jpeg);
    assert_eq!(whole.status, 200, "{}", whole.error_text());
    let half = post_bytes(
        &server.url("/api/images"),
        "image/jpeg",
        &jpeg[..jpeg.len() / 2],
    );
    assert_eq!(half.status, 400, "{}", half.error_text());
    assert!(
        half.error_text().contains("damaged JPEG"),
        "{}",
        half.error_text()
    );
    let mut edited = jpeg.clone();
    let sof = edited
        .windows(2)
        .position(|w| w == [0xFF, 0xC0])
        .expect("baseline frame")
        + 5;
    edited[sof..sof + 4].copy_from_slice(&[0x10, 0x00, 0x10, 0x00]);
    let big = post_bytes(&server.url("/api/images"), "image/jpeg", &edited);
    assert_eq!(big.status, 400, "{}", big.error_text());
    assert_eq!(get(&server.url("/api/info")).status, 200);
}

/// Failure 7: the achieved strength of each pair is the Bradley-Terry forward model at the
/// costmap method's beta (here 5), not at beta 1.
#[test]
fn achieved_strengths_use_the_methods_beta() {
    let server = TestServer::start_with(ramp_engine(5.0, Duration::ZERO), |_| {});
    let image_id = upload(&server);
    let job = post_json(
        &server.url("/api/costmap"),
        &json!({ "image_id": image_id, "context": example_context() }),
    );
    assert_eq!(job.status, 202, "{}", job.error_text());
    let costmap = wait_job(&server, job.json()["job_id"].as_u64().expect("job"));
    let beta5 = spacer_prefs::BradleyTerry::new(5.0).expect("beta");
    let pairs = costmap["pairs"].as_array().expect("pairs");
    assert!(!pairs.is_empty());
    for pair in pairs {
        let a = pair["preferred_mean"].as_f64().expect("mean") as f32;
        let b = pair["other_mean"].as_f64().expect("mean") as f32;
        let achieved = pair["achieved_strength"].as_f64().expect("strength");
        let expected = f64::from(beta5.strength_from_gap(b - a));
        assert!(
            (achieved - expected).abs() < 1e-5,
            "{achieved} vs {expected}"
        );
        if (b - a).abs() > 0.05 {
            let beta1 = f64::from(spacer_prefs::BradleyTerry::default().strength_from_gap(b - a));
            assert!((achieved - beta1).abs() > 1e-3, "still beta 1: {achieved}");
        }
    }
}

/// The shipped anchored checkpoint's scale is its training beta, 5.
#[test]
fn the_anchored_checkpoint_reports_its_training_beta() {
    let dir = crate::support::workspace_root().join("data/checkpoints/spacer-anchored");
    assert_eq!(spacer_cli::anchor_beta(&dir).expect("reads"), Some(5.0));
    assert!(spacer_cli::parse_anchor_beta(b"{\"synth\": {\"beta\": -1}}").is_err());
}

/// Smaller ones: names outside the folder through symlinks are not listed; elicitation
/// counts out of range are a 400.
#[test]
fn listing_and_elicitation_arguments() {
    let server = TestServer::start(spacer_cli::MAX_UPLOAD_BYTES);
    let outside = tempfile::tempdir().expect("tempdir");
    std::fs::write(outside.path().join("secret.png"), b"x").expect("write");
    std::fs::write(outside.path().join("secret.json"), b"{}").expect("write");
    std::os::unix::fs::symlink(outside.path(), server.root().join("linked")).expect("symlink");
    std::os::unix::fs::symlink(
        outside.path().join("secret.png"),
        server.root().join("demo/alias.png"),
    )
    .expect("symlink");
    let files = get(&server.url("/api/files")).json();
    assert_eq!(
        files["files"],
        json!(["demo/example.json", "demo/prefs.json", "demo/terrain.png"])
    );
    let image_id = upload(&server);
    let manifest = crate::support::example_manifest();
    for candidates in [
        json!(-3),
        json!(1e20),
        json!(1),
        json!(6),
        json!("3"),
        json!(2.5),
    ] {
        let reply = post_json(
            &server.url("/api/elicit"),
            &json!({ "image_id": image_id, "context": example_context(), "start": manifest["start"], "goal": manifest["goal"], "candidates": candidates }),
        );
        assert_eq!(reply.status, 400, "{candidates}: {}", reply.error_text());
        assert!(
            reply.error_text().contains("candidates"),
            "{}",
            reply.error_text()
        );
    }
    let reply = post_json(
        &server.url("/api/elicit"),
        &json!({ "image_id": image_id, "context": example_context(), "start": manifest["start"], "goal": manifest["goal"], "rounds_per_pair": 0 }),
    );
    assert_eq!(reply.status, 400, "{}", reply.error_text());
}
