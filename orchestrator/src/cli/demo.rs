//! `pi0 demo`: the main job until the agent lands. Builds a task scene, rolls the arm through a
//! short scripted motion (pan out and back, open and close the gripper), and writes camera frames.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use sim::World;

#[derive(Debug, Args)]
pub struct DemoArgs {
    #[arg(long, default_value = "bussing")]
    task: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Control ticks at 20 Hz.
    #[arg(long, default_value_t = 60)]
    ticks: u64,
    /// Write camera frames every this many ticks.
    #[arg(long, default_value_t = 10)]
    every: u64,
    #[arg(long, default_value_t = 224)]
    size: u32,
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
}

pub fn run(a: DemoArgs) -> anyhow::Result<ExitCode> {
    let mut world = World::new(&a.task, a.seed)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    println!(
        "task {:?} (seed {}): {:?}",
        world.task().name(),
        a.seed,
        world.prompt()
    );
    for o in &world.layout().objects {
        println!("  {:<18} -> {}", o.name, o.goal.phrase());
    }
    let home = world.state();
    let mut written = 0;
    for tick in 0..=a.ticks {
        if tick % a.every == 0 || tick == a.ticks {
            for (camera, image) in world.observe(a.size, a.size)?.images {
                image.save_png(&a.out.join(format!("{tick:04}_{camera}.png")))?;
                written += 1;
            }
        }
        if tick == a.ticks {
            break;
        }
        // One smooth out-and-back sweep: pan 0.5 rad, dip the shoulder, close then open.
        let phase = (tick as f32 / a.ticks as f32 * std::f32::consts::TAU).sin();
        let mut action = home;
        action[0] += 0.5 * phase;
        action[1] -= 0.15 * phase.abs();
        action[5] += 0.6 * phase;
        action[6] = phase.abs();
        world.step(&action)?;
    }
    let s = world.state();
    println!(
        "rolled {} ticks ({:.1} s simulated); final joints {:?}, gripper {:.2}",
        a.ticks,
        world.time(),
        &s[..6]
            .iter()
            .map(|v| (v * 1000.0).round() / 1000.0)
            .collect::<Vec<_>>(),
        s[6]
    );
    println!("wrote {written} frames to {}", a.out.display());
    Ok(ExitCode::SUCCESS)
}
