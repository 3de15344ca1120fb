//! `pi0 worker`s, `pi0 serve --database` and `pi0 eval --database` as processes on one real
//! PostgreSQL queue: two workers share an evaluation, a server in front of the queue runs
//! nothing itself yet follows and stops what the workers run, and the episode of a worker
//! killed mid-run is rerun from the start by another.

mod pg;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use orchestrator::client::Client;
use orchestrator::episode::{Condition, EpisodeConfig};
use orchestrator::store::{EpisodeRow, QueuedEpisode, Store};
use serde_json::{json, Value};

struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `pi0 worker` on the queue and returns it with its worker id, read off its first line.
fn worker(url: &str, data: &Path, flags: &[&str]) -> (Proc, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_pi0"))
        .args([
            "worker",
            "--database",
            url,
            "--slots",
            "1",
            "--frame-every",
            "0",
        ])
        .arg("--data-dir")
        .arg(data)
        .args(flags)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .expect("pi0 worker starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let id = line
        .strip_prefix("pi0 worker ")
        .and_then(|l| l.split_whitespace().next())
        .unwrap_or_else(|| panic!("no worker id in {line:?}"))
        .to_string();
    (Proc(child), id)
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Runtime::new().unwrap()
}

fn rows(url: &str, ids: &[String]) -> Vec<EpisodeRow> {
    rt().block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::connect(url, dir.path()).await.unwrap();
        let mut out = Vec::new();
        for id in ids {
            out.push(store.episode(id).await.unwrap());
        }
        out
    })
}

#[test]
fn two_workers_share_an_evaluation_queued_on_postgres() {
    let pg = pg::Postgres::start();
    let url = pg.database();
    let dir = tempfile::tempdir().unwrap();
    let (_w1, id1) = worker(&url, &dir.path().join("w1"), &[]);
    let (_w2, id2) = worker(&url, &dir.path().join("w2"), &[]);
    let out = dir.path().join("eval");
    let eval = Command::new(env!("CARGO_BIN_EXE_pi0"))
        .args([
            "eval",
            "--database",
            &url,
            "--tasks",
            "bussing,table_setting",
        ])
        .args([
            "--conditions",
            "human",
            "--episodes",
            "3",
            "--policy",
            "expert",
        ])
        .args(["--max-steps", "200", "--out"])
        .arg(&out)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        eval.status.success(),
        "{}",
        String::from_utf8_lossy(&eval.stderr)
    );
    let results: Value =
        serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let episodes = results["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 6);
    assert!(
        episodes
            .iter()
            .all(|e| e["error"].is_null() && e["score"].is_number()),
        "{episodes:#?}"
    );
    // The same layouts as a local evaluation: episode i of a cell has seed + i.
    let seeds: Vec<u64> = episodes
        .iter()
        .map(|e| e["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [0, 1, 2, 0, 1, 2]);
    assert_eq!(results["sources"][0][1], "oracle (expert human)");

    let all = rt().block_on(async {
        let store = Store::connect(&url, dir.path()).await.unwrap();
        store
            .list(&orchestrator::store::EpisodeFilter::default())
            .await
            .unwrap()
    });
    assert_eq!(all.len(), 6);
    assert!(all
        .iter()
        .all(|r| r.status == "finished" && r.attempts == 1));
    let by = |w: &str| {
        all.iter()
            .filter(|r| r.worker.as_deref() == Some(w))
            .count()
    };
    assert_eq!(by(&id1) + by(&id2), 6);
    assert!(
        by(&id1) > 0 && by(&id2) > 0,
        "both workers ran some: {} and {}",
        by(&id1),
        by(&id2)
    );
}

#[test]
fn a_server_in_front_of_the_queue_follows_and_stops_what_workers_run() {
    let pg = pg::Postgres::start();
    let url = pg.database();
    let dir = tempfile::tempdir().unwrap();
    let mut serve = Command::new(env!("CARGO_BIN_EXE_pi0"))
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--max-running",
            "0",
            "--database",
            &url,
        ])
        .arg("--data-dir")
        .arg(dir.path().join("server"))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(serve.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let _serve = Proc(serve);
    let base = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    let c = Client::new(base, None);

    // Queued while no worker is attached; a person's episode has no runner on this server.
    let short = c
        .submit(&json!({"task": "bussing", "condition": "human", "human": "oracle", "seed": 4, "max_steps": 150}))
        .unwrap();
    let long = c
        .submit(&json!({"task": "bussing", "condition": "human", "human": "oracle", "seed": 5, "max_steps": 12000, "realtime": true}))
        .unwrap();
    let person = c
        .raw(
            "POST",
            "/v1/episodes",
            Some((
                "application/json",
                json!({"task": "bussing", "condition": "human"})
                    .to_string()
                    .into_bytes(),
            )),
        )
        .unwrap();
    assert_eq!(
        person.status,
        409,
        "{}",
        String::from_utf8_lossy(&person.body)
    );
    let short = short["id"].as_str().unwrap();
    let long = long["id"].as_str().unwrap();
    assert_eq!(c.episode(short).unwrap()["status"], "queued");

    let (_w, wid) = worker(&url, &dir.path().join("w"), &[]);
    let done = c
        .wait_until(
            short,
            Duration::from_secs(120),
            "the worker to finish it",
            |e| e["status"] == "finished",
        )
        .unwrap();
    assert_eq!(done["worker"], wid.as_str());
    assert!(done["score"].is_number());
    // The server's event stream follows an episode another process ran, to its end.
    let kinds: Vec<String> = c
        .events(short, 0)
        .unwrap()
        .map(|e| e.unwrap().kind)
        .collect();
    assert_eq!(kinds.first().map(String::as_str), Some("started"));
    assert_eq!(kinds.last().map(String::as_str), Some("finished"));

    c.wait_until(
        long,
        Duration::from_secs(60),
        "the long one to start",
        |e| e["status"] == "running",
    )
    .unwrap();
    assert_eq!(c.stop(long).unwrap()["status"], "stopping");
    let stopped = c
        .wait_until(
            long,
            Duration::from_secs(30),
            "the worker to stop it",
            |e| e["status"] == "stopped",
        )
        .unwrap();
    assert_eq!(stopped["worker"], wid.as_str());
}

#[test]
fn a_killed_workers_episode_is_rerun_from_the_start_by_another() {
    let pg = pg::Postgres::start();
    let url = pg.database();
    let dir = tempfile::tempdir().unwrap();
    rt().block_on(async {
        let store = Store::connect(&url, dir.path()).await.unwrap();
        let mut cfg = EpisodeConfig::new("bussing", Condition::Human, 9);
        cfg.max_steps = 1200;
        store
            .enqueue(
                "ep_long",
                &QueuedEpisode {
                    config: &cfg,
                    policy: "expert".into(),
                    planner: None,
                    progress: None,
                    pinned_to: None,
                },
            )
            .await
            .unwrap();
    });
    let ids = ["ep_long".to_string()];
    let (mut first, first_id) = worker(&url, &dir.path().join("w1"), &["--dead-after", "4"]);
    let t0 = Instant::now();
    while rows(&url, &ids)[0].status != "running" {
        assert!(t0.elapsed() < Duration::from_secs(60), "never taken");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
    // SIGKILL: no chance to hand the episode back.
    first.0.kill().unwrap();
    first.0.wait().unwrap();
    let (_second, second_id) = worker(&url, &dir.path().join("w2"), &["--dead-after", "4"]);
    let t0 = Instant::now();
    let row = loop {
        let row = rows(&url, &ids).remove(0);
        if !matches!(row.status.as_str(), "queued" | "running") {
            break row;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "not rerun: {row:?}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(row.status, "finished", "{row:?}");
    assert_eq!(row.attempts, 2);
    assert_eq!(row.worker.as_deref(), Some(second_id.as_str()));
    assert_ne!(first_id, second_id);
    let events = rt().block_on(async {
        let store = Store::connect(&url, dir.path()).await.unwrap();
        store.events("ep_long", 0).await.unwrap()
    });
    let started = events.iter().filter(|e| e.kind == "started").count();
    assert_eq!(started, 1, "the dead run's events are gone");
    assert_eq!(events[0].seq, 1);
    assert_eq!(events.last().unwrap().kind, "finished");
}
