//! High-level policies: what to tell the low-level policy next. One command source per condition
//! of the paper's language-following experiment:
//!
//! - `flat`: the task prompt itself, every time;
//! - `human`: commands typed by a person, from a queue (in automated runs the oracle plays the
//!   expert human);
//! - `hl`: a high-level planner: the in-house VLM ([`vlm`]), any OpenAI-compatible served VLM
//!   ([`openai`]), or, for checks of the pipeline, the oracle standing in (and saying so in its
//!   name; it is never presented as a VLM).
//!
//! The planner knows nothing of the simulator: the episode loop hands a source the task, the
//! images and the commands issued so far ([`PlanContext`]); only the oracle is handed the
//! privileged next command ([`Privileged`]), and [`Source`] keeps the two apart by type.
//! `server` puts the VLM planner behind OpenAI's chat-completions shape.

pub mod openai;
pub mod server;
pub mod vlm;

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};

use low_level::Image;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Vlm(#[from] vlm::VlmError),
    #[error("{0}")]
    Backend(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// A command issued in this episode, and how long it ran (the one in force: so far).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Issued {
    pub text: String,
    pub seconds: f64,
    /// The episode called it finished: its progress judge (from the cameras under `--progress
    /// vlm`), or the low level reporting it done; `false` for one that stalled, was replaced,
    /// or is still in force unjudged.
    #[serde(default)]
    pub finished: bool,
}

/// What a command source is shown at a decision point: what a robot observes, and nothing of
/// the world's state. There is no object list, no scene vocabulary and no predicate verdict
/// here; the oracle, the one source that reads the world, is shown [`Privileged`] instead and
/// never this (see [`Source`]).
#[derive(Debug, Clone, Default)]
pub struct PlanContext {
    /// The whole-task prompt ("bus the table").
    pub task_prompt: String,
    /// The commands issued so far, oldest first; the last is the one in force, if any.
    /// Sources are asked when the command in force is called finished, when it stalls, and on
    /// a period.
    pub issued: Vec<Issued>,
    /// Camera images by name, for sources that look (the policy's image type).
    pub images: BTreeMap<String, Image>,
}

impl PlanContext {
    /// The command in force.
    pub fn current(&self) -> Option<&str> {
        self.issued.last().map(|c| c.text.as_str())
    }

    /// The progress judge calls the command in force finished.
    pub fn current_finished(&self) -> bool {
        self.issued.last().is_some_and(|c| c.finished)
    }
}

/// What the privileged oracle reads: the next correct command from the world's state, `None`
/// once the task is done.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Privileged {
    pub next: Option<String>,
}

/// The world's command grammar, as the orchestrator gives it from the simulator: every object
/// name and every destination phrase. A source that looks answers within it, never within a
/// scene's commands, which would tell it what the scene holds.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Grammar {
    /// `red cup`, ...
    pub objects: Vec<String>,
    /// `in the dish bin`, `to the left of the mat`, ...
    pub destinations: Vec<String>,
}

/// How a pick command begins (`pick up the red cup`).
pub const PICK: &str = "pick up the ";
/// How a place command begins (`put the red cup in the dish bin`).
pub const PLACE: &str = "put the ";

impl Grammar {
    /// Every command: a pick of each object and a place of it at each destination.
    pub fn commands(&self) -> Vec<String> {
        let mut v = Vec::with_capacity(self.objects.len() * (1 + self.destinations.len()));
        for o in &self.objects {
            v.push(format!("{PICK}{o}"));
            v.extend(self.destinations.iter().map(|d| format!("{PLACE}{o} {d}")));
        }
        v
    }

    /// What `command` does, by the object it names; `None` for text outside the grammar.
    pub fn step<'c>(&self, command: &'c str) -> Option<Step<'c>> {
        if command == vlm::text::DONE {
            return Some(Step::Done);
        }
        if let Some(o) = command.strip_prefix(PICK) {
            return self.objects.iter().any(|x| x == o).then_some(Step::Pick(o));
        }
        let rest = command.strip_prefix(PLACE)?;
        self.objects.iter().find_map(|o| {
            let d = rest.strip_prefix(o.as_str())?.strip_prefix(' ')?;
            self.destinations
                .iter()
                .any(|x| x == d)
                .then(|| Step::Place(&rest[..o.len()]))
        })
    }
}

/// A command of the [`Grammar`], by what it does and to which object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step<'a> {
    Pick(&'a str),
    Place(&'a str),
    Done,
}

/// What a source answers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Proposal {
    /// Carry out this command (equal to the current one: keep going).
    Command(String),
    /// Nothing new yet (a person has not typed anything): keep the current command.
    Wait,
    /// The source considers the task finished.
    Done,
}

/// A source of low-level commands that decides from observations, asked when the current
/// command ends, stalls, or on a period.
pub trait CommandSource: Send {
    /// Recorded as each command's source ("flat", "human", "oracle", ...).
    fn name(&self) -> &str;
    /// The size (square) of the camera images this source looks at; `None`: it does not look.
    fn image_size(&self) -> Option<u32> {
        None
    }
    /// The cameras it looks at, by name; `None`: whichever the episode observes by default.
    fn cameras(&self) -> Option<Vec<String>> {
        None
    }
    /// Chunks after which the source is asked again while a command runs (Hi Robot's fixed
    /// period; 0: only when a command ends).
    fn replan_chunks(&self) -> usize {
        0
    }
    fn propose(&mut self, ctx: &PlanContext) -> Result<Proposal>;
}

/// The re-planning period of the looking planners: 10 chunks of 16 actions, 8 s at 20 Hz.
pub const PLANNER_REPLAN_CHUNKS: usize = 10;

/// `flat`: the task prompt, every time.
#[derive(Debug, Default)]
pub struct Flat;

impl CommandSource for Flat {
    fn name(&self) -> &str {
        "flat"
    }
    fn propose(&mut self, ctx: &PlanContext) -> Result<Proposal> {
        Ok(Proposal::Command(ctx.task_prompt.clone()))
    }
}

/// The privileged oracle: the next correct command. Labelled by role, so that reports tell an
/// oracle playing the human or the planner from the real thing.
#[derive(Debug)]
pub struct Oracle {
    label: String,
}

impl Oracle {
    /// The oracle in the `human` condition of automated runs.
    pub fn as_human() -> Oracle {
        Oracle {
            label: "oracle (expert human)".into(),
        }
    }

    /// The oracle standing in for the high-level planner, for checks of the pipeline.
    pub fn as_planner_standin() -> Oracle {
        Oracle {
            label: "oracle (planner stand-in, not a VLM)".into(),
        }
    }

    pub fn name(&self) -> &str {
        &self.label
    }

    pub fn propose(&mut self, world: &Privileged) -> Proposal {
        match &world.next {
            Some(c) => Proposal::Command(c.clone()),
            None => Proposal::Done,
        }
    }
}

/// The command source of an episode. The split is the guarantee that nothing which looks is
/// handed the world's state: only the `Oracle` arm is ever given [`Privileged`].
pub enum Source {
    Observing(Box<dyn CommandSource>),
    Oracle(Oracle),
}

impl Source {
    pub fn name(&self) -> &str {
        match self {
            Source::Observing(s) => s.name(),
            Source::Oracle(o) => o.name(),
        }
    }

    pub fn image_size(&self) -> Option<u32> {
        match self {
            Source::Observing(s) => s.image_size(),
            Source::Oracle(_) => None,
        }
    }

    pub fn cameras(&self) -> Option<Vec<String>> {
        match self {
            Source::Observing(s) => s.cameras(),
            Source::Oracle(_) => None,
        }
    }

    pub fn replan_chunks(&self) -> usize {
        match self {
            Source::Observing(s) => s.replan_chunks(),
            Source::Oracle(_) => 0,
        }
    }

    /// Whether this source reads the world's state (reports say so).
    pub fn is_privileged(&self) -> bool {
        matches!(self, Source::Oracle(_))
    }
}

impl From<Oracle> for Source {
    fn from(o: Oracle) -> Source {
        Source::Oracle(o)
    }
}

impl From<Box<dyn CommandSource>> for Source {
    fn from(s: Box<dyn CommandSource>) -> Source {
        Source::Observing(s)
    }
}

impl<S: CommandSource + 'static> From<S> for Source {
    fn from(s: S) -> Source {
        Source::Observing(Box::new(s))
    }
}

/// A person's commands, pushed from a console or an HTTP request while the episode runs.
#[derive(Debug, Clone, Default)]
pub struct HumanQueue {
    inner: Arc<Mutex<VecDeque<String>>>,
}

impl HumanQueue {
    pub fn new() -> HumanQueue {
        HumanQueue::default()
    }

    /// Queues a command; the episode takes it at its next decision point.
    pub fn push(&self, text: impl Into<String>) {
        self.lock().push_back(text.into());
    }

    pub fn pending(&self) -> usize {
        self.lock().len()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<String>> {
        // A poisoned queue still holds valid strings; keep serving them.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// `human` with a person typing: the oldest queued command, or wait.
#[derive(Debug)]
pub struct Human {
    queue: HumanQueue,
}

impl Human {
    pub fn new(queue: HumanQueue) -> Human {
        Human { queue }
    }
}

impl CommandSource for Human {
    fn name(&self) -> &str {
        "human"
    }
    fn propose(&mut self, _ctx: &PlanContext) -> Result<Proposal> {
        Ok(match self.queue.lock().pop_front() {
            Some(c) => Proposal::Command(c),
            None => Proposal::Wait,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx() -> PlanContext {
        PlanContext {
            task_prompt: "bus the table".into(),
            ..Default::default()
        }
    }

    #[test]
    fn flat_always_gives_the_task_prompt() {
        let mut f = Flat;
        assert_eq!(
            f.propose(&ctx()).unwrap(),
            Proposal::Command("bus the table".into())
        );
    }

    #[test]
    fn oracle_relays_the_privileged_command_and_says_what_it_is() {
        let mut o = Oracle::as_planner_standin();
        assert!(o.name().contains("not a VLM"));
        let next = |c: Option<&str>| Privileged {
            next: c.map(str::to_string),
        };
        assert_eq!(
            o.propose(&next(Some("pick up the red cup"))),
            Proposal::Command("pick up the red cup".into())
        );
        assert_eq!(o.propose(&next(None)), Proposal::Done);
        assert!(Source::from(o).is_privileged());
        assert!(!Source::from(Flat).is_privileged());
    }

    #[test]
    fn human_serves_queued_commands_in_order_then_waits() {
        let q = HumanQueue::new();
        let mut h = Human::new(q.clone());
        assert_eq!(h.propose(&ctx()).unwrap(), Proposal::Wait);
        q.push("pick up the red cup");
        q.push("put the red cup in the dish bin");
        assert_eq!(q.pending(), 2);
        assert_eq!(
            h.propose(&ctx()).unwrap(),
            Proposal::Command("pick up the red cup".into())
        );
        assert_eq!(
            h.propose(&ctx()).unwrap(),
            Proposal::Command("put the red cup in the dish bin".into())
        );
        assert_eq!(h.propose(&ctx()).unwrap(), Proposal::Wait);
    }
}
