//! What the arm did during one commanded segment, read from the world's privileged state at
//! every tick: how close it came to the object the command names, whether it grasped anything,
//! the right thing, lifted it, dropped it. It is for scoring only, never shown to a policy. A
//! checkpoint that grasps more often but not yet correctly shows it here before its success
//! rates move.

use serde::Serialize;
use sim::{Command, Outcome, TaskState};

use crate::episode::EndedBy;

/// Within this distance (grasp point to the object's centre) the arm counts as having reached
/// the object: about the gripper's open span.
pub const APPROACH_M: f64 = 0.05;
/// A held object raised this far above where the command found it counts as lifted (the
/// predicates' own threshold).
pub const LIFT_M: f64 = 0.03;

/// The facts of one segment about the object its command names.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Motion {
    /// The closest the grasp point came to the named object, in metres.
    pub closest_m: f64,
    /// Within [`APPROACH_M`] of it at some tick.
    pub approached: bool,
    /// The gripper held some object at some tick.
    pub grasped_any: bool,
    /// It held the named object.
    pub grasped_named: bool,
    /// The named object, held, rose [`LIFT_M`] above where the command found it.
    pub lifted: bool,
    /// The named object was held and then let go, and the command was not carried out.
    pub dropped: bool,
}

/// Follows one command's segment tick by tick.
#[derive(Debug, Clone)]
pub struct MotionTracker {
    object: String,
    start_z: f64,
    motion: Motion,
    released: bool,
}

impl MotionTracker {
    /// For a command of the task (the flat condition's whole-task prompt names no object, so
    /// it gets none), from the state the command found.
    pub fn new(cmd: &Command, start: &TaskState) -> Option<MotionTracker> {
        let object = start.object(cmd.object())?;
        let mut t = MotionTracker {
            object: object.name.clone(),
            start_z: object.pos[2],
            motion: Motion {
                closest_m: f64::INFINITY,
                approached: false,
                grasped_any: false,
                grasped_named: false,
                lifted: false,
                dropped: false,
            },
            released: false,
        };
        t.observe(start);
        Some(t)
    }

    /// One tick's state.
    pub fn observe(&mut self, s: &TaskState) {
        let Some(o) = s.object(&self.object) else {
            return;
        };
        let m = &mut self.motion;
        let d = (0..3)
            .map(|i| (s.gripper_pos[i] - o.pos[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        m.closest_m = m.closest_m.min(d);
        m.approached |= d <= APPROACH_M;
        m.grasped_any |= s.held().is_some();
        if o.held {
            m.grasped_named = true;
            m.lifted |= o.pos[2] - self.start_z >= LIFT_M;
        } else if m.grasped_named {
            self.released = true;
        }
    }

    /// The segment's facts, given how its command was judged.
    pub fn finish(mut self, outcome: Option<&Outcome>) -> Motion {
        self.motion.dropped = self.released && outcome != Some(&Outcome::Done);
        self.motion
    }
}

/// Counts over commanded segments, summed over episodes: the rates `pi0 eval` reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct SegmentCounts {
    /// Segments whose command names an object (all but the flat condition's).
    pub segments: usize,
    /// Pick commands, and those that reached, grasped and lifted (a place command starts with
    /// its object in the gripper, so these are counted over picks).
    pub picks: usize,
    pub approached: usize,
    pub grasped_any: usize,
    pub grasped_named: usize,
    pub lifted: usize,
    pub dropped: usize,
    /// Place commands, and those whose object ended at the named destination.
    pub places: usize,
    pub placed_right: usize,
    /// Place commands whose object went to another destination.
    pub placed_wrong: usize,
    /// Segments that ran out of time (stalled, or the episode's end) without being done.
    pub timed_out: usize,
}

impl SegmentCounts {
    /// Adds one segment.
    pub fn add(&mut self, m: &Motion, cmd: &Command, outcome: Option<&Outcome>, ended: EndedBy) {
        self.segments += 1;
        self.dropped += m.dropped as usize;
        if matches!(cmd, Command::Pick { .. }) {
            self.picks += 1;
            self.approached += m.approached as usize;
            self.grasped_any += m.grasped_any as usize;
            self.grasped_named += m.grasped_named as usize;
            self.lifted += m.lifted as usize;
        } else {
            self.places += 1;
            self.placed_right += (outcome == Some(&Outcome::Done)) as usize;
            self.placed_wrong += matches!(outcome, Some(Outcome::WrongDestination { .. })) as usize;
        }
        let out_of_time = matches!(ended, EndedBy::Stalled | EndedBy::EpisodeEnd);
        self.timed_out += (out_of_time && outcome != Some(&Outcome::Done)) as usize;
    }

    pub fn merge(&mut self, o: &SegmentCounts) {
        self.segments += o.segments;
        self.picks += o.picks;
        self.approached += o.approached;
        self.grasped_any += o.grasped_any;
        self.grasped_named += o.grasped_named;
        self.lifted += o.lifted;
        self.dropped += o.dropped;
        self.places += o.places;
        self.placed_right += o.placed_right;
        self.placed_wrong += o.placed_wrong;
        self.timed_out += o.timed_out;
    }
}
