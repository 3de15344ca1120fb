//! `pi0 bench policy-server`: the websocket policy server's round trip as a client sees it, next
//! to the server's own infer time and the model's, with one client and with several at once.

use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use clap::Args;
use low_level::serving::{self, RemotePolicy, ServeConfig, Timing};
use low_level::{Image, Observation};

#[derive(Debug, Args)]
pub struct PolicyServerBenchArgs {
    /// Random-weight preset to serve (ignored with --checkpoint).
    #[arg(long, default_value = "small")]
    preset: String,
    /// Serve this checkpoint folder instead.
    #[arg(long)]
    checkpoint: Option<std::path::PathBuf>,
    /// Concurrent client counts to measure.
    #[arg(long, value_delimiter = ',', default_values_t = [1usize, 4])]
    clients: Vec<usize>,
    /// Requests per client, after one warm-up each.
    #[arg(long, default_value_t = 10)]
    requests: usize,
    /// Inferences the server runs at once.
    #[arg(long, default_value_t = 1)]
    parallel: usize,
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    super::bench_api::percentile(v, p)
}

pub fn run(a: PolicyServerBenchArgs) -> anyhow::Result<ExitCode> {
    let tmp = std::env::temp_dir().join(format!("pi0-bench-serve-{}", std::process::id()));
    let dir = match &a.checkpoint {
        Some(d) => d.clone(),
        None => {
            super::checkpoint::init_random(&a.preset, 0, false, &tmp)?;
            tmp.clone()
        }
    };
    let policy = low_level::Policy::load(&dir, &low_level::device::default())?;
    let cfg = policy.model.cfg.clone();
    let rt = tokio::runtime::Runtime::new()?;
    let (tx, rx) = std::sync::mpsc::channel();
    let serve_cfg = ServeConfig {
        addr: ([127, 0, 0, 1], 0).into(),
        parallel: a.parallel,
        ..Default::default()
    };
    rt.spawn(serving::serve(Arc::new(policy), serve_cfg, move |addr| {
        let _ = tx.send(addr);
    }));
    let addr = rx.recv()?;
    let url = format!("ws://{addr}");
    let s = cfg.image_size;
    let obs = Observation {
        images: cfg
            .cameras
            .iter()
            .map(|c| {
                let img = Image::U8 {
                    height: s,
                    width: s,
                    data: vec![128; s * s * 3],
                };
                (c.clone(), img)
            })
            .collect(),
        state: vec![0.0; cfg.state_dim],
        prompt: "pick up the blue cup".into(),
    };
    println!(
        "{}, {} cameras at {s}px, H={} on ws://{addr}, {} inference(s) at once; {} requests per client after a warm-up",
        a.checkpoint.as_ref().map_or(format!("random-weight {}", a.preset), |d| d.display().to_string()),
        cfg.cameras.len(),
        cfg.chunk_size,
        a.parallel,
        a.requests
    );
    println!("| clients | chunks/s | round trip p50 ms | p99 ms | queue p50 ms | server infer p50 ms | model infer p50 ms | wire p50 ms |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for &n in &a.clients {
        let t0 = Instant::now();
        let results: Vec<anyhow::Result<Vec<Timing>>> = std::thread::scope(|sc| {
            let handles: Vec<_> = (0..n)
                .map(|_| {
                    let (url, obs) = (&url, &obs);
                    sc.spawn(move || -> anyhow::Result<Vec<Timing>> {
                        let mut remote = RemotePolicy::connect(url, None)?;
                        remote.infer(obs)?;
                        let mut out = Vec::new();
                        for _ in 0..a.requests {
                            remote.infer(obs)?;
                            out.push(remote.last);
                        }
                        Ok(out)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("client thread"))
                .collect()
        });
        let wall = t0.elapsed().as_secs_f64();
        let timings: Vec<Timing> = results
            .into_iter()
            .collect::<anyhow::Result<Vec<_>>>()?
            .concat();
        let mut rtt: Vec<f64> = timings.iter().map(|t| t.round_trip_ms).collect();
        let mut server: Vec<f64> = timings.iter().map(|t| t.server_infer_ms).collect();
        let mut model: Vec<f64> = timings.iter().map(|t| t.policy_infer_ms).collect();
        let mut queue: Vec<f64> = timings.iter().map(|t| t.server_queue_ms).collect();
        let mut wire: Vec<f64> = timings
            .iter()
            .map(|t| t.round_trip_ms - t.server_infer_ms - t.server_queue_ms)
            .collect();
        // Throughput over the whole run, warm-ups included (they overlap the others).
        let chunks = (n * (a.requests + 1)) as f64;
        println!(
            "| {n} | {:.2} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} |",
            chunks / wall,
            pct(&mut rtt, 0.5),
            pct(&mut rtt.clone(), 0.99),
            pct(&mut queue, 0.5),
            pct(&mut server, 0.5),
            pct(&mut model, 0.5),
            pct(&mut wire, 0.5)
        );
    }
    if a.checkpoint.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    Ok(ExitCode::SUCCESS)
}
