//! The HTTP side: the accept loop (hyper, with the head size limit and head timeout), the
//! layers every request passes (localhost guard, concurrency limit, total timeout, no-store),
//! the request body reader (size limits, idle timeout, content types) and the replies.

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use http_body_util::BodyExt;
use hyper_util::rt::{TokioIo, TokioTimer};
use serde_json::{json, Value};
use tokio::sync::Semaphore;
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::timeout::TimeoutLayer;

use super::App;
use crate::Error;

/// An HTTP error: status and message (sent as `{"error": message}`).
#[derive(Debug)]
pub(super) struct HttpError {
    pub(super) status: StatusCode,
    pub(super) message: String,
    pub(super) retry_after_s: Option<u32>,
}

impl HttpError {
    pub(super) fn new(status: u16, message: impl Into<String>) -> Self {
        Self {
            status: StatusCode::from_u16(status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR),
            message: message.into(),
            retry_after_s: None,
        }
    }

    /// 503 with `Retry-After: seconds`.
    pub(super) fn busy(message: impl Into<String>, seconds: u32) -> Self {
        Self {
            retry_after_s: Some(seconds),
            ..Self::new(503, message)
        }
    }
}

impl From<Error> for HttpError {
    fn from(e: Error) -> Self {
        let status = match &e {
            Error::Io { .. } => 404,
            Error::ImageTooLarge { .. } => 413,
            Error::Image { .. } => 415,
            Error::Prefs { .. } | Error::Invalid { .. } | Error::PlanSettings { .. } => 400,
            Error::Costmap { .. }
            | Error::Model { .. }
            | Error::Checkpoint { .. }
            | Error::Plan { .. }
            | Error::Planner { .. } => 422,
            // The server's own installation lacks something: not the request's fault.
            _ => 500,
        };
        Self::new(status, e.to_string())
    }
}

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        let mut response =
            (self.status, json_body(&json!({ "error": self.message }))).into_response();
        if let Some(s) = self.retry_after_s {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        response
    }
}

pub(super) type HttpResult<T> = std::result::Result<T, HttpError>;

/// What a handler answers.
pub(super) enum Reply {
    Json(u16, Value),
    Bytes(&'static str, Vec<u8>, Option<String>),
}

impl IntoResponse for Reply {
    fn into_response(self) -> Response {
        match self {
            Reply::Json(status, value) => {
                let status = StatusCode::from_u16(status).unwrap_or(StatusCode::OK);
                (status, json_body(&value)).into_response()
            }
            Reply::Bytes(content_type, bytes, download) => {
                let mut response = ([(header::CONTENT_TYPE, content_type)], bytes).into_response();
                let disposition = download.and_then(|n| {
                    HeaderValue::from_str(&format!("attachment; filename=\"{n}\"")).ok()
                });
                if let Some(value) = disposition {
                    response
                        .headers_mut()
                        .insert(header::CONTENT_DISPOSITION, value);
                }
                response
            }
        }
    }
}

fn json_body(value: &Value) -> ([(header::HeaderName, &'static str); 1], String) {
    (
        [(header::CONTENT_TYPE, "application/json")],
        value.to_string(),
    )
}

/// What a request body must be.
#[derive(Debug, Clone, Copy)]
pub(super) enum BodyKind {
    /// `application/json`, at most [`super::MAX_JSON_BYTES`].
    Json,
    /// The bytes of a PNG or JPEG (`image/png`, `image/jpeg` or `application/octet-stream`),
    /// at most the server's upload limit.
    Image,
}

/// Checks the body's `Content-Type` against `kind`: a body of another type (a form or a
/// `text/plain` POST that another site's page could send without asking) is refused.
fn check_content_type(headers: &HeaderMap, kind: BodyKind) -> HttpResult<()> {
    let given = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let essence = given
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    let (ok, wanted) = match kind {
        BodyKind::Json => (essence == "application/json", "application/json"),
        BodyKind::Image => (
            matches!(
                essence.as_str(),
                "image/png" | "image/jpeg" | "image/jpg" | "application/octet-stream"
            ),
            "image/png, image/jpeg or application/octet-stream",
        ),
    };
    if ok {
        Ok(())
    } else {
        Err(HttpError::new(
            415,
            format!("a body of Content-Type {given:?} is not accepted here; send {wanted}"),
        ))
    }
}

/// Reads a request body of `kind`: its type checked, at most `limit` bytes (checked from
/// `Content-Length` before reading, and again while reading), each piece arriving within the
/// idle timeout.
pub(super) async fn read_body(
    headers: &HeaderMap,
    body: Body,
    kind: BodyKind,
    limit: usize,
    idle: Duration,
) -> HttpResult<Vec<u8>> {
    check_content_type(headers, kind)?;
    let what = match kind {
        BodyKind::Json => "JSON request",
        BodyKind::Image => "image upload",
    };
    let too_big = || {
        HttpError::new(
            413,
            format!(
                "{what} is larger than the {} limit; send a smaller file",
                human_bytes(limit)
            ),
        )
    };
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let mut body = body;
    if declared.is_some_and(|n| n > limit as u64) {
        drain(&mut body, idle).await;
        return Err(too_big());
    }
    let mut bytes = Vec::new();
    loop {
        let frame = match tokio::time::timeout(idle, body.frame()).await {
            Err(_) => {
                return Err(HttpError::new(
                    408,
                    format!(
                        "the request body stalled: nothing arrived for {} s; send it again",
                        idle.as_secs_f64()
                    ),
                ))
            }
            Ok(None) => break,
            Ok(Some(Err(e))) => {
                return Err(HttpError::new(
                    400,
                    format!("cannot read the request body: {e}"),
                ))
            }
            Ok(Some(Ok(frame))) => frame,
        };
        if let Ok(data) = frame.into_data() {
            if bytes.len().saturating_add(data.len()) > limit {
                drain(&mut body, idle).await;
                return Err(too_big());
            }
            bytes.extend_from_slice(&data);
        }
    }
    if bytes.is_empty() {
        return Err(HttpError::new(
            400,
            format!("{what}: the request body is empty"),
        ));
    }
    Ok(bytes)
}

/// The most bytes of a refused body that are read and dropped before the refusal is sent.
const DRAIN_MAX_BYTES: usize = 64 * 1024 * 1024;

/// Reads and drops what is left of a refused body (up to [`DRAIN_MAX_BYTES`], each piece within
/// the idle timeout), so that a client still sending it can read the refusal instead of
/// failing to write into a closed connection.
async fn drain(body: &mut Body, idle: Duration) {
    let mut seen = 0usize;
    while seen <= DRAIN_MAX_BYTES {
        match tokio::time::timeout(idle, body.frame()).await {
            Ok(Some(Ok(frame))) => {
                if let Ok(data) = frame.into_data() {
                    seen = seen.saturating_add(data.len());
                }
            }
            _ => return,
        }
    }
}

fn human_bytes(n: usize) -> String {
    const MIB: usize = 1024 * 1024;
    if n >= MIB && n.is_multiple_of(MIB) {
        format!("{} MiB", n / MIB)
    } else {
        format!("{n} byte")
    }
}

/// The localhost guard's verdict on a request: `Host` must name this server, and a POST's
/// `Origin`, when present, must be this server.
fn check_guard(app: &App, request: &Request) -> HttpResult<()> {
    let header_text = |name: header::HeaderName| {
        request
            .headers()
            .get(name)
            .map(|v| v.to_str().unwrap_or("\u{fffd}").to_owned())
    };
    let host = header_text(header::HOST)
        .or_else(|| request.uri().authority().map(|a| a.as_str().to_owned()))
        .unwrap_or_default();
    if !app.hosts.allows(&host) {
        return Err(HttpError::new(
            403,
            format!(
                "Host {host:?} does not name this server; open http://{} (to serve other names, start it with --allow-host NAME)",
                app.hosts.example()
            ),
        ));
    }
    if request.method() == Method::POST {
        let origin = header_text(header::ORIGIN);
        if !app.hosts.origin_allowed(origin.as_deref(), &host) {
            return Err(HttpError::new(
                403,
                format!(
                    "cross-origin request from {} refused; use the page served at http://{host}",
                    origin.as_deref().unwrap_or("")
                ),
            ));
        }
    }
    Ok(())
}

/// The localhost guard on every request ([`check_guard`]).
async fn guard(State(app): State<Arc<App>>, request: Request, next: Next) -> Response {
    if let Err(e) = check_guard(&app, &request) {
        return e.into_response();
    }
    next.run(request).await
}

/// At most `max_concurrent_requests` requests at once; the rest get 503 at once.
async fn limit_concurrency(
    State(permits): State<Arc<Semaphore>>,
    request: Request,
    next: Next,
) -> Response {
    let Ok(_permit) = permits.try_acquire_owned() else {
        return HttpError::busy(
            "the server is busy with other requests; try again in a moment",
            1,
        )
        .into_response();
    };
    next.run(request).await
}

/// The router with every layer, in the order a request meets them: the guard, the
/// concurrency limit, the total timeout, then the routes; every answer gets
/// `Cache-Control: no-store`.
fn router(app: Arc<App>) -> axum::Router {
    let limits = &app.cfg.limits;
    let permits = Arc::new(Semaphore::new(limits.max_concurrent_requests));
    axum::Router::new()
        .fallback(super::routes::dispatch)
        .with_state(app.clone())
        .layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            limits.request_timeout,
        ))
        .layer(axum::middleware::from_fn_with_state(
            permits,
            limit_concurrency,
        ))
        .layer(axum::middleware::from_fn_with_state(app.clone(), guard))
        .layer(SetResponseHeaderLayer::overriding(
            header::CACHE_CONTROL,
            HeaderValue::from_static("no-store"),
        ))
}

/// Accepts connections until `stop` fires (or Ctrl-C, when configured), then lets the
/// answers in flight finish within the grace time.
pub(super) async fn serve(
    listener: tokio::net::TcpListener,
    app: Arc<App>,
    stop: tokio::sync::oneshot::Receiver<()>,
) {
    let limits = app.cfg.limits.clone();
    let ctrl_c = app.cfg.stop_on_ctrl_c;
    let service = hyper_util::service::TowerToHyperService::new(router(app));
    let connections = Arc::new(Semaphore::new(limits.max_connections));
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let stopping = async move {
        if ctrl_c {
            tokio::select! {
                _ = stop => {}
                _ = tokio::signal::ctrl_c() => eprintln!("spacer serve: stopping (Ctrl-C)"),
            }
        } else {
            let _ = stop.await;
        }
    };
    tokio::pin!(stopping);
    loop {
        let (stream, _peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(pair) => pair,
                Err(e) => {
                    // Out of file descriptors and the like: wait a little rather than spin.
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut stopping => break,
        };
        let Ok(permit) = connections.clone().try_acquire_owned() else {
            drop(stream);
            continue;
        };
        let connection = hyper::server::conn::http1::Builder::new()
            .timer(TokioTimer::new())
            .header_read_timeout(limits.header_timeout)
            .max_buf_size(limits.max_header_bytes.max(8192))
            .serve_connection(TokioIo::new(stream), service.clone());
        let connection = graceful.watch(connection);
        tokio::spawn(async move {
            if let Err(e) = connection.await {
                tracing::debug!("connection ended: {e}");
            }
            drop(permit);
        });
    }
    drop(listener);
    tokio::select! {
        () = graceful.shutdown() => {}
        () = tokio::time::sleep(limits.shutdown_grace) => {
            tracing::warn!("answers still in flight after the grace time; stopping anyway");
        }
    }
}
