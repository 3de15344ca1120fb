//! `pi0 bench api`: the load check of the HTTP API. N episodes submitted at once and run
//! concurrently, each followed live over its event stream, while reader threads poll the list
//! and the episodes; afterwards every episode is checked for lost rows (status, commands, a
//! gap-free event stream equal to what the live follower saw). Prints episode throughput and
//! API latency percentiles.

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::Args;
use orchestrator::client::{Client, StreamEvent};
use orchestrator::server::{self, ServerConfig};
use serde_json::{json, Value};

#[derive(Debug, Args)]
pub struct ApiBenchArgs {
    /// Episodes submitted at once (all run concurrently).
    #[arg(long, default_value_t = 8)]
    episodes: usize,
    /// Threads polling GET /v1/episodes and GET /v1/episodes/{id} meanwhile.
    #[arg(long, default_value_t = 4)]
    readers: usize,
    /// Store folder of the in-process server (default: a fresh temporary folder).
    #[arg(long)]
    data_dir: Option<std::path::PathBuf>,
}

#[derive(Default)]
struct Latencies {
    by_route: std::collections::BTreeMap<&'static str, Vec<f64>>,
}

impl Latencies {
    fn add(&mut self, route: &'static str, ms: f64) {
        self.by_route.entry(route).or_default().push(ms);
    }
}

fn timed<T>(lat: &Mutex<Latencies>, route: &'static str, f: impl FnOnce() -> T) -> T {
    let t0 = Instant::now();
    let out = f();
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    lat.lock().unwrap_or_else(|p| p.into_inner()).add(route, ms);
    out
}

/// The `p` quantile (nearest rank) of `sorted`; NaN when empty.
pub(super) fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

pub fn run(a: ApiBenchArgs) -> anyhow::Result<ExitCode> {
    let tmp = tempfile_dir()?;
    let data = a.data_dir.clone().unwrap_or_else(|| tmp.clone());
    let mut cfg = ServerConfig::new(data.clone());
    cfg.addr = ([127, 0, 0, 1], 0).into();
    cfg.manager.max_running = a.episodes.max(1);
    cfg.manager.max_queued = a.episodes;
    let rt = tokio::runtime::Runtime::new()?;
    let running = rt.block_on(server::start(cfg))?;
    let base = format!("http://{}", running.addr);
    let client = Client::new(&base, None);
    let lat = Arc::new(Mutex::new(Latencies::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let ids: Arc<Mutex<Vec<String>>> = Arc::default();

    let readers: Vec<_> = (0..a.readers)
        .map(|r| {
            let (c, lat, stop, ids) = (client.clone(), lat.clone(), stop.clone(), ids.clone());
            std::thread::spawn(move || {
                let mut i = r;
                while !stop.load(Ordering::Relaxed) {
                    let _ = timed(&lat, "GET /v1/episodes", || {
                        c.call("GET", "/v1/episodes?limit=20", None)
                    });
                    let id = {
                        let ids = ids.lock().unwrap_or_else(|p| p.into_inner());
                        (!ids.is_empty()).then(|| ids[i % ids.len()].clone())
                    };
                    if let Some(id) = id {
                        let _ = timed(&lat, "GET /v1/episodes/{id}", || c.episode(&id));
                    }
                    i += 1;
                    std::thread::sleep(Duration::from_millis(20));
                }
            })
        })
        .collect();

    let tasks = ["bussing", "table_setting", "grocery_bagging"];
    let conditions = [
        json!({"condition": "hl", "planner": "oracle"}),
        json!({"condition": "human", "human": "oracle"}),
        json!({"condition": "flat"}),
    ];
    let t0 = Instant::now();
    let followers: Vec<_> = (0..a.episodes)
        .map(|i| {
            let (c, lat, ids) = (client.clone(), lat.clone(), ids.clone());
            let mut req = conditions[i % conditions.len()].clone();
            req["task"] = json!(tasks[i % tasks.len()]);
            req["seed"] = json!(i);
            std::thread::spawn(move || -> anyhow::Result<(String, Vec<StreamEvent>, f64)> {
                let r = timed(&lat, "POST /v1/episodes", || c.submit(&req))?;
                let id = r["id"].as_str().unwrap_or_default().to_string();
                ids.lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push(id.clone());
                let events: Vec<StreamEvent> = c.events(&id, 0)?.collect::<Result<_, _>>()?;
                Ok((id, events, t0.elapsed().as_secs_f64()))
            })
        })
        .collect();
    let mut followed = Vec::new();
    for f in followers {
        followed.push(
            f.join()
                .map_err(|_| anyhow::anyhow!("a follower thread panicked"))??,
        );
    }
    let wall = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    for r in readers {
        let _ = r.join();
    }

    // Nothing lost: every episode finished, its stored stream equals what was seen live and
    // has no gaps, and its commands are stored.
    let mut problems = Vec::new();
    let (mut ticks, mut events_total) = (0u64, 0usize);
    for (id, live, _) in &followed {
        let e: Value = client.episode(id)?;
        if e["status"] != "finished" {
            problems.push(format!("{id}: status {}", e["status"]));
        }
        let stored: Vec<StreamEvent> = client.events(id, 0)?.collect::<Result<_, _>>()?;
        let gap_free = stored
            .iter()
            .enumerate()
            .all(|(i, ev)| ev.seq == i as i64 + 1);
        if &stored != live || !gap_free {
            problems.push(format!(
                "{id}: {} events seen live, {} stored (gap-free: {gap_free})",
                live.len(),
                stored.len()
            ));
        }
        let ended = live.iter().filter(|ev| ev.kind == "command_ended").count();
        if e["commands"].as_array().map_or(0, Vec::len) != ended {
            problems.push(format!(
                "{id}: {ended} commands ended, {} stored",
                e["commands"]
            ));
        }
        ticks += e["timings"]["ticks"].as_u64().unwrap_or(0);
        events_total += stored.len();
    }

    let lat = lat.lock().unwrap_or_else(|p| p.into_inner());
    let mut all: Vec<f64> = lat.by_route.values().flatten().copied().collect();
    all.sort_by(f64::total_cmp);
    println!(
        "{} concurrent episodes in {wall:.1} s: {:.1} episodes/min, {:.0} simulated ticks/s in all, {} events, lost: {}",
        followed.len(),
        followed.len() as f64 / wall * 60.0,
        ticks as f64 / wall,
        events_total,
        if problems.is_empty() { "nothing".to_string() } else { problems.len().to_string() }
    );
    println!("| route | requests | p50 ms | p99 ms | max ms |\n| --- | --- | --- | --- | --- |");
    let mut table = serde_json::Map::new();
    for (route, v) in lat.by_route.iter().chain(std::iter::once((&"all", &all))) {
        let mut s = v.clone();
        s.sort_by(f64::total_cmp);
        let (p50, p99, max) = (
            percentile(&s, 0.5),
            percentile(&s, 0.99),
            s.last().copied().unwrap_or(f64::NAN),
        );
        println!("| {route} | {} | {p50:.2} | {p99:.2} | {max:.2} |", s.len());
        table.insert(
            route.to_string(),
            json!({"n": s.len(), "p50_ms": p50, "p99_ms": p99, "max_ms": max}),
        );
    }
    println!(
        "{}",
        json!({"episodes": followed.len(), "wall_s": wall, "episodes_per_min": followed.len() as f64 / wall * 60.0,
               "events": events_total, "lost": problems, "latency": table})
    );
    for p in &problems {
        eprintln!("lost: {p}");
    }
    rt.block_on(running.shutdown())?;
    if a.data_dir.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    Ok(if problems.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn tempfile_dir() -> anyhow::Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("pi0-bench-api-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
