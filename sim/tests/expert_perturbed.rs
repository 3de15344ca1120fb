//! The expert from states no demonstration starts in (what DAgger asks it to label): each kind
//! of perturbed start, on layouts of every task, at the rates `pi0 bench expert --perturbed`
//! documents in the README.

use sim::expert::perturbed::{evaluate_perturbed, Perturbation};
use sim::TaskKind;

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
