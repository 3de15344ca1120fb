//! The HTTP API (axum): submit episodes, follow them live, type commands into them, stop them,
//! read their frames; a small web page at `/`; the OpenAPI document at `/openapi.json`. Binds to
//! loopback unless told otherwise; with a token, every mutating route wants `Bearer <token>`
//! (and, with `token_reads`, every `/v1` read too). Without one, a loopback server still refuses
//! what a web page elsewhere could send it: a request naming another host (DNS rebinding) and a
//! mutating request from another origin. Connections are bounded by [`listen::Limits`], and a
//! request has [`REQUEST_TIMEOUT`] to be answered.

mod error;
mod events;
pub mod manager;
mod routes;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use low_level::serving::listen;
use tokio::sync::watch;
use tower_http::timeout::TimeoutLayer;

pub use error::ApiError;
pub use manager::{Manager, ManagerConfig};
pub use routes::MAX_STEPS_LIMIT;

use crate::store::Store;

/// Request bodies are small JSON documents.
pub const BODY_LIMIT: usize = 64 * 1024;

/// Time from a request's headers to its response's headers, a slowly sent body included (408
/// after it), by default. A live event stream answers at once, so it is not cut by this.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

/// After the shutdown signal, live episodes get this long to stop and be stored, then open
/// connections get [`listen::Limits::drain`]; together they stay within the documented 20 s.
pub const EPISODE_PATIENCE: Duration = Duration::from_secs(15);

/// Seconds without a heartbeat (sent every [`manager::HEARTBEAT`]) after which a worker of a
/// shared store counts as dead and its episodes are requeued.
pub const DEAD_AFTER_S: f64 = 15.0;

#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub addr: SocketAddr,
    /// The embedded store's folder, and the camera frames' under any store.
    pub data_dir: PathBuf,
    /// A shared PostgreSQL store and queue (`postgres://…`) instead of the embedded SQLite one.
    pub database: Option<String>,
    /// On a shared store, seconds without a heartbeat after which a worker counts as dead.
    pub dead_after_s: f64,
    pub manager: ManagerConfig,
    /// Guards the mutating routes when set.
    pub token: Option<String>,
    /// With a token, guard the `/v1` reads (episodes, events, frames) too.
    pub token_reads: bool,
    pub limits: listen::Limits,
    /// See [`REQUEST_TIMEOUT`].
    pub request_timeout: Duration,
}

impl ServerConfig {
    pub fn new(data_dir: PathBuf) -> ServerConfig {
        ServerConfig {
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            data_dir,
            database: None,
            dead_after_s: DEAD_AFTER_S,
            manager: ManagerConfig {
                max_running: 2,
                max_queued: 16,
                default_policy: crate::policies::PolicySpec::Expert,
                default_planner: crate::planners::DEFAULT_PLANNER.parse().ok(),
                frame_every: 16,
                allowed_policies: Vec::new(),
                allowed_planners: Vec::new(),
            },
            token: None,
            token_reads: false,
            limits: listen::Limits::default(),
            request_timeout: REQUEST_TIMEOUT,
        }
    }
}

#[derive(Clone)]
struct Auth {
    token: Option<Arc<str>>,
    token_reads: bool,
    /// Bound to loopback: only loopback host names may be asked for.
    loopback: bool,
}

/// The whole API over a manager, for a server configured by `cfg` bound to `bound`.
pub fn router(manager: Arc<Manager>, cfg: &ServerConfig, bound: SocketAddr) -> Router {
    let auth = Auth {
        token: cfg.token.clone().map(Into::into),
        token_reads: cfg.token_reads,
        loopback: bound.ip().is_loopback(),
    };
    Router::new()
        .route("/", get(routes::page))
        .route("/healthz", get(routes::healthz))
        .route("/openapi.json", get(routes::openapi))
        .route("/v1/episodes", get(routes::list).post(routes::submit))
        .route("/v1/episodes/{id}", get(routes::get_one))
        .route("/v1/episodes/{id}/events", get(events::events))
        .route("/v1/episodes/{id}/commands", post(routes::post_command))
        .route("/v1/episodes/{id}/stop", post(routes::stop))
        .route("/v1/episodes/{id}/frames", get(routes::frames))
        .route("/v1/episodes/{id}/frames/{tick}/{file}", get(routes::frame))
        .route("/v1/episodes/{id}/video.mp4", get(routes::video))
        .fallback(routes::no_route)
        .method_not_allowed_fallback(routes::wrong_method)
        .layer(axum::middleware::from_fn_with_state(auth, guard))
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        .layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            cfg.request_timeout,
        ))
        .with_state(manager)
}

async fn guard(State(auth): State<Auth>, req: Request, next: Next) -> Response {
    let headers = req.headers();
    // Checked on the raw bytes: a Host that is not text is refused, not read as empty, and of
    // two Host headers neither is trusted over the other.
    let mut hosts = headers.get_all(header::HOST).iter();
    let first = hosts.next();
    if hosts.next().is_some() {
        return ApiError::new(
            StatusCode::BAD_REQUEST,
            "duplicate_host",
            "the request has more than one Host header",
        )
        .on("Host")
        .into_response();
    }
    let raw_host = first.map_or(&b""[..], |v| v.as_bytes());
    let host = std::str::from_utf8(raw_host).ok();
    if auth.loopback && !raw_host.is_empty() && !host.is_some_and(routes::is_loopback_host) {
        return ApiError::new(
            StatusCode::MISDIRECTED_REQUEST,
            "wrong_host",
            format!(
                "this server listens on loopback and answers for localhost only, not Host {:?}",
                String::from_utf8_lossy(raw_host)
            ),
        )
        .on("Host")
        .into_response();
    }
    let host = host.unwrap_or("");
    let reads = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    let guarded_read = auth.token_reads && req.uri().path().starts_with("/v1/");
    if reads && !guarded_read {
        return next.run(req).await;
    }
    if !reads {
        if let Some(origin) = headers.get(header::ORIGIN) {
            let origin = origin.to_str().unwrap_or("");
            if !routes::same_origin(origin, host) {
                return ApiError::new(
                    StatusCode::FORBIDDEN,
                    "cross_origin",
                    format!(
                        "a mutating request from the page at {origin:?} is refused: only this \
                         server's own page, or a client that sends no Origin, may drive the robot"
                    ),
                )
                .on("Origin")
                .into_response();
            }
        }
    }
    if let Some(token) = &auth.token {
        if !routes::authorized(headers, token) {
            let which = if auth.token_reads {
                "every /v1 route"
            } else {
                "every mutating route"
            };
            return ApiError::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                format!("this server wants `Authorization: Bearer <token>` on {which}"),
            )
            .on("Authorization")
            .into_response();
        }
    }
    next.run(req).await
}

/// A server bound and running on the current tokio runtime.
pub struct Running {
    pub addr: SocketAddr,
    pub manager: Arc<Manager>,
    shutdown: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl Running {
    /// Stops taking requests, stops live episodes and waits until they are stored.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let _ = self.shutdown.send(());
        self.task.await??;
        Ok(())
    }
}

/// Opens the store, binds and serves until `shutdown` is called (or the returned task ends).
pub async fn start(cfg: ServerConfig) -> anyhow::Result<Running> {
    let store = Store::open_either(cfg.database.as_deref(), &cfg.data_dir).await?;
    let manager = Manager::new(store, cfg.manager.clone());
    // On a shared store this server's runners take episodes from the queue like any worker's.
    let (quit, quit_rx) = watch::channel(false);
    let runs_queue = manager.store.shared() && cfg.manager.max_running > 0;
    if runs_queue {
        // Attached before the first request, so a person's episode pinned here is never
        // taken for an orphan by another process's sweep.
        manager.store.attach(cfg.manager.max_running).await?;
    }
    let worker = runs_queue.then(|| {
        let m = manager.clone();
        let (slots, dead_after) = (cfg.manager.max_running, cfg.dead_after_s);
        tokio::spawn(async move {
            if let Err(e) = m.work(slots, dead_after, quit_rx).await {
                tracing::error!("the queue's runners stopped: {e:#}");
            }
        })
    });
    let listener = tokio::net::TcpListener::bind(cfg.addr)
        .await
        .map_err(|e| anyhow::anyhow!("binding {}: {e}", cfg.addr))?;
    let addr = listener.local_addr()?;
    let app = router(manager.clone(), &cfg, addr);
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let m = manager.clone();
    let limits = cfg.limits;
    let task = tokio::spawn(async move {
        // Connections stay open while the episodes stop, so their event streams see the end.
        listen::serve(listener, app, limits, async move {
            let _ = rx.await;
            let _ = quit.send(true);
            // Live episodes end as `stopped` with their reports, rather than `interrupted`.
            m.stop_all(EPISODE_PATIENCE).await;
            if let Some(w) = worker {
                let _ = w.await;
            }
        })
        .await
    });
    Ok(Running {
        addr,
        manager,
        shutdown: tx,
        task,
    })
}
