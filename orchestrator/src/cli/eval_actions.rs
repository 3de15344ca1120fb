//! `pi0 eval-actions`: a π0 checkpoint's open-loop action error on recorded (ideally held-out)
//! episodes, per action dim, beside holding the current state, and how much the prompt and the
//! cameras move the chunk; writes `results.md`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use low_level::lerobot::dataset::LeRobotDataset;
use low_level::tools::open_loop::{open_loop, OpenLoopReport};

#[derive(Debug, Args)]
pub struct EvalActionsArgs {
    /// The π0 checkpoint folder.
    #[arg(long, default_value = "checkpoints/pi0")]
    checkpoint: PathBuf,
    /// Comma-separated LeRobot datasets (collect held-out seeds with `pi0 collect --seed 1000`).
    #[arg(long, value_delimiter = ',', required = true)]
    data: Vec<PathBuf>,
    /// Score every k-th frame.
    #[arg(long, default_value_t = 20)]
    every: usize,
    /// Actions scored per chunk: those an episode executes before asking again.
    #[arg(long, default_value_t = 16)]
    executes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value = "reports/actions")]
    out: PathBuf,
}

fn table(name: &str, r: &OpenLoopReport) -> String {
    let mut md = format!(
        "{name}: {} frames, mean |action - recorded| over the first {} actions of each chunk\n\n\
         | dim | annotation prompt | task prompt | no cameras | hold the state | prompt effect | camera effect |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n",
        r.frames, r.executes
    );
    let d = r.annotation_err.len();
    for j in 0..d {
        md += &format!(
            "| {j} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
            r.annotation_err[j],
            r.task_err[j],
            r.no_images_err[j],
            r.hold_err[j],
            r.prompt_effect[j],
            r.image_effect[j]
        );
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    md += &format!(
        "| mean | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} |\n\n",
        mean(&r.annotation_err),
        mean(&r.task_err),
        mean(&r.no_images_err),
        mean(&r.hold_err),
        mean(&r.prompt_effect),
        mean(&r.image_effect)
    );
    md
}

pub fn run(a: EvalActionsArgs) -> anyhow::Result<ExitCode> {
    let policy = low_level::Policy::load(&a.checkpoint, &low_level::device::default())
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let mut md = format!(
        "Checkpoint {} (delta action dims: {:?}).\n\n",
        a.checkpoint.display(),
        policy.model.cfg.delta_action_mask
    );
    for root in &a.data {
        let ds =
            LeRobotDataset::open(root).map_err(|e| anyhow::anyhow!("{}: {e}", root.display()))?;
        let r = open_loop(&policy, &ds, a.every, a.executes, a.seed)
            .with_context(|| format!("scoring {}", root.display()))?;
        let t = table(&root.display().to_string(), &r);
        print!("{t}");
        md += &t;
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    std::fs::write(a.out.join("results.md"), &md)?;
    println!("written to {}", a.out.join("results.md").display());
    Ok(ExitCode::SUCCESS)
}
