//! `spacer serve`: a small HTTP server (tiny_http) with one embedded page where the operator
//! loads an image, clicks patch pairs, sets strengths, sees the costmap and a planned path, and
//! elicits strengths by picking paths. The JSON API is documented in `docs/CLI.md`.
//!
//! Heavy work (costmaps, plans, elicitation proposals) runs as jobs on one worker thread, so a
//! page polls `GET /api/jobs/{id}` for progress and the result; every bad request gets a JSON
//! `{"error": ...}` with a 4xx status and the server keeps serving.

use std::collections::VecDeque;
use std::io::Read;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::{Component, Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;

use image::RgbImage;
use serde_json::{json, Value};
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext};

use crate::elicit::{ElicitConfig, Elicitation};
use crate::engine::{cell_to_pixel, decode_image, pixel_to_cell, Engine, PlannedPath, Progress};
use crate::render::{colorize, png_bytes_rgb, png_bytes_rgba, render_overlay, OverlayConfig};
use crate::{write_costmap_bytes, CostRaster, Error, ExportConfig, Result};

/// Largest image upload accepted, in bytes (16 MiB).
pub const MAX_UPLOAD_BYTES: usize = 16 * 1024 * 1024;
/// Largest JSON request body accepted, in bytes (1 MiB).
pub const MAX_JSON_BYTES: usize = 1024 * 1024;

/// The page, embedded at build time.
const PAGE_HTML: &str = include_str!("page.html");

/// How many images, costmaps, jobs and elicitations the server keeps (oldest dropped first).
const STORE_CAPACITY: usize = 16;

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
    /// Threads answering HTTP requests.
    pub http_threads: usize,
    /// Largest image upload, in bytes.
    pub max_upload_bytes: usize,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            bind: IpAddr::V4(Ipv4Addr::LOCALHOST),
            port: 8080,
            root: PathBuf::from("data/examples"),
            cell_size_m: 0.1,
            http_threads: 4,
            max_upload_bytes: MAX_UPLOAD_BYTES,
        }
    }
}

/// A running server; [`ServerHandle::shutdown`] stops it.
pub struct ServerHandle {
    addr: SocketAddr,
    server: Arc<tiny_http::Server>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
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

    /// Blocks until the server stops (it stops only through [`Self::shutdown`] from another
    /// handle, so in practice: forever).
    pub fn wait(self) {
        for t in self.threads {
            let _ = t.join();
        }
    }

    /// Stops the HTTP threads and waits for them.
    pub fn shutdown(self) {
        self.stop.store(true, Ordering::SeqCst);
        for _ in 0..self.threads.len() {
            self.server.unblock();
        }
        for t in self.threads {
            let _ = t.join();
        }
    }
}

/// A bounded store of items by id; the oldest is dropped when full.
struct Store<T> {
    items: VecDeque<(u64, T)>,
}

impl<T: Clone> Store<T> {
    fn new() -> Self {
        Self {
            items: VecDeque::new(),
        }
    }

    fn insert(&mut self, id: u64, item: T) {
        if self.items.len() >= STORE_CAPACITY {
            self.items.pop_front();
        }
        self.items.push_back((id, item));
    }

    fn get(&self, id: u64) -> Option<T> {
        self.items
            .iter()
            .find(|(i, _)| *i == id)
            .map(|(_, t)| t.clone())
    }
}

struct StoredImage {
    image: RgbImage,
    name: String,
}

struct StoredCostmap {
    raster: CostRaster,
    image_id: u64,
    png: Vec<u8>,
}

enum JobState {
    Queued,
    Running,
    Done(Value),
    Failed(String),
}

struct Job {
    kind: &'static str,
    progress: Progress,
    state: Mutex<JobState>,
}

struct ElicitSession {
    elicitation: Elicitation,
    image_id: u64,
    start_px: (u32, u32),
    goal_px: (u32, u32),
    /// Overlay PNG of each candidate of the current round.
    candidate_pngs: Vec<Vec<u8>>,
}

type Work = Box<dyn FnOnce() + Send>;

struct App {
    engine: Engine,
    cfg: ServeConfig,
    root: PathBuf,
    next_id: AtomicU64,
    images: Mutex<Store<Arc<StoredImage>>>,
    costmaps: Mutex<Store<Arc<StoredCostmap>>>,
    jobs: Mutex<Store<Arc<Job>>>,
    elicits: Mutex<Store<Arc<Mutex<ElicitSession>>>>,
    work_tx: Mutex<mpsc::Sender<Work>>,
}

/// An HTTP error: status and message.
struct HttpError {
    status: u16,
    message: String,
}

impl HttpError {
    fn new(status: u16, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }
}

impl From<Error> for HttpError {
    fn from(e: Error) -> Self {
        let status = match &e {
            Error::Io { .. } => 404,
            Error::ImageTooLarge { .. } => 413,
            Error::Image { .. } => 415,
            Error::Prefs { .. } | Error::Invalid { .. } => 400,
            Error::Costmap { .. } | Error::Plan { .. } => 422,
            // The server's own installation lacks something: not the request's fault.
            Error::Weights { .. } | Error::Write(_) => 500,
        };
        Self::new(status, e.to_string())
    }
}

type HttpResult<T> = std::result::Result<T, HttpError>;

/// What a handler answers.
enum Reply {
    Json(u16, Value),
    Bytes(&'static str, Vec<u8>, Option<String>),
}

/// Starts the server on its own threads and returns at once.
pub fn start_server(cfg: ServeConfig, engine: Engine) -> Result<ServerHandle> {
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
    let addr = SocketAddr::new(cfg.bind, cfg.port);
    let server = tiny_http::Server::http(addr).map_err(|e| {
        Error::invalid(
            "--port",
            format!("cannot listen on {addr}: {e}; pick another port with --port"),
        )
    })?;
    let addr = server
        .server_addr()
        .to_ip()
        .ok_or_else(|| Error::invalid("--bind", "the server is not on an IP address"))?;
    let server = Arc::new(server);
    let (work_tx, work_rx) = mpsc::channel::<Work>();
    let http_threads = cfg.http_threads.max(1);
    let app = Arc::new(App {
        engine,
        cfg,
        root,
        next_id: AtomicU64::new(1),
        images: Mutex::new(Store::new()),
        costmaps: Mutex::new(Store::new()),
        jobs: Mutex::new(Store::new()),
        elicits: Mutex::new(Store::new()),
        work_tx: Mutex::new(work_tx),
    });
    let stop = Arc::new(AtomicBool::new(false));
    let mut threads = Vec::new();
    // The worker: one job at a time; it ends when the app (and its sender) is dropped.
    threads.push(std::thread::spawn(move || {
        while let Ok(work) = work_rx.recv() {
            work();
        }
    }));
    for _ in 0..http_threads {
        let (server, app, stop) = (server.clone(), app.clone(), stop.clone());
        threads.push(std::thread::spawn(move || {
            while !stop.load(Ordering::SeqCst) {
                let Ok(request) = server.recv() else { break };
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                handle(&app, request);
            }
        }));
    }
    // Drop the worker's join handle from the list that shutdown waits on: the worker lives
    // as long as some HTTP thread holds the app.
    let worker = threads.remove(0);
    drop(worker);
    tracing::info!("spacer serve: listening on http://{addr}");
    Ok(ServerHandle {
        addr,
        server,
        stop,
        threads,
    })
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn handle(app: &Arc<App>, mut request: tiny_http::Request) {
    let method = request.method().clone();
    let url = request.url().to_owned();
    let path = url.split('?').next().unwrap_or("").to_owned();
    let query = url
        .split_once('?')
        .map(|(_, q)| q.to_owned())
        .unwrap_or_default();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        route(app, &method, &path, &query, &mut request)
    }));
    let reply = match result {
        Ok(Ok(reply)) => reply,
        Ok(Err(e)) => Reply::Json(e.status, json!({ "error": e.message })),
        Err(_) => Reply::Json(
            500,
            json!({ "error": "internal error while handling the request; the server keeps running" }),
        ),
    };
    let response = match reply {
        Reply::Json(status, value) => with_header(
            tiny_http::Response::from_data(value.to_string().into_bytes()).with_status_code(status),
            "Content-Type",
            "application/json",
        ),
        Reply::Bytes(content_type, bytes, download) => {
            let mut r = with_header(
                tiny_http::Response::from_data(bytes),
                "Content-Type",
                content_type,
            );
            if let Some(name) = download {
                r = with_header(
                    r,
                    "Content-Disposition",
                    &format!("attachment; filename=\"{name}\""),
                );
            }
            r
        }
    };
    let response = with_header(response, "Cache-Control", "no-store");
    if let Err(e) = request.respond(response) {
        tracing::debug!("client went away before the reply: {e}");
    }
}

fn with_header<R: Read>(
    mut response: tiny_http::Response<R>,
    name: &str,
    value: &str,
) -> tiny_http::Response<R> {
    // tiny_http refuses only non-ASCII headers; names here are constants or sanitised.
    if let Ok(h) = tiny_http::Header::from_bytes(name.as_bytes(), value.as_bytes()) {
        response.add_header(h);
    }
    response
}

fn route(
    app: &Arc<App>,
    method: &tiny_http::Method,
    path: &str,
    query: &str,
    request: &mut tiny_http::Request,
) -> HttpResult<Reply> {
    use tiny_http::Method::{Get, Post};
    let segments: Vec<&str> = path.trim_start_matches('/').split('/').collect();
    match (method, segments.as_slice()) {
        (Get, [""]) | (Get, ["index.html"]) => Ok(Reply::Bytes(
            "text/html; charset=utf-8",
            PAGE_HTML.as_bytes().to_vec(),
            None,
        )),
        (Get, ["api", "info"]) => Ok(Reply::Json(200, info(app))),
        (Get, ["api", "files"]) => Ok(Reply::Json(200, json!({ "files": list_files(&app.root) }))),
        (Get, ["files", ..]) => serve_file(app, &path["/files/".len().min(path.len())..]),
        (Post, ["api", "images"]) => {
            let bytes = read_body(request, app.cfg.max_upload_bytes, "image upload")?;
            let name = query_param(query, "name").unwrap_or_else(|| "upload".to_owned());
            let image = decode_image(&bytes, "the uploaded file")?;
            Ok(Reply::Json(200, store_image(app, image, name)))
        }
        (Post, ["api", "images", "open"]) => {
            let body = read_json(request)?;
            let rel = body.get("path").and_then(Value::as_str).ok_or_else(|| {
                HttpError::new(400, "give {\"path\": \"file inside the served folder\"}")
            })?;
            let full = resolve_inside(&app.root, rel)?;
            let bytes = std::fs::read(&full)
                .map_err(|e| HttpError::new(404, format!("cannot read {rel}: {e}")))?;
            let image = decode_image(&bytes, rel)?;
            Ok(Reply::Json(200, store_image(app, image, rel.to_owned())))
        }
        (Get, ["api", "images", file]) => {
            let id = parse_id(file.trim_end_matches(".png"), "image")?;
            let stored = get_image(app, id)?;
            Ok(Reply::Bytes(
                "image/png",
                png_bytes_rgb(&stored.image)?,
                None,
            ))
        }
        (Post, ["api", "costmap"]) => {
            let body = read_json(request)?;
            let image_id = json_id(&body, "image_id")?;
            let stored = get_image(app, image_id)?;
            let context = parse_context(&body, &stored.image)?;
            Ok(Reply::Json(
                202,
                spawn_costmap_job(app, image_id, stored, context),
            ))
        }
        (Post, ["api", "plan"]) => {
            let body = read_json(request)?;
            let costmap_id = json_id(&body, "costmap_id")?;
            let costmap = get_costmap(app, costmap_id)?;
            let stored = get_image(app, costmap.image_id)?;
            let start = json_point(&body, "start", &stored.image)?;
            let goal = json_point(&body, "goal", &stored.image)?;
            Ok(Reply::Json(
                202,
                spawn_plan_job(app, costmap, stored, start, goal),
            ))
        }
        (Get, ["api", "jobs", id]) => {
            let id = parse_id(id, "job")?;
            let job = lock(&app.jobs).get(id).ok_or_else(|| {
                HttpError::new(
                    404,
                    format!("no job {id}; it finished long ago or never existed"),
                )
            })?;
            Ok(Reply::Json(200, job_json(id, &job)))
        }
        (Get, ["api", "costmaps", file]) => {
            let id = parse_id(file.trim_end_matches(".png"), "costmap")?;
            let costmap = get_costmap(app, id)?;
            Ok(Reply::Bytes("image/png", costmap.png.clone(), None))
        }
        (Get, ["api", "costmaps", id, "export", file]) => {
            let id = parse_id(id, "costmap")?;
            let costmap = get_costmap(app, id)?;
            let nav2 = query_param(query, "nav2").is_some_and(|v| v == "1" || v == "true");
            let cfg = ExportConfig {
                resolution_m: app.cfg.cell_size_m,
                nav2,
                ..ExportConfig::default()
            };
            let (content_type, bytes) = write_costmap_bytes(file, &costmap.raster, &cfg)?;
            Ok(Reply::Bytes(content_type, bytes, Some(sanitize_name(file))))
        }
        (Post, ["api", "elicit"]) => {
            let body = read_json(request)?;
            start_elicitation(app, &body)
        }
        (Post, ["api", "elicit", id, "choose"]) => {
            let id = parse_id(id, "elicitation")?;
            let body = read_json(request)?;
            let index = body
                .get("index")
                .and_then(Value::as_u64)
                .ok_or_else(|| HttpError::new(400, "give {\"index\": N}, the candidate picked"))?;
            choose_elicitation(app, id, index as usize)
        }
        (Get, ["api", "elicit", id, "candidates", file]) => {
            let id = parse_id(id, "elicitation")?;
            let index: usize = file
                .trim_end_matches(".png")
                .parse()
                .map_err(|_| HttpError::new(400, format!("{file} is not a candidate number")))?;
            let session = get_elicit(app, id)?;
            let session = lock(&session);
            let png = session.candidate_pngs.get(index).cloned().ok_or_else(|| {
                HttpError::new(404, format!("no candidate {index} in this round (yet)"))
            })?;
            Ok(Reply::Bytes("image/png", png, None))
        }
        (Get | Post, _) => Err(HttpError::new(
            404,
            format!("no such endpoint: {method} {path}"),
        )),
        _ => Err(HttpError::new(
            405,
            format!("method {method} is not served here"),
        )),
    }
}

fn info(app: &App) -> Value {
    json!({
        "method": app.engine.method.name(),
        "planner": app.engine.planner.name(),
        "cell_size_m": app.cfg.cell_size_m,
        "max_upload_bytes": app.cfg.max_upload_bytes,
        "max_image_side": crate::engine::MAX_IMAGE_SIDE,
        "max_image_pixels": crate::engine::MAX_IMAGE_PIXELS,
        "max_context_pairs": spacer_prefs::MAX_CONTEXT_PAIRS,
    })
}

fn new_id(app: &App) -> u64 {
    app.next_id.fetch_add(1, Ordering::SeqCst)
}

fn store_image(app: &App, image: RgbImage, name: String) -> Value {
    let id = new_id(app);
    let (w, h) = image.dimensions();
    lock(&app.images).insert(
        id,
        Arc::new(StoredImage {
            image,
            name: name.clone(),
        }),
    );
    json!({ "image_id": id, "width": w, "height": h, "name": name, "url": format!("/api/images/{id}.png") })
}

fn get_image(app: &App, id: u64) -> HttpResult<Arc<StoredImage>> {
    lock(&app.images)
        .get(id)
        .ok_or_else(|| HttpError::new(404, format!("no image {id}; load the image again")))
}

fn get_costmap(app: &App, id: u64) -> HttpResult<Arc<StoredCostmap>> {
    lock(&app.costmaps)
        .get(id)
        .ok_or_else(|| HttpError::new(404, format!("no costmap {id}; compute it again")))
}

fn get_elicit(app: &App, id: u64) -> HttpResult<Arc<Mutex<ElicitSession>>> {
    lock(&app.elicits)
        .get(id)
        .ok_or_else(|| HttpError::new(404, format!("no elicitation {id}; start a new one")))
}

fn parse_id(text: &str, what: &str) -> HttpResult<u64> {
    text.parse()
        .map_err(|_| HttpError::new(400, format!("{text:?} is not a {what} id")))
}

fn json_id(body: &Value, field: &str) -> HttpResult<u64> {
    body.get(field)
        .and_then(Value::as_u64)
        .ok_or_else(|| HttpError::new(400, format!("give \"{field}\" as a number")))
}

fn json_point(body: &Value, field: &str, image: &RgbImage) -> HttpResult<(u32, u32)> {
    let bad = || {
        HttpError::new(
            400,
            format!("give \"{field}\" as [x, y] pixels inside the image"),
        )
    };
    let arr = body.get(field).and_then(Value::as_array).ok_or_else(bad)?;
    let [x, y] = arr.as_slice() else {
        return Err(bad());
    };
    let (x, y) = (x.as_f64().ok_or_else(bad)?, y.as_f64().ok_or_else(bad)?);
    let (w, h) = image.dimensions();
    if !(x >= 0.0 && y >= 0.0 && x < f64::from(w) && y < f64::from(h)) {
        return Err(HttpError::new(
            400,
            format!("\"{field}\" ({x}, {y}) is outside the {w} x {h} image"),
        ));
    }
    Ok((x as u32, y as u32))
}

fn parse_context(body: &Value, image: &RgbImage) -> HttpResult<PreferenceContext> {
    let value = body.get("context").cloned().ok_or_else(|| {
        HttpError::new(
            400,
            "give \"context\": a preference context ({\"version\": 1, \"pairs\": [...]})",
        )
    })?;
    let context =
        PreferenceContext::from_json_value(value, Some(image.dimensions())).map_err(Error::from)?;
    if context
        .iter()
        .any(|p| matches!(p.preferred, Patch::File { .. }) || matches!(p.other, Patch::File { .. }))
    {
        return Err(HttpError::new(
            400,
            "file patches are not accepted by the server; click rectangles in the image",
        ));
    }
    Ok(context)
}

fn query_param(query: &str, key: &str) -> Option<String> {
    query.split('&').find_map(|kv| {
        let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
        (k == key).then(|| percent_decode(v))
    })
}

fn percent_decode(s: &str) -> String {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'%' if i + 2 < bytes.len() => {
                let hex = std::str::from_utf8(&bytes[i + 1..i + 3]).ok();
                match hex.and_then(|h| u8::from_str_radix(h, 16).ok()) {
                    Some(b) => {
                        out.push(b);
                        i += 3;
                    }
                    None => {
                        out.push(b'%');
                        i += 1;
                    }
                }
            }
            b'+' => {
                out.push(b' ');
                i += 1;
            }
            b => {
                out.push(b);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn sanitize_name(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn read_body(request: &mut tiny_http::Request, limit: usize, what: &str) -> HttpResult<Vec<u8>> {
    let too_big = || {
        HttpError::new(
            413,
            format!(
                "{what} is larger than the {} MiB limit; send a smaller file",
                limit / (1024 * 1024)
            ),
        )
    };
    if request.body_length().is_some_and(|n| n > limit) {
        return Err(too_big());
    }
    let mut bytes = Vec::new();
    request
        .as_reader()
        .take(limit as u64 + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| HttpError::new(400, format!("cannot read the request body: {e}")))?;
    if bytes.len() > limit {
        return Err(too_big());
    }
    if bytes.is_empty() {
        return Err(HttpError::new(
            400,
            format!("{what}: the request body is empty"),
        ));
    }
    Ok(bytes)
}

fn read_json(request: &mut tiny_http::Request) -> HttpResult<Value> {
    let bytes = read_body(request, MAX_JSON_BYTES, "JSON request")?;
    serde_json::from_slice(&bytes)
        .map_err(|e| HttpError::new(400, format!("malformed JSON in the request body: {e}")))
}

/// The path of `rel` inside `root`, refusing anything that leaves it (`..`, absolute paths,
/// symbolic links pointing out).
fn resolve_inside(root: &Path, rel: &str) -> HttpResult<PathBuf> {
    let decoded = percent_decode(rel);
    let rel_path = Path::new(&decoded);
    let outside = || HttpError::new(403, format!("{decoded} is outside the served folder"));
    if decoded.is_empty() || decoded.contains('\0') {
        return Err(HttpError::new(
            400,
            "give a file path inside the served folder",
        ));
    }
    if rel_path
        .components()
        .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(outside());
    }
    let full = root.join(rel_path);
    let canonical = full.canonicalize().map_err(|_| {
        HttpError::new(
            404,
            format!("{decoded} does not exist in the served folder"),
        )
    })?;
    if !canonical.starts_with(root) {
        return Err(outside());
    }
    Ok(canonical)
}

fn serve_file(app: &App, rel: &str) -> HttpResult<Reply> {
    let full = resolve_inside(&app.root, rel)?;
    if !full.is_file() {
        return Err(HttpError::new(404, format!("{rel} is not a file")));
    }
    let bytes =
        std::fs::read(&full).map_err(|e| HttpError::new(404, format!("cannot read {rel}: {e}")))?;
    let content_type = match full
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("png") => "image/png",
        Some("jpg" | "jpeg") => "image/jpeg",
        Some("json") => "application/json",
        Some("yaml" | "txt" | "md") => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    };
    Ok(Reply::Bytes(content_type, bytes, None))
}

/// Images and JSON files in the served folder (up to three levels deep), sorted.
fn list_files(root: &Path) -> Vec<String> {
    fn walk(dir: &Path, root: &Path, depth: usize, out: &mut Vec<String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() && depth < 3 {
                walk(&path, root, depth + 1, out);
            } else if let (Some(ext), Ok(rel)) = (
                path.extension().and_then(|e| e.to_str()),
                path.strip_prefix(root),
            ) {
                if matches!(
                    ext.to_ascii_lowercase().as_str(),
                    "png" | "jpg" | "jpeg" | "json"
                ) {
                    out.push(rel.to_string_lossy().replace('\\', "/"));
                }
            }
        }
    }
    let mut out = Vec::new();
    walk(root, root, 0, &mut out);
    out.sort();
    out
}

fn new_job(app: &App, kind: &'static str) -> (u64, Arc<Job>) {
    let id = new_id(app);
    let job = Arc::new(Job {
        kind,
        progress: Progress::new(),
        state: Mutex::new(JobState::Queued),
    });
    lock(&app.jobs).insert(id, job.clone());
    (id, job)
}

/// Queues `work` for the worker; its result or error becomes the job's.
fn run_job(
    app: &App,
    job: Arc<Job>,
    work: impl FnOnce(&Progress) -> Result<Value> + Send + 'static,
) {
    let job_for_work = job.clone();
    let task: Work = Box::new(move || {
        *lock(&job_for_work.state) = JobState::Running;
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            work(&job_for_work.progress)
        }));
        let state = match outcome {
            Ok(Ok(value)) => JobState::Done(value),
            Ok(Err(e)) => JobState::Failed(e.to_string()),
            Err(_) => {
                JobState::Failed("internal error in the job; try again or report it".to_owned())
            }
        };
        job_for_work.progress.set(1.0, "finished");
        *lock(&job_for_work.state) = state;
    });
    if lock(&app.work_tx).send(task).is_err() {
        *lock(&job.state) = JobState::Failed("the server is shutting down".to_owned());
    }
}

fn job_json(id: u64, job: &Job) -> Value {
    let (fraction, stage) = job.progress.get();
    let state = lock(&job.state);
    let (name, result, error) = match &*state {
        JobState::Queued => ("queued", Value::Null, Value::Null),
        JobState::Running => ("running", Value::Null, Value::Null),
        JobState::Done(v) => ("done", v.clone(), Value::Null),
        JobState::Failed(e) => ("failed", Value::Null, Value::String(e.clone())),
    };
    json!({ "job_id": id, "kind": job.kind, "state": name, "progress": fraction, "stage": stage, "result": result, "error": error })
}

/// Per pair: the costmap's mean cost in each rectangle and the strength those means give
/// under Bradley-Terry, so the operator sees how well the costmap follows the context.
fn pair_report(raster: &CostRaster, image: &RgbImage, context: &PreferenceContext) -> Vec<Value> {
    let bt = BradleyTerry::default();
    let mean = |p: &Patch| -> Option<f32> {
        let Patch::Rect {
            x,
            y,
            width,
            height,
        } = p
        else {
            return None;
        };
        let (x0, y0) = pixel_to_cell((*x, *y), image.dimensions(), raster);
        let (x1, y1) = pixel_to_cell(
            (
                x.saturating_add(*width).saturating_sub(1),
                y.saturating_add(*height).saturating_sub(1),
            ),
            image.dimensions(),
            raster,
        );
        raster.rect_mean(x0, y0, x1 - x0 + 1, y1 - y0 + 1)
    };
    context
        .iter()
        .map(|pair| match (mean(&pair.preferred), mean(&pair.other)) {
            (Some(a), Some(b)) => json!({
                "preferred_mean": a, "other_mean": b,
                "achieved_strength": bt.strength_from_mask_means(a, b),
                "requested_strength": pair.strength,
            }),
            _ => json!({ "requested_strength": pair.strength }),
        })
        .collect()
}

fn compute_costmap(
    app: &App,
    image_id: u64,
    stored: &StoredImage,
    context: &PreferenceContext,
    progress: &Progress,
) -> Result<(u64, Arc<StoredCostmap>, Value)> {
    let raster = app
        .engine
        .method
        .costmap(&stored.image, context, progress)?;
    let png = png_bytes_rgba(&colorize(&raster))?;
    let (lo, hi) = raster.finite_range().unwrap_or((f32::NAN, f32::NAN));
    let pairs = pair_report(&raster, &stored.image, context);
    let id = new_id(app);
    let summary = json!({
        "costmap_id": id,
        "width": raster.width,
        "height": raster.height,
        "min_cost": lo,
        "max_cost": hi,
        "method": app.engine.method.name(),
        "url": format!("/api/costmaps/{id}.png"),
        "pairs": pairs,
        "image_name": stored.name,
    });
    let costmap = Arc::new(StoredCostmap {
        raster,
        image_id,
        png,
    });
    lock(&app.costmaps).insert(id, costmap.clone());
    Ok((id, costmap, summary))
}

fn spawn_costmap_job(
    app: &Arc<App>,
    image_id: u64,
    stored: Arc<StoredImage>,
    context: PreferenceContext,
) -> Value {
    let (job_id, job) = new_job(app, "costmap");
    let app2 = app.clone();
    run_job(app, job, move |progress| {
        progress.set(0.0, "computing the costmap");
        compute_costmap(&app2, image_id, &stored, &context, progress).map(|(_, _, summary)| summary)
    });
    json!({ "job_id": job_id })
}

fn plan_px(
    app: &App,
    raster: &CostRaster,
    image: &RgbImage,
    start: (u32, u32),
    goal: (u32, u32),
) -> Result<(PlannedPath, Vec<(f32, f32)>)> {
    let size = image.dimensions();
    let path = app.engine.planner.plan(
        raster,
        app.cfg.cell_size_m,
        pixel_to_cell(start, size, raster),
        pixel_to_cell(goal, size, raster),
    )?;
    let px = path
        .waypoints_cells
        .iter()
        .map(|&c| cell_to_pixel(c, size, raster))
        .collect();
    Ok((path, px))
}

fn path_json(path: &PlannedPath, px: &[(f32, f32)]) -> Value {
    json!({
        "path": px.iter().map(|p| [p.0, p.1]).collect::<Vec<_>>(),
        "cost": path.cost,
        "length_m": path.length_m,
    })
}

fn spawn_plan_job(
    app: &Arc<App>,
    costmap: Arc<StoredCostmap>,
    stored: Arc<StoredImage>,
    start: (u32, u32),
    goal: (u32, u32),
) -> Value {
    let (job_id, job) = new_job(app, "plan");
    let app2 = app.clone();
    run_job(app, job, move |progress| {
        progress.set(0.1, "planning the path");
        let (path, px) = plan_px(&app2, &costmap.raster, &stored.image, start, goal)?;
        Ok(path_json(&path, &px))
    });
    json!({ "job_id": job_id })
}

fn start_elicitation(app: &Arc<App>, body: &Value) -> HttpResult<Reply> {
    let image_id = json_id(body, "image_id")?;
    let stored = get_image(app, image_id)?;
    let context = parse_context(body, &stored.image)?;
    let start_px = json_point(body, "start", &stored.image)?;
    let goal_px = json_point(body, "goal", &stored.image)?;
    let defaults = ElicitConfig::default();
    let cfg = ElicitConfig {
        n_candidates: body
            .get("candidates")
            .and_then(Value::as_u64)
            .map_or(defaults.n_candidates, |n| n as usize),
        rounds_per_pair: body
            .get("rounds_per_pair")
            .and_then(Value::as_u64)
            .map_or(defaults.rounds_per_pair, |n| n as usize),
    };
    let elicitation = Elicitation::new(context, cfg)?;
    let id = new_id(app);
    let session = Arc::new(Mutex::new(ElicitSession {
        elicitation,
        image_id,
        start_px,
        goal_px,
        candidate_pngs: Vec::new(),
    }));
    lock(&app.elicits).insert(id, session.clone());
    let job = spawn_proposal_job(app, id, session, stored);
    Ok(Reply::Json(202, json!({ "elicit_id": id, "job_id": job })))
}

fn choose_elicitation(app: &Arc<App>, id: u64, index: usize) -> HttpResult<Reply> {
    let session = get_elicit(app, id)?;
    let (done, image_id) = {
        let mut s = lock(&session);
        if s.candidate_pngs.is_empty() {
            return Err(HttpError::new(
                409,
                "this round's candidates are not ready yet; wait for its job",
            ));
        }
        s.elicitation.choose(index)?;
        s.candidate_pngs.clear();
        (s.elicitation.is_done(), s.image_id)
    };
    if done {
        let s = lock(&session);
        let context = s.elicitation.estimate();
        let json_text = context.to_json_string().map_err(Error::from)?;
        let context_value: Value = serde_json::from_str(&json_text)
            .map_err(|e| HttpError::new(500, format!("context did not serialise: {e}")))?;
        return Ok(Reply::Json(
            200,
            json!({ "elicit_id": id, "done": true, "context": context_value, "history": s.elicitation.history() }),
        ));
    }
    let stored = get_image(app, image_id)?;
    let job = spawn_proposal_job(app, id, session, stored);
    Ok(Reply::Json(
        202,
        json!({ "elicit_id": id, "done": false, "job_id": job }),
    ))
}

/// Computes the current round's candidates: a costmap, a path and an overlay per candidate.
fn spawn_proposal_job(
    app: &Arc<App>,
    elicit_id: u64,
    session: Arc<Mutex<ElicitSession>>,
    stored: Arc<StoredImage>,
) -> u64 {
    let (job_id, job) = new_job(app, "elicit");
    let app2 = app.clone();
    run_job(app, job, move |progress| {
        let (contexts, strengths, pair, round, total, start, goal, intervals, image_id) = {
            let s = lock(&session);
            let e = &s.elicitation;
            (
                e.candidate_contexts(),
                e.candidate_strengths(),
                e.current_pair().unwrap_or(0),
                e.round(),
                e.total_rounds(),
                s.start_px,
                s.goal_px,
                e.intervals().to_vec(),
                s.image_id,
            )
        };
        let n = contexts.len().max(1) as f32;
        let mut candidates = Vec::new();
        let mut pngs = Vec::new();
        let mut paths: Vec<Vec<(f32, f32)>> = Vec::new();
        for (i, (ctx, strength)) in contexts.iter().zip(&strengths).enumerate() {
            progress.set(
                i as f32 / n,
                &format!("candidate {} of {}: costmap", i + 1, contexts.len()),
            );
            let (costmap_id, costmap, summary) =
                compute_costmap(&app2, image_id, &stored, ctx, progress)?;
            progress.set(
                (i as f32 + 0.6) / n,
                &format!("candidate {} of {}: path", i + 1, contexts.len()),
            );
            let (path, px) = plan_px(&app2, &costmap.raster, &stored.image, start, goal)?;
            let start_goal = Some((
                (start.0 as f32 + 0.5, start.1 as f32 + 0.5),
                (goal.0 as f32 + 0.5, goal.1 as f32 + 0.5),
            ));
            let overlay = render_overlay(
                &stored.image,
                &costmap.raster,
                Some(&px),
                start_goal,
                &OverlayConfig::default(),
            );
            pngs.push(png_bytes_rgb(&overlay)?);
            let mut c = path_json(&path, &px);
            c["strength"] = json!(strength);
            c["costmap_id"] = json!(costmap_id);
            c["costmap"] = summary;
            c["url"] = json!(format!("/api/elicit/{elicit_id}/candidates/{i}.png"));
            candidates.push(c);
            paths.push(px);
        }
        let all_same = paths.windows(2).all(|w| w[0] == w[1]);
        lock(&session).candidate_pngs = pngs;
        Ok(json!({
            "elicit_id": elicit_id,
            "round": round,
            "total_rounds": total,
            "pair_index": pair,
            "intervals": intervals,
            "candidates": candidates,
            "all_paths_equal": all_same,
        }))
    });
    job_id
}
