//! A planner checkpoint behind the OpenAI chat-completions shape (`pi0 serve-planner`), so that
//! any OpenAI-compatible client, and the project's own `openai` backend, can use the in-house
//! VLM: `POST /v1/chat/completions` (the user message's `Task:` and `Issued so far:` lines of
//! `prompts/planner_user.txt`, images as PNG data URLs, each after a `camera: NAME` text part
//! or in the planner's camera order; answers held to the grammar the planner was loaded with),
//! `GET /v1/models`, `GET /healthz`. Loopback by default; an API key, when set, is wanted as
//! `Authorization: Bearer KEY`.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use base64::Engine;
use serde_json::{json, Value};

use crate::vlm::VlmPlanner;

#[derive(Clone)]
struct App {
    planner: Arc<VlmPlanner>,
    model: Arc<str>,
    api_key: Option<Arc<str>>,
}

/// An OpenAI-style error body.
fn error(status: StatusCode, kind: &str, message: impl Into<String>) -> Response {
    let body =
        json!({"error": {"message": message.into(), "type": kind, "param": null, "code": null}});
    (status, Json(body)).into_response()
}

fn bad(message: impl Into<String>) -> Response {
    error(StatusCode::BAD_REQUEST, "invalid_request_error", message)
}

/// What the planner needs, read out of a chat request.
#[derive(Debug, PartialEq)]
pub struct PlannerQuery {
    pub task: String,
    /// From the `Issued so far:` line (`COMMAND (N s); ...`, `(N s, finished)` for one the
    /// progress judge called finished; a command without a duration ran 0 s).
    pub issued: Vec<crate::Issued>,
    /// (camera or "" when unnamed, PNG bytes)
    pub images: Vec<(String, Vec<u8>)>,
}

/// `pick up the red cup (4 s)` or `(4 s, finished)` as a command, its duration and whether it
/// was judged finished.
fn issued_item(item: &str) -> Result<crate::Issued, String> {
    let Some((text, rest)) = item.rsplit_once(" (") else {
        return Ok(crate::Issued {
            text: item.to_string(),
            seconds: 0.0,
            finished: false,
        });
    };
    let (seconds, finished) = rest
        .strip_suffix(')')
        .map(|r| match r.rsplit_once(',') {
            Some((r, f)) if f.trim() == "finished" => (r, true),
            _ => (r, false),
        })
        .and_then(|(r, f)| Some((r.trim().strip_suffix('s')?, f)))
        .and_then(|(n, f)| Some((n.trim().parse::<f64>().ok()?, f)))
        .filter(|(s, _)| s.is_finite() && *s >= 0.0)
        .ok_or_else(|| {
            format!(
                "`Issued so far:` item {item:?}: write a duration as `(N s)` or `(N s, finished)`, \
                 N seconds"
            )
        })?;
    Ok(crate::Issued {
        text: text.trim().to_string(),
        seconds,
        finished,
    })
}

/// Images one request may carry: each is decoded in full (up to the PNG decoder's 64 MiB), so
/// the body limit alone does not bound the memory a request takes.
const MAX_IMAGES: usize = 8;

/// Reads the last user message of a chat-completions request.
pub fn parse_request(body: &Value) -> Result<PlannerQuery, String> {
    let messages = body["messages"]
        .as_array()
        .ok_or("`messages` must be an array of chat messages")?;
    let user = messages
        .iter()
        .rev()
        .find(|m| m["role"] == "user")
        .ok_or("no message with role `user`")?;
    let (mut text, mut images, mut camera) = (String::new(), Vec::new(), String::new());
    match &user["content"] {
        Value::String(s) => text = s.clone(),
        Value::Array(parts) => {
            for p in parts {
                match p["type"].as_str() {
                    Some("text") => {
                        let t = p["text"].as_str().unwrap_or_default();
                        match t.trim().strip_prefix("camera:") {
                            Some(name) => camera = name.trim().to_string(),
                            None => {
                                text.push_str(t);
                                text.push('\n');
                            }
                        }
                    }
                    Some("image_url") => {
                        let url = p["image_url"]["url"]
                            .as_str()
                            .ok_or("an image_url part without `image_url.url`")?;
                        let b64 = url
                            .strip_prefix("data:image/png;base64,")
                            .ok_or("images must be PNG data URLs (data:image/png;base64,...)")?;
                        let png = base64::engine::general_purpose::STANDARD
                            .decode(b64)
                            .map_err(|e| format!("an image is not valid base64: {e}"))?;
                        if images.len() == MAX_IMAGES {
                            return Err(format!(
                                "more than {MAX_IMAGES} images in the message: the planner reads one per camera"
                            ));
                        }
                        images.push((std::mem::take(&mut camera), png));
                    }
                    other => return Err(format!("unsupported content part type {other:?}")),
                }
            }
        }
        _ => return Err("the user message's `content` must be a string or an array".into()),
    }
    let line = |prefix: &str| {
        text.lines()
            .find_map(|l| l.trim().strip_prefix(prefix).map(|r| r.trim().to_string()))
    };
    let task = line("Task:").ok_or("the user message has no `Task:` line")?;
    if task.is_empty() {
        return Err("the `Task:` line is empty".into());
    }
    let items = |list: Option<String>| -> Vec<String> {
        match list.as_deref() {
            None | Some("") | Some("none") => Vec::new(),
            Some(list) => list
                .split(';')
                .map(|c| c.trim().to_string())
                .filter(|c| !c.is_empty())
                .collect(),
        }
    };
    let issued = items(line("Issued so far:"))
        .into_iter()
        .map(|c| issued_item(&c))
        .collect::<Result<_, String>>()?;
    Ok(PlannerQuery {
        task,
        issued,
        images,
    })
}

/// The request's images under the planner's camera names, decoded and checked as the policy
/// server checks its frames, and the cameras left without one. An image is named by the
/// `camera: NAME` part before it, or else takes the next camera in the planner's order.
fn camera_images(
    cameras: &[String],
    given: &[(String, Vec<u8>)],
) -> Result<(BTreeMap<String, low_level::Image>, Vec<String>), String> {
    use low_level::serving::transforms::{MAX_SIDE, MIN_SIDE};
    let mut images = BTreeMap::new();
    for (i, (name, png)) in given.iter().enumerate() {
        let name = if name.is_empty() {
            cameras.get(i).cloned().ok_or_else(|| {
                format!(
                    "image {i} is unnamed and the planner has only {} cameras ({}); name each image with a `camera: NAME` text part before it",
                    cameras.len(),
                    cameras.join(", ")
                )
            })?
        } else if cameras.contains(name) {
            name.clone()
        } else {
            return Err(format!(
                "image {i} is for camera `{name}`, which is not one of the planner's cameras ({})",
                cameras.join(", ")
            ));
        };
        let (data, (height, width)) = low_level::lerobot::dataset::decode_png(png)
            .map_err(|e| format!("image {i} (`{name}`): {e}"))?;
        let (height, width) = (height as usize, width as usize);
        if !(MIN_SIDE..=MAX_SIDE).contains(&height) || !(MIN_SIDE..=MAX_SIDE).contains(&width) {
            return Err(format!(
                "image {i} (`{name}`) is {width}x{height}: each side must be {MIN_SIDE} to {MAX_SIDE} px"
            ));
        }
        let image = low_level::Image::U8 {
            height,
            width,
            data,
        };
        if images.insert(name.clone(), image).is_some() {
            return Err(format!("two images for camera `{name}`"));
        }
    }
    let missing = cameras
        .iter()
        .filter(|c| !images.contains_key(c.as_str()))
        .cloned()
        .collect();
    Ok((images, missing))
}

async fn completions(
    State(app): State<App>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    if let Some(key) = &app.api_key {
        let given = headers
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        if !given.is_some_and(|g| low_level::serving::keys_match(g, key)) {
            return error(
                StatusCode::UNAUTHORIZED,
                "invalid_api_key",
                "a valid API key is required",
            );
        }
    }
    let body: Value = match serde_json::from_slice(&body) {
        Ok(v) => v,
        Err(e) => return bad(format!("the body is not JSON: {e}")),
    };
    let query = match parse_request(&body) {
        Ok(q) => q,
        Err(e) => return bad(e),
    };
    let planner = app.planner.clone();
    let t0 = std::time::Instant::now();
    let answer = tokio::task::spawn_blocking(move || -> Result<(String, Vec<String>), String> {
        let (images, missing) = camera_images(&planner.cameras_read(), &query.images)?;
        planner
            .next_command(&query.task, &query.issued, &images)
            .map(|text| (text, missing))
            .map_err(|e| e.to_string())
    })
    .await;
    let (text, missing) = match answer {
        Ok(Ok(t)) => t,
        Ok(Err(e)) => return bad(e),
        Err(e) => {
            return error(
                StatusCode::INTERNAL_SERVER_ERROR,
                "server_error",
                e.to_string(),
            )
        }
    };
    tracing::info!(
        "planned {text:?} in {:.1} ms",
        t0.elapsed().as_secs_f64() * 1e3
    );
    let created = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let model = body["model"].as_str().unwrap_or(&app.model).to_string();
    Json(json!({
        "id": format!("chatcmpl-{}", rand::random::<u64>()),
        "object": "chat.completion",
        "created": created,
        "model": model,
        "choices": [{
            "index": 0,
            "message": {"role": "assistant", "content": text},
            "finish_reason": "stop",
        }],
        "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
        // Not in OpenAI's shape (clients ignore it): a robot that lost a camera is otherwise
        // planned for without a word, as on the policy server.
        "warnings": missing
            .iter()
            .map(|c| format!("no image for camera `{c}`: planned without it"))
            .collect::<Vec<_>>(),
    }))
    .into_response()
}

pub fn router(planner: VlmPlanner, model: &str, api_key: Option<String>) -> Router {
    let app = App {
        planner: Arc::new(planner),
        model: model.into(),
        api_key: api_key.map(Into::into),
    };
    Router::new()
        .route("/healthz", get(|| async { "OK" }))
        .route(
            "/v1/models",
            get(|State(app): State<App>| async move {
                Json(json!({"object": "list", "data": [
                    {"id": app.model.as_ref(), "object": "model", "owned_by": "pi0"}
                ]}))
            }),
        )
        .route("/v1/chat/completions", post(completions))
        .layer(DefaultBodyLimit::max(16 * 1024 * 1024))
        .with_state(app)
}

/// Binds `addr` and serves, under the project's connection limits, until the process ends;
/// returns the bound address through `bound`.
pub async fn serve(
    addr: SocketAddr,
    router: Router,
    bound: impl FnOnce(SocketAddr),
) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| anyhow::anyhow!("binding {addr}: {e}"))?;
    bound(listener.local_addr()?);
    low_level::serving::listen::serve(
        listener,
        router,
        low_level::serving::listen::Limits::default(),
        std::future::pending(),
    )
    .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_are_read_into_queries() {
        let body = json!({"model": "m", "messages": [
            {"role": "system", "content": "rules"},
            {"role": "user", "content": [
                {"type": "text", "text": "Task: bus the table\nIssued so far: pick up the red cup (4 s, finished); put the red cup in the dish bin (6.5 s)\nCurrent command: none\n"},
                {"type": "text", "text": "camera: base_0_rgb"},
                {"type": "image_url", "image_url": {"url": "data:image/png;base64,AAAA"}},
            ]},
        ]});
        let q = parse_request(&body).unwrap();
        assert_eq!(q.task, "bus the table");
        assert_eq!(
            q.issued,
            vec![
                crate::Issued {
                    text: "pick up the red cup".into(),
                    seconds: 4.0,
                    finished: true,
                },
                crate::Issued {
                    text: "put the red cup in the dish bin".into(),
                    seconds: 6.5,
                    finished: false,
                }
            ]
        );
        assert_eq!(q.images, vec![("base_0_rgb".to_string(), vec![0, 0, 0])]);
        let none = json!({"messages": [{"role": "user", "content": "Task: set the table\nIssued so far: none"}]});
        assert!(parse_request(&none).unwrap().issued.is_empty());
        for bad in [
            json!({}),
            json!({"messages": [{"role": "system", "content": "x"}]}),
            json!({"messages": [{"role": "user", "content": "no task here"}]}),
            json!({"messages": [{"role": "user", "content": "Task: x\nIssued so far: pick up the red cup (soon)"}]}),
            json!({"messages": [{"role": "user", "content": "Task: x\nIssued so far: pick up the red cup (4 s, maybe)"}]}),
            json!({"messages": [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "http://x/y.png"}}]}]}),
            json!({"messages": [{"role": "user", "content": [{"type": "audio"}]}]}),
        ] {
            assert!(parse_request(&bad).is_err(), "{bad}");
        }
    }
}
