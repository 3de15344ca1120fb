//! `pi0 reference-check DIR`: runs lerobot's golden inputs through the Rust π0 and reports the
//! max abs difference per output tensor; fails beyond 1e-4.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

const TOLERANCE: f32 = 1e-4;

#[derive(Debug, Args)]
pub struct ReferenceCheckArgs {
    /// A folder made by make_golden.py: policy/, inputs.safetensors, outputs.safetensors.
    dir: PathBuf,
}

pub fn run(a: ReferenceCheckArgs) -> anyhow::Result<ExitCode> {
    let diffs = low_level::tools::reference::check(&a.dir)?;
    let mut worst = 0f32;
    for d in &diffs {
        let verdict = if d.max_abs_diff <= TOLERANCE {
            "ok"
        } else {
            "MISMATCH"
        };
        println!(
            "{:<36} max abs diff {:.3e}  {verdict}",
            d.name, d.max_abs_diff
        );
        worst = worst.max(d.max_abs_diff);
    }
    if diffs.is_empty() {
        anyhow::bail!(
            "{} compared no tensors: outputs.safetensors holds none this check knows",
            a.dir.display()
        );
    }
    if worst.is_nan() || worst > TOLERANCE {
        println!("FAILED: worst {worst:.3e} > {TOLERANCE:e}");
        return Ok(ExitCode::FAILURE);
    }
    println!(
        "all {} tensors within {TOLERANCE:e} (worst {worst:.3e})",
        diffs.len()
    );
    Ok(ExitCode::SUCCESS)
}
