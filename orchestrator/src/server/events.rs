//! `GET /v1/episodes/{id}/events`: the episode's events as server-sent events, in order. The
//! stream replays what is stored (after `Last-Event-ID` or `?after=`, so a client that reconnects
//! misses nothing and sees nothing twice), then follows the live episode until its end is stored.
//! The store is the one source of truth: live subscribers are only told that there is more.

use std::collections::{HashMap, VecDeque};
use std::convert::Infallible;
use std::time::Duration;

use axum::extract::{Path, Query, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use futures_util::stream::{self, Stream};
use tokio::sync::watch;

use super::error::ApiError;
use super::manager::plausible_id;
use super::routes::AppState;
use crate::store::StoredEvent;

struct Follow {
    m: AppState,
    id: String,
    after: i64,
    buffer: VecDeque<StoredEvent>,
    /// `None` once the episode is not live: replay what is stored, then end.
    progress: Option<watch::Receiver<(i64, bool)>>,
    done: bool,
}

pub async fn events(
    State(m): State<AppState>,
    Path(id): Path<String>,
    Query(q): Query<HashMap<String, String>>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, ApiError> {
    if !plausible_id(&id) {
        return Err(ApiError::not_found(format!("no episode with id {id:?}")));
    }
    let mut after = 0i64;
    if let Some(v) = headers.get("last-event-id") {
        after = v
            .to_str()
            .ok()
            .and_then(|s| s.trim().parse().ok())
            .ok_or_else(|| ApiError::field("Last-Event-ID", "must be an event seq (integer)"))?;
    }
    for (k, v) in &q {
        match k.as_str() {
            "after" => {
                after = v
                    .parse()
                    .map_err(|_| ApiError::field("after", "must be an event seq (integer)"))?
            }
            other => {
                return Err(ApiError::field(
                    other,
                    format!("unknown query parameter {other:?}: after"),
                ))
            }
        }
    }
    // Subscribe before the first read, so nothing stored in between goes unnoticed.
    let progress = m.live(&id).map(|l| l.subscribe());
    m.store.episode(&id).await?;
    let state = Follow {
        m,
        id,
        after,
        buffer: VecDeque::new(),
        progress,
        done: false,
    };
    let stream = stream::unfold(state, |mut s| async move {
        loop {
            if let Some(ev) = s.buffer.pop_front() {
                s.after = ev.seq;
                let sse = SseEvent::default()
                    .id(ev.seq.to_string())
                    .event(ev.kind.clone())
                    .json_data(&ev.body)
                    .unwrap_or_else(|_| SseEvent::default().comment("unencodable event"));
                return Some((Ok(sse), s));
            }
            if s.done {
                return None;
            }
            // Read the end flag before the store, so an end seen means all events are readable.
            let ended = match &s.progress {
                Some(p) => p.borrow().1,
                // Another process of a shared store runs it: its row says when it has ended.
                None if s.m.store.shared() => match s.m.store.episode(&s.id).await {
                    Ok(row) => !matches!(row.status.as_str(), "queued" | "running"),
                    Err(_) => true,
                },
                None => true,
            };
            match s.m.store.events(&s.id, s.after).await {
                Ok(evs) if !evs.is_empty() => {
                    s.buffer.extend(evs);
                    continue;
                }
                Ok(_) => {}
                Err(e) => {
                    tracing::warn!(episode = %s.id, "reading events: {e}");
                    return None;
                }
            }
            if ended {
                s.done = true;
                continue;
            }
            match s.progress.as_mut() {
                // Woken by the writer; the timeout only guards against a lost wake-up.
                Some(p) => {
                    let _ = tokio::time::timeout(Duration::from_secs(1), p.changed()).await;
                }
                None => tokio::time::sleep(Duration::from_millis(250)).await,
            }
        }
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}
