//! `pi0 eval-planner`: the planner's offline accuracy on held-out datasets, per task, with the
//! misses summarised; writes `results.json` and `results.md`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use planner::vlm::accuracy;
use planner::vlm::data::PlannerData;
use planner::vlm::VlmPlanner;

#[derive(Debug, Args)]
pub struct EvalPlannerArgs {
    /// The planner checkpoint folder.
    #[arg(long, default_value = "checkpoints/planner")]
    checkpoint: PathBuf,
    /// Comma-separated datasets of held-out seeds (never trained on).
    #[arg(long, value_delimiter = ',', required = true)]
    data: Vec<PathBuf>,
    /// Also score every k-th frame between decision points.
    #[arg(long, default_value_t = 10)]
    every: usize,
    #[arg(long, default_value = "reports/planner")]
    out: PathBuf,
}

fn table(results: &[accuracy::DatasetAccuracy]) -> String {
    let mut md = String::from(
        "| task | episodes | decision points | accuracy | frames | accuracy | misses by kind |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for r in results {
        let kinds: Vec<String> = r
            .miss_kinds
            .iter()
            .map(|(k, n)| format!("{k} {n}"))
            .collect();
        md += &format!(
            "| {} | {} | {} | {:.1}% | {} | {:.1}% | {} |\n",
            r.task,
            r.episodes,
            r.decisions.n,
            100.0 * r.decisions.rate(),
            r.frames.n,
            100.0 * r.frames.rate(),
            if kinds.is_empty() {
                "none".into()
            } else {
                kinds.join(", ")
            }
        );
    }
    for r in results.iter().filter(|r| !r.top_misses.is_empty()) {
        md += &format!("\nMost frequent misses, {}:\n\n", r.task);
        for (want, got, n) in &r.top_misses {
            md += &format!("- {n} x oracle \"{want}\", planner \"{got}\"\n");
        }
    }
    md
}

pub fn run(a: EvalPlannerArgs) -> anyhow::Result<ExitCode> {
    let planner = VlmPlanner::load(&a.checkpoint)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let data = PlannerData::open(&a.data, 0.0, 0)?;
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} frames [{elapsed} < {eta}]")
            .expect("a valid template"),
    );
    let t0 = std::time::Instant::now();
    let mut runs = Vec::new();
    for constrained in [true, false] {
        let results = accuracy::evaluate(&planner, &data, a.every, constrained, |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })?;
        runs.push((constrained, results));
    }
    bar.finish_and_clear();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let json = serde_json::json!({
        "checkpoint": a.checkpoint,
        "data": a.data,
        "every": a.every,
        "wall_s": t0.elapsed().as_secs_f64(),
        "constrained": runs[0].1,
        "free": runs[1].1,
    });
    std::fs::write(
        a.out.join("results.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    let md = format!(
        "Decoding held to the scene's commands and `done` (as in an episode):\n\n{}\n\
         Free greedy decoding:\n\n{}",
        table(&runs[0].1),
        table(&runs[1].1)
    );
    std::fs::write(a.out.join("results.md"), &md)?;
    print!("{md}");
    println!("\nwritten to {}", a.out.display());
    Ok(ExitCode::SUCCESS)
}
