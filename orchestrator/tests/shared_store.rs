//! The store's queue on both engines, and on a real PostgreSQL server shared by several
//! processes' stores: each queued episode goes to one claimer, a stop reaches the worker
//! through its heartbeat, and a dead worker's episode is requeued from the start, then marked
//! `interrupted` once workers have died with it too often.

mod pg;

use std::collections::HashSet;
use std::time::Duration;

use orchestrator::episode::{Condition, EpisodeConfig, Event};
use orchestrator::store::{QueuedEpisode, Store, MAX_ATTEMPTS};

fn queued(cfg: &EpisodeConfig) -> QueuedEpisode<'_> {
    QueuedEpisode {
        config: cfg,
        policy: "expert".into(),
        planner: None,
        progress: Some("privileged".into()),
        pinned_to: None,
    }
}

fn progress(tick: u64) -> Event {
    Event::Progress { tick, score: 0.5 }
}

/// Claims, heartbeats, stops and sweeps, on one store (SQLite has one process).
async fn one_store_queue(store: &Store) {
    let cfg = EpisodeConfig::new("bussing", Condition::Human, 7);
    store.enqueue("a", &queued(&cfg)).await.unwrap();
    store.enqueue("b", &queued(&cfg)).await.unwrap();
    assert_eq!(store.queued().await.unwrap(), 2);

    let a = store.claim().await.unwrap().expect("a queued episode");
    assert_eq!((a.id.as_str(), a.attempts), ("a", 1), "oldest first");
    assert_eq!(a.policy, "expert");
    assert_eq!(a.progress.as_deref(), Some("privileged"));
    let back: EpisodeConfig = serde_json::from_str(&a.config_json).unwrap();
    assert_eq!((back.task.as_str(), back.seed), ("bussing", 7));
    let row = store.episode("a").await.unwrap();
    assert_eq!(row.status, "running");
    assert_eq!(row.worker.as_deref(), Some(store.owner()));
    assert!(
        !store.heartbeat("a").await.unwrap(),
        "nobody asked it to stop"
    );

    // A stop for a running episode reaches it at its next heartbeat; a queued one stops now.
    assert_eq!(store.request_stop("a").await.unwrap(), "running");
    assert!(store.heartbeat("a").await.unwrap());
    assert_eq!(store.request_stop("b").await.unwrap(), "stopped");
    assert!(store.claim().await.unwrap().is_none());

    // A worker that goes silent: its episode goes back to the queue without its events.
    store.enqueue("c", &queued(&cfg)).await.unwrap();
    let c = store.claim().await.unwrap().unwrap();
    assert_eq!(c.id, "c");
    for t in 0..3 {
        store
            .append_event("c", t as i64 + 1, &progress(t))
            .await
            .unwrap();
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    store.heartbeat("a").await.unwrap();
    let swept = store.sweep(0.2).await.unwrap();
    assert_eq!(
        swept.requeued,
        vec!["c".to_string()],
        "a sent a heartbeat, c did not"
    );
    let row = store.episode("c").await.unwrap();
    assert_eq!(
        (row.status.as_str(), row.worker.as_deref()),
        ("queued", None)
    );
    assert!(store.events("c", 0).await.unwrap().is_empty());
    assert!(
        store.heartbeat("c").await.unwrap(),
        "no longer this worker's: stop"
    );
    // Taken again (attempt 2, 3), each time silent: then it is given up.
    for attempt in 2..=MAX_ATTEMPTS {
        let again = store.claim().await.unwrap().unwrap();
        assert_eq!((again.id.as_str(), again.attempts), ("c", attempt));
        tokio::time::sleep(Duration::from_millis(300)).await;
        store.heartbeat("a").await.unwrap();
        store.sweep(0.2).await.unwrap();
    }
    let row = store.episode("c").await.unwrap();
    assert_eq!(row.status, "interrupted");
    assert!(row.error.unwrap().contains("stopped sending heartbeats"));
    assert_eq!(row.attempts, MAX_ATTEMPTS);
}

#[tokio::test]
async fn the_embedded_store_has_the_queue_too() {
    let dir = tempfile::tempdir().unwrap();
    one_store_queue(&Store::open(dir.path()).await.unwrap()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn postgres_stores_share_one_queue() {
    let pg = pg::Postgres::start();
    let dir = tempfile::tempdir().unwrap();

    // The same checks as the embedded store's, on PostgreSQL.
    let url = pg.database();
    one_store_queue(&Store::connect(&url, dir.path()).await.unwrap()).await;

    // Two processes' stores on one database: every episode is claimed exactly once.
    let url = pg.database();
    let a = Store::connect(&url, dir.path()).await.unwrap();
    let b = Store::connect(&url, dir.path()).await.unwrap();
    assert_ne!(a.owner(), b.owner());
    let cfg = EpisodeConfig::new("table_setting", Condition::Flat, 0);
    for i in 0..40 {
        a.enqueue(&format!("e{i:02}"), &queued(&cfg)).await.unwrap();
    }
    let drain = |s: Store| {
        tokio::spawn(async move {
            let mut mine = Vec::new();
            while let Some(c) = s.claim().await.unwrap() {
                mine.push(c.id);
            }
            mine
        })
    };
    let (ta, tb) = (drain(a.clone()), drain(b.clone()));
    let (ma, mb) = (ta.await.unwrap(), tb.await.unwrap());
    let all: HashSet<&String> = ma.iter().chain(&mb).collect();
    assert_eq!(ma.len() + mb.len(), 40, "{} + {}", ma.len(), mb.len());
    assert_eq!(all.len(), 40, "no episode claimed twice");
    for (s, mine) in [(&a, &ma), (&b, &mb)] {
        for id in mine {
            s.finish_episode(id, orchestrator::store::EpisodeStatus::Finished, None, None)
                .await
                .unwrap();
        }
    }

    // Events of an episode a sweep took from its worker are dropped, and its end is not
    // stored over the rerun's.
    a.enqueue("z", &queued(&cfg)).await.unwrap();
    assert_eq!(a.claim().await.unwrap().unwrap().id, "z");
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(b.sweep(0.2).await.unwrap().requeued, vec!["z".to_string()]);
    a.append_event("z", 1, &progress(0)).await.unwrap();
    assert!(a.events("z", 0).await.unwrap().is_empty());
    assert_eq!(b.claim().await.unwrap().unwrap().id, "z");
    a.finish_episode(
        "z",
        orchestrator::store::EpisodeStatus::Stopped,
        None,
        Some("late"),
    )
    .await
    .unwrap();
    let row = b.episode("z").await.unwrap();
    assert_eq!(
        (row.status.as_str(), row.worker.as_deref()),
        ("running", Some(b.owner()))
    );

    // A person's episode waits for its own server; once that server is gone it is given up.
    let mut pinned = queued(&cfg);
    pinned.pinned_to = Some(a.owner().to_string());
    a.attach(1).await.unwrap();
    b.enqueue("mine", &pinned).await.unwrap();
    assert!(b.claim().await.unwrap().is_none(), "pinned to a");
    assert_eq!(b.workers(60.0).await.unwrap().len(), 1);
    a.detach().await.unwrap();
    let swept = b.sweep(60.0).await.unwrap();
    assert!(swept.interrupted.contains(&"mine".to_string()));
    assert!(b
        .episode("mine")
        .await
        .unwrap()
        .error
        .unwrap()
        .contains("is gone"));

    // A wrong URL is named without its password.
    let bad = Store::connect("mysql://u:secret@h/db", dir.path())
        .await
        .err()
        .unwrap();
    assert!(!bad.to_string().contains("secret"), "{bad}");
}
