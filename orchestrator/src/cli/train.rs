//! `pi0 train`: π0 on LeRobot datasets (low_level's training loop) with a progress bar, then the
//! loss curve as a PNG beside `metrics.jsonl`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use low_level::train::{Run, StepLog, TrainConfig, Trainable};
use low_level::Pi0Config;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Model preset for a fresh run (`tiny`, `small`, `pi0`); its cameras and state/action dims
    /// are set from the first dataset.
    #[arg(long, default_value = "small")]
    preset: String,
    /// Comma-separated LeRobot dataset folders, mixed with weights ∝ frames^0.43.
    #[arg(long, value_delimiter = ',', required_unless_present = "resume")]
    data: Vec<PathBuf>,
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    #[arg(long)]
    out: PathBuf,
    /// Fine-tune from this checkpoint folder instead of random weights.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Continue the run saved in OUT/latest (its config and data; --steps may extend it).
    #[arg(long)]
    resume: bool,
    /// A tokenizer.json to use unchanged (PaliGemma's, say); by default one is trained on the
    /// datasets' tasks and annotations.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 100)]
    warmup: u64,
    #[arg(long, default_value_t = 500)]
    save_every: u64,
    #[arg(long, default_value_t = 100)]
    val_every: u64,
    /// Probability of the segment annotation (not the task name) as a sample's prompt.
    #[arg(long, default_value_t = 0.5)]
    annotation_prob: f64,
    /// Keep the SigLIP tower fixed (fine-tuning).
    #[arg(long, conflicts_with = "expert_only")]
    freeze_vision: bool,
    /// Train the action expert and the state/action/time projections only.
    #[arg(long)]
    expert_only: bool,
    /// Predict the first N action dims as offsets from the current state (openpi's
    /// DeltaActions; 6 = this arm's joints, the gripper staying absolute). 0: absolute actions.
    #[arg(long, default_value_t = 0)]
    delta_actions: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seed of the held-out validation episodes (default: --seed). When fine-tuning a run of
    /// this project on the same data, give that run's seed so validation stays on unseen
    /// episodes.
    #[arg(long)]
    val_seed: Option<u64>,
    /// Mixed precision: the linear layers' and attention's products in bf16 on the CPU's AMX
    /// units (as torch.autocast), weights, gradients and AdamW in f32: 1.5-1.7x faster steps on
    /// this 2-core machine (docs/perf.md).
    #[arg(long)]
    bf16_products: bool,
    /// Train on the frames as recorded, without openpi's crop, rotation and colour jitter.
    #[arg(long)]
    no_augment: bool,
    /// Stop (saved) at this step, to continue later with --resume on the same schedule.
    #[arg(long)]
    stop_at: Option<u64>,
}

pub fn run(a: TrainArgs) -> anyhow::Result<ExitCode> {
    let mut run = if a.resume {
        let mut r = Run::resume(&a.out)?;
        r.cfg.steps = r.cfg.steps.max(a.steps);
        r
    } else {
        let cfg = TrainConfig {
            steps: a.steps,
            batch: a.batch,
            peak_lr: a.lr,
            end_lr: a.lr * 0.1,
            warmup: a.warmup,
            save_every: a.save_every,
            val_every: a.val_every,
            annotation_prob: a.annotation_prob,
            bf16_products: a.bf16_products,
            augment: !a.no_augment,
            trainable: if a.expert_only {
                Trainable::ExpertOnly
            } else if a.freeze_vision {
                Trainable::FreezeVision
            } else {
                Trainable::All
            },
            seed: a.seed,
            val_seed: a.val_seed,
            ..TrainConfig::default()
        };
        let mut model_cfg = Pi0Config::preset(&a.preset)?;
        let first = a.data.first().context("--data names no dataset")?;
        let ds = low_level::dataset::LeRobotDataset::open(first)
            .map_err(|e| anyhow::anyhow!("{}: {e}", first.display()))?;
        model_cfg.cameras = ds
            .image_keys()
            .iter()
            .map(|k| {
                k.strip_prefix("observation.images.")
                    .unwrap_or(k)
                    .to_string()
            })
            .collect();
        model_cfg.state_dim = ds.state_dim();
        model_cfg.action_dim = ds.action_dim();
        if a.delta_actions > model_cfg.action_dim.min(model_cfg.state_dim) {
            anyhow::bail!(
                "--delta-actions {}: {} has {} action and {} state dims",
                a.delta_actions,
                first.display(),
                model_cfg.action_dim,
                model_cfg.state_dim
            );
        }
        if a.delta_actions > 0 {
            model_cfg.delta_action_mask = model_cfg.delta_mask_first(a.delta_actions);
        }
        Run::new(
            cfg,
            model_cfg,
            &a.data,
            &a.out,
            a.init.as_deref(),
            a.tokenizer.as_deref(),
        )?
    };
    println!(
        "training to step {} from step {} (batch {}, {} datasets, weights {:?}) into {}",
        run.cfg.steps,
        run.step,
        run.cfg.batch,
        run.data.roots.len(),
        run.data
            .weights
            .iter()
            .map(|w| (w * 1000.0).round() / 1000.0)
            .collect::<Vec<_>>(),
        run.out.display()
    );
    let bar = progress_bar(run.cfg.steps, run.step);
    let stop_at = a.stop_at.unwrap_or(run.cfg.steps);
    run.run_until(stop_at, |log: &StepLog| show_step(&bar, log))?;
    bar.finish();
    let metrics = a.out.join("metrics.jsonl");
    let png = a.out.join("loss.png");
    orchestrator::charts::loss_curve(&metrics, &png)?;
    if run.step < run.cfg.steps {
        println!("stopped at step {}: continue with --resume", run.step);
    }
    println!("checkpoint: {}", a.out.join("latest").display());
    println!("metrics: {}, curve: {}", metrics.display(), png.display());
    Ok(ExitCode::SUCCESS)
}

/// The training progress bar, at `pos` of `total` steps (π0's and the planner's).
pub(super) fn progress_bar(total: u64, pos: u64) -> ProgressBar {
    ProgressBar::new(total).with_position(pos).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} [{elapsed} < {eta}]")
            .expect("a valid template"),
    )
}

/// One step's loss, learning rate, throughput and validation loss on the bar.
pub(super) fn show_step(bar: &ProgressBar, log: &StepLog) {
    bar.set_position(log.step);
    bar.set_message(format!(
        "loss {:.4} lr {:.2e} {:.1} samples/s{}",
        log.loss,
        log.lr,
        log.samples_per_s,
        log.val_loss
            .map_or(String::new(), |v| format!(" val {v:.4}"))
    ));
}
