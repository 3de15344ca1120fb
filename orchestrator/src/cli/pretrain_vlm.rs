//! `pi0 pretrain-vlm`: the VLM (SigLIP tower, projector, Gemma backbone at π0's shapes) trained
//! on the simulator's pre-training mixture (`pi0 mixture`) with π0's machinery, then scored per
//! skill on a held-out mixture: detection, pointing error in pixels per camera, VQA, next
//! command. The result is the shared start of π0 (`pi0 train --init-vlm`) and the planner
//! (`pi0 train-planner --init`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use planner::vlm::mixture;
use planner::vlm::train::{DataSpec, PlannerRun, PlannerTrainConfig};
use planner::vlm::VlmConfig;

#[derive(Debug, Args)]
pub struct PretrainVlmArgs {
    /// The training mixture (written by `pi0 mixture`).
    #[arg(long, required_unless_present = "resume")]
    data: Option<PathBuf>,
    /// A held-out mixture (other layout seeds): validation loss and the final scores (a resumed
    /// run keeps its own).
    #[arg(long)]
    val: Option<PathBuf>,
    /// π0 preset whose vision tower and backbone the VLM has (`small`, `tiny`, `pi0`).
    #[arg(long, default_value = "small")]
    pi0_preset: String,
    /// PaliGemma location bins per image side.
    #[arg(long, default_value_t = planner::vlm::locations::DEFAULT_BINS)]
    bins: usize,
    /// Steps of the schedule (default 4000); with --resume, a larger value extends it.
    #[arg(long)]
    steps: Option<u64>,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// The skills asked, comma-separated (`detect,point,list,holding,where,nearest,next`, and
    /// `name`: the object at a point); the first seven by default.
    #[arg(long, value_delimiter = ',')]
    skills: Vec<String>,
    /// Start the vision tower from this folder's (`pi0 probe-vision --save`, or a VLM
    /// checkpoint), every other weight from random as without it.
    #[arg(long)]
    init_tower: Option<PathBuf>,
    /// Keep the vision tower as it starts (with --init-tower, the probe's); everything else
    /// trains.
    #[arg(long)]
    freeze_tower: bool,
    /// Weight of the grounding loss beside the answers': on every detect, point and name
    /// question, and every next question that picks an object in view, the prompt's last token
    /// picks the named object's image token among its camera's (no weights added; the logged
    /// losses stay the answers').
    #[arg(long, default_value_t = 0.0)]
    grounding_weight: f64,
    /// Held-out questions scored per skill at the end (0: none).
    #[arg(long, default_value_t = 100)]
    score_per_skill: usize,
    #[command(flatten)]
    run: super::train::RunArgs,
    #[command(flatten)]
    shape: super::train::ShapeArgs,
}

pub fn run(a: PretrainVlmArgs) -> anyhow::Result<ExitCode> {
    let r = &a.run;
    if r.resume {
        a.shape.refuse_with("--resume")?;
        if a.init_tower.is_some() || a.freeze_tower || a.grounding_weight != 0.0 {
            anyhow::bail!(
                "--init-tower, --freeze-tower and --grounding-weight start a run; --resume \
                 continues one as it began"
            );
        }
    }
    let mut run = if r.resume {
        let mut run = PlannerRun::resume(&r.out)?;
        run.cfg.steps = run.cfg.steps.max(a.steps.unwrap_or(0));
        run
    } else {
        let data = a.data.clone().context("--data names no mixture")?;
        let cfg = PlannerTrainConfig {
            steps: a.steps.unwrap_or(4000),
            batch: a.batch,
            peak_lr: r.lr,
            end_lr: r.lr * 0.1,
            warmup: r.warmup,
            save_every: r.save_every,
            val_every: if a.val.is_some() { r.val_every } else { 0 },
            // Answers are positions in the images as rendered: no crop or rotation.
            augment: false,
            seed: r.seed,
            init_tower: a.init_tower.clone(),
            freeze_tower: a.freeze_tower,
            grounding_weight: a.grounding_weight,
            ..PlannerTrainConfig::default()
        };
        let mut pi0 = low_level::Pi0Config::preset(&a.pi0_preset)?;
        a.shape.apply(&mut pi0)?;
        let shape = VlmConfig::for_pi0(&pi0);
        let skills: Vec<mixture::Skill> = a
            .skills
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?;
        check_grounding(a.grounding_weight, &skills)?;
        let spec = DataSpec::Mixture {
            train: data,
            val: a.val.clone(),
            bins: a.bins,
            skills,
        };
        PlannerRun::new(cfg, shape, spec, &r.out, None)?
    };
    println!(
        "pre-training the VLM to step {} from step {} (batch {}, {} questions, {} held out, {} \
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
    let planner::vlm::train::RunData::Mixture {
        val: Some(held_out),
        ..
    } = &run.data
    else {
        return Ok(ExitCode::SUCCESS);
    };
    if a.score_per_skill == 0 {
        return Ok(ExitCode::SUCCESS);
    }
    let ema = run.out.join("latest/ema");
    let (vlm, _) = planner::vlm::checkpoint::load(&ema, &low_level::device::default())?;
    let tok = planner::vlm::PlannerTokenizer::from_file(&ema.join("tokenizer.json"))?;
    let t0 = std::time::Instant::now();
    let scores = mixture::score(&vlm, &tok, held_out, a.score_per_skill, false)?;
    let path = run.out.join("mixture_scores.json");
    std::fs::write(&path, serde_json::to_string_pretty(&scores)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "held-out scores (EMA, step {}, {:.0} s): {}\nwritten to {}",
        run.step,
        t0.elapsed().as_secs_f64(),
        scores.summary(),
        path.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Refuses a grounding weight that is not one, or that none of `skills` (empty: the default
/// mixture) would train.
pub(super) fn check_grounding(weight: f64, skills: &[mixture::Skill]) -> anyhow::Result<()> {
    if !(weight.is_finite() && weight >= 0.0) {
        anyhow::bail!("--grounding-weight {weight}: give a weight of 0 or more");
    }
    let grounded = [
        mixture::Skill::Detect,
        mixture::Skill::Point,
        mixture::Skill::Name,
        mixture::Skill::Next,
    ];
    if weight > 0.0 && !skills.is_empty() && !skills.iter().any(|s| grounded.contains(s)) {
        anyhow::bail!(
            "--grounding-weight trains on detect, point, name and next questions: --skills asks \
             none"
        );
    }
    Ok(())
}
