//! `pi0 train`: π0 on LeRobot datasets (low_level's training loop) with a progress bar, then the
//! loss curve as a PNG beside `metrics.jsonl`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use low_level::train::{Run, StepLog, TrainConfig, Trainable, TrainingRun};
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
    /// Fine-tune from this checkpoint folder instead of random weights.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Start a fresh model's vision tower, projector, embedding and backbone (and take the
    /// tokenizer) from a pre-trained VLM (`pi0 pretrain-vlm`'s output, e.g. its `latest/ema`,
    /// or a PaliGemma single-file `model.safetensors` folder at this preset's shapes); the
    /// action expert starts fresh.
    #[arg(long, conflicts_with_all = ["init", "tokenizer"])]
    init_vlm: Option<PathBuf>,
    #[command(flatten)]
    run: RunArgs,
    #[command(flatten)]
    shape: ShapeArgs,
    /// A tokenizer.json to use unchanged (PaliGemma's, say); by default one is trained on the
    /// datasets' tasks and annotations.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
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
    /// (noise, flow time) draws per observation in a step, sharing one pass of the prefix
    /// (images and prompt through the backbone); 1 is lerobot's joint forward.
    #[arg(long, default_value_t = 1)]
    draws: usize,
}

/// A preset's image side and patch size changed for a fresh model (`train`, `pretrain-vlm`,
/// `bench train`): how finely the vision tower sees the objects, against what a step costs.
#[derive(Debug, Clone, Default, Args)]
pub struct ShapeArgs {
    /// The side in pixels images are resized to for the model (default: the preset's).
    #[arg(long)]
    pub image_size: Option<usize>,
    /// The vision tower's patch side in pixels (default: the preset's); image tokens per camera
    /// are (image side / patch side)².
    #[arg(long)]
    pub patch_size: Option<usize>,
}

impl ShapeArgs {
    /// Refuses the flags where no fresh model is made (`what`: the flag that keeps a model's
    /// own shape), rather than ignoring them.
    pub fn refuse_with(&self, what: &str) -> anyhow::Result<()> {
        if self.image_size.is_some() || self.patch_size.is_some() {
            anyhow::bail!(
                "--image-size/--patch-size shape a fresh model; {what} keeps the shape it has"
            );
        }
        Ok(())
    }

    pub fn apply(&self, cfg: &mut Pi0Config) -> anyhow::Result<()> {
        if let Some(s) = self.image_size {
            cfg.image_size = s;
        }
        if let Some(p) = self.patch_size {
            cfg.vision.patch_size = p;
        }
        if !cfg.image_size.is_multiple_of(cfg.vision.patch_size) {
            anyhow::bail!(
                "--image-size {} is not a multiple of --patch-size {}: the patches must tile the image",
                cfg.image_size,
                cfg.vision.patch_size
            );
        }
        cfg.validate()
            .map_err(|e| anyhow::anyhow!("--image-size/--patch-size: {e}"))
    }
}

/// The flags `train` and `train-planner` share: where the run lives, its schedule and seed.
#[derive(Debug, Args)]
pub struct RunArgs {
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run saved in OUT/latest (its config and data; --steps may extend it).
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 100)]
    pub warmup: u64,
    #[arg(long, default_value_t = 500)]
    pub save_every: u64,
    #[arg(long, default_value_t = 100)]
    pub val_every: u64,
    /// Train on the frames as recorded, without openpi's crop, rotation and colour jitter.
    #[arg(long)]
    pub no_augment: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop (saved) at this step, to continue later with --resume on the same schedule.
    #[arg(long)]
    pub stop_at: Option<u64>,
}

pub fn run(a: TrainArgs) -> anyhow::Result<ExitCode> {
    let r = &a.run;
    if r.resume {
        a.shape.refuse_with("--resume")?;
    } else if a.init.is_some() {
        a.shape.refuse_with("--init")?;
    }
    let mut run = if r.resume {
        let mut r = Run::resume(&r.out)?;
        r.cfg.steps = r.cfg.steps.max(a.steps);
        r
    } else {
        let cfg = TrainConfig {
            steps: a.steps,
            batch: a.batch,
            peak_lr: r.lr,
            end_lr: r.lr * 0.1,
            warmup: r.warmup,
            save_every: r.save_every,
            val_every: r.val_every,
            annotation_prob: a.annotation_prob,
            bf16_products: a.bf16_products,
            draws: a.draws.max(1),
            augment: !r.no_augment,
            trainable: if a.expert_only {
                Trainable::ExpertOnly
            } else if a.freeze_vision {
                Trainable::FreezeVision
            } else {
                Trainable::All
            },
            seed: r.seed,
            val_seed: a.val_seed,
            init_vlm: a.init_vlm.clone(),
            ..TrainConfig::default()
        };
        let mut model_cfg = Pi0Config::preset(&a.preset)?;
        a.shape.apply(&mut model_cfg)?;
        let first = a.data.first().context("--data names no dataset")?;
        let ds = low_level::lerobot::dataset::LeRobotDataset::open(first)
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
            &r.out,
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
    drive(&mut run, r, "")?;
    Ok(ExitCode::SUCCESS)
}

/// Trains `run` to `--stop-at` (or its end) with a progress bar, then draws the loss curve
/// beside `metrics.jsonl` and says where the checkpoint is (`note` after its path).
pub(super) fn drive<T>(run: &mut T, a: &RunArgs, note: &str) -> anyhow::Result<()>
where
    T: TrainingRun,
    T::Error: std::error::Error + Send + Sync + 'static,
{
    let p = run.progress();
    let bar = progress_bar(p.total_steps, p.step);
    let stop_at = a.stop_at.unwrap_or(p.total_steps);
    low_level::train::train_until(run, stop_at, |log: &StepLog| show_step(&bar, log))?;
    bar.finish();
    let metrics = a.out.join("metrics.jsonl");
    let png = a.out.join("loss.png");
    orchestrator::charts::loss_curve(&metrics, &png)
        .with_context(|| format!("drawing {}", png.display()))?;
    let p = run.progress();
    if p.step < p.total_steps {
        println!("stopped at step {}: continue with --resume", p.step);
    }
    println!("checkpoint: {}{note}", a.out.join("latest").display());
    println!("metrics: {}, curve: {}", metrics.display(), png.display());
    Ok(())
}

/// The training progress bar, at `pos` of `total` steps.
fn progress_bar(total: u64, pos: u64) -> ProgressBar {
    ProgressBar::new(total).with_position(pos).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} [{elapsed} < {eta}]")
            .expect("a valid template"),
    )
}

/// One step's loss, learning rate, throughput and validation loss on the bar.
fn show_step(bar: &ProgressBar, log: &StepLog) {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shape_override_changes_the_image_tokens_and_a_patch_that_does_not_tile_is_refused() {
        let mut cfg = Pi0Config::small();
        assert_eq!(cfg.image_tokens_per_camera(), 64);
        let finer = ShapeArgs {
            image_size: None,
            patch_size: Some(8),
        };
        finer.apply(&mut cfg).unwrap();
        assert_eq!((cfg.image_size, cfg.image_tokens_per_camera()), (96, 144));

        let mut cfg = Pi0Config::small();
        let bad = ShapeArgs {
            image_size: Some(100),
            patch_size: Some(12),
        };
        let err = bad.apply(&mut cfg).unwrap_err().to_string();
        assert!(
            err.contains("--image-size 100") && err.contains("--patch-size 12"),
            "{err}"
        );
        let err = finer.refuse_with("--resume").unwrap_err().to_string();
        assert!(err.contains("--resume keeps the shape"), "{err}");
        ShapeArgs::default().refuse_with("--resume").unwrap();
    }
}
