//! The page end to end in headless Chromium, driven through chromedriver's WebDriver HTTP API:
//! open the example, click two pairs of patches, move a strength slider, see a costmap, click a
//! start and a goal, see a path, run one elicitation, trip an error, and save a screenshot
//! under `target/browser-artifacts/`.
//!
//! When chromium or chromedriver is not installed it fails on CI (`CI=true`) and elsewhere
//! skips with a printed message saying how to install them
//! (`bash scripts/install-browser-test-deps.sh`, which CI runs first).

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine as _;
use serde_json::{json, Value};

use crate::support::{example_manifest, workspace_root, TestServer};

fn find_binary(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    for name in names {
        for dir in std::env::split_paths(&path).chain([
            PathBuf::from("/usr/bin"),
            PathBuf::from("/usr/lib/chromium"),
        ]) {
            let candidate = dir.join(name);
            if candidate.is_file() {
                return Some(candidate);
            }
        }
    }
    None
}

/// Whether this runs on CI (`CI` set to anything but empty, `0` or `false`).
fn on_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| !matches!(v.trim(), "" | "0" | "false"))
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// chromedriver, killed (by its own pid) when dropped.
struct Driver {
    child: Child,
    base: String,
    session: Option<String>,
    _profile: tempfile::TempDir,
}

impl Drop for Driver {
    fn drop(&mut self) {
        if let Some(s) = self.session.take() {
            let _ = ureq::delete(&format!("{}/session/{s}", self.base)).call();
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn call(method: &str, url: &str, body: Option<&Value>) -> Value {
    let req = ureq::request(method, url).timeout(Duration::from_secs(90));
    let result = match body {
        Some(b) => req
            .set("Content-Type", "application/json")
            .send_string(&b.to_string()),
        None => req.call(),
    };
    let response = match result {
        Ok(r) => r,
        Err(ureq::Error::Status(code, r)) => {
            let text = r.into_string().unwrap_or_default();
            panic!("WebDriver {method} {url} -> {code}: {text}");
        }
        Err(e) => panic!("WebDriver {method} {url}: {e}"),
    };
    let text = response.into_string().expect("WebDriver reply");
    serde_json::from_str(&text).expect("WebDriver JSON")
}

const ELEMENT_KEY: &str = "element-6066-11e4-a52e-4f735466cecf";

impl Driver {
    fn start(chromium: &Path, chromedriver: &Path) -> Self {
        let port = free_port();
        let child = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let base = format!("http://127.0.0.1:{port}");
        let profile = tempfile::tempdir().expect("profile dir");
        let mut driver = Self {
            child,
            base,
            session: None,
            _profile: profile,
        };
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Ok(r) = ureq::get(&format!("{}/status", driver.base)).call() {
                let v: Value =
                    serde_json::from_str(&r.into_string().unwrap_or_default()).unwrap_or_default();
                if v["value"]["ready"] == json!(true) {
                    break;
                }
            }
            assert!(
                Instant::now() < deadline,
                "chromedriver did not become ready"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        let args = json!([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-quic",
            "--no-first-run",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            "--window-size=1280,900",
            format!("--user-data-dir={}", driver._profile.path().display()),
        ]);
        let caps = json!({ "capabilities": { "alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": { "binary": chromium.display().to_string(), "args": args }
        } } });
        let reply = call("POST", &format!("{}/session", driver.base), Some(&caps));
        let session = reply["value"]["sessionId"]
            .as_str()
            .expect("session id")
            .to_owned();
        driver.session = Some(session);
        driver
    }

    fn url(&self, tail: &str) -> String {
        format!(
            "{}/session/{}{tail}",
            self.base,
            self.session.as_deref().unwrap_or_default()
        )
    }

    fn goto(&self, url: &str) {
        call("POST", &self.url("/url"), Some(&json!({ "url": url })));
    }

    fn script(&self, js: &str, args: Value) -> Value {
        call(
            "POST",
            &self.url("/execute/sync"),
            Some(&json!({ "script": js, "args": args })),
        )["value"]
            .clone()
    }

    fn find(&self, css: &str) -> String {
        let v = call(
            "POST",
            &self.url("/element"),
            Some(&json!({ "using": "css selector", "value": css })),
        );
        v["value"][ELEMENT_KEY]
            .as_str()
            .unwrap_or_else(|| panic!("no element {css}: {v}"))
            .to_owned()
    }

    fn click(&self, css: &str) {
        let id = self.find(css);
        call(
            "POST",
            &self.url(&format!("/element/{id}/click")),
            Some(&json!({})),
        );
    }

    fn send_keys(&self, css: &str, text: &str) {
        let id = self.find(css);
        call(
            "POST",
            &self.url(&format!("/element/{id}/value")),
            Some(&json!({ "text": text })),
        );
    }

    /// A real pointer click at viewport coordinates.
    fn click_at(&self, x: f64, y: f64) {
        let actions = json!({ "actions": [{
            "type": "pointer", "id": "mouse", "parameters": { "pointerType": "mouse" },
            "actions": [
                { "type": "pointerMove", "duration": 0, "origin": "viewport", "x": x.round() as i64, "y": y.round() as i64 },
                { "type": "pointerDown", "button": 0 },
                { "type": "pointerUp", "button": 0 }
            ]
        }] });
        call("POST", &self.url("/actions"), Some(&actions));
    }

    /// Clicks image pixel `(px, py)` of the canvas.
    fn click_image(&self, px: f64, py: f64) {
        let r = self.script(
            "const r = document.getElementById('view').getBoundingClientRect(); const c = document.getElementById('view'); return [r.left, r.top, r.width, r.height, c.width, c.height];",
            json!([]),
        );
        let f = |i: usize| r[i].as_f64().expect("rect");
        self.click_at(
            f(0) + (px + 0.5) * f(2) / f(4),
            f(1) + (py + 0.5) * f(3) / f(5),
        );
    }

    fn wait_for(&self, what: &str, js: &str) -> Value {
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            let v = self.script(js, json!([]));
            if !(v.is_null() || v == json!(false) || v == json!("") || v == json!(0)) {
                return v;
            }
            let error = self.script(
                "const e = document.getElementById('error'); return e.hidden ? '' : e.textContent;",
                json!([]),
            );
            assert!(
                Instant::now() < deadline,
                "timed out waiting for {what}; page error: {error}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn screenshot(&self, path: &Path) {
        let v = call("GET", &self.url("/screenshot"), None);
        let png = base64::engine::general_purpose::STANDARD
            .decode(v["value"].as_str().expect("screenshot data"))
            .expect("base64");
        std::fs::create_dir_all(path.parent().expect("parent")).expect("artifact dir");
        std::fs::write(path, png).expect("write screenshot");
    }
}

fn artifact_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("target"))
        .join("browser-artifacts")
}

#[test]
fn page_end_to_end_in_headless_chromium() {
    let (Some(chromium), Some(chromedriver)) = (
        find_binary(&["chromium", "chromium-browser"]),
        find_binary(&["chromedriver"]),
    ) else {
        let missing = "chromium and chromedriver are not installed; install them with \
                       `bash scripts/install-browser-test-deps.sh`";
        // CI must run this test: there a missing browser is a failure, not a skip.
        assert!(!on_ci(), "{missing} (CI is set, so this test may not skip)");
        println!("SKIPPED page_end_to_end_in_headless_chromium: {missing}");
        return;
    };
    let server = TestServer::start(spacer_cli::MAX_UPLOAD_BYTES);
    let driver = Driver::start(&chromium, &chromedriver);
    driver.goto(&server.url("/"));

    // Open the shipped example from the server's folder.
    driver.wait_for(
        "the example list",
        "return document.querySelectorAll('#example-select option').length > 1;",
    );
    driver.click("#example-select option[value='demo/terrain.png']");
    driver.click("#open-example");
    driver.wait_for(
        "the image",
        "return document.getElementById('image-info').textContent.includes('256 x 256');",
    );

    // Two pairs from the example's context: asphalt over grass, grass over mud.
    let ctx = crate::support::example_context();
    let centre = |p: &Value| {
        let f = |k: &str| p[k].as_f64().expect("rect field");
        (f("x") + f("width") / 2.0, f("y") + f("height") / 2.0)
    };
    // The second pair's preferred patch is the first pair's other one, clicked off its centre:
    // a click inside a patch in use reuses it, which links the two pairs.
    for (i, pair) in ctx["pairs"]
        .as_array()
        .expect("pairs")
        .iter()
        .take(2)
        .enumerate()
    {
        for side in ["preferred", "other"] {
            let (x, y) = centre(&pair[side]);
            let (dx, dy) = if i == 1 && side == "preferred" {
                (5.0, -5.0)
            } else {
                (0.0, 0.0)
            };
            driver.click_image(x + dx, y + dy);
        }
    }
    assert_eq!(
        driver.script(
            "return JSON.stringify(state.pairs[1].preferred) === JSON.stringify(state.pairs[0].other);",
            json!([])
        ),
        json!(true),
        "the off-centre click reuses the patch"
    );
    assert_eq!(
        driver.script(
            "return document.querySelectorAll('#pairs li.pair').length;",
            json!([])
        ),
        json!(2)
    );
    let first = driver.wait_for(
        "a costmap",
        "return document.getElementById('view').dataset.costmap;",
    );
    assert_eq!(
        driver.script(
            "return document.getElementById('warnings').hidden;",
            json!([])
        ),
        json!(true),
        "a linked context has no warning"
    );

    // Move the first pair's strength slider: a click near its right end sets a strong preference.
    let r = driver.script(
        "const r = document.querySelector('#pairs li.pair .pair-strength').getBoundingClientRect(); return [r.left, r.top, r.width, r.height];",
        json!([]),
    );
    let f = |i: usize| r[i].as_f64().expect("rect");
    driver.click_at(f(0) + 0.92 * f(2), f(1) + f(3) / 2.0);
    let strength = driver.script(
        "return parseFloat(document.querySelector('#pairs li.pair .pair-strength').value);",
        json!([]),
    );
    assert!(
        strength.as_f64().expect("value") > 0.8,
        "slider moved: {strength}"
    );
    let js = format!("const c = document.getElementById('view').dataset.costmap; return c && c !== '{}' ? c : '';", first.as_str().unwrap_or_default());
    driver.wait_for("a new costmap after the slider moved", &js);

    // Start and goal, then the path.
    let manifest = example_manifest();
    driver.click("#mode-route");
    let pt = |k: &str, i: usize| manifest[k][i].as_f64().expect("point");
    driver.click_image(pt("start", 0), pt("start", 1));
    driver.click_image(pt("goal", 0), pt("goal", 1));
    let points = driver.wait_for(
        "a planned path",
        "return parseInt(document.getElementById('view').dataset.pathPoints, 10) > 1;",
    );
    assert_eq!(points, json!(true));
    let info = driver.script(
        "return document.getElementById('path-info').textContent;",
        json!([]),
    );
    assert!(
        info.as_str().unwrap_or_default().contains("waypoints"),
        "{info}"
    );
    driver.screenshot(&artifact_dir().join("spacer-serve.png"));

    // Elicitation: one round per pair, always pick the last path.
    driver.click("#elicit-rounds option[value='1']");
    driver.click("#elicit-candidates option[value='2']");
    driver.click("#elicit-start");
    for round in 0..2 {
        let js = format!(
            "return document.querySelectorAll('#candidates button.pick:not([disabled])').length === 2 && document.getElementById('elicit-status').textContent.startsWith('round {} of 2');",
            round + 1
        );
        driver.wait_for(&format!("elicitation round {round}"), &js);
        driver.screenshot(&artifact_dir().join(format!("spacer-elicit-round-{round}.png")));
        driver.click("#candidates button.pick[data-index='1']");
    }
    driver.wait_for(
        "the elicitation to finish",
        "return document.getElementById('elicit-status').dataset.done === '1';",
    );
    let strengths = driver.script("return [...document.querySelectorAll('#pairs .pair-strength')].map(s => parseFloat(s.value));", json!([]));
    assert_eq!(strengths, json!([0.75, 0.75]));

    // An image that does not decode: the page shows the server's error, and keeps working.
    let dir = tempfile::tempdir().expect("tempdir");
    let garbage = dir.path().join("broken.png");
    std::fs::write(&garbage, b"this is not a PNG").expect("write");
    driver.send_keys("#file-input", &garbage.display().to_string());
    let error = driver.wait_for(
        "the error message",
        "const e = document.getElementById('error'); return e.hidden ? '' : e.textContent;",
    );
    assert!(
        error.as_str().unwrap_or_default().contains("PNG or JPEG"),
        "{error}"
    );
    driver.screenshot(&artifact_dir().join("spacer-serve-error.png"));
    assert_eq!(
        driver.script(
            "return document.querySelectorAll('#pairs li.pair').length;",
            json!([])
        ),
        json!(2)
    );

    // A third pair that shares no patch with the others: the page shows the server's warning.
    driver.click("#mode-pairs");
    driver.script(
        "document.getElementById('view').scrollIntoView({ block: 'start' });",
        json!([]),
    );
    driver.click_image(20.0, 20.0);
    driver.click_image(100.0, 20.0);
    let warning = driver.wait_for(
        "the unlinked-pairs warning",
        "const w = document.getElementById('warnings'); return w.hidden ? '' : w.textContent;",
    );
    assert!(
        warning
            .as_str()
            .unwrap_or_default()
            .contains("groups that no pair links (pairs 0, 1; pair 2)"),
        "{warning}"
    );
    driver.screenshot(&artifact_dir().join("spacer-serve-warning.png"));
    println!("screenshots in {}", artifact_dir().display());
}
