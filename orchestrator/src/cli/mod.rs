//! Subcommands of `pi0`.

mod bench;
mod bench_api;
mod bench_policy_server;
mod checkpoint;
mod collect;
mod console;
mod dagger;
mod dataset;
mod demo;
mod eval;
mod eval_actions;
mod eval_planner;
mod eval_vlm;
mod export;
mod infer;
mod mixture;
mod pretrain_vlm;
mod probe_vision;
mod reference_check;
mod run;
mod serve;
mod serve_planner;
mod serve_policy;
mod sim;
mod train;
mod train_planner;
mod worker;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "pi0",
    version,
    about = "π0 vision-language-action policy in a hierarchical agent, on a MuJoCo tabletop"
)]
pub struct Cli {
    /// Where π0 and the planner run: cpu, or cuda / cuda:N in a binary built with
    /// `--features cuda`.
    #[arg(long, global = true, env = "PI0_DEVICE", default_value = "cpu")]
    device: String,
    /// Bypass the CPU kernels for the device-generic candle ops a GPU runs (to check that
    /// path here; slower).
    #[arg(long, global = true, env = "PI0_PORTABLE_OPS")]
    portable_ops: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run one episode end to end under a condition and write its report.
    Run(run::RunArgs),
    /// The HTTP API and web page: submit, follow, command and stop episodes.
    Serve(serve::ServeArgs),
    /// Take episodes from a shared `--database` queue and run them, beside other workers.
    Worker(worker::WorkerArgs),
    /// A π0 checkpoint served over openpi's websocket policy protocol.
    ServePolicy(serve_policy::ServePolicyArgs),
    /// Train π0 on LeRobot datasets (fresh, fine-tuning, or resuming).
    Train(train::TrainArgs),
    /// Train the in-house VLM planner on the datasets' segment commands.
    TrainPlanner(train_planner::TrainPlannerArgs),
    /// A π0 checkpoint's open-loop action error on recorded episodes, beside holding still.
    EvalActions(eval_actions::EvalActionsArgs),
    /// One action chunk for one recorded frame, from a fixed noise (`.npy`) when given: the
    /// number-for-number check against lerobot's `predict_action_chunk(batch, noise=...)`.
    Infer(infer::InferArgs),
    /// The planner's offline accuracy: its command against the oracle's on dataset frames.
    EvalPlanner(eval_planner::EvalPlannerArgs),
    /// A planner checkpoint served as an OpenAI-compatible chat-completions endpoint.
    ServePlanner(serve_planner::ServePlannerArgs),
    /// Checkpoint folders: a random-weight one for this robot.
    #[command(subcommand)]
    Checkpoint(checkpoint::CheckpointCommand),
    /// An interactive prompt: start episodes, give commands, watch outcomes.
    Console(console::ConsoleArgs),
    /// The language-following evaluation: tasks x conditions x episodes, with a table and chart.
    Eval(eval::EvalArgs),
    /// The simulated world: render a task scene, print its layout.
    #[command(subcommand)]
    Sim(sim::SimCommand),
    /// The main job: set up a task scene, roll the arm through a short motion, write frames.
    Demo(demo::DemoArgs),
    /// Scripted-expert demonstrations written as a LeRobot v3.0 dataset.
    Collect(collect::CollectArgs),
    /// DAgger rounds from a π0 checkpoint: β-mixed rollouts under `human`, every visited step
    /// labelled by the scripted expert, aggregated with the demonstrations, fine-tuned, evaluated.
    Dagger(dagger::DaggerArgs),
    /// The VLM pre-training mixture from the simulator: frames of random layouts as the expert
    /// works through them, each with its facts (boxes, points, what is held, the next command).
    Mixture(mixture::MixtureArgs),
    /// Pre-train the VLM (π0's vision tower and backbone) on a mixture from `pi0 mixture`.
    PretrainVlm(pretrain_vlm::PretrainVlmArgs),
    /// Score a pre-trained VLM per skill on a held-out mixture.
    EvalVlm(eval_vlm::EvalVlmArgs),
    /// Can the vision tower tell which object is where? A head learns to name each patch's
    /// object on a mixture's frames, scored on held-out ones.
    ProbeVision(probe_vision::ProbeVisionArgs),
    /// Write a checkpoint in another project's layout (lerobot's `PI0Policy`).
    #[command(subcommand)]
    Export(export::ExportCommand),
    /// Inspect LeRobot datasets.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Compare the Rust π0 with lerobot's golden tensors (exit status 1 beyond 1e-4).
    ReferenceCheck(reference_check::ReferenceCheckArgs),
    /// Benchmarks (never timed tests).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

/// A token or key from its flag or environment variable: absent is none, empty is an error (an
/// unset-looking variable must not silently turn authentication off).
fn secret(source: &str, value: Option<String>) -> anyhow::Result<Option<String>> {
    match value {
        Some(v) if v.trim().is_empty() => anyhow::bail!(
            "{source} is empty: give a non-empty secret, or unset it to serve without one"
        ),
        v => Ok(v),
    }
}

pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    low_level::device::set_portable(cli.portable_ops);
    low_level::device::set_default(low_level::device::parse(&cli.device)?)?;
    match cli.command {
        Command::Sim(c) => sim::run(c),
        Command::Run(a) => run::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Worker(a) => worker::run(a),
        Command::ServePolicy(a) => serve_policy::run(a),
        Command::Checkpoint(c) => checkpoint::run(c),
        Command::Train(a) => train::run(a),
        Command::TrainPlanner(a) => train_planner::run(a),
        Command::EvalActions(a) => eval_actions::run(a),
        Command::Infer(a) => infer::run(a),
        Command::EvalPlanner(a) => eval_planner::run(a),
        Command::ServePlanner(a) => serve_planner::run(a),
        Command::Console(a) => console::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Bench(c) => bench::run(c),
        Command::Collect(a) => collect::run(a),
        Command::Dagger(a) => dagger::run(a),
        Command::ReferenceCheck(a) => reference_check::run(a),
        Command::Dataset(c) => dataset::run(c),
        Command::Mixture(a) => mixture::run(a),
        Command::PretrainVlm(a) => pretrain_vlm::run(a),
        Command::EvalVlm(a) => eval_vlm::run(a),
        Command::ProbeVision(a) => probe_vision::run(a),
        Command::Export(c) => export::run(c),
    }
}
