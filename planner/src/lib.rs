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
//! The planner knows nothing of the simulator: the episode loop hands it the task, the images,
//! the command history, the scene's objects and the commands it understands, and (for the
//! oracle only) the privileged next command. `server` puts the VLM planner behind OpenAI's
//! chat-completions shape.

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

/// A command that has ended, and whether it was carried out (its predicate said done).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ended {
    pub text: String,
    pub done: bool,
}

/// What the source sees when it is asked for a command.
#[derive(Debug, Clone, Default)]
pub struct PlanContext {
    /// The whole-task prompt ("bus the table").
    pub task_prompt: String,
    /// Commands that have ended in this episode, oldest first (the one in force is `current`).
    pub history: Vec<Ended>,
    /// The command in force, if any, and whether it has just been carried out (its predicate
    /// says done). Sources are asked then, when it stalls, and on a period while it runs.
    pub current: Option<String>,
    pub current_done: bool,
    /// The scene's objects by name ("red cup"), in the layout's order, and every command it
    /// understands (for backends that must answer one of them).
    pub objects: Vec<String>,
    pub vocabulary: Vec<String>,
    /// The command the privileged oracle would give now; `None` when the task is done. Only
    /// oracle sources read it.
    pub oracle_next: Option<String>,
    /// Camera images by name, for sources that look (the policy's image type).
    pub images: BTreeMap<String, Image>,
}

impl PlanContext {
    /// The commands carried out so far, the current one included once it is done (a stalled or
    /// replaced command is not: what it asked for has not happened).
    pub fn finished(&self) -> Vec<String> {
        let mut f: Vec<String> = self
            .history
            .iter()
            .filter(|e| e.done)
            .map(|e| e.text.clone())
            .collect();
        if let (Some(c), true) = (&self.current, self.current_done) {
            f.push(c.clone());
        }
        f
    }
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

/// A source of low-level commands, asked when the current command ends, stalls, or on a period.
pub trait CommandSource: Send {
    /// Recorded as each command's source ("flat", "human", "oracle", ...).
    fn name(&self) -> &str;
    /// The size (square) of the camera images this source looks at; `None`: it does not look.
    fn image_size(&self) -> Option<u32> {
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
}

impl CommandSource for Oracle {
    fn name(&self) -> &str {
        &self.label
    }
    fn propose(&mut self, ctx: &PlanContext) -> Result<Proposal> {
        Ok(match &ctx.oracle_next {
            Some(c) => Proposal::Command(c.clone()),
            None => Proposal::Done,
        })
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

    fn ctx(next: Option<&str>) -> PlanContext {
        PlanContext {
            task_prompt: "bus the table".into(),
            oracle_next: next.map(str::to_string),
            ..Default::default()
        }
    }

    #[test]
    fn flat_always_gives_the_task_prompt() {
        let mut f = Flat;
        assert_eq!(
            f.propose(&ctx(Some("pick up the red cup"))).unwrap(),
            Proposal::Command("bus the table".into())
        );
        assert_eq!(
            f.propose(&ctx(None)).unwrap(),
            Proposal::Command("bus the table".into())
        );
    }

    #[test]
    fn oracle_relays_the_privileged_command_and_says_what_it_is() {
        let mut o = Oracle::as_planner_standin();
        assert!(o.name().contains("not a VLM"));
        assert_eq!(
            o.propose(&ctx(Some("pick up the red cup"))).unwrap(),
            Proposal::Command("pick up the red cup".into())
        );
        assert_eq!(o.propose(&ctx(None)).unwrap(), Proposal::Done);
    }

    #[test]
    fn human_serves_queued_commands_in_order_then_waits() {
        let q = HumanQueue::new();
        let mut h = Human::new(q.clone());
        assert_eq!(h.propose(&ctx(None)).unwrap(), Proposal::Wait);
        q.push("pick up the red cup");
        q.push("put the red cup in the dish bin");
        assert_eq!(q.pending(), 2);
        assert_eq!(
            h.propose(&ctx(None)).unwrap(),
            Proposal::Command("pick up the red cup".into())
        );
        assert_eq!(
            h.propose(&ctx(None)).unwrap(),
            Proposal::Command("put the red cup in the dish bin".into())
        );
        assert_eq!(h.propose(&ctx(None)).unwrap(), Proposal::Wait);
    }
}
