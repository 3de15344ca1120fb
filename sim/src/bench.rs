//! Throughput of the world (a benchmark, never a timed test): control steps per second with both
//! cameras rendered, physics alone, and the renderer's start time.

use std::time::Instant;

use serde::Serialize;

use crate::error::SimError;
use crate::scene::CAMERAS;
use crate::world::World;

#[derive(Debug, Clone, Serialize)]
pub struct SimBench {
    pub task: String,
    /// Control ticks per second, physics only (25 substeps each).
    pub physics_ticks_per_s: f64,
    /// Physics steps (2 ms) per second.
    pub physics_steps_per_s: f64,
    /// Seconds to build the world (compile the MJCF, settle the objects).
    pub world_build_s: f64,
    /// Seconds to create the offscreen renderer and draw its first frame.
    pub renderer_start_s: f64,
    /// (image size, control ticks per second with both cameras rendered at that size).
    pub ticks_per_s_with_cameras: Vec<(u32, f64)>,
}

/// Runs `ticks` control ticks per measurement on one layout, holding the arm's home pose.
pub fn run(task: &str, seed: u64, ticks: usize, sizes: &[u32]) -> Result<SimBench, SimError> {
    let t0 = Instant::now();
    let mut world = World::new(task, seed)?;
    let world_build_s = t0.elapsed().as_secs_f64();
    let hold = world.state();

    let t0 = Instant::now();
    for _ in 0..ticks {
        world.step(&hold)?;
    }
    let physics = t0.elapsed().as_secs_f64();

    let mut renderer_start_s = f64::NAN;
    let mut with_cameras = Vec::new();
    for &size in sizes {
        let t0 = Instant::now();
        world.render(CAMERAS[0], size, size)?;
        if renderer_start_s.is_nan() {
            renderer_start_s = t0.elapsed().as_secs_f64();
        }
        let t0 = Instant::now();
        for _ in 0..ticks {
            world.step(&hold)?;
            world.observe(size, size)?;
        }
        with_cameras.push((size, ticks as f64 / t0.elapsed().as_secs_f64()));
    }
    Ok(SimBench {
        task: task.to_string(),
        physics_ticks_per_s: ticks as f64 / physics,
        physics_steps_per_s: (ticks * crate::world::SUBSTEPS) as f64 / physics,
        world_build_s,
        renderer_start_s,
        ticks_per_s_with_cameras: with_cameras,
    })
}
