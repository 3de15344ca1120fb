//! `pi0 sim render` and `pi0 sim info`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use sim::{TaskKind, World};

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Write one PNG per camera of a task's start scene.
    Render(RenderArgs),
    /// Print a task's layout, prompt and the oracle's command list.
    Info(InfoArgs),
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    /// bussing, table_setting or grocery_bagging.
    #[arg(long)]
    task: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image width and height in pixels (at most 224).
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// The cameras to render, by name (`base_0_rgb`, `wrist_0_rgb`, `base_1_rgb`); by default
    /// those an observation carries.
    #[arg(long, value_delimiter = ',')]
    cameras: Vec<String>,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, Args)]
pub struct InfoArgs {
    #[arg(long)]
    task: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: SimCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        SimCommand::Render(a) => render(a),
        SimCommand::Info(a) => info(a),
    }
}

fn render(a: RenderArgs) -> anyhow::Result<ExitCode> {
    let mut world = World::new(&a.task, a.seed)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let obs = if a.cameras.is_empty() {
        world.observe(a.size, a.size)?
    } else {
        world.observe_cameras(
            &orchestrator::recording::cameras(&a.cameras)?,
            a.size,
            a.size,
        )?
    };
    for (camera, image) in &obs.images {
        let path = a.out.join(format!("{camera}.png"));
        image.save_png(&path)?;
        println!("{}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn info(a: InfoArgs) -> anyhow::Result<ExitCode> {
    let task: TaskKind = a.task.parse()?;
    let layout = sim::Layout::generate(task, a.seed);
    if a.json {
        let plan: Vec<String> = layout.oracle_plan().iter().map(|c| c.to_string()).collect();
        let v =
            serde_json::json!({"layout": layout, "prompt": layout.prompt(), "oracle_plan": plan});
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("task:   {} (seed {})", task, a.seed);
    println!("prompt: {:?}", layout.prompt());
    println!("receptacles:");
    for r in &layout.receptacles {
        println!(
            "  {:<11} at ({:+.3}, {:+.3})",
            r.kind.name(),
            r.pos[0],
            r.pos[1]
        );
    }
    println!("objects:");
    for o in &layout.objects {
        println!(
            "  {:<18} at ({:+.3}, {:+.3}, {:.3}) yaw {:+.2}  goal: {}",
            o.name,
            o.pos[0],
            o.pos[1],
            o.pos[2],
            o.yaw,
            o.goal.phrase()
        );
    }
    println!("oracle plan:");
    for (i, c) in layout.oracle_plan().iter().enumerate() {
        println!("  {:>2}. {c}", i + 1);
    }
    Ok(ExitCode::SUCCESS)
}
