//! `pi0 eval`: the language-following evaluation over tasks and conditions.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use orchestrator::episode::{Condition, EpisodeConfig};
use orchestrator::eval::{self, EvalSpec};

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Comma-separated tasks.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "bussing,table_setting,grocery_bagging"
    )]
    tasks: Vec<String>,
    /// Comma-separated conditions.
    #[arg(long, value_delimiter = ',', default_value = "flat,human,hl")]
    conditions: Vec<Condition>,
    /// Episodes per (task, condition).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Layout seed of the first episode (episode i uses seed + i under every condition).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    low_level: super::run::PolicyArgs,
    /// Episodes simulated at once (default: the CPU count).
    #[arg(long, conflicts_with = "database")]
    jobs: Option<usize>,
    /// Queue the episodes on a shared PostgreSQL store (`postgres://…`) for the `pi0 worker`s
    /// attached to it, here or on other machines, instead of simulating them in this process.
    /// The camera frames stay with the workers, so it writes no failures contact sheet.
    #[arg(long, env = "PI0_DATABASE_URL", hide_env_values = true)]
    database: Option<String>,
    /// Folder for results.json, results.md and results.png.
    #[arg(long, default_value = "reports/eval")]
    out: PathBuf,
}

pub fn run(a: EvalArgs) -> anyhow::Result<ExitCode> {
    let tasks = a
        .tasks
        .iter()
        .map(|t| t.parse::<sim::TaskKind>())
        .collect::<Result<Vec<_>, _>>()?;
    if a.episodes == 0 {
        anyhow::bail!("--episodes must be at least 1");
    }
    // The same checks as `pi0 run`'s, on an episode of the first task.
    if let Some(t) = tasks.first() {
        let mut probe = EpisodeConfig::new(t.name(), Condition::Flat, a.seed);
        a.low_level.configure(&mut probe)?;
    }
    let spec = EvalSpec {
        tasks,
        conditions: a.conditions.clone(),
        episodes: a.episodes,
        seed: a.seed,
        policy: a.low_level.policy.clone(),
        planner: a.low_level.planner.clone(),
        progress: a.low_level.progress.clone(),
        max_steps: a.low_level.max_steps,
        n_exec: a.low_level.execute,
        jobs: a
            .jobs
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get())),
    };
    let total = spec.tasks.len() * spec.conditions.len() * spec.episodes;
    let bar = ProgressBar::new(total as u64).with_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes, {elapsed} elapsed, eta {eta}")
            .expect("a valid template"),
    );
    let results = match &a.database {
        None => eval::run(&spec, |done, _| bar.set_position(done as u64))?,
        Some(url) => {
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                // Frames stay with the workers that run the episodes.
                let scratch = std::env::temp_dir().join("pi0-eval-queue");
                let store = orchestrator::store::Store::connect(url, &scratch).await?;
                bar.set_style(
                    ProgressStyle::with_template(
                        "{bar:40} {pos}/{len} episodes, {msg}, {elapsed} elapsed, eta {eta}",
                    )
                    .expect("a valid template"),
                );
                eval::run_queued(&spec, &store, |done, _, workers| {
                    bar.set_position(done as u64);
                    bar.set_message(match workers {
                        0 => "no worker attached (start `pi0 worker --database URL`)".to_string(),
                        n => format!("{n} worker(s)"),
                    });
                })
                .await
            })?
        }
    };
    bar.finish_and_clear();
    let files = eval::write(&results, &a.out)?;
    print!("{}", eval::markdown(&results));
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(ExitCode::SUCCESS)
}
