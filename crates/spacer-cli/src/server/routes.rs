//! The endpoints (`docs/CLI.md`, "HTTP API"): the request's path is matched by segments on
//! the raw, undecoded URL, its body read with the endpoint's type and size, and the handler
//! run on a blocking thread (decoding and encoding images is CPU work), its panics caught.

use std::path::{Component, Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use axum::extract::{Request, State};
use axum::http::Method;
use axum::response::{IntoResponse, Response};
use image::RgbImage;
use serde_json::{json, Value};
use spacer_prefs::{Patch, PreferenceContext};

use super::http::{read_body, BodyKind, HttpError, HttpResult, Reply};
use super::work::{self, ElicitSession, StoredCostmap, StoredImage};
use super::{lock, App, MAX_JSON_BYTES};
use crate::elicit::{ElicitConfig, Elicitation};
use crate::imageio::{decode_image, read_file_limited, MAX_IMAGE_FILE_BYTES};
use crate::render::png_bytes_rgb;
use crate::{write_costmap_bytes, Error, ExportConfig};

/// The page, embedded at build time.
const PAGE_HTML: &str = include_str!("../page.html");

/// An endpoint, with the path pieces it takes.
#[derive(Debug)]
enum Route {
    Page,
    Info,
    Files,
    File(String),
    Upload,
    Open,
    Image(String),
    Costmap,
    Plan,
    Job(String),
    CostmapPng(String),
    Export(String, String),
    Elicit,
    Choose(String),
    Candidate(String, String),
}

impl Route {
    fn parse(method: &Method, path: &str) -> HttpResult<Self> {
        let segments: Vec<&str> = path.trim_start_matches('/').split('/').collect();
        let s = |t: &str| t.to_owned();
        let get = method == Method::GET;
        let post = method == Method::POST;
        let route = match segments.as_slice() {
            [""] | ["index.html"] if get => Route::Page,
            ["api", "info"] if get => Route::Info,
            ["api", "files"] if get => Route::Files,
            ["files", ..] if get => Route::File(s(&path["/files/".len().min(path.len())..])),
            ["api", "images"] if post => Route::Upload,
            ["api", "images", "open"] if post => Route::Open,
            ["api", "images", file] if get => Route::Image(s(file)),
            ["api", "costmap"] if post => Route::Costmap,
            ["api", "plan"] if post => Route::Plan,
            ["api", "jobs", id] if get => Route::Job(s(id)),
            ["api", "costmaps", file] if get => Route::CostmapPng(s(file)),
            ["api", "costmaps", id, "export", file] if get => Route::Export(s(id), s(file)),
            ["api", "elicit"] if post => Route::Elicit,
            ["api", "elicit", id, "choose"] if post => Route::Choose(s(id)),
            ["api", "elicit", id, "candidates", file] if get => Route::Candidate(s(id), s(file)),
            _ if get || post => {
                return Err(HttpError::new(
                    404,
                    format!("no such endpoint: {method} {path}"),
                ))
            }
            _ => {
                return Err(HttpError::new(
                    405,
                    format!("method {method} is not served here"),
                ))
            }
        };
        Ok(route)
    }

    /// The body the endpoint reads, if any.
    fn body(&self) -> Option<BodyKind> {
        match self {
            Route::Upload => Some(BodyKind::Image),
            Route::Open | Route::Costmap | Route::Plan | Route::Elicit | Route::Choose(_) => {
                Some(BodyKind::Json)
            }
            _ => None,
        }
    }
}

/// Every request that passed the layers lands here.
pub(super) async fn dispatch(State(app): State<Arc<App>>, request: Request) -> Response {
    let (parts, body) = request.into_parts();
    let route = match Route::parse(&parts.method, parts.uri.path()) {
        Ok(r) => r,
        Err(e) => return e.into_response(),
    };
    let query = parts.uri.query().unwrap_or("").to_owned();
    let bytes = match route.body() {
        None => Vec::new(),
        Some(kind) => {
            let limit = match kind {
                BodyKind::Json => MAX_JSON_BYTES,
                BodyKind::Image => app.cfg.max_upload_bytes,
            };
            let idle = app.cfg.limits.body_idle_timeout;
            match read_body(&parts.headers, body, kind, limit, idle).await {
                Ok(b) => b,
                Err(e) => return e.into_response(),
            }
        }
    };
    let handled = tokio::task::spawn_blocking(move || handle(&app, route, &query, &bytes)).await;
    match handled {
        Ok(Ok(reply)) => reply.into_response(),
        Ok(Err(e)) => e.into_response(),
        Err(_) => HttpError::new(
            500,
            "internal error while handling the request; the server keeps running",
        )
        .into_response(),
    }
}

fn handle(app: &Arc<App>, route: Route, query: &str, body: &[u8]) -> HttpResult<Reply> {
    let json = || parse_json(body);
    match route {
        Route::Page => Ok(Reply::Bytes(
            "text/html; charset=utf-8",
            PAGE_HTML.as_bytes().to_vec(),
            None,
        )),
        Route::Info => Ok(Reply::Json(200, info(app))),
        Route::Files => Ok(Reply::Json(200, json!({ "files": list_files(&app.root) }))),
        Route::File(rel) => serve_file(app, &rel),
        Route::Upload => {
            let name = query_param(query, "name").unwrap_or_else(|| "upload".to_owned());
            let image = decode_image(body, "the uploaded file")?;
            Ok(Reply::Json(200, store_image(app, image, name)))
        }
        Route::Open => open_image(app, &json()?),
        Route::Image(file) => {
            let stored = get_image(app, parse_id(file.trim_end_matches(".png"), "image")?)?;
            Ok(Reply::Bytes(
                "image/png",
                png_bytes_rgb(&stored.image)?,
                None,
            ))
        }
        Route::Costmap => {
            let body = json()?;
            let image_id = json_id(&body, "image_id")?;
            let stored = get_image(app, image_id)?;
            let context = parse_context(&body, &stored.image)?;
            let job = work::spawn_costmap_job(app, image_id, &stored, context)?;
            Ok(Reply::Json(202, job))
        }
        Route::Plan => plan(app, &json()?),
        Route::Job(id) => {
            let id = parse_id(&id, "job")?;
            let job = app.jobs.get(id).ok_or_else(|| {
                HttpError::new(
                    404,
                    format!("no job {id}; it finished long ago or never existed"),
                )
            })?;
            Ok(Reply::Json(200, job.to_json(id)))
        }
        Route::CostmapPng(file) => {
            let costmap = get_costmap(app, parse_id(file.trim_end_matches(".png"), "costmap")?)?;
            Ok(Reply::Bytes("image/png", costmap.png.clone(), None))
        }
        Route::Export(id, file) => export(app, &id, &file, query),
        Route::Elicit => start_elicitation(app, &json()?),
        Route::Choose(id) => {
            let id = parse_id(&id, "elicitation")?;
            let index = json()?
                .get("index")
                .and_then(Value::as_u64)
                .ok_or_else(|| HttpError::new(400, "give {\"index\": N}, the candidate picked"))?;
            choose_elicitation(app, id, usize::try_from(index).unwrap_or(usize::MAX))
        }
        Route::Candidate(id, file) => candidate_png(app, &id, &file),
    }
}

fn info(app: &App) -> Value {
    let limits = &app.cfg.limits;
    json!({
        "method": app.engine.method.name(),
        "planner": app.engine.planner.name(),
        "cell_size_m": app.cfg.cell_size_m,
        "max_upload_bytes": app.cfg.max_upload_bytes,
        "max_json_bytes": MAX_JSON_BYTES,
        "max_image_side": crate::engine::MAX_IMAGE_SIDE,
        "max_image_pixels": crate::engine::MAX_IMAGE_PIXELS,
        "max_context_pairs": spacer_prefs::MAX_CONTEXT_PAIRS,
        "job_queue_depth": limits.job_queue_depth,
        "jobs_waiting": app.jobs.waiting(),
    })
}

fn open_image(app: &App, body: &Value) -> HttpResult<Reply> {
    let rel = body
        .get("path")
        .and_then(Value::as_str)
        .ok_or_else(|| HttpError::new(400, "give {\"path\": \"file inside the served folder\"}"))?;
    let full = resolve_inside(&app.root, rel)?;
    let bytes =
        read_file_limited(&full, MAX_IMAGE_FILE_BYTES, "the image").map_err(|e| match e {
            Error::Io { .. } => HttpError::new(404, format!("cannot read {rel}: {e}")),
            other => HttpError::new(413, other.to_string()),
        })?;
    let image = decode_image(&bytes, rel)?;
    Ok(Reply::Json(200, store_image(app, image, rel.to_owned())))
}

fn plan(app: &Arc<App>, body: &Value) -> HttpResult<Reply> {
    let costmap = get_costmap(app, json_id(body, "costmap_id")?)?;
    let stored = get_image(app, costmap.image_id)?;
    let start = json_point(body, "start", &stored.image)?;
    let goal = json_point(body, "goal", &stored.image)?;
    let job = work::spawn_plan_job(app, &costmap, stored.image.dimensions(), start, goal)?;
    Ok(Reply::Json(202, job))
}

fn export(app: &App, id: &str, file: &str, query: &str) -> HttpResult<Reply> {
    let costmap = get_costmap(app, parse_id(id, "costmap")?)?;
    let flag = |name: &str| query_param(query, name).is_some_and(|v| v == "1" || v == "true");
    let cfg = ExportConfig {
        resolution_m: app.cfg.cell_size_m,
        nav2: flag("nav2"),
        ..ExportConfig::default()
    };
    // `planning=1`: the costmap a planner is given, as `spacer costmap --for-planning` writes.
    let raster = if flag("planning") {
        costmap.for_planning()
    } else {
        &costmap.raster
    };
    let (content_type, bytes) = write_costmap_bytes(file, raster, &cfg)?;
    Ok(Reply::Bytes(content_type, bytes, Some(sanitize_name(file))))
}

fn candidate_png(app: &App, id: &str, file: &str) -> HttpResult<Reply> {
    let id = parse_id(id, "elicitation")?;
    let index: usize = file
        .trim_end_matches(".png")
        .parse()
        .map_err(|_| HttpError::new(400, format!("{file} is not a candidate number")))?;
    let session = get_elicit(app, id)?;
    let session = lock(&session);
    let png =
        session.candidate_pngs.get(index).cloned().ok_or_else(|| {
            HttpError::new(404, format!("no candidate {index} in this round (yet)"))
        })?;
    Ok(Reply::Bytes("image/png", png, None))
}

/// An optional whole-number field of `body` in `range`, or `default` when absent.
fn json_count(
    body: &Value,
    field: &str,
    range: std::ops::RangeInclusive<usize>,
    default: usize,
) -> HttpResult<usize> {
    let Some(value) = body.get(field) else {
        return Ok(default);
    };
    let bad = || {
        HttpError::new(
            400,
            format!(
                "\"{field}\" is {value}; give a whole number from {} to {}",
                range.start(),
                range.end()
            ),
        )
    };
    let n = value.as_u64().ok_or_else(bad)?;
    let n = usize::try_from(n).map_err(|_| bad())?;
    if range.contains(&n) {
        Ok(n)
    } else {
        Err(bad())
    }
}

/// Candidates a round may propose.
const CANDIDATES: std::ops::RangeInclusive<usize> = 2..=5;
/// Rounds per pair an elicitation may run.
const ROUNDS_PER_PAIR: std::ops::RangeInclusive<usize> = 1..=8;

fn start_elicitation(app: &Arc<App>, body: &Value) -> HttpResult<Reply> {
    let image_id = json_id(body, "image_id")?;
    let stored = get_image(app, image_id)?;
    let context = parse_context(body, &stored.image)?;
    let start_px = json_point(body, "start", &stored.image)?;
    let goal_px = json_point(body, "goal", &stored.image)?;
    let defaults = ElicitConfig::default();
    let cfg = ElicitConfig {
        n_candidates: json_count(body, "candidates", CANDIDATES, defaults.n_candidates)?,
        rounds_per_pair: json_count(
            body,
            "rounds_per_pair",
            ROUNDS_PER_PAIR,
            defaults.rounds_per_pair,
        )?,
    };
    let elicitation = Elicitation::new(context, cfg)?;
    let id = app.new_id();
    let session = Arc::new(Mutex::new(ElicitSession {
        elicitation,
        image_id,
        start_px,
        goal_px,
        candidate_pngs: Vec::new(),
    }));
    lock(&app.elicits).insert(id, session.clone());
    let job = work::spawn_proposal_job(app, id, &session, &stored)?;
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
    let job = work::spawn_proposal_job(app, id, &session, &stored)?;
    Ok(Reply::Json(
        202,
        json!({ "elicit_id": id, "done": false, "job_id": job }),
    ))
}

fn store_image(app: &App, image: RgbImage, name: String) -> Value {
    let id = app.new_id();
    let (w, h) = image.dimensions();
    lock(&app.images).insert(
        id,
        Arc::new(StoredImage {
            image,
            name: name.clone(),
            prepared: OnceLock::new(),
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

fn parse_json(body: &[u8]) -> HttpResult<Value> {
    serde_json::from_slice(body)
        .map_err(|e| HttpError::new(400, format!("malformed JSON in the request body: {e}")))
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
        let hex = bytes
            .get(i + 1..i + 3)
            .and_then(|h| std::str::from_utf8(h).ok())
            .and_then(|h| u8::from_str_radix(h, 16).ok());
        match (bytes[i], hex) {
            (b'%', Some(b)) => {
                out.push(b);
                i += 3;
            }
            (b'+', _) => {
                out.push(b' ');
                i += 1;
            }
            (b, _) => {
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
    let bytes = read_file_limited(&full, MAX_IMAGE_FILE_BYTES, "a served file")
        .map_err(|e| HttpError::new(404, format!("cannot read {rel}: {e}")))?;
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

/// Images and JSON files in the served folder (up to three levels deep), sorted. Entries whose
/// real location (through symbolic links) is outside the folder are left out, as reading them
/// is refused.
pub(super) fn list_files(root: &Path) -> Vec<String> {
    fn walk(dir: &Path, root: &Path, depth: usize, out: &mut Vec<String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            let inside = path.canonicalize().is_ok_and(|real| real.starts_with(root));
            if !inside {
                continue;
            }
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
