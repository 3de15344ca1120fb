//! The episode store: rows survive a restart, unfinished episodes become `interrupted`, and
//! concurrent episodes write without losing or mixing rows.

use orchestrator::episode::{self, Condition, EpisodeConfig, EpisodeReport, Event};
use orchestrator::policies::LowLevel;
use orchestrator::store::{EpisodeFilter, EpisodeStatus, Store, StoreError};
use planner::Oracle;

/// A short real episode: its events and report.
fn short_episode(seed: u64) -> (EpisodeConfig, Vec<Event>, EpisodeReport) {
    let mut cfg = EpisodeConfig::new("bussing", Condition::Human, seed);
    cfg.max_steps = 60;
    let mut events = Vec::new();
    let report = episode::run(
        &cfg,
        &mut LowLevel::expert(),
        &mut Oracle::as_human().into(),
        &episode::stop_flag(),
        |e| events.push(e.clone()),
    )
    .unwrap();
    (cfg, events, report)
}

#[tokio::test]
async fn an_episode_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let (cfg, events, report) = short_episode(0);
    store.create_episode("ep1", &cfg, "expert").await.unwrap();
    assert_eq!(store.episode("ep1").await.unwrap().status, "queued");
    store.set_running("ep1").await.unwrap();
    for (i, e) in events.iter().enumerate() {
        store.append_event("ep1", i as i64, e).await.unwrap();
    }
    store
        .finish_episode("ep1", EpisodeStatus::Finished, Some(&report), None)
        .await
        .unwrap();
    let row = store.episode("ep1").await.unwrap();
    assert_eq!(row.status, "finished");
    assert_eq!(row.score, Some(report.score));
    assert!(row.started_at.is_some() && row.finished_at.is_some());
    let stored = store.events("ep1", -1).await.unwrap();
    assert_eq!(stored.len(), events.len());
    assert_eq!(stored[0].kind, "started");
    assert_eq!(stored.last().unwrap().kind, "finished");
    assert!(stored
        .windows(2)
        .all(|w| w[0].seq < w[1].seq && w[0].tick <= w[1].tick));
    assert_eq!(
        store.events("ep1", 2).await.unwrap().len(),
        events.len() - 3
    );
    let commands = store.commands("ep1").await.unwrap();
    assert_eq!(commands.len(), report.commands.len());
    assert_eq!(commands[0]["text"], report.commands[0].text.as_str());
    assert_eq!(commands[0]["source"], "oracle (expert human)");

    let png = store
        .save_frame("ep1", 16, "base_0_rgb", b"\x89PNG fake")
        .unwrap();
    assert_eq!(std::fs::read(&png).unwrap(), b"\x89PNG fake");
    assert!(matches!(
        store.episode("nope").await,
        Err(StoreError::NotFound(_))
    ));
    assert!(matches!(
        store.set_running("nope").await,
        Err(StoreError::NotFound(_))
    ));
}

#[tokio::test]
async fn a_restart_marks_unfinished_episodes_interrupted_and_loses_no_rows() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, events, report) = short_episode(1);
    {
        let store = Store::open(dir.path()).await.unwrap();
        store.create_episode("done", &cfg, "expert").await.unwrap();
        store.set_running("done").await.unwrap();
        for (i, e) in events.iter().enumerate() {
            store.append_event("done", i as i64, e).await.unwrap();
        }
        store
            .finish_episode("done", EpisodeStatus::Finished, Some(&report), None)
            .await
            .unwrap();
        store.create_episode("mid", &cfg, "expert").await.unwrap();
        store.set_running("mid").await.unwrap();
        for (i, e) in events.iter().take(5).enumerate() {
            store.append_event("mid", i as i64, e).await.unwrap();
        }
        store
            .create_episode("waiting", &cfg, "expert")
            .await
            .unwrap();
        // The server dies here: the store is dropped without finishing anything.
    }
    let store = Store::open(dir.path()).await.unwrap();
    assert_eq!(store.episode("done").await.unwrap().status, "finished");
    assert_eq!(store.episode("mid").await.unwrap().status, "interrupted");
    assert_eq!(
        store.episode("waiting").await.unwrap().status,
        "interrupted"
    );
    assert_eq!(store.events("done", -1).await.unwrap().len(), events.len());
    assert_eq!(store.events("mid", -1).await.unwrap().len(), 5);
    assert_eq!(
        store.commands("done").await.unwrap().len(),
        report.commands.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_episodes_do_not_corrupt_each_other() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let (cfg, _, _) = short_episode(2);
    let mut tasks = Vec::new();
    for k in 0..8 {
        let store = store.clone();
        let cfg = cfg.clone();
        tasks.push(tokio::spawn(async move {
            let id = format!("ep{k}");
            store.create_episode(&id, &cfg, "expert").await.unwrap();
            store.set_running(&id).await.unwrap();
            for seq in 0..100 {
                let e = Event::Progress {
                    tick: seq as u64,
                    score: k as f64 / 10.0,
                };
                store.append_event(&id, seq, &e).await.unwrap();
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    for k in 0..8 {
        let ev = store.events(&format!("ep{k}"), -1).await.unwrap();
        assert_eq!(ev.len(), 100);
        assert!(ev
            .iter()
            .enumerate()
            .all(|(i, e)| e.seq == i as i64 && e.body["score"] == k as f64 / 10.0));
    }
    let running = store
        .list(&EpisodeFilter {
            status: Some(EpisodeStatus::Running),
            limit: 5,
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(running.len(), 5, "pagination limit");
    let page2 = store
        .list(&EpisodeFilter {
            status: Some(EpisodeStatus::Running),
            limit: 5,
            offset: 5,
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(page2.len(), 3);
    let none = store
        .list(&EpisodeFilter {
            condition: Some("flat".into()),
            ..Default::default()
        })
        .await
        .unwrap();
    assert!(none.is_empty());
}

#[tokio::test]
async fn a_data_dir_has_one_store_at_a_time() {
    let dir = tempfile::tempdir().unwrap();
    let first = Store::open(dir.path()).await.unwrap();
    match Store::open(dir.path()).await {
        Err(StoreError::Locked { holder, .. }) => {
            assert!(
                holder.contains(&format!("process {}", std::process::id())),
                "{holder}"
            );
        }
        Err(e) => panic!("refused for another reason: {e}"),
        Ok(_) => panic!("a second store opened on the same data dir"),
    }
    // The lock goes with the last clone.
    let clone = first.clone();
    drop(first);
    assert!(Store::open(dir.path()).await.is_err());
    drop(clone);
    Store::open(dir.path()).await.unwrap();
}

/// The two engines take one schema: every migration exists in both folders, under one name.
#[test]
fn both_engines_have_the_same_migrations() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("migrations");
    let names = |engine: &str| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir.join(engine))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let (sqlite, postgres) = (names("sqlite"), names("postgres"));
    assert!(sqlite.len() >= 2, "{sqlite:?}");
    assert_eq!(sqlite, postgres);
}
