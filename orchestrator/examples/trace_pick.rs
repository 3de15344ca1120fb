//! Where a policy's gripper goes under the oracle's first command of a scene, chunk by chunk,
//! read from the privileged state: its distance to the commanded object and to the nearest one,
//! the closure and what it holds. It tells "reaches the wrong object" from "reaches none" from
//! "reaches it but misses the grasp", which task scores cannot.
//!
//! `cargo run --release -p orchestrator --example trace_pick -- POLICY TASK SEED CHUNKS`
//! (POLICY as `pi0 run --policy`: `expert`, `pi0:DIR`, `ws://HOST:PORT`).
use orchestrator::models::Models;
use orchestrator::policies::PolicySpec;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    if a.len() != 4 {
        anyhow::bail!("usage: trace_pick POLICY TASK SEED CHUNKS");
    }
    let spec: PolicySpec = a[0].parse().map_err(anyhow::Error::msg)?;
    let mut policy = spec.low_level(&Models::new(), 0)?;
    let mut world = sim::World::new(&a[1], a[2].parse()?)?;
    let chunks: usize = a[3].parse()?;
    let cmd = world
        .oracle_next()
        .ok_or_else(|| anyhow::anyhow!("the scene has nothing to do"))?;
    let text = cmd.to_string();
    println!("{text}");
    let size = policy.image_size();
    for c in 0..chunks {
        let obs = world.observe(size, size)?;
        let actions = policy.chunk(&world, obs, &text, 50, 16)?;
        for act in actions.iter().take(16) {
            world.step(act)?;
        }
        let ts = world.task_state();
        let o = ts
            .object(cmd.object())
            .ok_or_else(|| anyhow::anyhow!("no object {}", cmd.object()))?;
        let g = ts.gripper_pos;
        let dxy = ((g[0] - o.pos[0]).powi(2) + (g[1] - o.pos[1]).powi(2)).sqrt();
        let nearest = ts
            .objects
            .iter()
            .map(|x| {
                (
                    ((g[0] - x.pos[0]).powi(2) + (g[1] - x.pos[1]).powi(2)).sqrt(),
                    &x.name,
                )
            })
            .min_by(|p, q| p.0.total_cmp(&q.0))
            .ok_or_else(|| anyhow::anyhow!("the scene has no objects"))?;
        println!(
            "chunk {c:2}: xy to target {:.3} m, dz {:+.3} m, gripper {:.2}, held {:?}, nearest {} at {:.3} m",
            dxy,
            g[2] - o.pos[2],
            ts.gripper,
            ts.held().map(|h| h.name.clone()),
            nearest.1,
            nearest.0
        );
    }
    Ok(())
}
