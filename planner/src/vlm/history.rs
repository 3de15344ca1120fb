//! What the planner's own history says, and which answers it leaves open. The planner's prompt
//! holds the commands it issued and how long each ran; its decoding is held, besides, by
//! whether the episode called each finished ([`Issued::finished`]).

use super::scene_reader::SceneReading;
use crate::{Grammar, Issued, Step};

/// A pick in force this long, unfinished, has failed: every pick of the training mixtures took
/// 2.35 to 9.75 s (median 2.7 s), and an episode asks again once a command has stalled for 10
/// s. A planner that decides the same from the same frames would otherwise name the object it
/// cannot find for the rest of the episode; it names another, or none.
pub const GIVEN_UP_S: f64 = 10.0;

/// The objects the planner's commands picked, gave up and put away.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct History<'a> {
    /// Picks that ran [`GIVEN_UP_S`] or longer unfinished.
    pub given_up: Vec<&'a str>,
    /// Objects a place command finished with: they are where they go, so picking one again
    /// would take it back out (a reader still sees an object in a bin or beside a mat).
    pub put_away: Vec<&'a str>,
    /// The object of a pick judged finished, while the commands since are places of it not yet
    /// finished nor given up (one in force when the re-plan period asks): the next command
    /// places it.
    pub holding: Option<&'a str>,
}

impl<'a> History<'a> {
    pub fn read(issued: &'a [Issued], grammar: &Grammar) -> History<'a> {
        let mut h = History::default();
        for c in issued {
            match grammar.step(&c.text) {
                Some(Step::Pick(o)) if !c.finished && c.seconds >= GIVEN_UP_S => h.given_up.push(o),
                Some(Step::Place(o)) if c.finished => h.put_away.push(o),
                _ => {}
            }
        }
        // Back from the command in force, over places of the object that are still going.
        let mut placing = Vec::new();
        for c in issued.iter().rev() {
            match grammar.step(&c.text) {
                Some(Step::Place(o)) if !c.finished && c.seconds < GIVEN_UP_S => placing.push(o),
                Some(Step::Pick(o)) if c.finished && placing.iter().all(|p| *p == o) => {
                    h.holding = Some(o);
                    break;
                }
                _ => break,
            }
        }
        h
    }

    /// Whether `step` may come next: after a finished pick, a place of that object; else a pick
    /// of an object neither given up nor put away, or `done`, or a place (a place judged
    /// finished too early is given again, and the expert picks an object it does not hold
    /// first). With a scene `reading`, picks name what it reads, and what it is
    /// [`sure`](SceneReading::sure) of while it is sure of one; an object put away only when sure
    /// (a reader still half-sees one in a bin); and the task is not done while a pick is open.
    pub fn allows(&self, step: Step, reading: Option<&SceneReading>) -> bool {
        let Some(r) = reading else {
            let open = |o: &str| !self.given_up.contains(&o) && !self.put_away.contains(&o);
            return match (step, self.holding) {
                (Step::Place(o), Some(held)) => o == held,
                (_, Some(_)) => false,
                (Step::Pick(o), None) => open(o),
                (Step::Place(_) | Step::Done, None) => true,
            };
        };
        let has = |names: &[String], o: &str| names.iter().any(|x| x == o);
        let open = |o: &str| {
            !self.given_up.contains(&o)
                && has(&r.seen, o)
                && (!self.put_away.contains(&o) || has(&r.sure, o))
        };
        let sure_open = r.sure.iter().any(|o| open(o));
        match (step, self.holding) {
            (Step::Place(o), Some(held)) => o == held,
            (_, Some(_)) => false,
            (Step::Place(_), None) => true,
            (Step::Pick(o), None) => open(o) && (!sure_open || has(&r.sure, o)),
            (Step::Done, None) => !r.seen.iter().any(|o| open(o)),
        }
    }
}
