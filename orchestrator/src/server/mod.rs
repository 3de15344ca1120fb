//! The HTTP API (axum): submit episodes, follow them live, type commands into them, stop them,
//! read their frames; a small web page at `/`; the OpenAPI document at `/openapi.json`. Binds to
//! loopback unless told otherwise; with a token, every mutating route wants `Bearer <token>`.
//! Without one, a loopback server still refuses what a web page elsewhere could send it: a
//! request naming another host (DNS rebinding) and a mutating request from another origin.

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

pub use error::ApiError;
pub use manager::{Manager, ManagerConfig};
pub use routes::MAX_STEPS_LIMIT;

use crate::store::Store;

/// Request bodies are small JSON documents.
pub const BODY_LIMIT: usize = 64 * 1024;

#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub addr: SocketAddr,
    pub data_dir: PathBuf,
    pub manager: ManagerConfig,
    /// Guards the mutating routes when set.
    pub token: Option<String>,
}

impl ServerConfig {
    pub fn new(data_dir: PathBuf) -> ServerConfig {
        ServerConfig {
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            data_dir,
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
        }
    }
}

#[derive(Clone)]
struct Auth {
    token: Option<Arc<str>>,
    /// Bound to loopback: only loopback host names may be asked for.
    loopback: bool,
}

/// The whole API over a manager, for a server bound to `bound`.
pub fn router(manager: Arc<Manager>, token: Option<String>, bound: SocketAddr) -> Router {
    let auth = Auth {
        token: token.map(Into::into),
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
        .fallback(routes::no_route)
        .method_not_allowed_fallback(routes::wrong_method)
        .layer(axum::middleware::from_fn_with_state(auth, guard))
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        .with_state(manager)
}

async fn guard(State(auth): State<Auth>, req: Request, next: Next) -> Response {
    let headers = req.headers();
    let host = headers
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if auth.loopback && !host.is_empty() && !routes::is_loopback_host(host) {
        return ApiError::new(
            StatusCode::MISDIRECTED_REQUEST,
            "wrong_host",
            format!(
                "this server listens on loopback and answers for localhost only, not Host {host:?}"
            ),
        )
        .on("Host")
        .into_response();
    }
    let reads = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if reads {
        return next.run(req).await;
    }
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
    if let Some(token) = &auth.token {
        if !routes::authorized(headers, token) {
            return ApiError::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "this server wants `Authorization: Bearer <token>` on every mutating route",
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
    let store = Store::open(&cfg.data_dir).await?;
    let manager = Manager::new(store, cfg.manager.clone());
    let listener = tokio::net::TcpListener::bind(cfg.addr)
        .await
        .map_err(|e| anyhow::anyhow!("binding {}: {e}", cfg.addr))?;
    let addr = listener.local_addr()?;
    let app = router(manager.clone(), cfg.token.clone(), addr);
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let m = manager.clone();
    let task = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async move {
                let _ = rx.await;
                // Live episodes end as `stopped` with their reports, rather than `interrupted`.
                m.stop_all(Duration::from_secs(20)).await;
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
