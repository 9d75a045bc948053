//! `spacer serve`: an HTTP server (axum on hyper and tokio) with one embedded page where the
//! operator loads an image, clicks patch pairs, sets strengths, sees the costmap and a planned
//! path, and elicits strengths by picking paths. The JSON API and every limit are documented
//! in `docs/CLI.md`.
//!
//! Heavy work (costmaps, plans, elicitation proposals) runs as jobs on one worker thread behind
//! a bounded queue, so a page polls `GET /api/jobs/{id}` for progress and the result. Every bad
//! request gets a JSON `{"error": ...}` with a 4xx status and the server keeps serving; slow or
//! hostile clients are cut off by size limits and timeouts without holding up the others.

mod guard;
mod http;
mod jobs;
mod routes;
mod store;
mod work;

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::engine::Engine;
use crate::{Error, Result};

use self::guard::AllowedHosts;
use self::jobs::JobQueue;
use self::store::Store;
pub use self::store::StoreLimits;
use self::work::{ElicitSession, StoredCostmap, StoredImage};

/// Largest image upload accepted, in bytes (16 MiB).
pub const MAX_UPLOAD_BYTES: usize = 16 * 1024 * 1024;
/// Largest JSON request body accepted, in bytes (1 MiB).
pub(crate) const MAX_JSON_BYTES: usize = 1024 * 1024;

/// The limits that keep the server responsive under slow, large or many requests. The
/// defaults are the documented ones (`docs/CLI.md`, "Limits and bad input").
#[derive(Debug, Clone)]
pub struct ServeLimits {
    /// Largest request head (request line and headers), in bytes; more is answered 431.
    pub max_header_bytes: usize,
    /// Time a client has to send a request's head once it starts one (or after the previous
    /// request on a kept-alive connection); then the connection is closed.
    pub header_timeout: Duration,
    /// Longest wait for the next piece of a request body; a stalled upload gets 408.
    pub body_idle_timeout: Duration,
    /// Longest time from a request's head to its answer, body included; then 408.
    pub request_timeout: Duration,
    /// Open connections at once; further ones are closed at once.
    pub max_connections: usize,
    /// Requests handled at once; further ones get 503 with `Retry-After`.
    pub max_concurrent_requests: usize,
    /// Jobs waiting behind the running one; further submissions get 503 with `Retry-After`.
    pub job_queue_depth: usize,
    /// Finished jobs kept for their results (queued and running jobs are always kept).
    pub finished_jobs_kept: usize,
    /// Stored uploaded or opened images (count, and decoded bytes).
    pub images: StoreLimits,
    /// Stored costmaps (count, and bytes of the costs and the colour PNG).
    pub costmaps: StoreLimits,
    /// Stored elicitations (count, and bytes of their candidate overlays).
    pub elicitations: StoreLimits,
    /// How long a graceful shutdown waits for answers in flight.
    pub shutdown_grace: Duration,
}

impl Default for ServeLimits {
    fn default() -> Self {
        const MIB: usize = 1024 * 1024;
        Self {
            max_header_bytes: 32 * 1024,
            header_timeout: Duration::from_secs(10),
            body_idle_timeout: Duration::from_secs(10),
            request_timeout: Duration::from_secs(60),
            max_connections: 128,
            max_concurrent_requests: 32,
            job_queue_depth: 8,
            finished_jobs_kept: 64,
            images: StoreLimits::new(16, 256 * MIB),
            costmaps: StoreLimits::new(16, 256 * MIB),
            elicitations: StoreLimits::new(16, 128 * MIB),
            shutdown_grace: Duration::from_secs(5),
        }
    }
}

/// Settings of the server.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Address to bind (default 127.0.0.1: only this machine).
    pub bind: IpAddr,
    /// Port (0: any free port).
    pub port: u16,
    /// The served folder: `GET /files/...` and `POST /api/images/open` read only inside it.
    pub root: PathBuf,
    /// Metres per costmap cell, used by the planner.
    pub cell_size_m: f64,
    /// Threads answering HTTP requests (the async runtime's workers).
    pub http_threads: usize,
    /// Largest image upload, in bytes.
    pub max_upload_bytes: usize,
    /// Host names accepted besides the bound address and, on a loopback or unspecified
    /// address, `127.0.0.1`, `localhost` and `[::1]` (`--allow-host`; `name` or `name:port`).
    pub allow_hosts: Vec<String>,
    /// Sizes, timeouts and budgets.
    pub limits: ServeLimits,
    /// Stop gracefully on Ctrl-C (the binary sets it; tests leave the signal alone).
    pub stop_on_ctrl_c: bool,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            bind: IpAddr::V4(Ipv4Addr::LOCALHOST),
            port: 8080,
            root: PathBuf::from("data/examples"),
            cell_size_m: 0.1,
            http_threads: 2,
            max_upload_bytes: MAX_UPLOAD_BYTES,
            allow_hosts: Vec::new(),
            limits: ServeLimits::default(),
            stop_on_ctrl_c: false,
        }
    }
}

/// A running server; [`ServerHandle::shutdown`] stops it.
pub struct ServerHandle {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
    app: Arc<App>,
}

impl std::fmt::Debug for ServerHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerHandle")
            .field("addr", &self.addr)
            .finish()
    }
}

impl ServerHandle {
    /// The address the server listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://ADDR` of the server.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Blocks until the server stops: after Ctrl-C when [`ServeConfig::stop_on_ctrl_c`] is
    /// set (answers in flight get [`ServeLimits::shutdown_grace`] to finish), else forever.
    pub fn wait(mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.app.jobs.close();
    }

    /// Stops accepting connections, lets answers in flight finish (within the grace time),
    /// refuses the queued jobs and waits for the HTTP side to end.
    pub fn shutdown(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.app.jobs.close();
    }
}

/// The server's state, shared by the HTTP side and the job worker.
struct App {
    engine: crate::engine::Engine,
    cfg: ServeConfig,
    root: PathBuf,
    hosts: AllowedHosts,
    next_id: AtomicU64,
    images: Mutex<Store<Arc<StoredImage>>>,
    costmaps: Mutex<Store<Arc<StoredCostmap>>>,
    elicits: Mutex<Store<Arc<Mutex<ElicitSession>>>>,
    jobs: JobQueue,
}

impl App {
    fn new_id(&self) -> u64 {
        self.next_id
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst)
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn check_config(cfg: &ServeConfig) -> Result<PathBuf> {
    let root = cfg
        .root
        .canonicalize()
        .map_err(|e| Error::io("open served folder", &cfg.root, e))?;
    if !root.is_dir() {
        return Err(Error::invalid(
            "--root",
            format!("{} is not a folder", root.display()),
        ));
    }
    if !(cfg.cell_size_m.is_finite() && cfg.cell_size_m > 0.0) {
        return Err(Error::invalid(
            "--resolution",
            "must be a positive number of metres per cell",
        ));
    }
    if cfg.limits.job_queue_depth == 0 || cfg.limits.max_concurrent_requests == 0 {
        return Err(Error::invalid(
            "limits",
            "the job queue and the request limit must each allow at least one",
        ));
    }
    Ok(root)
}

/// Starts the server on its own threads and returns at once.
pub fn start_server(cfg: ServeConfig, engine: Engine) -> Result<ServerHandle> {
    let root = check_config(&cfg)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(cfg.http_threads.max(1))
        .thread_name("spacer-http")
        .enable_all()
        .build()
        .map_err(|source| Error::Serve {
            field: "serve",
            action: "start the HTTP runtime".into(),
            hint: "",
            source,
        })?;
    let requested = SocketAddr::new(cfg.bind, cfg.port);
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind(requested))
        .map_err(|source| Error::Serve {
            field: "--port",
            action: format!("listen on {requested}"),
            hint: "; pick another port with --port",
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| Error::Serve {
        field: "--bind",
        action: "read the server's address".into(),
        hint: "",
        source,
    })?;
    let hosts = AllowedHosts::new(addr, &cfg.allow_hosts)?;
    let jobs = JobQueue::new(cfg.limits.job_queue_depth, cfg.limits.finished_jobs_kept);
    let app = Arc::new(App {
        engine,
        images: Mutex::new(Store::new(cfg.limits.images)),
        costmaps: Mutex::new(Store::new(cfg.limits.costmaps)),
        elicits: Mutex::new(Store::new(cfg.limits.elicitations)),
        cfg,
        root,
        hosts,
        next_id: AtomicU64::new(1),
        jobs,
    });
    jobs::spawn_worker(&app.jobs);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let app_http = app.clone();
    let thread = std::thread::Builder::new()
        .name("spacer-serve".into())
        .spawn(move || runtime.block_on(http::serve(listener, app_http, stop_rx)))
        .map_err(|source| Error::Serve {
            field: "serve",
            action: "start the server thread".into(),
            hint: "",
            source,
        })?;
    tracing::info!("spacer serve: listening on http://{addr}");
    Ok(ServerHandle {
        addr,
        stop: Some(stop_tx),
        thread: Some(thread),
        app,
    })
}
