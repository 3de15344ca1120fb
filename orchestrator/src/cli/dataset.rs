//! `pi0 dataset info`: what a LeRobot dataset holds.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;
use low_level::lerobot::dataset::{checksums, LeRobotDataset};

#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Episodes, frames, tasks, annotations and stats of a dataset folder.
    Info {
        dir: PathBuf,
        /// Also list every annotation with its frame count.
        #[arg(long)]
        annotations: bool,
        /// Check every file against the checksum manifest (meta/checksums.sha256).
        #[arg(long)]
        verify: bool,
    },
}

pub fn run(cmd: DatasetCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        DatasetCommand::Info {
            dir,
            annotations,
            verify,
        } => {
            if verify {
                match checksums::verify(&dir)? {
                    checksums::Verified::Intact(n) => {
                        println!("verified  {n} files match {}", checksums::MANIFEST)
                    }
                    checksums::Verified::NoManifest => anyhow::bail!(
                        "{} has no {}: nothing to verify against",
                        dir.display(),
                        checksums::MANIFEST
                    ),
                }
            }
            let ds = LeRobotDataset::open(&dir)?;
            let info = &ds.info;
            println!("dataset   {}", dir.display());
            println!(
                "format    LeRobot {} ({} fps, robot {})",
                info.codebase_version,
                info.fps,
                info.robot_type.as_deref().unwrap_or("?")
            );
            println!("episodes  {}", ds.episodes.len());
            println!(
                "frames    {} ({:.1} s)",
                ds.len(),
                ds.len() as f64 / info.fps as f64
            );
            println!("features:");
            for (k, f) in &info.features {
                println!("  {k:<32} {:<8} {:?}", f.dtype, f.shape);
            }
            println!("tasks:");
            for (i, t) in ds.tasks.iter().enumerate() {
                let n = ds.episodes.iter().filter(|e| e.tasks.contains(t)).count();
                println!("  {i}: {t:?} ({n} episodes)");
            }
            let counts = ds.annotation_counts();
            if ds.has_annotations() {
                println!("annotations: {} distinct", counts.len());
            } else {
                println!("annotations: no annotation column (the task stands in for it)");
            }
            if annotations {
                for (a, n) in &counts {
                    println!("  {n:>6}  {a}");
                }
            }
            println!("stats:");
            for key in ["observation.state", "action"] {
                let s = &ds.stats[key];
                let fmt = |v: &serde_json::Value| {
                    v.as_array()
                        .map(|a| {
                            a.iter()
                                .map(|x| format!("{:+.3}", x.as_f64().unwrap_or(f64::NAN)))
                                .collect::<Vec<_>>()
                                .join(" ")
                        })
                        .unwrap_or_default()
                };
                println!("  {key} mean [{}]", fmt(&s["mean"]));
                println!("  {key} std  [{}]", fmt(&s["std"]));
                println!("  {key} q01  [{}]", fmt(&s["q01"]));
                println!("  {key} q99  [{}]", fmt(&s["q99"]));
            }
            for key in ds.image_keys() {
                let m = &ds.stats[key.as_str()]["mean"];
                let c = |i: usize| m[i][0][0].as_f64().unwrap_or(f64::NAN);
                println!("  {key} mean rgb [{:.3} {:.3} {:.3}]", c(0), c(1), c(2));
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
