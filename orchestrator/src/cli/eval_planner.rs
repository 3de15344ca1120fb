//! `pi0 eval-planner`: the planner's offline accuracy on held-out frames, per task, with the
//! misses summarised, decoding held to the world's grammar and free, with the cameras and (with
//! `--mask-cameras`) with every camera blanked; writes `results.json` and `results.md`. The
//! frames are a held-out mixture's (`pi0 mixture`: the oracle's command from each frame's
//! state) or demonstration datasets' (the segment's command).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use planner::vlm::accuracy::{self, Asking, Case};
use planner::vlm::data::PlannerData;
use planner::vlm::mixture::{MixtureData, Skill, FACTS};
use planner::vlm::VlmPlanner;

#[derive(Debug, Args)]
pub struct EvalPlannerArgs {
    /// The planner checkpoint folder.
    #[arg(long, default_value = "checkpoints/planner")]
    checkpoint: PathBuf,
    /// Comma-separated held-out mixtures or demonstration datasets (layout seeds never trained
    /// on).
    #[arg(long, value_delimiter = ',', required = true)]
    data: Vec<PathBuf>,
    /// Also score the same frames with every camera blank: how much of the answer the images
    /// carry.
    #[arg(long)]
    mask_cameras: bool,
    /// A scene reader to hold the picks to (`probe-vision --to-put-away --save`), in place of
    /// the one in the checkpoint's `scene_reader` folder.
    #[arg(long)]
    reader: Option<PathBuf>,
    /// The scene reader's presence threshold, in place of its own.
    #[arg(long)]
    seen: Option<f32>,
    /// Also score every k-th frame between decision points.
    #[arg(long, default_value_t = 10)]
    every: usize,
    #[arg(long, default_value = "reports/planner")]
    out: PathBuf,
}

fn table(results: &[accuracy::TaskAccuracy]) -> String {
    let mut md = String::from(
        "| task | decision points | accuracy | pick / place / done | picks of an object left | carries the task on | frames | accuracy | misses by kind |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for r in results {
        let kinds: Vec<String> = r
            .miss_kinds
            .iter()
            .map(|(k, n)| format!("{k} {n}"))
            .collect();
        let by_step: Vec<String> = ["pick", "place", "done"]
            .iter()
            .map(|k| match r.decisions_by_step.get(*k) {
                Some(t) => format!("{}/{}", t.correct, t.n),
                None => "-".into(),
            })
            .collect();
        let left = &r.picks_of_an_object_left;
        md += &format!(
            "| {} | {} | {:.1}% | {} | {} | {:.1}% | {} | {:.1}% | {} |\n",
            r.task,
            r.decisions.n,
            100.0 * r.decisions.rate(),
            by_step.join(" / "),
            if left.n == 0 {
                "-".to_string()
            } else {
                format!("{}/{}", left.correct, left.n)
            },
            100.0 * r.decisions_valid.rate(),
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

/// The frames of one `--data` folder.
enum Frames {
    Mixture(Box<MixtureData>),
    Demonstrations(PlannerData),
}

pub fn run(a: EvalPlannerArgs) -> anyhow::Result<ExitCode> {
    let mut planner = VlmPlanner::load(&a.checkpoint)
        .and_then(|p| p.with_grammar(&orchestrator::planners::grammar()))
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    if let Some(dir) = &a.reader {
        let reader = planner::vlm::SceneReader::load(dir, &low_level::device::default())
            .with_context(|| format!("loading the scene reader {}", dir.display()))?;
        planner = planner.with_reader(reader);
    }
    if let Some(t) = a.seen {
        planner = planner.with_reader_threshold(t).context("--seen")?;
    }
    let mut sets = Vec::new();
    let mut cases: Vec<Case> = Vec::new();
    for root in &a.data {
        if root.join(FACTS).exists() {
            let m = MixtureData::open(
                root,
                planner::vlm::locations::DEFAULT_BINS,
                &[Skill::Next],
                0,
            )?;
            cases.extend(accuracy::mixture_cases(&m, sets.len()));
            sets.push(Frames::Mixture(Box::new(m)));
        } else {
            let d = PlannerData::open(std::slice::from_ref(root), 0.0, 0)?;
            cases.extend(accuracy::demonstration_cases(&d, sets.len()));
            sets.push(Frames::Demonstrations(d));
        }
    }
    let mut cfg = planner.config().clone();
    cfg.cameras = planner.cameras_read();
    let images =
        |c: &Case| -> planner::vlm::Result<std::collections::BTreeMap<String, low_level::Image>> {
            let mut out = std::collections::BTreeMap::new();
            match &sets[c.set] {
                Frames::Mixture(m) => {
                    for cam in &cfg.cameras {
                        if let Some(img) = m.image(cam, c.frame)? {
                            out.insert(cam.clone(), img);
                        }
                    }
                }
                Frames::Demonstrations(d) => {
                    // Each --data folder is its own PlannerData: its dataset 0.
                    for (img, cam) in d
                        .frame_images(0, c.frame, &cfg)?
                        .into_iter()
                        .zip(&cfg.cameras)
                    {
                        if let Some(img) = img {
                            out.insert(cam.clone(), img);
                        }
                    }
                }
            }
            Ok(out)
        };
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} frames [{elapsed} < {eta}]")
            .expect("a valid template"),
    );
    let t0 = std::time::Instant::now();
    let mut askings = vec![
        Asking {
            constrained: true,
            masked: false,
        },
        Asking {
            constrained: false,
            masked: false,
        },
    ];
    if a.mask_cameras {
        askings.push(Asking {
            constrained: true,
            masked: true,
        });
    }
    let mut runs = Vec::new();
    for asking in askings {
        let results =
            accuracy::evaluate(&planner, &cases, a.every, asking, images, |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
        runs.push((asking, results));
    }
    bar.finish_and_clear();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let json = serde_json::json!({
        "checkpoint": a.checkpoint,
        "scene_reader": a.reader.clone().or_else(|| planner.reader().map(|_| a.checkpoint.join(planner::vlm::SCENE_READER))),
        "scene_reader_threshold": planner.reader().map(|r| r.threshold()),
        "data": a.data,
        "every": a.every,
        "wall_s": t0.elapsed().as_secs_f64(),
        "runs": runs
            .iter()
            .map(|(asking, r)| serde_json::json!({"asking": asking, "results": r}))
            .collect::<Vec<_>>(),
    });
    std::fs::write(
        a.out.join("results.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    let mut md = String::new();
    for (asking, r) in &runs {
        let how = match (asking.constrained, asking.masked) {
            (true, false) => "Decoding held to the world's command grammar and `done` (as in an episode), with the cameras:",
            (false, false) => "Free greedy decoding, with the cameras:",
            (_, true) => "Decoding held to the grammar, every camera blank (`--mask-cameras`):",
        };
        md += &format!("{how}\n\n{}\n", table(r));
    }
    std::fs::write(a.out.join("results.md"), &md)?;
    print!("{md}");
    println!(
        "written to {} ({:.0} s)",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}
