//! The planner's offline accuracy: on held-out frames, how often its command equals the
//! oracle's, at the decision points (where a command has just ended, which is when an episode
//! asks) and on every k-th frame, per task, with a summary of the misses. The frames come from
//! a held-out mixture (`pi0 mixture`: the oracle's command from each frame's state, layouts in
//! the house order and in random ones) or from demonstration datasets (the segment's command).
//! With the cameras blanked the same frames tell how much of the answer the images carry.

use std::collections::BTreeMap;

use serde::Serialize;

use super::data::PlannerData;
use super::mixture::MixtureData;
use super::text::DONE;
use super::{Result, VlmPlanner};
use crate::{Issued, PICK, PLACE};

/// One question: a frame, the prompt's parts and the oracle's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    /// Which of the evaluated data sets the frame is in.
    pub set: usize,
    pub frame: usize,
    pub task: String,
    pub issued: Vec<Issued>,
    pub target: String,
    pub decision: bool,
    /// The scene's objects, where the data knows them (a mixture's facts): an answer naming
    /// another object is counted as such.
    pub scene: Vec<String>,
    /// The objects still to put away (on the table and not held), where the data knows them:
    /// any of them is a pick a planner that looks could defend, whatever order the oracle keeps.
    pub left: Vec<String>,
}

/// The cases of a mixture: every frame's `next` question.
pub fn mixture_cases(data: &MixtureData, set: usize) -> Vec<Case> {
    data.facts
        .iter()
        .map(|f| Case {
            set,
            frame: f.frame,
            task: f.task.clone(),
            issued: f.issued.clone(),
            target: f.next.clone(),
            decision: f.decision,
            scene: f.objects.iter().map(|o| o.name.clone()).collect(),
            left: f
                .objects
                .iter()
                .filter(|o| f.is_to_put_away(o))
                .map(|o| o.name.clone())
                .collect(),
        })
        .collect()
}

/// The cases of demonstration datasets (open them with no validation split), the `k`-th
/// dataset as set `first + k`.
pub fn demonstration_cases(data: &PlannerData, first: usize) -> Vec<Case> {
    data.train
        .iter()
        .map(|e| Case {
            set: first + e.dataset,
            frame: e.frame,
            task: e.task.clone(),
            issued: e.issued.clone(),
            target: e.target.clone(),
            decision: e.decision,
            scene: Vec::new(),
            left: Vec::new(),
        })
        .collect()
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Tally {
    pub n: usize,
    pub correct: usize,
}

impl Tally {
    pub fn rate(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            self.correct as f64 / self.n as f64
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct TaskAccuracy {
    pub task: String,
    pub decisions: Tally,
    /// The decision points by the step the oracle takes there (`pick`, `place`, `done`): a
    /// place's object is the one just picked, which the prompt's history names, while a pick's
    /// must be found in the images.
    pub decisions_by_step: BTreeMap<String, Tally>,
    /// At the decision points where the oracle picks and the data knows what is left: the
    /// planner's picks that name an object still to put away, the oracle's or another.
    pub picks_of_an_object_left: Tally,
    /// The decision points where the planner's command carries the task on: the oracle's, or
    /// where the oracle picks, a pick of any object still to put away (which the oracle keeps
    /// in its own order, the house's or a random one).
    pub decisions_valid: Tally,
    pub frames: Tally,
    /// Misses by kind (wrong object, object not in the scene, wrong destination, pick/place
    /// confusion, early done, missed done, not a command).
    pub miss_kinds: BTreeMap<String, usize>,
    /// The most frequent (expected, answered) pairs.
    pub top_misses: Vec<(String, String, usize)>,
}

/// How the planner is asked in an evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Asking {
    /// Decoding held to the planner's grammar (as in an episode); otherwise free.
    pub constrained: bool,
    /// Every camera blank.
    pub masked: bool,
}

/// What kind of miss answering `got` for `want` is.
pub fn miss_kind(want: &str, got: &str) -> &'static str {
    let split = |s: &str| -> Option<(&'static str, String, String)> {
        if let Some(o) = s.strip_prefix(PICK) {
            return Some(("pick", o.to_string(), String::new()));
        }
        let rest = s.strip_prefix(PLACE)?;
        for sep in [
            " in the ",
            " on the ",
            " left of the ",
            " right of the ",
            " behind the ",
        ] {
            if let Some((o, d)) = rest.split_once(sep) {
                return Some(("place", o.to_string(), format!("{sep}{d}")));
            }
        }
        None
    };
    match (want, got) {
        (DONE, DONE) => "none",
        (_, DONE) => "early done",
        (DONE, _) => "missed done",
        _ => match (split(want), split(got)) {
            (_, None) => "not a command",
            (Some(w), Some(g)) if w.0 != g.0 => "pick/place confusion",
            (Some(w), Some(g)) if w.1 != g.1 => "wrong object",
            (Some(_), Some(_)) => "wrong destination",
            (None, Some(_)) => "other",
        },
    }
}

/// The step a command takes: `pick`, `place`, `done`, or `other`.
pub fn step_of(command: &str) -> &'static str {
    if command == DONE {
        "done"
    } else if command.starts_with(PICK) {
        "pick"
    } else if command.starts_with(PLACE) {
        "place"
    } else {
        "other"
    }
}

/// The object a command names.
fn named_object(command: &str) -> Option<&str> {
    if let Some(o) = command.strip_prefix(PICK) {
        return Some(o);
    }
    let rest = command.strip_prefix(PLACE)?;
    [" in the ", " on the ", " to the ", " behind the "]
        .iter()
        .filter_map(|sep| rest.split_once(sep).map(|(o, _)| o))
        .min_by_key(|o| o.len())
}

/// Scores `planner` on `cases`, sampled every `every` frames (decision points always count);
/// `images` gives a case's camera images by name.
pub fn evaluate(
    planner: &VlmPlanner,
    cases: &[Case],
    every: usize,
    asking: Asking,
    images: impl Fn(&Case) -> Result<BTreeMap<String, low_level::Image>>,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<TaskAccuracy>> {
    let every = every.max(1);
    let picked: Vec<&Case> = cases
        .iter()
        .enumerate()
        .filter(|(i, c)| c.decision || i % every == 0)
        .map(|(_, c)| c)
        .collect();
    // Per task: the tallies, and how often each (expected, answered) miss came.
    type Misses = BTreeMap<(String, String), usize>;
    let mut by_task: BTreeMap<String, (TaskAccuracy, Misses)> = BTreeMap::new();
    for (k, case) in picked.iter().enumerate() {
        let imgs = if asking.masked {
            BTreeMap::new()
        } else {
            images(case)?
        };
        let got = if asking.constrained {
            planner.next_command(&case.task, &case.issued, &imgs)?
        } else {
            planner.next_command_free(&case.task, &case.issued, &imgs)?
        };
        let ok = got == case.target;
        let (acc, pairs) = by_task.entry(case.task.clone()).or_insert_with(|| {
            (
                TaskAccuracy {
                    task: case.task.clone(),
                    decisions: Tally::default(),
                    decisions_by_step: BTreeMap::new(),
                    picks_of_an_object_left: Tally::default(),
                    decisions_valid: Tally::default(),
                    frames: Tally::default(),
                    miss_kinds: BTreeMap::new(),
                    top_misses: Vec::new(),
                },
                BTreeMap::new(),
            )
        });
        if case.decision {
            let t = acc
                .decisions_by_step
                .entry(step_of(&case.target).to_string())
                .or_default();
            t.n += 1;
            t.correct += ok as usize;
            let of_an_object_left = got
                .strip_prefix(PICK)
                .is_some_and(|o| case.left.iter().any(|l| l == o));
            let picks = step_of(&case.target) == "pick";
            if picks && !case.left.is_empty() {
                let t = &mut acc.picks_of_an_object_left;
                t.n += 1;
                t.correct += of_an_object_left as usize;
            }
            acc.decisions_valid.n += 1;
            acc.decisions_valid.correct += (ok || (picks && of_an_object_left)) as usize;
        }
        for tally in [
            Some(&mut acc.frames),
            case.decision.then_some(&mut acc.decisions),
        ]
        .into_iter()
        .flatten()
        {
            tally.n += 1;
            tally.correct += ok as usize;
        }
        if !ok {
            let foreign = named_object(&got)
                .is_some_and(|o| !case.scene.is_empty() && !case.scene.iter().any(|s| s == o));
            let kind = if foreign {
                "object not in the scene"
            } else {
                miss_kind(&case.target, &got)
            };
            *acc.miss_kinds.entry(kind.to_string()).or_default() += 1;
            *pairs.entry((case.target.clone(), got)).or_default() += 1;
        }
        progress(k + 1, picked.len());
    }
    Ok(by_task
        .into_values()
        .map(|(mut acc, pairs)| {
            let mut v: Vec<(String, String, usize)> =
                pairs.into_iter().map(|((w, g), n)| (w, g, n)).collect();
            v.sort_by_key(|m| std::cmp::Reverse(m.2));
            v.truncate(8);
            acc.top_misses = v;
            acc
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn misses_are_named() {
        let k = miss_kind;
        assert_eq!(k("pick up the red cup", "done"), "early done");
        assert_eq!(k("done", "pick up the red cup"), "missed done");
        assert_eq!(
            k("pick up the red cup", "pick up the blue cup"),
            "wrong object"
        );
        assert_eq!(
            k(
                "put the red cup in the dish bin",
                "put the red cup in the trash bin"
            ),
            "wrong destination"
        );
        assert_eq!(
            k("put the red cup in the dish bin", "pick up the red cup"),
            "pick/place confusion"
        );
        assert_eq!(k("pick up the red cup", "the the"), "not a command");
        assert_eq!(
            named_object("put the red cup to the left of the mat"),
            Some("red cup")
        );
        assert_eq!(
            named_object("pick up the blue chip bag"),
            Some("blue chip bag")
        );
        assert_eq!(named_object("done"), None);
        assert_eq!(step_of("pick up the blue chip bag"), "pick");
        assert_eq!(step_of("put the red cup to the left of the mat"), "place");
        assert_eq!(step_of("done"), "done");
        assert_eq!(step_of("wave"), "other");
    }
}
