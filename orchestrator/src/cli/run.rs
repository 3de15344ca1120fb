//! `pi0 run`: one episode end to end under a condition, with a report written to disk.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use orchestrator::episode::{self, Condition, EpisodeConfig, Event};
use orchestrator::episode_video::EpisodeVideo;
use orchestrator::models::Models;
use orchestrator::planners::{PlannerSpec, ProgressSpec};
use orchestrator::policies::PolicySpec;

/// The low-level policy and the episode length, as `run` and `eval` take them.
#[derive(Debug, Args)]
pub struct PolicyArgs {
    /// `expert` (the scripted stand-in), `pi0:CHECKPOINT_DIR` or `ws://HOST:PORT`.
    #[arg(long, default_value = "expert")]
    pub policy: String,
    /// The `hl` condition's planner: `vlm:CHECKPOINT_DIR`, `openai:URL[#MODEL]` (an
    /// OpenAI-compatible server; key from PI0_PLANNER_API_KEY) or `oracle`.
    #[arg(long, default_value = orchestrator::planners::DEFAULT_PLANNER)]
    pub planner: String,
    /// What judges a command finished: `privileged` (the task's predicates), `vlm` (the
    /// planner's VLM, from the cameras) or `vlm:CHECKPOINT_DIR`. Default: `vlm` under `hl`,
    /// `privileged` elsewhere and under the oracle stand-in.
    #[arg(long)]
    pub progress: Option<String>,
    /// Control ticks (20 Hz) before an episode ends unfinished.
    #[arg(long, default_value_t = 3000)]
    pub max_steps: u64,
    /// Actions executed from each 50-action chunk before the policy is asked again (the
    /// paper's 16; openpi's examples replan after 5 to 10).
    #[arg(long, default_value_t = 16)]
    pub execute: usize,
}

impl PolicyArgs {
    /// The episode settings these flags give, checked.
    pub fn configure(&self, cfg: &mut EpisodeConfig) -> anyhow::Result<()> {
        if self.execute == 0 || self.execute > cfg.horizon {
            anyhow::bail!(
                "--execute must be 1 to {} (the chunk length), not {}",
                cfg.horizon,
                self.execute
            );
        }
        cfg.max_steps = self.max_steps;
        cfg.n_exec = self.execute;
        Ok(())
    }

    pub fn policy(&self) -> anyhow::Result<PolicySpec> {
        self.policy
            .parse()
            .map_err(|e| anyhow::anyhow!("--policy: {e}"))
    }

    /// The progress judge under `condition` with `planner`.
    pub fn progress_for(
        &self,
        condition: Condition,
        planner: &PlannerSpec,
    ) -> anyhow::Result<ProgressSpec> {
        match &self.progress {
            Some(p) => p.parse().map_err(|e| anyhow::anyhow!("--progress: {e}")),
            None => Ok(ProgressSpec::default_for(condition, planner)),
        }
    }

    /// The planner, read only under `hl` (elsewhere the default need not exist).
    pub fn planner_for(&self, condition: Condition) -> anyhow::Result<PlannerSpec> {
        if condition != Condition::Hl {
            return Ok(PlannerSpec::Oracle);
        }
        self.planner
            .parse()
            .map_err(|e| anyhow::anyhow!("--planner: {e}"))
    }
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// bussing, table_setting or grocery_bagging (or its prompt: "bus the table").
    #[arg(long, default_value = "bussing")]
    task: String,
    #[arg(long, value_enum, default_value_t = Condition::Human)]
    condition: Condition,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    low_level: PolicyArgs,
    /// Folder for report.json, episode.mp4 and timeline.png.
    #[arg(long, default_value = "reports/run")]
    out: PathBuf,
    /// Control ticks between the video's frames (2: 10 frames per second); 0 writes no video.
    #[arg(long, default_value_t = 2)]
    video_every: u64,
}

pub fn run(a: RunArgs) -> anyhow::Result<ExitCode> {
    let task: sim::TaskKind = a.task.parse()?;
    let mut cfg = EpisodeConfig::new(task.name(), a.condition, a.seed);
    a.low_level.configure(&mut cfg)?;
    let models = Models::new();
    let mut policy = a.low_level.policy()?.low_level(&models, a.seed)?;
    // Automated runs: the oracle plays the expert human.
    let planner = a.low_level.planner_for(a.condition)?;
    let mut source = a.condition.source(None, &planner, &models)?;
    cfg.progress = a
        .low_level
        .progress_for(a.condition, &planner)?
        .progress(&planner, &models)?;
    let stop = episode::stop_flag();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut video = EpisodeVideo::new(&a.out.join("episode.mp4"), a.video_every);
    let print = |ev: &Event| match ev {
        Event::Command { tick, text, source } => println!("[{tick:>5}] {source}: {text}"),
        Event::CommandEnded { command: c, .. } => {
            println!(
                "[{:>5}]   -> {} ({})",
                c.end_tick,
                c.outcome
                    .as_ref()
                    .map_or("n/a".into(), |o| format!("{o:?}")),
                c.ended_by
            )
        }
        Event::Finished { tick, score, end } => {
            println!("[{tick:>5}] finished: {end:?}, score {score:.2}")
        }
        _ => {}
    };
    let report = if a.video_every > 0 {
        episode::run_observed(&cfg, &mut policy, &mut source, &stop, video.beside(print))?
    } else {
        episode::run(&cfg, &mut policy, &mut source, &stop, print)?
    };
    let path = a.out.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "{} under {} with {}: score {:.2}, language following {}, {} ticks ({:.1} s simulated, {:.1} s wall)",
        report.prompt,
        a.condition.name(),
        report.policy,
        report.score,
        report.language_following.map_or("n/a".into(), |v| format!("{:.0}%", v * 100.0)),
        report.ticks,
        report.ticks as f64 / sim::CONTROL_HZ,
        report.wall_s
    );
    let p = &report.progress;
    if p.checks > 0 {
        println!(
            "progress judged by {}: {} checks, the predicates disagreed at {} ({} early, {} late)",
            p.judge,
            p.checks,
            p.disagreements(),
            p.early,
            p.late
        );
    }
    println!("report: {}", path.display());
    let timeline = a.out.join("timeline.png");
    orchestrator::charts::timeline(&report, &timeline)
        .with_context(|| format!("drawing {}", timeline.display()))?;
    println!("timeline: {}", timeline.display());
    // The report is written first: a video that fails loses nothing else.
    match video.finish() {
        Ok(Some(p)) => println!("video: {}", p.display()),
        Ok(None) => {}
        Err(e) => eprintln!("warning: no episode video: {e:#}"),
    }
    Ok(ExitCode::SUCCESS)
}
