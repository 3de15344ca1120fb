//! `pi0 checkpoint init`: a random-weight π0 checkpoint for this robot (the sim's two cameras,
//! 7-dim state and action) with a tokenizer trained on the tasks' command vocabulary. Random
//! weights do not do the task; the folder serves to exercise loading, serving and episodes
//! before a trained checkpoint exists, and as the starting point of training.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use low_level::model::weights::RandomSource;
use low_level::{Pi0Config, Pi0Model, Policy, WeightDtype};

#[derive(Debug, Subcommand)]
pub enum CheckpointCommand {
    /// Write a random-weight checkpoint folder for this robot.
    Init(InitArgs),
}

#[derive(Debug, Args)]
pub struct InitArgs {
    /// `tiny`, `small` or `pi0`.
    #[arg(long, default_value = "small")]
    preset: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Store bf16 weights instead of f32.
    #[arg(long)]
    bf16: bool,
    #[arg(long)]
    out: PathBuf,
}

/// Every command and prompt of the three tasks over many layouts: the tokenizer's corpus.
pub fn command_corpus() -> Vec<String> {
    let mut corpus = Vec::new();
    for task in sim::TaskKind::ALL {
        corpus.push(task.prompt().to_string());
        for seed in 0..300 {
            let layout = sim::Layout::generate(task, seed);
            corpus.extend(layout.vocabulary().iter().map(|c| c.to_string()));
        }
    }
    corpus.sort();
    corpus.dedup();
    corpus
}

pub fn run(cmd: CheckpointCommand) -> anyhow::Result<ExitCode> {
    let CheckpointCommand::Init(a) = cmd;
    let (cfg, words) = init_random(&a.preset, a.seed, a.bf16, &a.out)?;
    println!(
        "random-weight {} checkpoint in {} (cameras {:?}, state/action {}/{}, {words} words in the tokenizer)",
        a.preset,
        a.out.display(),
        cfg.cameras,
        cfg.state_dim,
        cfg.action_dim,
    );
    Ok(ExitCode::SUCCESS)
}

/// Writes a random-weight checkpoint of `preset` for this robot into `out`; returns its config
/// and the tokenizer's word count.
pub fn init_random(
    preset: &str,
    seed: u64,
    bf16: bool,
    out: &std::path::Path,
) -> anyhow::Result<(Pi0Config, usize)> {
    let mut cfg = Pi0Config::preset(preset)?;
    cfg.cameras = sim::scene::CAMERAS.iter().map(|c| c.to_string()).collect();
    cfg.state_dim = sim::STATE_DIM;
    cfg.action_dim = sim::ACTION_DIM;
    let dtype = if bf16 {
        WeightDtype::Bf16
    } else {
        WeightDtype::F32
    };
    let device = candle_core::Device::Cpu;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    // Trained beside the folder, then copied in by `save` with the rest.
    let tok = out.join(".tokenizer.trained.json");
    let corpus = command_corpus();
    low_level::transforms::tokenize::train_word_level(&corpus, &tok)?;
    // The tiny preset's 8 token slots are a unit-test size; a checkpoint for this robot takes
    // its longest command (token slots hold no weights, so this changes no parameter).
    if preset == "tiny" {
        let counter =
            low_level::transforms::tokenize::PromptTokenizer::from_file(&tok, usize::MAX)?;
        for c in &corpus {
            cfg.max_token_len = cfg.max_token_len.max(counter.count(c)?);
        }
    }
    let model = Pi0Model::new(&cfg, &mut RandomSource::new(seed, dtype, &device))?;
    let policy = Policy::new(model, None, Some(&tok))?;
    if let Some(Err(e)) = corpus
        .iter()
        .map(|c| policy.check_prompt(c))
        .find(|r| r.is_err())
    {
        anyhow::bail!("the {preset} preset's token budget is too short for the commands: {e}");
    }
    policy.save(out)?;
    std::fs::remove_file(&tok).with_context(|| format!("removing {}", tok.display()))?;
    let words = corpus
        .iter()
        .flat_map(|c| c.split(' '))
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    Ok((cfg, words))
}
