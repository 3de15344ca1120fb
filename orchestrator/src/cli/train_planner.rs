//! `pi0 train-planner`: the in-house VLM planner on the demonstration datasets (each frame's
//! target is its segment command, `done` after the last), with π0's training machinery: progress
//! bar, `metrics.jsonl`, loss curve, EMA and exactly-resuming checkpoints.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use planner::vlm::train::{DataSpec, PlannerRun, PlannerTrainConfig};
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
    /// Fine-tune from this planner checkpoint (its tokenizer is kept).
    #[arg(long)]
    init: Option<PathBuf>,
    #[command(flatten)]
    run: super::train::RunArgs,
    /// Share of training examples shown with blank cameras.
    #[arg(long, default_value_t = 0.0)]
    image_dropout: f64,
}

pub fn run(a: TrainPlannerArgs) -> anyhow::Result<ExitCode> {
    let r = &a.run;
    let mut run = if r.resume {
        let mut r = PlannerRun::resume(&r.out)?;
        r.cfg.steps = r.cfg.steps.max(a.steps);
        r
    } else {
        let cfg = PlannerTrainConfig {
            steps: a.steps,
            batch: a.batch,
            peak_lr: r.lr,
            end_lr: r.lr * 0.1,
            warmup: r.warmup,
            save_every: r.save_every,
            val_every: r.val_every,
            augment: !r.no_augment,
            image_dropout: a.image_dropout,
            seed: r.seed,
            ..PlannerTrainConfig::default()
        };
        anyhow::ensure!(!a.data.is_empty(), "--data names no dataset");
        PlannerRun::new(
            cfg,
            VlmConfig::preset(&a.preset)?,
            DataSpec::Planner(a.data.clone()),
            &r.out,
            a.init.as_deref(),
        )?
    };
    println!(
        "training the planner to step {} from step {} (batch {}, {} examples, {} held out, {} \
         parameters) into {}",
        run.cfg.steps,
        run.step,
        run.cfg.batch,
        run.data.train_len(),
        run.data.val_len(),
        run.model().num_params()?,
        run.out.display()
    );
    super::train::drive(&mut run, r, " (EMA weights in ema/)")?;
    Ok(ExitCode::SUCCESS)
}
