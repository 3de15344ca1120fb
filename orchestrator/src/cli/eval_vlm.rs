//! `pi0 eval-vlm`: a pre-trained VLM's per-skill scores on a held-out mixture (`pi0 mixture` on
//! other seeds): detection, pointing error in pixels per camera, listing, VQA, next command.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use planner::vlm::mixture::{self, MixtureData};

#[derive(Debug, Args)]
pub struct EvalVlmArgs {
    /// A VLM checkpoint folder (`pi0 pretrain-vlm`'s `latest/ema`, or a `step_N/ema`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// A held-out mixture.
    #[arg(long)]
    data: PathBuf,
    /// The location bins the VLM was trained with.
    #[arg(long, default_value_t = planner::vlm::locations::DEFAULT_BINS)]
    bins: usize,
    /// Questions scored per skill, spread over the whole mixture.
    #[arg(long, default_value_t = 100)]
    per_skill: usize,
    /// The skills scored, comma-separated (those a run trained on, `pretrain-vlm --skills`);
    /// all but `name` by default.
    #[arg(long, value_delimiter = ',')]
    skills: Vec<String>,
    /// Show the VLM every camera blank (as a missing camera): what it answers without looking.
    #[arg(long)]
    mask_cameras: bool,
    /// Also score the grounding picks read after each decoder layer (the first k layers, k = 1
    /// to the depth): where in the depth the VLM binds a name to the object's image tokens.
    #[arg(long)]
    grounding_by_depth: bool,
    /// Also score the grounding picks with each question's prompt rephrased, `{object}` the
    /// named object and `{camera}` the camera's word (`"pick up the {object}"`: π0's command).
    #[arg(long)]
    grounding_prompt: Option<String>,
    /// Where to write the scores as JSON.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: EvalVlmArgs) -> anyhow::Result<ExitCode> {
    if (a.grounding_by_depth || a.grounding_prompt.is_some()) && a.mask_cameras {
        anyhow::bail!(
            "--grounding-by-depth and --grounding-prompt read the cameras: drop --mask-cameras"
        );
    }
    let (vlm, _) = planner::vlm::checkpoint::load(&a.checkpoint, &low_level::device::default())?;
    let tok = planner::vlm::PlannerTokenizer::from_file(&a.checkpoint.join("tokenizer.json"))?;
    let skills = a
        .skills
        .iter()
        .map(|s| s.parse())
        .collect::<Result<Vec<_>, _>>()?;
    let data = MixtureData::open(&a.data, a.bins, &skills, 0)?;
    let t0 = std::time::Instant::now();
    // The rephrased picks first: a template that names no object is refused before the rest.
    let rephrased = match &a.grounding_prompt {
        Some(t) => {
            let (hits, n) = mixture::grounding_with_prompt(&vlm, &tok, &data, a.per_skill, t)?;
            Some((t.clone(), hits, n))
        }
        None => None,
    };
    let mut scores = mixture::score(&vlm, &tok, &data, a.per_skill, a.mask_cameras)?;
    scores.grounding_with_prompt = rephrased;
    if a.grounding_by_depth {
        scores.grounding_by_depth = mixture::grounding_by_depth(&vlm, &tok, &data, a.per_skill)?;
    }
    println!(
        "{} on {}{} ({:.0} s): {}",
        a.checkpoint.display(),
        a.data.display(),
        if a.mask_cameras {
            ", every camera blank"
        } else {
            ""
        },
        t0.elapsed().as_secs_f64(),
        scores.summary()
    );
    if let Some(out) = &a.out {
        std::fs::write(out, serde_json::to_string_pretty(&scores)?)
            .with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}
