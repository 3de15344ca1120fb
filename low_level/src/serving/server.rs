//! The policy server of openpi's protocol (`serving/websocket_policy_server.py`): on connect one
//! binary frame with the policy's metadata, then one action frame per observation frame. A bad
//! request is answered with a text frame saying what was wrong and a close with code 1011, as
//! openpi does; the server keeps serving other connections. `GET /healthz` answers `OK`. With an
//! API key, a client without `Authorization: Api-Key <key>` is refused before the upgrade.
//!
//! Inference runs on blocking threads (at most `parallel` at once, since each one already uses
//! every core through the matmul kernels), never on the async workers.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use tokio::sync::Semaphore;

use super::numpy::{self, Item, NdArray, MAX_FRAME_BYTES};
use super::transforms::Robot;
use crate::policy::Policy;

#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub addr: SocketAddr,
    pub api_key: Option<String>,
    /// The observation layout; `None` detects it from each dict's keys.
    pub robot: Option<Robot>,
    /// Inferences at once.
    pub parallel: usize,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            addr: SocketAddr::from(([127, 0, 0, 1], 8000)),
            api_key: None,
            robot: None,
            parallel: 1,
        }
    }
}

struct Shared {
    policy: Arc<Policy>,
    cfg: ServeConfig,
    metadata: Item,
    slots: Semaphore,
}

/// The metadata frame: what a client needs to know of the policy.
pub fn metadata(policy: &Policy, robot: Option<Robot>) -> serde_json::Value {
    let c = &policy.model.cfg;
    serde_json::json!({
        "server": format!("pi0-rs {}", env!("CARGO_PKG_VERSION")),
        "model": "pi0",
        "cameras": c.cameras,
        "image_size": c.image_size,
        "state_dim": c.state_dim,
        "action_dim": c.action_dim,
        "action_horizon": c.chunk_size,
        "max_token_len": c.max_token_len,
        "num_steps": c.num_steps,
        "robot": robot.map_or("auto", Robot::name),
    })
}

pub fn router(policy: Arc<Policy>, cfg: ServeConfig) -> Router {
    let metadata = Item::from_json(&metadata(&policy, cfg.robot));
    let shared = Arc::new(Shared {
        slots: Semaphore::new(cfg.parallel.max(1)),
        policy,
        cfg,
        metadata,
    });
    Router::new()
        .route("/", get(upgrade))
        .route("/healthz", get(|| async { "OK" }))
        .with_state(shared)
}

/// Binds and serves until the process ends; returns the bound address through `bound`.
pub async fn serve(
    policy: Arc<Policy>,
    cfg: ServeConfig,
    bound: impl FnOnce(SocketAddr),
) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(cfg.addr)
        .await
        .map_err(|e| anyhow::anyhow!("binding {}: {e}", cfg.addr))?;
    bound(listener.local_addr()?);
    axum::serve(listener, router(policy, cfg)).await?;
    Ok(())
}

fn authorized(headers: &HeaderMap, key: &str) -> bool {
    headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Api-Key "))
        .is_some_and(|given| keys_match(given, key))
}

/// Compares a presented key with the expected one in time that depends on their lengths only,
/// so a client cannot find the key a prefix at a time.
pub fn keys_match(given: &str, key: &str) -> bool {
    given.len() == key.len()
        && given
            .bytes()
            .zip(key.bytes())
            .fold(0u8, |acc, (a, b)| acc | (a ^ b))
            == 0
}

async fn upgrade(
    State(s): State<Arc<Shared>>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    if let Some(key) = &s.cfg.api_key {
        if !authorized(&headers, key) {
            tracing::warn!("refused a client without the API key");
            return (
                StatusCode::UNAUTHORIZED,
                "this policy server wants `Authorization: Api-Key <key>`",
            )
                .into_response();
        }
    }
    ws.max_message_size(MAX_FRAME_BYTES)
        .max_frame_size(MAX_FRAME_BYTES)
        .on_upgrade(move |socket| connection(s, socket))
}

async fn connection(s: Arc<Shared>, mut socket: WebSocket) {
    if socket
        .send(Message::binary(numpy::encode(&s.metadata)))
        .await
        .is_err()
    {
        return;
    }
    let mut prev_total_ms: Option<f64> = None;
    while let Some(msg) = socket.recv().await {
        let start = Instant::now();
        let frame = match msg {
            Ok(Message::Binary(b)) => b,
            Ok(Message::Close(_)) | Err(_) => return,
            Ok(Message::Ping(_) | Message::Pong(_)) => continue,
            Ok(Message::Text(_)) => {
                refuse(
                    &mut socket,
                    "expected a binary msgpack frame, got a text frame".into(),
                )
                .await;
                return;
            }
        };
        match handle(&s, &frame, prev_total_ms).await {
            Ok(reply) => {
                if socket.send(Message::binary(reply)).await.is_err() {
                    return;
                }
                let total = start.elapsed().as_secs_f64() * 1e3;
                tracing::info!(total_ms = total, "served an action chunk");
                prev_total_ms = Some(total);
            }
            Err(why) => {
                tracing::warn!("bad request: {why}");
                refuse(&mut socket, why).await;
                return;
            }
        }
    }
}

/// A text frame with the reason, then close with 1011 (internal error), as openpi does.
async fn refuse(socket: &mut WebSocket, why: String) {
    let _ = socket.send(Message::text(why.clone())).await;
    // A close reason is at most 123 bytes.
    let mut reason = why;
    while reason.len() > 120 {
        reason.pop();
    }
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code: 1011,
            reason: reason.into(),
        })))
        .await;
}

async fn handle(
    s: &Arc<Shared>,
    frame: &[u8],
    prev_total_ms: Option<f64>,
) -> Result<Vec<u8>, String> {
    let t0 = Instant::now();
    let obs = match numpy::decode(frame).map_err(|e| e.to_string())? {
        Item::Map(m) => m,
        other => {
            return Err(format!(
                "the observation must be a dict, not {}",
                other.kind()
            ))
        }
    };
    let robot = match s.cfg.robot {
        Some(r) => r,
        None => Robot::detect(&obs)?,
    };
    let obs = robot.to_observation(&obs, &s.policy.model.cfg.cameras)?;
    s.policy
        .check_prompt(&obs.prompt)
        .map_err(|e| e.to_string())?;
    let queued = Instant::now();
    let _slot = s.slots.acquire().await.map_err(|e| e.to_string())?;
    let queue_ms = queued.elapsed().as_secs_f64() * 1e3;
    let policy = s.policy.clone();
    let (chunk, infer_ms) = tokio::task::spawn_blocking(move || {
        let t = Instant::now();
        let chunk = policy.infer(&obs, None);
        (chunk, t.elapsed().as_secs_f64() * 1e3)
    })
    .await
    .map_err(|e| format!("inference thread failed: {e}"))?;
    let chunk = chunk.map_err(|e| e.to_string())?;
    let (h, d) = (
        chunk.actions.len(),
        chunk.actions.first().map_or(0, Vec::len),
    );
    let flat: Vec<f32> = chunk.actions.into_iter().flatten().collect();
    let actions = NdArray::from_f32(vec![h, d], &flat).map_err(|e| e.to_string())?;
    // As openpi's: the request's own work (decode, transform, infer, encode), not the wait for
    // a free inference slot, which is reported beside it.
    let mut server_timing = BTreeMap::from([
        (
            "infer_ms".to_string(),
            Item::Float(t0.elapsed().as_secs_f64() * 1e3 - queue_ms),
        ),
        ("queue_ms".to_string(), Item::Float(queue_ms)),
    ]);
    if let Some(p) = prev_total_ms {
        server_timing.insert("prev_total_ms".into(), Item::Float(p));
    }
    Ok(numpy::encode(&Item::map([
        ("actions", Item::Array(actions)),
        (
            "policy_timing",
            Item::map([("infer_ms", Item::Float(infer_ms))]),
        ),
        ("server_timing", Item::Map(server_timing)),
    ])))
}
