//! The expert started from states no demonstration starts in, as DAgger needs it: a learned
//! policy leaves the arm anywhere, the gripper closed on nothing, the object nudged, or the
//! object lying where a place command expects it in hand, and the expert must carry the command
//! in force out from there. Each start is made by driving the world (or moving an object), then
//! a fresh expert, which knows nothing of how the state came about, takes the command.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{Expert, ExpertStatus};
use crate::error::SimError;
use crate::task::{Command, Outcome, TaskKind};
use crate::world::{World, ACTION_DIM};

/// Ticks a fresh expert gets to carry one command out (its own motions take 150-400).
const BUDGET_TICKS: u64 = 900;

/// A state a learned policy could leave the world in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Perturbation {
    /// The arm driven to a random pose near its working posture (each joint up to 0.4 rad off),
    /// then the task's next pick.
    ArmAnywhere,
    /// The gripper closed on nothing at the start pose, then the next pick.
    GripperClosed,
    /// The object to pick nudged 3-5 cm in a random direction and settled.
    ObjectNudged,
    /// A place command while its object still lies where it was: the expert must pick it first.
    PlaceNotHeld,
    /// The object picked by one expert, the place command taken over by a fresh one.
    PlaceHandedOver,
    /// The object grasped by one expert but not yet lifted, the pick taken over by a fresh one
    /// (which must lift it, not let go to grasp again).
    PickInHand,
}

impl Perturbation {
    pub const ALL: [Perturbation; 6] = [
        Perturbation::ArmAnywhere,
        Perturbation::GripperClosed,
        Perturbation::ObjectNudged,
        Perturbation::PlaceNotHeld,
        Perturbation::PlaceHandedOver,
        Perturbation::PickInHand,
    ];
}

/// How a fresh expert did from one kind of start over seeds.
#[derive(Debug, Clone, Serialize)]
pub struct PerturbedReport {
    pub task: TaskKind,
    pub perturbation: Perturbation,
    pub starts: usize,
    /// Commands whose predicate said done within [`BUDGET_TICKS`].
    pub success: f64,
    pub failures: Vec<String>,
}

/// Steps `action` for `ticks` ticks.
fn hold(world: &mut World, action: &[f32; ACTION_DIM], ticks: usize) -> Result<(), SimError> {
    for _ in 0..ticks {
        world.step(action)?;
    }
    Ok(())
}

/// Puts `world` into the perturbed state and returns the command to carry out from it.
pub fn perturb(world: &mut World, p: Perturbation, seed: u64) -> Result<Command, SimError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9);
    let first = world
        .oracle_next()
        .ok_or_else(|| SimError::Scene("the scene has nothing to do".into()))?;
    let object = first.object().to_string();
    let place = world
        .layout()
        .oracle_plan()
        .into_iter()
        .find(|c| matches!(c, Command::Place { object: o, .. } if *o == object))
        .ok_or_else(|| SimError::Scene(format!("no place command for {object}")))?;
    match p {
        Perturbation::ArmAnywhere => {
            let mut a = world.commanded();
            for q in a.iter_mut().take(6) {
                *q += rng.gen_range(-0.4f32..0.4);
            }
            hold(world, &a, 60)?;
            Ok(first)
        }
        Perturbation::GripperClosed => {
            let mut a = world.commanded();
            a[6] = 1.0;
            hold(world, &a, 30)?;
            Ok(first)
        }
        Perturbation::ObjectNudged => {
            let o = world
                .task_state()
                .object(&object)
                .map(|o| o.pos)
                .ok_or_else(|| SimError::Scene(format!("no object {object}")))?;
            let (angle, r) = (
                rng.gen_range(0.0..std::f64::consts::TAU),
                rng.gen_range(0.03..0.05),
            );
            let pos = [o[0] + r * angle.cos(), o[1] + r * angle.sin(), o[2] + 0.01];
            world.set_object_pose(&object, pos)?;
            let a = world.commanded();
            hold(world, &a, 30)?;
            Ok(first)
        }
        Perturbation::PlaceNotHeld => Ok(place),
        Perturbation::PlaceHandedOver => {
            let mut picker = Expert::new(world);
            picker.set_command(first);
            let mut ticks = 0;
            while let Some(a) = picker.next_action(world) {
                world.step(&a)?;
                ticks += 1;
                if ticks > BUDGET_TICKS {
                    break;
                }
            }
            Ok(place)
        }
        Perturbation::PickInHand => {
            let mut picker = Expert::new(world);
            picker.set_command(first.clone());
            let held = |w: &World| w.task_state().object(&object).is_some_and(|o| o.held);
            let mut ticks = 0;
            while let Some(a) = picker.next_action(world) {
                world.step(&a)?;
                ticks += 1;
                if held(world) || ticks > BUDGET_TICKS {
                    break;
                }
            }
            Ok(first)
        }
    }
}

/// A fresh expert carries `cmd` out from the world as it is; returns its outcome.
pub fn carry_out(world: &mut World, cmd: &Command) -> Result<Outcome, SimError> {
    let start = world.task_state();
    let mut expert = Expert::take_over(world, cmd.clone());
    let until = world.tick() + BUDGET_TICKS;
    while world.tick() < until {
        match expert.next_action(world) {
            Some(a) => world.step(&a)?,
            None => break,
        }
    }
    if let ExpertStatus::Failed(why) = expert.status() {
        tracing::debug!("{cmd}: {why}");
    }
    Ok(world.outcome(cmd, &start))
}

/// The expert's success from each kind of perturbed start on `seeds`.
pub fn evaluate_perturbed(
    task: TaskKind,
    seeds: std::ops::Range<u64>,
    kinds: &[Perturbation],
) -> Result<Vec<PerturbedReport>, SimError> {
    let mut out = Vec::new();
    for &p in kinds {
        let (mut ok, mut n, mut failures) = (0, 0, Vec::new());
        for seed in seeds.clone() {
            let mut world = World::new(task.name(), seed)?;
            let cmd = perturb(&mut world, p, seed)?;
            let outcome = carry_out(&mut world, &cmd)?;
            n += 1;
            if outcome == Outcome::Done {
                ok += 1;
            } else {
                failures.push(format!("seed {seed}: {cmd} -> {outcome:?}"));
            }
        }
        out.push(PerturbedReport {
            task,
            perturbation: p,
            starts: n,
            success: ok as f64 / n.max(1) as f64,
            failures,
        });
    }
    Ok(out)
}
