//! The policy server of openpi's protocol (`serving/websocket_policy_server.py`): on connect one
//! binary frame with the policy's metadata, then one action frame per observation frame. A bad
//! request is answered with a text frame saying what was wrong and a close with code 1011, as
//! openpi does, or 1009 when the frame is over [`MAX_FRAME_BYTES`] or decodes past the
//! [`numpy::Limits`]; the server keeps serving other connections. `GET /healthz` answers `OK`.
//! With an API key, a client without `Authorization: Api-Key <key>` is refused before the
//! upgrade. A reply has openpi's `actions`, `policy_timing` and `server_timing`, and a
//! `warnings` list when there is something to say (a model camera with no image). An observation
//! may carry a fixed `noise` (the metadata's `noise_shape`), as lerobot's and openpi's policies
//! take one, so that a chunk can be compared exactly with theirs.
//!
//! Decoding and the observation transforms run on blocking threads (a few at once), inference
//! too (at most `parallel` at once, since each one already uses every core through the matmul
//! kernels), never on the async workers.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::ws::{close_code, CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use tokio::sync::Semaphore;

use super::numpy::{self, Item, NdArray, MAX_FRAME_BYTES};
use super::transforms::{self, Robot};
use crate::policy::{Observation, Policy};

/// How far past [`MAX_FRAME_BYTES`] the transport reads a frame whole. tungstenite drops a
/// frame over its own cap at the header with no close frame; one up to this far over is read
/// to its end and answered with the reason and 1009 while the client is listening.
pub const TRANSPORT_SLACK_BYTES: usize = 1 << 20;
/// How long a connection refused at a frame header over the transport cap stays open, so
/// that a client still sending that frame can read the close before the socket is reset.
const LINGER: Duration = Duration::from_millis(500);

/// How many frames are decoded and transformed at once. That work runs on blocking threads so
/// that a big frame never holds an async worker (and the health check and other connections
/// behind it); the cap bounds the memory frames being decoded hold together.
fn decode_workers() -> usize {
    std::thread::available_parallelism()
        .map_or(2, |n| n.get())
        .clamp(2, 4)
}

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
    decoders: Semaphore,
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
        // The shape of the optional `noise` an observation may carry (the model's padded
        // action space, as lerobot's and openpi's fixed noise).
        "noise_shape": [c.chunk_size, c.max_action_dim],
        "max_token_len": c.max_token_len,
        "num_steps": c.num_steps,
        "robot": robot.map_or("auto", Robot::name),
    })
}

pub fn router(policy: Arc<Policy>, cfg: ServeConfig) -> Router {
    let metadata = Item::from_json(&metadata(&policy, cfg.robot));
    let shared = Arc::new(Shared {
        slots: Semaphore::new(cfg.parallel.max(1)),
        decoders: Semaphore::new(decode_workers()),
        policy,
        cfg,
        metadata,
    });
    Router::new()
        .route("/", get(upgrade))
        .route("/healthz", get(|| async { "OK" }))
        .with_state(shared)
}

/// Binds and serves, under the connection limits of [`super::listen`], until the process ends;
/// returns the bound address through `bound`.
pub async fn serve(
    policy: Arc<Policy>,
    cfg: ServeConfig,
    bound: impl FnOnce(SocketAddr),
) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(cfg.addr)
        .await
        .map_err(|e| anyhow::anyhow!("binding {}: {e}", cfg.addr))?;
    bound(listener.local_addr()?);
    // A websocket session leaves hyper's connection once upgraded, so the header timeout
    // bounds only the handshake, not a client's session.
    super::listen::serve(
        listener,
        router(policy, cfg),
        super::listen::Limits::default(),
        std::future::pending(),
    )
    .await?;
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
    ws.max_message_size(MAX_FRAME_BYTES + TRANSPORT_SLACK_BYTES)
        .max_frame_size(MAX_FRAME_BYTES + TRANSPORT_SLACK_BYTES)
        .on_upgrade(move |socket| connection(s, socket))
}

/// A refusal: what the client is told, and the close code.
struct Refusal {
    code: u16,
    why: String,
}

impl Refusal {
    fn bad(why: impl Into<String>) -> Refusal {
        Refusal {
            code: close_code::ERROR,
            why: why.into(),
        }
    }

    fn too_big(why: impl Into<String>) -> Refusal {
        Refusal {
            code: close_code::SIZE,
            why: why.into(),
        }
    }
}

impl From<numpy::WireError> for Refusal {
    fn from(e: numpy::WireError) -> Refusal {
        if e.too_big {
            Refusal::too_big(e.message)
        } else {
            Refusal::bad(e.message)
        }
    }
}

/// The size tungstenite refused a frame or message at, if that is what `e` is.
fn too_long(e: &axum::Error) -> Option<usize> {
    match std::error::Error::source(e)?.downcast_ref::<tungstenite::Error>()? {
        tungstenite::Error::Capacity(tungstenite::error::CapacityError::MessageTooLong {
            size,
            ..
        }) => Some(*size),
        _ => None,
    }
}

fn over_the_cap(size: usize) -> Refusal {
    Refusal::too_big(format!(
        "a frame of {size} bytes is over the policy server's limit of {MAX_FRAME_BYTES} bytes"
    ))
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
    let mut warned = false;
    while let Some(msg) = socket.recv().await {
        let start = Instant::now();
        let frame = match msg {
            Ok(Message::Binary(b)) if b.len() > MAX_FRAME_BYTES => {
                let r = over_the_cap(b.len());
                drop(b);
                tracing::warn!("bad request: {}", r.why);
                refuse(&mut socket, r).await;
                return;
            }
            Ok(Message::Binary(b)) => b,
            Ok(Message::Close(_)) => return,
            Err(e) => {
                if let Some(size) = too_long(&e) {
                    // Past the transport's cap tungstenite stopped at the frame's header and the
                    // client may still be sending: it can only read the reason if the socket
                    // stays open a moment instead of being reset under it.
                    let r = over_the_cap(size);
                    tracing::warn!("bad request: {}", r.why);
                    refuse(&mut socket, r).await;
                    tokio::time::sleep(LINGER).await;
                }
                return;
            }
            Ok(Message::Ping(_) | Message::Pong(_)) => continue,
            Ok(Message::Text(_)) => {
                refuse(
                    &mut socket,
                    Refusal::bad("expected a binary msgpack frame, got a text frame"),
                )
                .await;
                return;
            }
        };
        match handle(&s, frame, prev_total_ms, &mut warned).await {
            Ok(reply) => {
                if socket.send(Message::binary(reply)).await.is_err() {
                    return;
                }
                let total = start.elapsed().as_secs_f64() * 1e3;
                tracing::info!(total_ms = total, "served an action chunk");
                prev_total_ms = Some(total);
            }
            Err(r) => {
                tracing::warn!("bad request: {}", r.why);
                refuse(&mut socket, r).await;
                return;
            }
        }
    }
}

/// A text frame with the reason, then a close with its code: 1009 (message too big) for a
/// frame or message over a limit, 1011 (internal error) for anything else, as openpi does.
async fn refuse(socket: &mut WebSocket, r: Refusal) {
    let _ = socket.send(Message::text(r.why.clone())).await;
    // A close reason is at most 123 bytes.
    let mut reason = r.why;
    while reason.len() > 120 {
        reason.pop();
    }
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code: r.code,
            reason: reason.into(),
        })))
        .await;
}

/// Decodes a frame into the model's observation, with the model cameras it lacks: what runs on
/// the decode workers.
fn prepare(s: &Shared, frame: &[u8]) -> Result<Prepared, Refusal> {
    let mut obs = match numpy::decode(frame)? {
        Item::Map(m) => m,
        other => {
            return Err(Refusal::bad(format!(
                "the observation must be a dict, not {}",
                other.kind()
            )))
        }
    };
    let robot = match s.cfg.robot {
        Some(r) => r,
        None => Robot::detect(&obs).map_err(Refusal::bad)?,
    };
    let cfg = &s.policy.model.cfg;
    let noise = transforms::take_noise(&mut obs, cfg.chunk_size, cfg.max_action_dim)
        .map_err(Refusal::bad)?;
    let cameras = &cfg.cameras;
    let obs = robot.to_observation(&obs, cameras).map_err(Refusal::bad)?;
    s.policy
        .check_prompt(&obs.prompt)
        .map_err(|e| Refusal::bad(e.to_string()))?;
    let missing = transforms::missing_cameras(&obs, cameras)
        .into_iter()
        .map(|c| format!("camera `{c}` has no image in this observation; the policy masks it"))
        .collect();
    Ok(Prepared {
        obs,
        noise,
        missing,
    })
}

/// A decoded request: the observation, its fixed noise if it sent one, and the model cameras
/// it has no image for.
struct Prepared {
    obs: Observation,
    noise: Option<Vec<f32>>,
    missing: Vec<String>,
}

async fn handle(
    s: &Arc<Shared>,
    frame: Bytes,
    prev_total_ms: Option<f64>,
    warned: &mut bool,
) -> Result<Vec<u8>, Refusal> {
    let t0 = Instant::now();
    let decoder = s
        .decoders
        .acquire()
        .await
        .map_err(|e| Refusal::bad(e.to_string()))?;
    let mut queue_ms = t0.elapsed().as_secs_f64() * 1e3;
    let shared = s.clone();
    let Prepared {
        obs,
        noise,
        missing: warnings,
    } = tokio::task::spawn_blocking(move || prepare(&shared, &frame))
        .await
        .map_err(|e| Refusal::bad(format!("decoding thread failed: {e}")))??;
    drop(decoder);
    if !warnings.is_empty() && !*warned {
        tracing::warn!("{}", warnings.join("; "));
        *warned = true;
    }
    let queued = Instant::now();
    let _slot = s
        .slots
        .acquire()
        .await
        .map_err(|e| Refusal::bad(e.to_string()))?;
    queue_ms += queued.elapsed().as_secs_f64() * 1e3;
    let policy = s.policy.clone();
    let (chunk, infer_ms) = tokio::task::spawn_blocking(move || {
        let t = Instant::now();
        let chunk = policy.infer(&obs, noise.as_deref());
        (chunk, t.elapsed().as_secs_f64() * 1e3)
    })
    .await
    .map_err(|e| Refusal::bad(format!("inference thread failed: {e}")))?;
    let chunk = chunk.map_err(|e| Refusal::bad(e.to_string()))?;
    let (h, d) = (
        chunk.actions.len(),
        chunk.actions.first().map_or(0, Vec::len),
    );
    let flat: Vec<f32> = chunk.actions.into_iter().flatten().collect();
    let actions = NdArray::from_f32(vec![h, d], &flat).map_err(|e| Refusal::bad(e.to_string()))?;
    // As openpi's: the request's own work (decode, transform, infer, encode), not the waits
    // for a free decode worker and inference slot, which are reported beside it.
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
    let mut reply = BTreeMap::from([
        ("actions".to_string(), Item::Array(actions)),
        (
            "policy_timing".to_string(),
            Item::map([("infer_ms", Item::Float(infer_ms))]),
        ),
        ("server_timing".to_string(), Item::Map(server_timing)),
    ]);
    // Only when there is something to say, so that a complete observation's reply has exactly
    // openpi's keys.
    if !warnings.is_empty() {
        reply.insert(
            "warnings".into(),
            Item::List(warnings.into_iter().map(Item::Str).collect()),
        );
    }
    Ok(numpy::encode(&Item::Map(reply)))
}
