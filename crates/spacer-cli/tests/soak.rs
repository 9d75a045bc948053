//! A `spacer serve` process on loopback under stalled uploads, oversized request heads, a job
//! flood and cross-origin POSTs at once, while a well-behaved client gets its costmap. The
//! server's peak memory (`VmHWM` of the child process) must stay under [`PEAK_RSS_BOUND`],
//! and Ctrl-C (SIGINT) stops it gracefully. It prints the figures it measured.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::json;

use crate::support::{example_context, example_dir, raw_post, vae_dir};

/// The bound on the server's peak resident memory under the soak (the frozen encoder, the
/// runtime and the stores' budgets for 256 px images fit well inside it).
const PEAK_RSS_BOUND: u64 = 1024 * 1024 * 1024;

/// The `spacer serve` child, killed by its own pid when dropped.
struct ServeProcess {
    child: Child,
    addr: SocketAddr,
    _root: tempfile::TempDir,
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_serve() -> ServeProcess {
    let root = tempfile::tempdir().expect("tempdir");
    let demo = root.path().join("demo");
    std::fs::create_dir_all(&demo).expect("mkdir");
    std::fs::copy(example_dir().join("terrain.png"), demo.join("terrain.png")).expect("copy");
    let mut child = Command::new(env!("CARGO_BIN_EXE_spacer"))
        .args([
            "serve",
            "--method",
            "nearest-patch",
            "--port",
            "0",
            "--root",
        ])
        .arg(root.path())
        .arg("--vae-dir")
        .arg(vae_dir())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spacer serve starts");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("first line");
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    ServeProcess {
        child,
        addr,
        _root: root,
    }
}

/// Tallies of what the server answered.
#[derive(Default)]
struct Tally {
    served: AtomicUsize,
    rejected: AtomicUsize,
    timed_out: AtomicUsize,
}

impl Tally {
    fn count(&self, status: u16) {
        let bucket = match status {
            200..=299 => &self.served,
            408 | 0 => &self.timed_out,
            _ => &self.rejected,
        };
        bucket.fetch_add(1, Ordering::SeqCst);
    }
}

/// Sends `request` and returns the status (0: closed without an answer) and the body.
fn send(addr: SocketAddr, request: &[u8]) -> (u16, String) {
    let Ok(mut stream) = TcpStream::connect(addr) else {
        return (0, String::new());
    };
    let _ = stream.set_read_timeout(Some(Duration::from_secs(40)));
    let _ = stream.write_all(request);
    let mut raw = Vec::new();
    let _ = stream.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).into_owned();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_owned())
        .unwrap_or_default();
    (status, body)
}

fn get(addr: SocketAddr, path: &str) -> (u16, String) {
    send(
        addr,
        format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes(),
    )
}

fn post_json(addr: SocketAddr, path: &str, body: &serde_json::Value, extra: &str) -> (u16, String) {
    let headers = format!("Content-Type: application/json\r\n{extra}");
    send(
        addr,
        &raw_post(
            &addr.to_string(),
            path,
            &headers,
            body.to_string().as_bytes(),
        ),
    )
}

fn peak_rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map(|kb| kb * 1024)
        .expect("VmHWM")
}

fn upload(addr: SocketAddr) -> u64 {
    let png = std::fs::read(example_dir().join("terrain.png")).expect("png");
    let (status, body) = send(
        addr,
        &raw_post(
            &addr.to_string(),
            "/api/images?name=t.png",
            "Content-Type: image/png\r\n",
            &png,
        ),
    );
    assert_eq!(status, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).expect("json");
    v["image_id"].as_u64().expect("image id")
}

/// The well-behaved client: upload, ask for a costmap (waiting out 503s as Retry-After
/// says), poll the job, fetch the costmap's picture.
fn good_client(addr: SocketAddr, deadline: Instant) -> Result<u64, String> {
    let image_id = upload(addr);
    let body = json!({ "image_id": image_id, "context": example_context() });
    let job_id = loop {
        let (status, text) = post_json(addr, "/api/costmap", &body, "");
        if status == 202 {
            let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| e.to_string())?;
            break v["job_id"].as_u64().ok_or("no job id")?;
        }
        if status != 503 || Instant::now() > deadline {
            return Err(format!("costmap request answered {status}: {text}"));
        }
        std::thread::sleep(Duration::from_millis(250));
    };
    loop {
        let (status, text) = get(addr, &format!("/api/jobs/{job_id}"));
        let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        match (status, v["state"].as_str()) {
            (200, Some("done")) => {
                let id = v["result"]["costmap_id"].as_u64().ok_or("no costmap id")?;
                let (status, _) = get(addr, &format!("/api/costmaps/{id}.png"));
                return if status == 200 {
                    Ok(id)
                } else {
                    Err(format!("png: {status}"))
                };
            }
            (200, Some("failed")) => return Err(format!("job failed: {text}")),
            _ if Instant::now() > deadline => return Err(format!("job not done: {text}")),
            _ => std::thread::sleep(Duration::from_millis(100)),
        }
    }
}

fn spawn_hostiles(
    addr: SocketAddr,
    tally: &Arc<Tally>,
    image_id: u64,
) -> Vec<std::thread::JoinHandle<()>> {
    let mut threads = Vec::new();
    // Stalled uploads: a head promising 10 MB, then nothing.
    for _ in 0..16 {
        let tally = tally.clone();
        threads.push(std::thread::spawn(move || {
            let head = format!("POST /api/images HTTP/1.1\r\nHost: {addr}\r\nContent-Type: image/png\r\nContent-Length: 10000000\r\n\r\n");
            tally.count(send(addr, head.as_bytes()).0);
        }));
    }
    // Oversized request heads: 1 MiB of headers each.
    for _ in 0..8 {
        let tally = tally.clone();
        threads.push(std::thread::spawn(move || {
            let mut request = format!("GET /api/info HTTP/1.1\r\nHost: {addr}\r\n").into_bytes();
            let filler = format!("X-Filler: {}\r\n", "b".repeat(1022));
            for _ in 0..1024 {
                request.extend_from_slice(filler.as_bytes());
            }
            request.extend_from_slice(b"\r\n");
            // Refused with 431, or the connection closed mid-send: either way, rejected.
            let status = send(addr, &request).0;
            tally.count(if status == 0 { 431 } else { status });
        }));
    }
    // A job flood and cross-origin POSTs.
    for t in 0..4 {
        let tally = tally.clone();
        threads.push(std::thread::spawn(move || {
            let body = json!({ "image_id": image_id, "context": example_context() });
            for i in 0..15 {
                let origin = if (i + t) % 3 == 0 {
                    "Origin: http://evil.example\r\n"
                } else {
                    ""
                };
                tally.count(post_json(addr, "/api/costmap", &body, origin).0);
                let open = json!({ "path": "demo/terrain.png" });
                let evil = format!("Origin: http://evil.example:{}\r\n", addr.port());
                tally.count(post_json(addr, "/api/images/open", &open, &evil).0);
            }
        }));
    }
    threads
}

#[test]
fn serve_holds_under_hostile_load() {
    let t0 = Instant::now();
    let server = start_serve();
    let addr = server.addr;
    let tally = Arc::new(Tally::default());
    let flood_image = upload(addr);
    let hostiles = spawn_hostiles(addr, &tally, flood_image);
    std::thread::sleep(Duration::from_millis(200));
    let info_t0 = Instant::now();
    let (status, _) = get(addr, "/api/info");
    let info_latency = info_t0.elapsed();
    assert_eq!(status, 200, "the server stopped answering under load");
    let good = good_client(addr, t0 + Duration::from_secs(40));
    for h in hostiles {
        h.join().expect("hostile client thread");
    }
    let peak = peak_rss_bytes(server.child.id());
    let (served, rejected, timed_out) = (
        tally.served.load(Ordering::SeqCst),
        tally.rejected.load(Ordering::SeqCst),
        tally.timed_out.load(Ordering::SeqCst),
    );
    println!(
        "soak: {served} hostile requests served, {rejected} rejected, {timed_out} timed out; \
         /api/info under load in {} ms; well-behaved client: {good:?}; \
         server peak memory {:.1} MiB (bound {} MiB); {:.1} s",
        info_latency.as_millis(),
        peak as f64 / (1024.0 * 1024.0),
        PEAK_RSS_BOUND / (1024 * 1024),
        t0.elapsed().as_secs_f64()
    );
    assert!(
        good.is_ok(),
        "the well-behaved client got no costmap: {good:?}"
    );
    assert!(info_latency < Duration::from_secs(2), "{info_latency:?}");
    assert_eq!(timed_out, 16, "every stalled upload is cut off");
    assert!(
        rejected >= 8 + 60,
        "oversized heads and cross-origin POSTs: {rejected}"
    );
    assert!(peak < PEAK_RSS_BOUND, "peak memory {peak} bytes");
    // Ctrl-C stops the server gracefully.
    let mut server = server;
    let pid = server.child.id().to_string();
    let signalled = Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .expect("kill");
    assert!(signalled.success());
    let stop_deadline = Instant::now() + Duration::from_secs(10);
    let exit = loop {
        if let Some(status) = server.child.try_wait().expect("wait") {
            break status;
        }
        assert!(
            Instant::now() < stop_deadline,
            "the server did not stop on SIGINT"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(exit.success(), "{exit:?}");
    assert!(t0.elapsed() < Duration::from_secs(60), "{:?}", t0.elapsed());
}
