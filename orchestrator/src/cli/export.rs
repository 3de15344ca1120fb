//! `pi0 export lerobot CKPT OUT`: a π0 checkpoint (this project's, or a lerobot folder) written
//! as a lerobot `PI0Policy` folder, for `PI0Policy.from_pretrained` and lerobot's processors.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use low_level::Policy;

#[derive(Debug, Subcommand)]
pub enum ExportCommand {
    /// Write a checkpoint as a lerobot `PI0Policy` folder (config, weights, processors,
    /// tokenizer).
    Lerobot(LerobotArgs),
}

#[derive(Debug, Args)]
pub struct LerobotArgs {
    /// The checkpoint folder to export.
    checkpoint: PathBuf,
    /// The folder to write: new, or empty.
    out: PathBuf,
}

pub fn run(cmd: ExportCommand) -> anyhow::Result<ExitCode> {
    let ExportCommand::Lerobot(a) = cmd;
    // Refused before a possibly long load; the exporter checks again.
    if std::fs::read_dir(&a.out).is_ok_and(|mut d| d.next().is_some()) {
        anyhow::bail!(
            "{} is not empty: export into a new or empty folder",
            a.out.display()
        );
    }
    let policy = Policy::load(&a.checkpoint, &candle_core::Device::Cpu)
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    // The sim robot's joint names say which actions lerobot keeps absolute (the gripper).
    let names = orchestrator::recording::action_names();
    let names = (policy.model.cfg.action_dim == names.len()).then_some(names.as_slice());
    let done = policy.export_lerobot(&a.out, names).with_context(|| {
        format!(
            "exporting {} to {}",
            a.checkpoint.display(),
            a.out.display()
        )
    })?;
    println!(
        "lerobot PI0Policy folder in {}: {}",
        done.dir.display(),
        done.files.join(", ")
    );
    println!("prompts are tokenized with {}", done.tokenizer_name);
    for w in &done.warnings {
        println!("warning: {w}");
    }
    if !done.lerobot_sizes {
        println!(
            "its sizes are not lerobot's π0 (PaliGemma 2B, Gemma 300M, SigLIP So400m): \
             hf_configs.json holds them, and lerobot builds the model only with them injected \
             (tools/check_lerobot_export.py does that)"
        );
    }
    Ok(ExitCode::SUCCESS)
}
