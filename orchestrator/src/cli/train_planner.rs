//! `pi0 train-planner`: the in-house VLM planner on the demonstration datasets (each frame's
//! target is its segment command, `done` after the last), with π0's training machinery: progress
//! bar, `metrics.jsonl`, loss curve, EMA and exactly-resuming checkpoints.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use planner::vlm::train::{PlannerRun, PlannerTrainConfig};
use planner::vlm::VlmConfig;

#[derive(Debug, Args)]
pub struct TrainPlannerArgs {
    /// Planner preset for a fresh run (`small`, `tiny`, `paligemma`).
    #[arg(long, default_value = "small")]
    preset: String,
    /// Comma-separated LeRobot dataset folders with per-frame `annotation`s.
    #[arg(long, value_delimiter = ',', required_unless_present = "resume")]
    data: Vec<PathBuf>,
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long)]
    out: PathBuf,
    /// Fine-tune from this planner checkpoint (its tokenizer is kept).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Continue the run saved in OUT/latest (--steps may extend it).
    #[arg(long)]
    resume: bool,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 100)]
    warmup: u64,
    #[arg(long, default_value_t = 500)]
    save_every: u64,
    #[arg(long, default_value_t = 100)]
    val_every: u64,
    /// No image augmentation.
    #[arg(long)]
    no_augment: bool,
    /// Share of training examples shown with blank cameras.
    #[arg(long, default_value_t = 0.0)]
    image_dropout: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Stop (saved) at this step, to continue later with --resume.
    #[arg(long)]
    stop_at: Option<u64>,
}

pub fn run(a: TrainPlannerArgs) -> anyhow::Result<ExitCode> {
    let mut run = if a.resume {
        let mut r = PlannerRun::resume(&a.out)?;
        r.cfg.steps = r.cfg.steps.max(a.steps);
        r
    } else {
        let cfg = PlannerTrainConfig {
            steps: a.steps,
            batch: a.batch,
            peak_lr: a.lr,
            end_lr: a.lr * 0.1,
            warmup: a.warmup,
            save_every: a.save_every,
            val_every: a.val_every,
            augment: !a.no_augment,
            image_dropout: a.image_dropout,
            seed: a.seed,
            ..PlannerTrainConfig::default()
        };
        anyhow::ensure!(!a.data.is_empty(), "--data names no dataset");
        PlannerRun::new(
            cfg,
            VlmConfig::preset(&a.preset)?,
            &a.data,
            &a.out,
            a.init.as_deref(),
        )?
    };
    println!(
        "training the planner to step {} from step {} (batch {}, {} examples, {} held out, {} \
         parameters) into {}",
        run.cfg.steps,
        run.step,
        run.cfg.batch,
        run.data.train.len(),
        run.data.val.len(),
        run.model().num_params()?,
        run.out.display()
    );
    let bar = super::train::progress_bar(run.cfg.steps, run.step);
    let stop_at = a.stop_at.unwrap_or(run.cfg.steps);
    run.run_until(stop_at, |log| super::train::show_step(&bar, log))?;
    bar.finish();
    let metrics = a.out.join("metrics.jsonl");
    let png = a.out.join("loss.png");
    orchestrator::charts::loss_curve(&metrics, &png)
        .with_context(|| format!("drawing {}", png.display()))?;
    if run.step < run.cfg.steps {
        println!("stopped at step {}: continue with --resume", run.step);
    }
    println!(
        "checkpoint: {} (EMA weights in ema/)",
        a.out.join("latest").display()
    );
    println!("metrics: {}, curve: {}", metrics.display(), png.display());
    Ok(ExitCode::SUCCESS)
}
