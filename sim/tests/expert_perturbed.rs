//! The expert from states no demonstration starts in (what DAgger asks it to label): each kind
//! of perturbed start, on layouts of every task, at the rates `pi0 bench expert --perturbed`
//! documents in the README.

use sim::expert::perturbed::{evaluate_perturbed, perturb, Perturbation};
use sim::expert::Expert;
use sim::{Command, Outcome, TaskKind, World};

#[test]
fn a_fresh_expert_carries_commands_out_from_perturbed_states() {
    for task in TaskKind::ALL {
        for r in evaluate_perturbed(task, 0..8, &Perturbation::ALL).unwrap() {
            // Driving the arm to random poses sometimes sweeps the object out of reach (off the
            // table, or against the arm's base); every other start is recovered.
            let floor = match r.perturbation {
                Perturbation::ArmAnywhere => 0.75,
                _ => 1.0,
            };
            assert!(
                r.success >= floor,
                "{task} from {:?}: {:.0}% < {:.0}%: {:?}",
                r.perturbation,
                100.0 * r.success,
                100.0 * floor,
                r.failures
            );
        }
    }
}

/// DAgger's label for a state is a fresh expert's open-loop plan from it
/// ([`Expert::take_over`] then [`Expert::plan_ahead`]). Executing the first 16 actions of each
/// label and labelling again carries the task's first pick and place out from a disturbed start,
/// so the labels lead somewhere from wherever the arm is.
#[test]
fn executing_fresh_labels_carries_commands_out() {
    for task in TaskKind::ALL {
        for seed in 0..2 {
            let mut world = World::new(task.name(), seed).unwrap();
            let pick = perturb(&mut world, Perturbation::GripperClosed, seed).unwrap();
            let place = world
                .layout()
                .oracle_plan()
                .into_iter()
                .find(|c| matches!(c, Command::Place { object, .. } if object == pick.object()))
                .unwrap();
            for cmd in [pick, place] {
                let start = world.task_state();
                let mut ticks = 0;
                while world.outcome(&cmd, &start) != Outcome::Done {
                    let label = Expert::take_over(&world, cmd.clone()).plan_ahead(&world, 50);
                    assert!(
                        !label.is_empty() && label.len() <= 50,
                        "{task} seed {seed}, {cmd}: a label of {} actions at tick {}",
                        label.len(),
                        world.tick()
                    );
                    for a in label.iter().take(16) {
                        world.step(a).unwrap();
                        ticks += 1;
                    }
                    assert!(
                        ticks < 900,
                        "{task} seed {seed}: {cmd} not done in 900 ticks"
                    );
                }
            }
        }
    }
}
