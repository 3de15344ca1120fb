//! `pi0 train-planner`: the in-house VLM planner, with π0's training machinery (progress bar,
//! `metrics.jsonl`, loss curve, EMA and exactly-resuming checkpoints), on a pre-training
//! mixture's `next` and progress questions (`--mixture`: the oracle's command from each frame's
//! state, and what is held and where things are, as the progress judge asks), usually
//! fine-tuning the pre-trained VLM (`--init`), or on demonstration datasets (`--data`: each
//! frame's segment command, `done` after the last).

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
    #[arg(long, value_delimiter = ',', required_unless_present_any = ["resume", "mixture"], conflicts_with = "mixture")]
    data: Vec<PathBuf>,
    /// A pre-training mixture (`pi0 mixture`) to train on instead.
    #[arg(long)]
    mixture: Option<PathBuf>,
    /// With --mixture: a held-out mixture for the validation loss.
    #[arg(long, requires = "mixture")]
    val: Option<PathBuf>,
    /// With --mixture: the skills asked, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "next,holding,where",
        requires = "mixture"
    )]
    skills: Vec<String>,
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
    /// With --mixture: weight of the grounding loss beside the answers' (as `pretrain-vlm`'s):
    /// a next question that picks an object in view also asks the prompt's last token to pick
    /// that object's image token.
    #[arg(long, default_value_t = 0.0, requires = "mixture")]
    grounding_weight: f64,
}

pub fn run(a: TrainPlannerArgs) -> anyhow::Result<ExitCode> {
    let r = &a.run;
    if r.resume && a.grounding_weight != 0.0 {
        anyhow::bail!("--grounding-weight starts a run; --resume continues one as it began");
    }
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
            grounding_weight: a.grounding_weight,
            seed: r.seed,
            ..PlannerTrainConfig::default()
        };
        let spec = match &a.mixture {
            Some(train) => {
                let skills: Vec<_> = a
                    .skills
                    .iter()
                    .map(|s| s.parse())
                    .collect::<Result<_, _>>()?;
                super::pretrain_vlm::check_grounding(a.grounding_weight, &skills)?;
                DataSpec::Mixture {
                    train: train.clone(),
                    val: a.val.clone(),
                    bins: planner::vlm::locations::DEFAULT_BINS,
                    skills,
                }
            }
            None => {
                anyhow::ensure!(!a.data.is_empty(), "--data names no dataset");
                DataSpec::Planner(a.data.clone())
            }
        };
        let cfg = PlannerTrainConfig {
            // Mixture answers are positions in the images as rendered: no crop or rotation.
            augment: cfg.augment && a.mixture.is_none(),
            val_every: if a.mixture.is_some() && a.val.is_none() {
                0
            } else {
                cfg.val_every
            },
            ..cfg
        };
        PlannerRun::new(
            cfg,
            VlmConfig::preset(&a.preset)?,
            spec,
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
