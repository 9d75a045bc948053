//! Helpers shared by the integration tests.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use serde_json::Value;
use spacer_cli::{Engine, LatticePlanner, NearestPatchMethod, ServeConfig, ServerHandle};

/// The workspace root.
pub(crate) fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The frozen autoencoder folder: `SPACER_VAE_DIR`, else the repository's copy.
pub(crate) fn vae_dir() -> PathBuf {
    std::env::var_os(spacer_nn::VAE_DIR_ENV)
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join(spacer_nn::REPO_VAE_DIR))
}

/// The shipped example folder.
pub(crate) fn example_dir() -> PathBuf {
    workspace_root().join("data/examples/demo")
}

/// The nearest-patch engine (loaded once per test binary).
pub(crate) fn engine() -> Engine {
    static METHOD: OnceLock<Arc<NearestPatchMethod>> = OnceLock::new();
    let method = METHOD
        .get_or_init(|| {
            Arc::new(
                NearestPatchMethod::load(Some(&vae_dir())).expect("the frozen autoencoder loads"),
            )
        })
        .clone();
    Engine {
        method,
        planner: Arc::new(LatticePlanner::default()),
    }
}

/// A server on a free port serving a temporary copy of the example folder.
pub(crate) struct TestServer {
    pub(crate) handle: Option<ServerHandle>,
    _root: tempfile::TempDir,
}

impl TestServer {
    pub(crate) fn start(max_upload_bytes: usize) -> Self {
        Self::start_with(engine(), |cfg| cfg.max_upload_bytes = max_upload_bytes)
    }

    /// A server with `engine` and the settings `adjust` makes to the test defaults.
    pub(crate) fn start_with(engine: Engine, adjust: impl FnOnce(&mut ServeConfig)) -> Self {
        let root = tempfile::tempdir().expect("tempdir");
        let demo = root.path().join("demo");
        std::fs::create_dir_all(&demo).expect("mkdir");
        for name in ["terrain.png", "prefs.json", "example.json"] {
            std::fs::copy(example_dir().join(name), demo.join(name)).expect("copy example");
        }
        let mut cfg = ServeConfig {
            port: 0,
            root: root.path().to_path_buf(),
            ..ServeConfig::default()
        };
        adjust(&mut cfg);
        let handle = spacer_cli::start_server(cfg, engine).expect("server starts");
        Self {
            handle: Some(handle),
            _root: root,
        }
    }

    pub(crate) fn addr(&self) -> SocketAddr {
        self.handle.as_ref().map(|h| h.addr()).expect("running")
    }

    pub(crate) fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr())
    }

    /// The served folder.
    pub(crate) fn root(&self) -> &Path {
        self._root.path()
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(h) = self.handle.take() {
            h.shutdown();
        }
    }
}

/// A response: status and body.
pub(crate) struct Reply {
    pub(crate) status: u16,
    pub(crate) body: Vec<u8>,
}

impl Reply {
    pub(crate) fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }

    pub(crate) fn error_text(&self) -> String {
        self.json()["error"].as_str().unwrap_or_default().to_owned()
    }
}

fn agent() -> ureq::Agent {
    ureq::AgentBuilder::new()
        .timeout(Duration::from_secs(120))
        .build()
}

fn finish(result: Result<ureq::Response, ureq::Error>) -> Reply {
    let response = match result {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("request failed: {e}"),
    };
    let status = response.status();
    let mut body = Vec::new();
    response
        .into_reader()
        .read_to_end(&mut body)
        .expect("read body");
    Reply { status, body }
}

pub(crate) fn get(url: &str) -> Reply {
    finish(agent().get(url).call())
}

pub(crate) fn post_json(url: &str, body: &Value) -> Reply {
    finish(
        agent()
            .post(url)
            .set("Content-Type", "application/json")
            .send_bytes(body.to_string().as_bytes()),
    )
}

pub(crate) fn post_bytes(url: &str, content_type: &str, body: &[u8]) -> Reply {
    finish(
        agent()
            .post(url)
            .set("Content-Type", content_type)
            .send_bytes(body),
    )
}

/// Sends `request` (head and body) verbatim and returns the status code (0 when the server
/// closed the connection without an answer) and the body.
pub(crate) fn raw_request(addr: SocketAddr, request: &[u8]) -> (u16, String) {
    let mut stream = TcpStream::connect(addr).expect("connect");
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .expect("timeout");
    // The server may answer and close before it has read everything; that is fine.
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

/// A POST of `body` with extra header lines (each ending in `\r\n`), as raw bytes.
pub(crate) fn raw_post(host: &str, path: &str, headers: &str, body: &[u8]) -> Vec<u8> {
    let mut request = format!(
        "POST {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\nContent-Length: {}\r\n{headers}\r\n",
        body.len()
    )
    .into_bytes();
    request.extend_from_slice(body);
    request
}

/// Sends `request_line` verbatim (no URL normalisation) and returns the status code and body.
pub(crate) fn raw_get(addr: SocketAddr, path: &str) -> (u16, String) {
    let mut stream = TcpStream::connect(addr).expect("connect");
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .expect("timeout");
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .expect("send");
    let mut raw = Vec::new();
    stream.read_to_end(&mut raw).expect("read");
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

/// Polls a job until it is done (returns its result) or failed (panics with its error).
pub(crate) fn wait_job(server: &TestServer, job_id: u64) -> Value {
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let job = get(&server.url(&format!("/api/jobs/{job_id}"))).json();
        match job["state"].as_str() {
            Some("done") => return job["result"].clone(),
            Some("failed") => panic!("job {job_id} failed: {}", job["error"]),
            _ => {}
        }
        assert!(
            Instant::now() < deadline,
            "job {job_id} did not finish: {job}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The shipped example's context as JSON.
pub(crate) fn example_context() -> Value {
    let text = std::fs::read_to_string(example_dir().join("prefs.json")).expect("prefs.json");
    serde_json::from_str(&text).expect("prefs JSON")
}

/// The shipped example's manifest as JSON.
pub(crate) fn example_manifest() -> Value {
    let text = std::fs::read_to_string(example_dir().join("example.json")).expect("example.json");
    serde_json::from_str(&text).expect("example JSON")
}

/// A costmap method for server tests: a fixed left-to-right ramp of costs, made after
/// `delay` (so that jobs queue up), on the Bradley-Terry scale `beta`.
pub(crate) struct RampMethod {
    pub(crate) beta: f32,
    pub(crate) delay: Duration,
}

impl spacer_cli::CostmapMethod for RampMethod {
    fn name(&self) -> &'static str {
        "ramp"
    }

    fn bradley_terry(&self) -> spacer_prefs::BradleyTerry {
        spacer_prefs::BradleyTerry::new(self.beta).expect("a valid beta")
    }

    fn costmap(
        &self,
        image: &image::RgbImage,
        _context: &spacer_prefs::PreferenceContext,
        _progress: &spacer_cli::Progress,
    ) -> spacer_cli::Result<spacer_model::Costmap> {
        std::thread::sleep(self.delay);
        let (w, h) = image.dimensions();
        let costs = (0..w * h).map(|i| (i % w) as f32 / w as f32).collect();
        Ok(spacer_model::Costmap::new(w, h, costs).expect("a ramp fills its grid"))
    }
}

/// An engine with a [`RampMethod`].
pub(crate) fn ramp_engine(beta: f32, delay: Duration) -> Engine {
    Engine {
        method: Arc::new(RampMethod { beta, delay }),
        planner: Arc::new(LatticePlanner::default()),
    }
}

/// A costmap method for server tests that prepares: [`RampMethod`]'s costmaps, each image's
/// preparation reported as `bytes` bytes, with counts of its calls and of the preparations
/// dropped.
pub(crate) struct PreparingMethod {
    pub(crate) bytes: usize,
    pub(crate) prepares: AtomicUsize,
    pub(crate) one_shot: AtomicUsize,
    pub(crate) dropped: Arc<AtomicUsize>,
}

impl PreparingMethod {
    pub(crate) fn new(bytes: usize) -> Self {
        Self {
            bytes,
            prepares: AtomicUsize::new(0),
            one_shot: AtomicUsize::new(0),
            dropped: Arc::new(AtomicUsize::new(0)),
        }
    }
}

/// What [`PreparingMethod`] keeps of an image; counts its drops.
struct Ramp {
    width: u32,
    dropped: Arc<AtomicUsize>,
}

impl Drop for Ramp {
    fn drop(&mut self) {
        self.dropped.fetch_add(1, Ordering::SeqCst);
    }
}

fn ramp(w: u32, h: u32) -> spacer_cli::Result<spacer_model::Costmap> {
    let costs = (0..w * h).map(|i| (i % w) as f32 / w as f32).collect();
    Ok(spacer_model::Costmap::new(w, h, costs).expect("a ramp fills its grid"))
}

impl spacer_cli::CostmapMethod for PreparingMethod {
    fn name(&self) -> &'static str {
        "preparing-ramp"
    }

    fn bradley_terry(&self) -> spacer_prefs::BradleyTerry {
        spacer_prefs::BradleyTerry::default()
    }

    fn costmap(
        &self,
        image: &image::RgbImage,
        _context: &spacer_prefs::PreferenceContext,
        _progress: &spacer_cli::Progress,
    ) -> spacer_cli::Result<spacer_model::Costmap> {
        self.one_shot.fetch_add(1, Ordering::SeqCst);
        ramp(image.width(), image.height())
    }

    fn prepare(
        &self,
        image: &image::RgbImage,
        _progress: &spacer_cli::Progress,
    ) -> spacer_cli::Result<spacer_cli::PreparedImage> {
        self.prepares.fetch_add(1, Ordering::SeqCst);
        let work = Ramp {
            width: image.width(),
            dropped: self.dropped.clone(),
        };
        Ok(spacer_cli::PreparedImage::new(
            self.name(),
            image.dimensions(),
            self.bytes,
            work,
        ))
    }

    fn costmap_prepared(
        &self,
        image: &image::RgbImage,
        prepared: &spacer_cli::PreparedImage,
        _context: &spacer_prefs::PreferenceContext,
        _progress: &spacer_cli::Progress,
    ) -> spacer_cli::Result<spacer_model::Costmap> {
        let work = prepared.work::<Ramp>(self.name(), image)?;
        ramp(work.width, image.height())
    }
}

/// Counts the runs of every frozen encoder loaded while it is the tracing subscriber (the
/// encoder's `taesd` span with `part = "encoder"`, entered once a forward pass).
#[derive(Clone, Default)]
pub(crate) struct EncoderRuns(pub(crate) Arc<AtomicUsize>);

/// Marks an encoder's span.
struct IsEncoder;

struct PartField(Option<String>);

impl tracing::field::Visit for PartField {
    fn record_str(&mut self, field: &tracing::field::Field, value: &str) {
        if field.name() == "part" {
            self.0 = Some(value.to_owned());
        }
    }

    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "part" {
            self.0 = Some(format!("{value:?}").trim_matches('"').to_owned());
        }
    }
}

impl<S> tracing_subscriber::Layer<S> for EncoderRuns
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    fn on_new_span(
        &self,
        attrs: &tracing::span::Attributes<'_>,
        id: &tracing::span::Id,
        ctx: tracing_subscriber::layer::Context<'_, S>,
    ) {
        if attrs.metadata().name() != "taesd" {
            return;
        }
        let mut part = PartField(None);
        attrs.record(&mut part);
        if part.0.as_deref() == Some("encoder") {
            if let Some(span) = ctx.span(id) {
                span.extensions_mut().insert(IsEncoder);
            }
        }
    }

    fn on_enter(&self, id: &tracing::span::Id, ctx: tracing_subscriber::layer::Context<'_, S>) {
        if ctx
            .span(id)
            .is_some_and(|s| s.extensions().get::<IsEncoder>().is_some())
        {
            self.0.fetch_add(1, Ordering::SeqCst);
        }
    }
}

impl EncoderRuns {
    /// Runs `load` with this counter as the thread's tracing subscriber, so that the encoders
    /// it loads are counted wherever they run.
    pub(crate) fn loading<T>(&self, load: impl FnOnce() -> T) -> T {
        use tracing_subscriber::layer::SubscriberExt;
        // While a single subscriber is registered, tracing works out a callsite's interest
        // from the default subscriber of whichever thread meets the callsite first. Another
        // test's thread, which has none, can then mark the encoder's span as wanted by nobody,
        // and its runs would go uncounted. A second registered subscriber that lives as long
        // as the process makes tracing ask every registered subscriber instead.
        static SECOND: OnceLock<tracing::Dispatch> = OnceLock::new();
        SECOND.get_or_init(|| tracing::Dispatch::new(tracing::subscriber::NoSubscriber::default()));
        let subscriber = tracing_subscriber::registry().with(self.clone());
        tracing::subscriber::with_default(subscriber, load)
    }

    pub(crate) fn get(&self) -> usize {
        self.0.load(Ordering::SeqCst)
    }
}
