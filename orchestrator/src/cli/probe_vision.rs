//! `pi0 probe-vision`: can the vision tower tell which object is where? A linear head on its
//! tokens learns to name the object whose centre is in each patch of one camera
//! (`planner::vlm::patch_names`), on a mixture's frames, scored on a held-out mixture's. From
//! random weights at a preset and image/patch size it measures what the tower can learn to
//! resolve; with `--checkpoint` and `--freeze`, what a pre-trained tower already holds. With
//! `--to-put-away` it names only what is still to put away, and `--save` writes a scene reader
//! for the planner (`planner::vlm::scene_reader`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use low_level::model::weights::RandomSource;
use low_level::WeightDtype;
use planner::vlm::mixture::{MixtureData, Skill};
use planner::vlm::patch_names::{self, ProbeConfig};
use planner::vlm::{Vlm, VlmConfig};

#[derive(Debug, Args)]
pub struct ProbeVisionArgs {
    /// The training mixtures (`pi0 mixture`), comma-separated; their frames are drawn alike.
    #[arg(long, value_delimiter = ',', required = true)]
    data: Vec<PathBuf>,
    /// A held-out mixture (other layout seeds), scored.
    #[arg(long)]
    val: PathBuf,
    /// The camera whose patches are named.
    #[arg(long, default_value = "base_1_rgb")]
    camera: String,
    /// A VLM checkpoint whose tower is probed (default: random weights of --pi0-preset).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// π0 preset whose tower a random probe has (`small`, `tiny`, `pi0`).
    #[arg(long, default_value = "small")]
    pi0_preset: String,
    #[command(flatten)]
    shape: super::train::ShapeArgs,
    /// Train only the head, on the tower's tokens as they are.
    #[arg(long)]
    freeze: bool,
    /// Name only the objects still to put away (not at their destination, not held), and
    /// score how the head reads each frame's scene.
    #[arg(long)]
    to_put_away: bool,
    #[arg(long, default_value_t = 600)]
    steps: u64,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 30)]
    warmup: u64,
    /// Score the held-out frames every so many steps (and at the end).
    #[arg(long, default_value_t = 100)]
    eval_every: u64,
    /// Held-out frames scored, spread over the mixture (0: all).
    #[arg(long, default_value_t = 400)]
    eval_frames: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where to write every scoring as JSON.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the trained tower here (`model.safetensors` under PaliGemma's keys, with the
    /// scores in `probe.json`): a start for `pi0 pretrain-vlm --init-tower`. The head is
    /// written beside it; one trained `--to-put-away` is a scene reader, which a planner
    /// checkpoint takes in its `scene_reader` folder.
    #[arg(long)]
    save: Option<PathBuf>,
}

pub fn run(a: ProbeVisionArgs) -> anyhow::Result<ExitCode> {
    let dev = low_level::device::default();
    let vlm = match &a.checkpoint {
        Some(dir) => {
            a.shape.refuse_with("--checkpoint")?;
            planner::vlm::checkpoint::load(dir, &dev)?.0
        }
        None => {
            let mut pi0 = low_level::Pi0Config::preset(&a.pi0_preset)?;
            a.shape.apply(&mut pi0)?;
            let mut cfg = VlmConfig::for_pi0(&pi0);
            // The decoder is not used; it only has to exist.
            cfg.vocab_size = 2;
            Vlm::new(
                &cfg,
                &mut RandomSource::new(a.seed, WeightDtype::F32, &dev),
                planner::vlm::model::LM,
            )?
        }
    };
    // Only the frames and their facts are read. Asking for one skill keeps the questions drawn
    // at open few, and lets mixtures from before the planner's history be probed.
    let open = |root: &PathBuf| MixtureData::open(root, 1024, &[Skill::Detect], 0);
    let train = a.data.iter().map(open).collect::<Result<Vec<_>, _>>()?;
    let val = open(&a.val)?;
    let cfg = ProbeConfig {
        camera: a.camera.clone(),
        steps: a.steps,
        batch: a.batch,
        peak_lr: a.lr,
        warmup: a.warmup,
        freeze: a.freeze,
        eval_every: a.eval_every,
        eval_frames: a.eval_frames,
        seed: a.seed,
        to_put_away: a.to_put_away,
    };
    let side = vlm.cfg.image_size / vlm.cfg.vision.patch_size;
    println!(
        "probing {} of {} ({} px, {side}x{side} patches{}) on {} frames, {} steps of {}",
        a.camera,
        a.checkpoint
            .as_ref()
            .map_or(format!("a random {} tower", a.pi0_preset), |c| c
                .display()
                .to_string()),
        vlm.cfg.image_size,
        if a.freeze { ", frozen" } else { "" },
        train.iter().map(|d| d.facts.len()).sum::<usize>(),
        a.steps,
        a.batch
    );
    let probed = patch_names::probe(&vlm, &train, &val, &cfg, |s| {
        println!("{} ({:.0} s)", s.summary(), s.seconds);
        println!("  {}", s.scene_summary());
    })?;
    let json = serde_json::json!({
        "config": cfg,
        "vision": vlm.cfg.vision,
        "image_size": vlm.cfg.image_size,
        "scores": probed.scores,
    });
    let json = serde_json::to_string_pretty(&json)?;
    if let Some(out) = &a.out {
        std::fs::write(out, &json).with_context(|| format!("writing {}", out.display()))?;
    }
    if let Some(dir) = &a.save {
        planner::vlm::SceneReader::save(
            dir,
            &vlm.cfg,
            &probed.tower,
            &probed.head,
            &probed.names,
            &a.camera,
        )
        .with_context(|| format!("writing the tower and head into {}", dir.display()))?;
        std::fs::write(dir.join("probe.json"), &json)
            .with_context(|| format!("writing {}", dir.display()))?;
        println!("the tower written to {}", dir.display());
    }
    Ok(ExitCode::SUCCESS)
}
