//! `pi0 bench ...`: throughput figures, printed as a table and as JSON.

use std::process::ExitCode;

use clap::{Args, Subcommand};

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Control steps per second (physics + both cameras), physics alone, renderer start time.
    Sim(SimBenchArgs),
    /// π0 chunk latency split as the paper's table (image encoders, prefix, suffix steps), peak
    /// memory and FLOPs per chunk, random weights in f32 and bf16.
    Policy(PolicyBenchArgs),
    /// The scripted expert's success table: complete-task and per-command success over seeds.
    Expert(ExpertBenchArgs),
    /// The HTTP API under load: concurrent episodes, live followers and readers; throughput,
    /// latency percentiles, and a check that nothing was lost.
    Api(super::bench_api::ApiBenchArgs),
    /// One training step (forward, backward, AdamW) of a preset on a random batch.
    Train(TrainBenchArgs),
    /// The websocket policy server: round trip vs server and model time, 1 and N clients.
    PolicyServer(super::bench_policy_server::PolicyServerBenchArgs),
    /// Episode start: how long each of N episodes of one policy takes to get its low level
    /// and first observation, with checkpoints loaded once per process and shared.
    EpisodeStart(EpisodeStartBenchArgs),
}

#[derive(Debug, Args)]
pub struct EpisodeStartBenchArgs {
    /// The policy, as `pi0 run --policy` takes it (`pi0:DIR`, `expert`, `ws://HOST:PORT`).
    #[arg(long)]
    policy: String,
    #[arg(long, default_value_t = 3)]
    episodes: u64,
    #[arg(long, default_value = "bussing")]
    task: String,
}

#[derive(Debug, Args)]
pub struct PolicyBenchArgs {
    /// Presets to time (`small`, `pi0`).
    #[arg(long, value_delimiter = ',', default_values_t = ["small".to_string()])]
    presets: Vec<String>,
    /// Weight dtypes to time (`f32`, `bf16`).
    #[arg(long, value_delimiter = ',', default_values_t = ["f32".to_string(), "bf16".to_string()])]
    dtypes: Vec<String>,
    /// Timed chunks per configuration, after one warm-up.
    #[arg(long, default_value_t = 3)]
    iters: usize,
    /// Valid prompt tokens of the timed observation (default: every slot, as lerobot's bench
    /// fills them). The sampler leaves padded slots out of the prefix; lerobot computes them.
    #[arg(long)]
    prompt_tokens: Option<usize>,
    /// Cameras missing from the timed observation (the last ones of the preset's list; default
    /// none). The sampler skips them; lerobot encodes a missing camera's blank image.
    #[arg(long, default_value_t = 0)]
    missing_cameras: usize,
}

#[derive(Debug, Args)]
pub struct TrainBenchArgs {
    #[arg(long, default_value = "small")]
    preset: String,
    #[command(flatten)]
    shape: super::train::ShapeArgs,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Timed steps, after one warm-up.
    #[arg(long, default_value_t = 3)]
    iters: usize,
    /// The linear layers' and attention's products in bf16 on AMX (`pi0 train --bf16-products`).
    #[arg(long)]
    bf16_products: bool,
    /// (noise, time) draws per observation, sharing one prefix pass (`pi0 train --draws`).
    #[arg(long, default_value_t = 1)]
    draws: usize,
}

#[derive(Debug, Args)]
pub struct ExpertBenchArgs {
    #[arg(long, value_delimiter = ',', default_values_t = ["bussing".to_string(), "table_setting".to_string(), "grocery_bagging".to_string()])]
    tasks: Vec<String>,
    /// Seeds 0..N per task.
    #[arg(long, default_value_t = 50)]
    seeds: u64,
    #[arg(long, default_value_t = 0)]
    first_seed: u64,
    /// Print every failed command.
    #[arg(long)]
    verbose: bool,
    /// Start each command from a perturbed state instead (the arm anywhere, the gripper closed
    /// on nothing, the object nudged, a place without the object in hand, a place handed over
    /// to a fresh expert) and tabulate a fresh expert's success from each.
    #[arg(long)]
    perturbed: bool,
}

#[derive(Debug, Args)]
pub struct SimBenchArgs {
    #[arg(long, default_value = "bussing")]
    task: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 200)]
    ticks: usize,
    /// Square image sizes to render both cameras at.
    #[arg(long, value_delimiter = ',', default_values_t = [224u32, 96])]
    sizes: Vec<u32>,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        BenchCommand::Sim(a) => {
            let b = sim::bench::run(&a.task, a.seed, a.ticks, &a.sizes)?;
            println!("task {} ({} ticks per measurement)", b.task, a.ticks);
            println!(
                "  world build (MJCF compile + settle): {:8.3} s",
                b.world_build_s
            );
            println!(
                "  renderer start (context + first frame): {:8.3} s",
                b.renderer_start_s
            );
            println!(
                "  physics only: {:8.1} control ticks/s = {:9.0} physics steps/s ({:.1}x real time)",
                b.physics_ticks_per_s,
                b.physics_steps_per_s,
                b.physics_ticks_per_s / sim::CONTROL_HZ
            );
            for (size, tps) in &b.ticks_per_s_with_cameras {
                println!(
                    "  physics + 2 cameras at {size}x{size}: {tps:8.1} control ticks/s ({:.2}x real time)",
                    tps / sim::CONTROL_HZ
                );
            }
            println!("{}", serde_json::to_string(&b)?);
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Expert(a) => expert(a),
        BenchCommand::Policy(a) => policy(a),
        BenchCommand::Api(a) => super::bench_api::run(a),
        BenchCommand::Train(a) => {
            let mut cfg = low_level::Pi0Config::preset(&a.preset)?;
            a.shape.apply(&mut cfg)?;
            let name = match (a.shape.image_size, a.shape.patch_size) {
                (None, None) => a.preset.clone(),
                _ => format!(
                    "{} at {} px, patch {}",
                    a.preset, cfg.image_size, cfg.vision.patch_size
                ),
            };
            let b = low_level::tools::bench::train_step(
                &name,
                &cfg,
                a.batch,
                a.iters,
                a.bf16_products,
                a.draws,
            )?;
            let peak = low_level::tools::bench::matmul_gflops(2048)?;
            println!(
                "{}{} batch {} x {} draws: forward {:.0} ms, backward {:.0} ms, AdamW {:.0} ms; step {:.0} ms = {:.1} samples/s ({:.1} sample-draws/s), {:.1} GFLOP/s ({:.0}% of a 2048^3 matmul's {:.0})",
                b.preset, if b.bf16_products { " (bf16 products)" } else { "" }, b.batch, b.draws, b.forward_ms, b.backward_ms, b.optimizer_ms, b.step_ms, b.samples_per_s, b.draws_per_s, b.gflops,
                100.0 * b.gflops / peak, peak
            );
            println!("{}", serde_json::to_string(&b)?);
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::PolicyServer(a) => super::bench_policy_server::run(a),
        BenchCommand::EpisodeStart(a) => episode_start(a),
    }
}

fn episode_start(a: EpisodeStartBenchArgs) -> anyhow::Result<ExitCode> {
    let spec: orchestrator::policies::PolicySpec = a
        .policy
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--policy: {e}"))?;
    let models = orchestrator::models::Models::new();
    let mut starts = Vec::new();
    for seed in 0..a.episodes {
        let t0 = std::time::Instant::now();
        let policy = spec.low_level(&models, seed)?;
        let mut world = sim::World::new(&a.task, seed)?;
        let s = policy.image_size();
        world.observe(s, s)?;
        let secs = t0.elapsed().as_secs_f64();
        println!(
            "episode {}: low level and first observation in {secs:.3} s (checkpoints read: {}, \
             peak RSS {:.0} MiB)",
            seed + 1,
            models.loads(),
            low_level::tools::bench::peak_rss_mib()
        );
        starts.push(secs);
    }
    println!(
        "{}",
        serde_json::json!({"policy": spec.to_string(), "start_s": starts, "loads": models.loads()})
    );
    Ok(ExitCode::SUCCESS)
}

fn policy(a: PolicyBenchArgs) -> anyhow::Result<ExitCode> {
    use low_level::{tools::bench, Pi0Config, WeightDtype};
    let dtypes = a
        .dtypes
        .iter()
        .map(|d| d.parse::<WeightDtype>())
        .collect::<Result<Vec<_>, _>>()?;
    let mut rows = Vec::new();
    for name in &a.presets {
        let cfg = Pi0Config::preset(name)?;
        let full = bench::Observed::full(&cfg);
        let Some(cameras) = full.cameras.checked_sub(a.missing_cameras) else {
            anyhow::bail!(
                "--missing-cameras {} is more than {name}'s {} cameras",
                a.missing_cameras,
                full.cameras
            );
        };
        let observed = bench::Observed {
            prompt_tokens: a.prompt_tokens.unwrap_or(full.prompt_tokens),
            cameras,
        };
        for &dtype in &dtypes {
            rows.push(bench::policy(name, &cfg, dtype, a.iters, observed)?);
        }
    }
    let gflops = bench::matmul_gflops(2048)?;
    print!("{}", bench::format_table(&rows, gflops));
    Ok(ExitCode::SUCCESS)
}

fn expert(a: ExpertBenchArgs) -> anyhow::Result<ExitCode> {
    if a.perturbed {
        return expert_perturbed(a);
    }
    println!(
        "| task | episodes | task success | mean score | commands | command success | retried |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let mut reports = Vec::new();
    for t in &a.tasks {
        let task: sim::TaskKind = t.parse()?;
        let start = std::time::Instant::now();
        let r = sim::expert::evaluate(task, a.first_seed..a.first_seed + a.seeds)?;
        println!(
            "| {} | {} | {:.1}% | {:.3} | {} | {:.1}% | {} |",
            task,
            r.episodes,
            100.0 * r.task_success,
            r.mean_score,
            r.commands,
            100.0 * r.command_success,
            r.retried
        );
        tracing::info!("{task}: {:.1} s", start.elapsed().as_secs_f64());
        if a.verbose {
            for f in &r.failures {
                println!("    {f}");
            }
        }
        reports.push(r);
    }
    println!("{}", serde_json::to_string(&reports)?);
    Ok(ExitCode::SUCCESS)
}

fn expert_perturbed(a: ExpertBenchArgs) -> anyhow::Result<ExitCode> {
    use sim::expert::perturbed::{evaluate_perturbed, Perturbation};
    println!("| task | start | starts | success |");
    println!("| --- | --- | --- | --- |");
    let mut reports = Vec::new();
    for t in &a.tasks {
        let task: sim::TaskKind = t.parse()?;
        let seeds = a.first_seed..a.first_seed + a.seeds;
        for r in evaluate_perturbed(task, seeds, &Perturbation::ALL)? {
            println!(
                "| {} | {} | {} | {:.1}% |",
                task,
                serde_json::to_value(r.perturbation)?
                    .as_str()
                    .unwrap_or("?"),
                r.starts,
                100.0 * r.success
            );
            if a.verbose {
                for f in &r.failures {
                    println!("    {f}");
                }
            }
            reports.push(r);
        }
    }
    println!("{}", serde_json::to_string(&reports)?);
    Ok(ExitCode::SUCCESS)
}
