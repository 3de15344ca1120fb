//! `pi0 bench ...`: throughput figures, printed as a table and as JSON.

use std::process::ExitCode;

use clap::{Args, Subcommand};

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Control steps per second (physics + both cameras), physics alone, renderer start time.
    Sim(SimBenchArgs),
}

#[derive(Debug, Args)]
pub struct SimBenchArgs {
    #[arg(long, default_value = "bussing")]
    task: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 200)]
    ticks: usize,
    /// Square image sizes to render both cameras at.
    #[arg(long, value_delimiter = ',', default_values_t = [224u32, 96])]
    sizes: Vec<u32>,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        BenchCommand::Sim(a) => {
            let b = sim::bench::run(&a.task, a.seed, a.ticks, &a.sizes)?;
            println!("task {} ({} ticks per measurement)", b.task, a.ticks);
            println!(
                "  world build (MJCF compile + settle): {:8.3} s",
                b.world_build_s
            );
            println!(
                "  renderer start (context + first frame): {:8.3} s",
                b.renderer_start_s
            );
            println!(
                "  physics only: {:8.1} control ticks/s = {:9.0} physics steps/s ({:.1}x real time)",
                b.physics_ticks_per_s,
                b.physics_steps_per_s,
                b.physics_ticks_per_s / sim::CONTROL_HZ
            );
            for (size, tps) in &b.ticks_per_s_with_cameras {
                println!(
                    "  physics + 2 cameras at {size}x{size}: {tps:8.1} control ticks/s ({:.2}x real time)",
                    tps / sim::CONTROL_HZ
                );
            }
            println!("{}", serde_json::to_string(&b)?);
            Ok(ExitCode::SUCCESS)
        }
    }
}
