//! The planner's offline accuracy: on the frames of held-out episodes, how often its command
//! equals the oracle's (the frame's segment annotation, or `done` after the last segment), at the
//! decision points (where a new command starts, which is when an episode asks) and on every k-th
//! frame, with a summary of the misses.

use std::collections::BTreeMap;

use serde::Serialize;

use super::data::{Example, PlannerData};
use super::text::DONE;
use super::{Result, VlmPlanner};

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
pub struct DatasetAccuracy {
    pub dataset: String,
    pub task: String,
    pub episodes: usize,
    pub decisions: Tally,
    pub frames: Tally,
    /// Misses by kind (wrong object, wrong destination, pick/place confusion, early done,
    /// missed done, not a command).
    pub miss_kinds: BTreeMap<String, usize>,
    /// The most frequent (expected, answered) pairs.
    pub top_misses: Vec<(String, String, usize)>,
}

/// What kind of miss answering `got` for `want` is.
pub fn miss_kind(want: &str, got: &str) -> &'static str {
    let split = |s: &str| -> Option<(&'static str, String, String)> {
        if let Some(o) = s.strip_prefix("pick up the ") {
            return Some(("pick", o.to_string(), String::new()));
        }
        let rest = s.strip_prefix("put the ")?;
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

/// The commands an episode's scene understands, as far as a dataset shows them: a pick of each of
/// its objects, a place of each into every destination the dataset's places name, and `done`.
fn scene_answers(ex: &Example, destinations: &[String]) -> Vec<String> {
    let mut v: Vec<String> = ex
        .objects
        .iter()
        .map(|o| format!("pick up the {o}"))
        .collect();
    for o in &ex.objects {
        for d in destinations {
            v.push(format!("put the {o} {d}"));
        }
    }
    v.push(DONE.to_string());
    v
}

/// Scores `planner` on every dataset of `data` (all of whose examples are read: open it with
/// no validation split); frames are sampled every `every` (decision points always count).
/// `constrained`: decoding held to the scene's commands, as in an episode; otherwise free.
pub fn evaluate(
    planner: &VlmPlanner,
    data: &PlannerData,
    every: usize,
    constrained: bool,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<DatasetAccuracy>> {
    // Destination phrases per dataset ("in the dish bin", "left of the place mat", ...).
    let destinations: Vec<Vec<String>> = data
        .datasets
        .iter()
        .enumerate()
        .map(|(d, _)| {
            let mut v: Vec<String> = data
                .train
                .iter()
                .filter(|e| e.dataset == d)
                .filter_map(|e| {
                    let rest = e.target.strip_prefix("put the ")?;
                    let o = e
                        .objects
                        .iter()
                        .find(|o| rest.starts_with(&format!("{o} ")))?;
                    Some(rest[o.len() + 1..].to_string())
                })
                .collect();
            v.sort();
            v.dedup();
            v
        })
        .collect();
    let every = every.max(1);
    let picked: Vec<&Example> = data
        .train
        .iter()
        .enumerate()
        .filter(|(i, e)| e.decision || i % every == 0)
        .map(|(_, e)| e)
        .collect();
    let mut out: Vec<DatasetAccuracy> = data
        .roots
        .iter()
        .zip(&data.datasets)
        .map(|(root, ds)| DatasetAccuracy {
            dataset: root.display().to_string(),
            task: ds.tasks.first().cloned().unwrap_or_default(),
            episodes: ds.episodes.len(),
            decisions: Tally::default(),
            frames: Tally::default(),
            miss_kinds: BTreeMap::new(),
            top_misses: Vec::new(),
        })
        .collect();
    let mut pairs: Vec<BTreeMap<(String, String), usize>> = vec![BTreeMap::new(); out.len()];
    for (k, ex) in picked.iter().enumerate() {
        let images: BTreeMap<String, low_level::Image> = data
            .images(ex, planner.config())?
            .into_iter()
            .zip(&planner.config().cameras)
            .filter_map(|(img, cam)| Some((cam.clone(), img?)))
            .collect();
        let answers = constrained.then(|| scene_answers(ex, &destinations[ex.dataset]));
        let got = planner.next_command_within(
            &ex.task,
            &ex.objects,
            &ex.finished,
            &images,
            answers.as_deref(),
        )?;
        let ok = got == ex.target;
        let acc = &mut out[ex.dataset];
        let tally = if ex.decision {
            &mut acc.decisions
        } else {
            &mut acc.frames
        };
        tally.n += 1;
        tally.correct += ok as usize;
        if ex.decision {
            // Decision points are frames too.
            acc.frames.n += 1;
            acc.frames.correct += ok as usize;
        }
        if !ok {
            *acc.miss_kinds
                .entry(miss_kind(&ex.target, &got).to_string())
                .or_default() += 1;
            *pairs[ex.dataset]
                .entry((ex.target.clone(), got))
                .or_default() += 1;
        }
        progress(k + 1, picked.len());
    }
    for (acc, p) in out.iter_mut().zip(pairs) {
        let mut v: Vec<(String, String, usize)> =
            p.into_iter().map(|((w, g), n)| (w, g, n)).collect();
        v.sort_by_key(|m| std::cmp::Reverse(m.2));
        v.truncate(8);
        acc.top_misses = v;
    }
    Ok(out)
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
    }
}
