//! The handlers of the HTTP API, one per route of `openapi.json`.

use std::collections::HashMap;
use std::sync::Arc;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};

use super::error::{ApiError, ApiJson};
use super::manager::{plausible_id, Manager, Submission, SubmitError};
use crate::episode::{Condition, EpisodeConfig};
use crate::planners::ProgressSpec;
use crate::store::{EpisodeFilter, EpisodeStatus};

pub type AppState = Arc<Manager>;

/// The most control ticks one request may ask for (10 minutes of simulated time at 20 Hz).
pub const MAX_STEPS_LIMIT: u64 = 12_000;
const MAX_COMMAND_CHARS: usize = 256;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRequest {
    task: String,
    condition: Condition,
    seed: Option<u64>,
    max_steps: Option<u64>,
    policy: Option<String>,
    /// Under `hl`: the planner spec (`vlm:DIR`, `openai:URL[#MODEL]`, `oracle`).
    planner: Option<String>,
    /// Under `human`: "person" (commands come from POST .../commands, the default) or "oracle"
    /// (the oracle plays the expert human, as in automated runs).
    human: Option<HumanDriver>,
    /// Pace the episode at the robot's 20 Hz; default: on when a person gives the commands.
    realtime: Option<bool>,
    /// What judges a command finished: "privileged" (the task's predicates) or "vlm" (the
    /// planner's VLM, else the default planner's, from the cameras); default: "vlm" under
    /// `hl` with a planner that looks, "privileged" elsewhere. A folder cannot be named here.
    progress: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "snake_case")]
enum HumanDriver {
    Person,
    Oracle,
}

pub async fn submit(
    State(m): State<AppState>,
    ApiJson(req): ApiJson<EpisodeRequest>,
) -> Result<Response, ApiError> {
    let task: sim::TaskKind = req
        .task
        .parse()
        .map_err(|e: sim::SimError| ApiError::field("task", e.to_string()))?;
    let seed = req.seed.unwrap_or_else(|| rand::random::<u32>() as u64);
    // The store keeps seeds as SQLite integers (i64).
    if seed > i64::MAX as u64 {
        return Err(ApiError::field(
            "seed",
            format!("seed must be 0 to {}, not {seed}", i64::MAX),
        ));
    }
    let mut config = EpisodeConfig::new(task.name(), req.condition, seed);
    if let Some(n) = req.max_steps {
        if n == 0 || n > MAX_STEPS_LIMIT {
            return Err(ApiError::field(
                "max_steps",
                format!("max_steps must be 1 to {MAX_STEPS_LIMIT}, not {n}"),
            ));
        }
        config.max_steps = n;
    }
    // Specs are matched as text against those the operator offered (parsed when the server
    // started), so a request never makes this server look at a folder or a URL.
    let policy = match &req.policy {
        None => m.cfg.default_policy.clone(),
        Some(name) => offered("policy", name, &m.cfg.policies_offered(), "--allow-policy")?,
    };
    let planner = match (req.condition, &req.planner) {
        (Condition::Hl, None) => Some(m.cfg.default_planner.clone().ok_or_else(|| {
            ApiError::field(
                "planner",
                format!(
                    "this server has no default planner ({} is not there): name one of {}",
                    crate::planners::DEFAULT_PLANNER,
                    names(&m.cfg.planners_offered())
                ),
            )
        })?),
        (Condition::Hl, Some(name)) => Some(offered(
            "planner",
            name,
            &m.cfg.planners_offered(),
            "--allow-planner",
        )?),
        (_, None) => None,
        (c, Some(_)) => {
            return Err(ApiError::field(
                "planner",
                format!(
                    "`planner` applies to the hl condition only, not {}",
                    c.name()
                ),
            ))
        }
    };
    let person = match (req.condition, req.human) {
        (Condition::Human, h) => h != Some(HumanDriver::Oracle),
        (_, None) => false,
        (c, Some(_)) => {
            return Err(ApiError::field(
                "human",
                format!(
                    "`human` applies to the human condition only, not {}",
                    c.name()
                ),
            ))
        }
    };
    config.realtime = req.realtime.unwrap_or(person);
    let progress = match req.progress.as_deref() {
        None => ProgressSpec::default_for(
            req.condition,
            planner
                .as_ref()
                .unwrap_or(&crate::planners::PlannerSpec::Oracle),
        ),
        Some("privileged") => ProgressSpec::Privileged,
        Some("vlm") => ProgressSpec::Vlm(None),
        Some(other) => {
            return Err(ApiError::field(
                "progress",
                format!("progress must be \"privileged\" or \"vlm\", not {other:?}"),
            ))
        }
    };
    let sub = Submission {
        config,
        policy,
        planner,
        person,
        progress,
    };
    let id = m.submit(sub).await.map_err(|e| match e {
        SubmitError::Full { .. } => {
            ApiError::new(StatusCode::TOO_MANY_REQUESTS, "queue_full", e.to_string())
        }
        SubmitError::ShuttingDown => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "shutting_down",
            e.to_string(),
        ),
        SubmitError::NoRunner => ApiError::conflict(e.to_string()),
        SubmitError::Store(s) => s.into(),
    })?;
    let body = json!({
        "id": id,
        "status": EpisodeStatus::Queued,
        "task": task.name(),
        "condition": req.condition.name(),
        "seed": seed,
        "url": format!("/v1/episodes/{id}"),
        "events": format!("/v1/episodes/{id}/events"),
    });
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, format!("/v1/episodes/{id}"))],
        Json(body),
    )
        .into_response())
}

/// The offered spec a request names, or a refusal: a spec the operator did not offer is never
/// looked at, since looking means reading a folder or connecting to a server with this
/// server's API keys.
fn offered<S: Clone + std::fmt::Display>(
    field: &str,
    spec: &str,
    offered: &[S],
    flag: &str,
) -> Result<S, ApiError> {
    if let Some(s) = offered.iter().find(|o| o.to_string() == spec) {
        return Ok(s.clone());
    }
    Err(ApiError::new(
        StatusCode::FORBIDDEN,
        "not_offered",
        format!(
            "{field} {spec:?} is not one this server offers: {} (its operator adds others with \
             `pi0 serve {flag} SPEC`)",
            names(offered)
        ),
    )
    .on(field))
}

fn names<S: std::fmt::Display>(specs: &[S]) -> String {
    specs
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

pub async fn list(
    State(m): State<AppState>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Json<Value>, ApiError> {
    let mut f = EpisodeFilter {
        limit: 50,
        ..Default::default()
    };
    for (k, v) in &q {
        match k.as_str() {
            "status" => {
                f.status = Some(v.parse().map_err(|e| ApiError::field("status", e))?);
            }
            "task" => {
                let t: sim::TaskKind = v
                    .parse()
                    .map_err(|e: sim::SimError| ApiError::field("task", e.to_string()))?;
                f.task = Some(t.name().to_string());
            }
            "condition" => {
                let c: Condition = v.parse().map_err(|e| ApiError::field("condition", e))?;
                f.condition = Some(c.name().to_string());
            }
            "limit" => {
                f.limit = v
                    .parse()
                    .ok()
                    .filter(|n| (1..=500).contains(n))
                    .ok_or_else(|| ApiError::field("limit", "limit must be 1 to 500"))?
            }
            "offset" => {
                f.offset = v.parse().ok().filter(|n: &i64| *n >= 0).ok_or_else(|| {
                    ApiError::field("offset", "offset must be a non-negative integer")
                })?
            }
            other => {
                return Err(ApiError::field(
                    other,
                    format!(
                        "unknown query parameter {other:?}: status, task, condition, limit, offset"
                    ),
                ))
            }
        }
    }
    let rows = m.store.list(&f).await?;
    let next = (rows.len() as i64 == f.limit).then_some(f.offset + f.limit);
    Ok(Json(json!({
        "episodes": rows,
        "limit": f.limit,
        "offset": f.offset,
        "next_offset": next,
    })))
}

fn check_id(id: &str) -> Result<(), ApiError> {
    if plausible_id(id) {
        Ok(())
    } else {
        Err(ApiError::not_found(format!("no episode with id {id:?}")))
    }
}

pub async fn get_one(
    State(m): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    check_id(&id)?;
    let row = m.store.episode(&id).await?;
    let commands = m.store.commands(&id).await?;
    let report = m.store.report(&id).await?;
    let mut body = serde_json::to_value(&row).map_err(ApiError::internal)?;
    let timings = report.as_ref().map(|r| {
        json!({
            "wall_s": r["wall_s"],
            "ticks": r["ticks"],
            "simulated_s": r["ticks"].as_f64().map(|t| t / sim::CONTROL_HZ),
            "chunks": r["chunks"],
            "policy_ms_mean": r["policy_ms_mean"],
        })
    });
    body["commands"] = Value::Array(commands);
    body["end"] = report.as_ref().map_or(Value::Null, |r| r["end"].clone());
    body["timings"] = timings.unwrap_or(Value::Null);
    body["live"] = match m.live(&id) {
        Some(l) => serde_json::to_value(l.state()).map_err(ApiError::internal)?,
        None => Value::Null,
    };
    body["frame_every"] = json!(m.cfg.frame_every);
    Ok(Json(body))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandRequest {
    text: String,
}

pub async fn post_command(
    State(m): State<AppState>,
    Path(id): Path<String>,
    ApiJson(req): ApiJson<CommandRequest>,
) -> Result<Response, ApiError> {
    check_id(&id)?;
    let text = req.text.trim();
    if text.is_empty() {
        return Err(ApiError::field("text", "the command is empty"));
    }
    if text.chars().count() > MAX_COMMAND_CHARS {
        return Err(ApiError::field(
            "text",
            format!("the command is over {MAX_COMMAND_CHARS} characters"),
        ));
    }
    let Some(live) = m.live(&id) else {
        let row = m.store.episode(&id).await?;
        return Err(ApiError::conflict(format!(
            "episode {id} is {}: it takes no more commands",
            row.status
        )));
    };
    let Some(pending) = live.say(text) else {
        return Err(ApiError::conflict(format!(
            "episode {id} runs under the {} condition{}: it takes no typed commands",
            live.condition.name(),
            if live.condition == Condition::Human {
                " with the oracle as the human"
            } else {
                ""
            }
        )));
    };
    Ok((
        StatusCode::ACCEPTED,
        Json(json!({"id": id, "text": text, "pending": pending})),
    )
        .into_response())
}

pub async fn stop(State(m): State<AppState>, Path(id): Path<String>) -> Result<Response, ApiError> {
    check_id(&id)?;
    match m.live(&id) {
        Some(live) => {
            live.stop();
            Ok((
                StatusCode::ACCEPTED,
                Json(json!({"id": id, "status": "stopping"})),
            )
                .into_response())
        }
        // Run by another process of a shared store: queued ones stop at once, running ones at
        // their worker's next heartbeat.
        None if m.store.shared() => {
            let before = m.store.episode(&id).await?.status;
            if !matches!(before.as_str(), "queued" | "running") {
                return Err(ApiError::conflict(format!(
                    "episode {id} is already {before}"
                )));
            }
            let status = m.store.request_stop(&id).await?;
            let status = if status == "running" {
                "stopping"
            } else {
                status.as_str()
            };
            Ok((
                StatusCode::ACCEPTED,
                Json(json!({"id": id, "status": status})),
            )
                .into_response())
        }
        None => {
            let row = m.store.episode(&id).await?;
            Err(ApiError::conflict(format!(
                "episode {id} is already {}",
                row.status
            )))
        }
    }
}

pub async fn frames(
    State(m): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    check_id(&id)?;
    m.store.episode(&id).await?;
    let dir = m.store.frame_path(&id, 0, "x");
    let dir = dir.parent().expect("frame paths sit in a folder");
    let mut ticks = std::collections::BTreeSet::new();
    // The cameras the episode's low level observed through, in the scene's order.
    let mut seen = std::collections::BTreeSet::new();
    if let Ok(mut rd) = tokio::fs::read_dir(dir).await {
        while let Ok(Some(e)) = rd.next_entry().await {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some((t, camera)) = name
                .strip_suffix(".png")
                .and_then(|n| n.split_once('_'))
                .and_then(|(t, c)| Some((t.parse::<u64>().ok()?, c)))
            {
                ticks.insert(t);
                seen.insert(camera.to_string());
            }
        }
    }
    let cameras: Vec<&str> = if seen.is_empty() {
        sim::scene::CAMERAS.to_vec()
    } else {
        sim::scene::ALL_CAMERAS
            .into_iter()
            .filter(|c| seen.contains(*c))
            .collect()
    };
    Ok(Json(json!({
        "id": id,
        "cameras": cameras,
        "frame_every": m.cfg.frame_every,
        "ticks": ticks,
    })))
}

pub async fn frame(
    State(m): State<AppState>,
    Path((id, tick, file)): Path<(String, String, String)>,
) -> Result<Response, ApiError> {
    check_id(&id)?;
    let tick: u64 = tick
        .parse()
        .map_err(|_| ApiError::field("tick", format!("tick must be an integer, not {tick:?}")))?;
    let camera = file.strip_suffix(".png").ok_or_else(|| {
        ApiError::not_found(format!("frames are PNG files: {file:?} should end in .png"))
    })?;
    if !sim::scene::ALL_CAMERAS.contains(&camera) {
        return Err(ApiError::field(
            "camera",
            format!(
                "unknown camera {camera:?}: one of {}",
                sim::scene::ALL_CAMERAS.join(", ")
            ),
        ));
    }
    m.store.episode(&id).await?;
    let path = m.store.frame_path(&id, tick, camera);
    match tokio::fs::read(&path).await {
        Ok(png) => Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response()),
        Err(_) => Err(ApiError::not_found(format!(
            "episode {id} has no {camera} frame at tick {tick} (frames are kept every {} ticks)",
            m.cfg.frame_every
        ))),
    }
}

/// The episode's `episode.mp4`, written when it finishes; served with byte ranges, so that a
/// browser's player can seek.
pub async fn video(
    State(m): State<AppState>,
    Path(id): Path<String>,
    req: axum::extract::Request,
) -> Result<Response, ApiError> {
    check_id(&id)?;
    let row = m.store.episode(&id).await?;
    let path = m.store.video_path(&id);
    if !path.is_file() {
        return Err(ApiError::not_found(format!(
            "episode {id} has no video{}",
            if matches!(row.status.as_str(), "queued" | "running") {
                " yet: it is written when the episode ends"
            } else {
                " (the server keeps none when --frame-every is 0)"
            }
        )));
    }
    use tower::ServiceExt;
    let served = tower_http::services::ServeFile::new(&path)
        .oneshot(req)
        .await
        .map_err(|e| ApiError::internal(format!("reading {}: {e}", path.display())))?;
    Ok(served.into_response())
}

pub async fn healthz(State(m): State<AppState>) -> Json<Value> {
    Json(json!({
        "status": "ok",
        "active_episodes": m.active(),
        "checkpoints_loaded": m.models.loads(),
    }))
}

pub async fn openapi() -> Response {
    (
        [(header::CONTENT_TYPE, "application/json")],
        include_str!("openapi.json"),
    )
        .into_response()
}

pub async fn page() -> Html<&'static str> {
    Html(include_str!("page.html"))
}

pub async fn no_route(method: axum::http::Method, uri: axum::http::Uri) -> ApiError {
    ApiError::not_found(format!("no route {method} {}", uri.path()))
}

pub async fn wrong_method(method: axum::http::Method, uri: axum::http::Uri) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{} does not take {method}", uri.path()),
    )
}

/// Whether a `Host` header names this machine's loopback interface (`localhost`, `127.x.x.x`,
/// `[::1]`, any port): anything else reaching a loopback server came through a browser that was
/// pointed at it under another name.
pub fn is_loopback_host(host: &str) -> bool {
    let name = match host.strip_prefix('[') {
        Some(rest) => rest.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map_or(host, |(h, _)| h),
    };
    name.eq_ignore_ascii_case("localhost")
        || name
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// Whether an `Origin` header is the server's own (`http://` or `https://` and the `Host`).
pub fn same_origin(origin: &str, host: &str) -> bool {
    let rest = origin
        .strip_prefix("http://")
        .or_else(|| origin.strip_prefix("https://"));
    rest.is_some_and(|r| !host.is_empty() && r.eq_ignore_ascii_case(host))
}

/// Mutating routes need `Authorization: Bearer <token>` when the server has a token.
pub fn authorized(headers: &HeaderMap, token: &str) -> bool {
    headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .is_some_and(|given| low_level::serving::keys_match(given, token))
}
