//! Accepting connections for the project's HTTP servers (the episode API and the policy server)
//! with the limits a port reachable by anyone needs, set through hyper's own connection options:
//!
//! - a client has `header_read` to send a request's headers, and the same to send the next one
//!   on a kept-alive connection, or the connection is closed;
//! - at most `max_connections` are served at once, fewer where the process's descriptor limit
//!   is low, so stalled clients can never take the descriptors the store and the camera frames
//!   need; the next clients wait in the kernel's backlog until one closes;
//! - on shutdown the listener closes, open connections are asked to finish their response and
//!   close, and those still open after `drain` are dropped, so no client can hold the process.

use std::future::Future;
use std::time::Duration;

use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};
use tokio::task::JoinSet;

/// Descriptors kept back from connections for the process's own files (the SQLite database and
/// its WAL, frame PNGs being written, checkpoints being read, the runtime's own).
pub const RESERVED_FDS: usize = 48;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Time to send a request's headers, from the connection's start or from the end of the
    /// previous response (an idle keep-alive connection is closed after it too).
    pub header_read: Duration,
    /// Connections served at once (lowered to fit the descriptor limit, see [`connection_cap`]).
    pub max_connections: usize,
    /// Time open connections get to finish after the shutdown signal before they are dropped.
    pub drain: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            header_read: Duration::from_secs(10),
            max_connections: 512,
            drain: Duration::from_secs(4),
        }
    }
}

/// `requested`, lowered so that the connections and [`RESERVED_FDS`] fit the soft descriptor
/// limit (each connection holds one descriptor), and at least 1.
pub fn connection_cap(requested: usize) -> usize {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit only writes the struct it is given.
    let soft = if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } == 0 {
        usize::try_from(lim.rlim_cur).unwrap_or(usize::MAX)
    } else {
        usize::MAX
    };
    requested.min(soft.saturating_sub(RESERVED_FDS)).max(1)
}

/// Serves `app` on `listener` under `limits` until `shutdown` resolves, then drains (see the
/// module's notes). Returns once every connection is closed or dropped.
pub async fn serve<F>(
    listener: TcpListener,
    app: Router,
    limits: Limits,
    shutdown: F,
) -> std::io::Result<()>
where
    F: Future<Output = ()> + Send,
{
    let cap = connection_cap(limits.max_connections);
    if cap < limits.max_connections {
        tracing::info!(
            "serving at most {cap} connections at once (the descriptor limit leaves no more)"
        );
    }
    let slots = std::sync::Arc::new(Semaphore::new(cap));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut conns = JoinSet::new();
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read)
        .keep_alive(true);
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        // Finished connection tasks are reaped as we go, so the set holds live ones only.
        while conns.try_join_next().is_some() {}
        let permit = tokio::select! {
            p = slots.clone().acquire_owned() => p.expect("the semaphore is never closed"),
            () = &mut shutdown => break,
        };
        let (stream, peer) = tokio::select! {
            r = listener.accept() => match r {
                Ok(s) => s,
                Err(e) => {
                    // Out of descriptors or a connection reset before it was taken: neither
                    // ends the server. Back off so a full table does not spin the loop.
                    tracing::warn!("accepting a connection: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let service = TowerToHyperService::new(app.clone());
        let conn = builder
            .serve_connection(TokioIo::new(stream), service)
            .with_upgrades();
        let mut stop = stop_rx.clone();
        conns.spawn(async move {
            let _permit = permit;
            let mut conn = std::pin::pin!(conn);
            let mut asked = false;
            loop {
                tokio::select! {
                    r = conn.as_mut() => {
                        if let Err(e) = r {
                            tracing::debug!(%peer, "connection ended: {e}");
                        }
                        break;
                    }
                    _ = stop.changed(), if !asked => {
                        asked = true;
                        conn.as_mut().graceful_shutdown();
                    }
                }
            }
        });
    }
    drop(listener);
    let _ = stop_tx.send(true);
    let drained = tokio::time::timeout(limits.drain, async {
        while conns.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        tracing::warn!(
            "dropping {} connections still open {} s after the shutdown signal",
            conns.len(),
            limits.drain.as_secs()
        );
        conns.shutdown().await;
    }
    Ok(())
}
