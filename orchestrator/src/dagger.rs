//! DAgger (Ross, Gordon and Bagnell, 2011) with the scripted expert: π0 drives the arm under the
//! `human` condition (the oracle gives each command), the expert's chunk replaces π0's with
//! probability β, and every visited control step is recorded with the chunk the expert would
//! execute from that state ([`sim::expert::Expert::take_over`], then `plan_ahead`). The states
//! are the policy's own, so the data teaches what to do where its errors lead; the labels are
//! the expert's, read from the simulator's privileged state as every label is.
//!
//! One rollout is one episode of a relabelled LeRobot dataset (`expert_chunk`, `source`): see
//! `low_level::lerobot::dataset`. `pi0 dagger` runs the rounds: roll out, aggregate, fine-tune,
//! evaluate.

use std::collections::VecDeque;
use std::time::Instant;

use low_level::lerobot::dataset::{Frame, Relabel, Source};
use rand::{Rng, SeedableRng};
use sim::expert::Expert;
use sim::{Outcome, TaskKind, World};

use crate::policies::{Action, Pi0Policy};

/// Consecutive steps without a label after which a rollout ends: the command's object has left
/// the arm's reach (knocked off the table), and the oracle would name it again and again.
const UNREACHABLE_TICKS: usize = 40;

/// One rollout's settings.
#[derive(Debug, Clone)]
pub struct RolloutConfig {
    pub task: TaskKind,
    /// Layout seed (and the β draws' seed).
    pub seed: u64,
    /// Probability that a chunk is the expert's rather than π0's.
    pub beta: f64,
    /// Control ticks before the episode ends unfinished.
    pub max_steps: u64,
    /// Actions executed from each chunk before the next is asked for (the eval's `--execute`).
    pub n_exec: usize,
    /// Actions per expert label: the model's chunk length.
    pub horizon: usize,
    /// Ticks a command runs before the oracle gives the next (it names the same command again
    /// when that one is still to do), as the `human` condition's stall rule does.
    pub command_ticks: u64,
}

/// A finished rollout: its frames, ready for a relabelled dataset, and what happened.
#[derive(Debug, Clone, Default)]
pub struct Rollout {
    pub frames: Vec<Frame>,
    /// The task's score at the end, 0 to 1.
    pub score: f64,
    /// Commands given, and those the privileged predicate judged done.
    pub commands: usize,
    pub commands_done: usize,
    /// Frames whose action was the expert's, and π0's.
    pub expert_frames: usize,
    pub policy_frames: usize,
    /// Visited steps the expert could not label (an IK target out of reach): not recorded.
    pub unlabelled: usize,
    /// The rollout ended early: the object of the command in force was out of reach.
    pub out_of_reach: bool,
    pub ticks: u64,
    pub policy_s: f64,
    pub wall_s: f64,
}

/// Rolls out one episode of `cfg.task` with π0 (β-mixed with the expert) and labels every
/// visited step.
pub fn rollout(policy: &mut Pi0Policy, cfg: &RolloutConfig) -> anyhow::Result<Rollout> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&cfg.beta),
        "beta must be in [0, 1], not {}",
        cfg.beta
    );
    anyhow::ensure!(
        cfg.n_exec >= 1 && cfg.n_exec <= cfg.horizon,
        "the executed actions per chunk must be 1 to {}, not {}",
        cfg.horizon,
        cfg.n_exec
    );
    let started = Instant::now();
    let mut world = World::new(cfg.task.name(), cfg.seed)?;
    let size = policy.image_size();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xda66_e400);
    let mut out = Rollout::default();
    let mut command = world.oracle_next();
    let (mut start, mut since) = (world.task_state(), 0);
    let mut queue: VecDeque<Action> = VecDeque::new();
    let mut source = Source::Policy;
    let mut unlabelled_run = 0;
    while world.tick() < cfg.max_steps && world.score() < 1.0 {
        let Some(cmd) = command.clone() else { break };
        let outcome = world.outcome(&cmd, &start);
        if outcome == Outcome::Done || world.tick() - since >= cfg.command_ticks {
            out.commands += 1;
            out.commands_done += usize::from(outcome == Outcome::Done);
            command = world.oracle_next();
            (start, since) = (world.task_state(), world.tick());
            queue.clear();
            continue;
        }
        let obs = world.observe_cameras(policy.cameras(), size, size)?;
        let mut expert = Expert::take_over(&world, cmd.clone());
        let label = expert.plan_ahead(&world, cfg.horizon);
        if queue.is_empty() {
            source = if rng.gen_bool(cfg.beta) {
                Source::Expert
            } else {
                Source::Policy
            };
            match source {
                Source::Expert => queue.extend(label.iter().take(cfg.n_exec)),
                Source::Policy => {
                    let t = Instant::now();
                    let text = cmd.to_string();
                    queue.extend(policy.chunk(obs.clone(), &text, cfg.n_exec)?);
                    out.policy_s += t.elapsed().as_secs_f64();
                }
            }
            if queue.is_empty() {
                queue.push_back(world.commanded());
            }
        }
        match label.first() {
            Some(first) => {
                unlabelled_run = 0;
                match source {
                    Source::Expert => out.expert_frames += 1,
                    Source::Policy => out.policy_frames += 1,
                }
                out.frames.push(Frame {
                    images: obs.images.into_iter().map(|(_, i)| i.data).collect(),
                    state: obs.state.to_vec(),
                    action: first.to_vec(),
                    annotation: cmd.to_string(),
                    relabel: Some(Relabel {
                        source,
                        expert_chunk: label.iter().map(|a| a.to_vec()).collect(),
                    }),
                });
            }
            None => {
                tracing::debug!(
                    "tick {}: no label for {cmd}: {:?}",
                    world.tick(),
                    expert.status()
                );
                out.unlabelled += 1;
                unlabelled_run += 1;
                if unlabelled_run >= UNREACHABLE_TICKS {
                    out.out_of_reach = true;
                    break;
                }
            }
        }
        let action = queue.pop_front().expect("the queue was filled above");
        world.step(&action)?;
    }
    if let Some(cmd) = &command {
        // The command in force when the episode ended.
        out.commands += 1;
        out.commands_done += usize::from(world.outcome(cmd, &start) == Outcome::Done);
    }
    out.score = world.score();
    out.ticks = world.tick();
    out.wall_s = started.elapsed().as_secs_f64();
    Ok(out)
}

/// β for round `round` (0-based): `beta0 · decay^round`, the usual geometric schedule.
pub fn beta_schedule(beta0: f64, decay: f64, round: usize) -> f64 {
    (beta0 * decay.powi(round as i32)).clamp(0.0, 1.0)
}
