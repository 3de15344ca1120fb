//! One episode: the loop of DESIGN.md's data flow. Every control tick the robot observes; when the
//! action queue is empty the low-level policy gives a chunk for the current command and the first
//! `n_exec` actions are executed open loop (16 of 50 at 20 Hz, as the paper). The command source
//! is asked again when the current command is done, stalled, or the re-plan period is up. Each
//! command records its source, its ticks and the task predicate's outcome.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;

use planner::{CommandSource, Ended, Flat, Human, HumanQueue, Oracle, PlanContext, Proposal};
use serde::{Deserialize, Serialize};
use sim::{Observation, Outcome, TaskState, World};

use crate::policies::{Action, LowLevelPolicy};

/// The paper's three command conditions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// The task prompt alone.
    Flat,
    /// A person's step commands (the oracle plays the expert human in automated runs).
    Human,
    /// The high-level planner's commands.
    Hl,
}

impl Condition {
    pub fn name(self) -> &'static str {
        match self {
            Condition::Flat => "flat",
            Condition::Human => "human",
            Condition::Hl => "hl",
        }
    }

    /// The command source of this condition. Under `human`, `person` is the queue a person
    /// types into; without one (automated runs) the oracle plays the expert human. Under `hl`,
    /// `planner` is a planner spec (`crate::planners`).
    pub fn source(
        self,
        person: Option<HumanQueue>,
        planner: &str,
    ) -> anyhow::Result<Box<dyn CommandSource>> {
        Ok(match (self, person) {
            (Condition::Flat, _) => Box::new(Flat),
            (Condition::Human, Some(queue)) => Box::new(Human::new(queue)),
            (Condition::Human, None) => Box::new(Oracle::as_human()),
            (Condition::Hl, _) => crate::planners::from_spec(planner)?,
        })
    }
}

impl std::str::FromStr for Condition {
    type Err = String;
    fn from_str(s: &str) -> Result<Condition, String> {
        <Condition as clap::ValueEnum>::from_str(s, true)
            .map_err(|_| format!("unknown condition {s:?}: use flat, human or hl"))
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeConfig {
    pub task: String,
    pub condition: Condition,
    pub seed: u64,
    /// Control ticks before the episode ends unfinished.
    pub max_steps: u64,
    /// Actions executed from each chunk before asking the policy again.
    pub n_exec: usize,
    /// Actions asked of the policy per chunk.
    pub horizon: usize,
    /// Ticks without progress after which the command counts as stalled.
    pub stall_ticks: u64,
    /// Ask the source again after this many chunks even if nothing ended (0: the source's own
    /// period, `CommandSource::replan_chunks`).
    pub replan_chunks: usize,
    /// Pace the simulation at the robot's 20 Hz instead of as fast as it goes, so that a person
    /// typing commands watches the robot at its real speed.
    pub realtime: bool,
}

impl EpisodeConfig {
    pub fn new(task: &str, condition: Condition, seed: u64) -> EpisodeConfig {
        EpisodeConfig {
            task: task.to_string(),
            condition,
            seed,
            max_steps: 3000,
            n_exec: 16,
            horizon: 50,
            stall_ticks: 200,
            replan_chunks: 0,
            realtime: false,
        }
    }
}

#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    Completed,
    StepLimit,
    Stopped,
    /// The source said the task is done before the score reached 1.
    SourceDone,
    /// A part failed (the simulator, the policy, the command source): see the episode's error.
    Failed,
}

/// The error of an episode that failed part way, with its report up to then (commands closed
/// as `error`), so that what it did is not lost with it.
#[derive(Debug)]
pub struct EpisodeFailed {
    pub report: Box<EpisodeReport>,
    pub error: anyhow::Error,
}

impl std::fmt::Display for EpisodeFailed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "the episode failed at tick {}", self.report.ticks)
    }
}

impl std::error::Error for EpisodeFailed {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(self.error.as_ref())
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct CommandLog {
    pub text: String,
    pub source: String,
    pub start_tick: u64,
    pub end_tick: u64,
    /// The task predicate's verdict; `None` for text outside the task's vocabulary (the flat
    /// condition's whole-task prompt).
    pub outcome: Option<Outcome>,
    /// Why it ended: done, stalled, replaced, replanned, episode_end.
    pub ended_by: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeReport {
    pub config: EpisodeConfig,
    pub prompt: String,
    pub policy: String,
    pub commands: Vec<CommandLog>,
    pub score: f64,
    /// Commands whose outcome matched their object and destination / commands with a predicate.
    pub language_following: Option<f64>,
    pub ticks: u64,
    pub chunks: usize,
    pub end: EndReason,
    pub wall_s: f64,
    pub policy_ms_mean: f64,
}

/// Live events, in order, for stores and subscribers.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    Started {
        task: String,
        condition: Condition,
        seed: u64,
        prompt: String,
    },
    Command {
        tick: u64,
        text: String,
        source: String,
    },
    CommandEnded {
        tick: u64,
        text: String,
        source: String,
        start_tick: u64,
        outcome: Option<Outcome>,
        ended_by: String,
    },
    Chunk {
        tick: u64,
        actions: usize,
        policy_ms: f64,
    },
    Progress {
        tick: u64,
        score: f64,
    },
    /// The low level has finished its command and the source has nothing new yet.
    Waiting {
        tick: u64,
        after: Option<String>,
    },
    /// Camera frames of this tick went to the observer (every `frame_every` ticks).
    Frame {
        tick: u64,
        cameras: Vec<String>,
    },
    Finished {
        tick: u64,
        score: f64,
        end: EndReason,
    },
}

/// Who watches an episode: every event in order and, if it asks, the camera frames every
/// `frame_every()` ticks. A closure over events is an observer that wants no frames.
pub trait EpisodeObserver {
    fn event(&mut self, ev: &Event);
    /// Ticks between frames; 0 for none.
    fn frame_every(&self) -> u64 {
        0
    }
    fn frame(&mut self, _tick: u64, _obs: &Observation) {}
}

impl<F: FnMut(&Event)> EpisodeObserver for F {
    fn event(&mut self, ev: &Event) {
        self(ev)
    }
}

impl Event {
    /// The control tick the event happened at (0 for the start).
    pub fn tick(&self) -> u64 {
        match self {
            Event::Started { .. } => 0,
            Event::Command { tick, .. }
            | Event::CommandEnded { tick, .. }
            | Event::Chunk { tick, .. }
            | Event::Progress { tick, .. }
            | Event::Waiting { tick, .. }
            | Event::Frame { tick, .. }
            | Event::Finished { tick, .. } => *tick,
        }
    }
}

struct Active {
    text: String,
    source: String,
    start_tick: u64,
    start_state: TaskState,
    /// Last tick at which something moved towards the goal.
    progress_tick: u64,
    progress_mark: f64,
    chunks: usize,
    policy_finished: bool,
}

/// Runs one episode to its end. `stop` ends it early; `on_event` sees every event, then the
/// final report is returned.
pub fn run(
    cfg: &EpisodeConfig,
    policy: &mut dyn LowLevelPolicy,
    source: &mut dyn CommandSource,
    stop: &AtomicBool,
    on_event: impl FnMut(&Event),
) -> anyhow::Result<EpisodeReport> {
    run_observed(cfg, policy, source, stop, on_event)
}

/// [`run`] with an observer that may also take camera frames.
pub fn run_observed(
    cfg: &EpisodeConfig,
    policy: &mut dyn LowLevelPolicy,
    source: &mut dyn CommandSource,
    stop: &AtomicBool,
    mut observer: impl EpisodeObserver,
) -> anyhow::Result<EpisodeReport> {
    let started = Instant::now();
    let mut world = World::new(&cfg.task, cfg.seed)?;
    let prompt = world.prompt().to_string();
    observer.event(&Event::Started {
        task: world.task().name().into(),
        condition: cfg.condition,
        seed: cfg.seed,
        prompt: prompt.clone(),
    });
    let size = policy.image_size();
    let mut log: Vec<CommandLog> = Vec::new();
    let mut active: Option<Active> = None;
    let mut queue: std::collections::VecDeque<Action> = Default::default();
    let (mut chunks, mut policy_ms) = (0usize, 0f64);
    let mut last_score = world.score();
    let mut waiting = false;
    let frame_every = observer.frame_every();
    let vocabulary: Vec<String> = world
        .layout()
        .vocabulary()
        .iter()
        .map(|c| c.to_string())
        .collect();
    let replan_chunks = if cfg.replan_chunks > 0 {
        cfg.replan_chunks
    } else {
        source.replan_chunks()
    };

    // The loop's errors end the episode, but after its commands are closed and reported.
    let outcome = (|| -> anyhow::Result<EndReason> {
        let end = loop {
            if stop.load(Ordering::Relaxed) {
                break EndReason::Stopped;
            }
            if last_score >= 1.0 {
                break EndReason::Completed;
            }
            if world.tick() >= cfg.max_steps {
                break EndReason::StepLimit;
            }
            let mut frame_obs = None;
            if frame_every > 0 && world.tick() % frame_every == 0 {
                let obs = world.observe(size, size)?;
                observer.frame(world.tick(), &obs);
                observer.event(&Event::Frame {
                    tick: world.tick(),
                    cameras: obs.images.iter().map(|(name, _)| name.clone()).collect(),
                });
                frame_obs = Some(obs);
            }
            if queue.is_empty() {
                // A decision point: between chunks.
                let (done, stalled, replan) = match &active {
                    None => (false, false, false),
                    Some(a) => {
                        let outcome = predicate(&world, a);
                        (
                            a.policy_finished || outcome == Some(Outcome::Done),
                            world.tick() - a.progress_tick >= cfg.stall_ticks,
                            replan_chunks > 0 && a.chunks >= replan_chunks,
                        )
                    }
                };
                if active.is_none() || done || stalled || replan {
                    let images = match source.image_size() {
                        Some(s) => world
                            .observe(s, s)?
                            .images
                            .into_iter()
                            .map(|(name, img)| (name, img.data, img.width, img.height))
                            .collect(),
                        None => Vec::new(),
                    };
                    let ctx = PlanContext {
                        task_prompt: prompt.clone(),
                        history: log
                            .iter()
                            .map(|c| Ended {
                                text: c.text.clone(),
                                done: c.outcome == Some(Outcome::Done),
                            })
                            .collect(),
                        current: active.as_ref().map(|a| a.text.clone()),
                        current_done: done,
                        vocabulary: vocabulary.clone(),
                        oracle_next: world.oracle_next().map(|c| c.to_string()),
                        images,
                    };
                    let proposal = source
                        .propose(&ctx)
                        .with_context(|| format!("the {} command source", source.name()))?;
                    match proposal {
                        Proposal::Command(text) => {
                            let same = active.as_ref().is_some_and(|a| a.text == text);
                            if same && !done {
                                // Hi Robot: the same command again lets the low level continue.
                                if let Some(a) = active.as_mut() {
                                    a.chunks = 0;
                                    a.progress_tick = world.tick();
                                }
                            } else {
                                let why = if done {
                                    "done"
                                } else if stalled {
                                    "stalled"
                                } else if replan {
                                    "replanned"
                                } else {
                                    "replaced"
                                };
                                close(&world, &mut active, &mut log, why, &mut observer);
                                waiting = false;
                                let now = world.task_state();
                                observer.event(&Event::Command {
                                    tick: world.tick(),
                                    text: text.clone(),
                                    source: source.name().into(),
                                });
                                active = Some(Active {
                                    text,
                                    source: source.name().to_string(),
                                    start_tick: world.tick(),
                                    progress_mark: progress_mark(&now),
                                    start_state: now,
                                    progress_tick: world.tick(),
                                    chunks: 0,
                                    policy_finished: false,
                                });
                            }
                        }
                        // Nothing new: the low level goes on with the current command (finishing
                        // its motion) until a new one arrives.
                        Proposal::Wait => {
                            let finished = active.as_ref().is_none_or(|a| a.policy_finished);
                            if finished && !waiting {
                                waiting = true;
                                let after = active.as_ref().map(|a| a.text.clone());
                                observer.event(&Event::Waiting {
                                    tick: world.tick(),
                                    after,
                                });
                            }
                        }
                        Proposal::Done => break EndReason::SourceDone,
                    }
                }
                match active.as_mut() {
                    Some(a) if !a.policy_finished => {
                        let obs = match frame_obs.take() {
                            Some(obs) => obs,
                            None => world.observe(size, size)?,
                        };
                        let t0 = Instant::now();
                        let chunk = policy.chunk(&world, &obs, &a.text, cfg.horizon, cfg.n_exec)?;
                        let ms = t0.elapsed().as_secs_f64() * 1e3;
                        policy_ms += ms;
                        chunks += 1;
                        a.chunks += 1;
                        if chunk.is_empty() {
                            a.policy_finished = true;
                        }
                        queue.extend(chunk.into_iter().take(cfg.n_exec));
                        observer.event(&Event::Chunk {
                            tick: world.tick(),
                            actions: queue.len(),
                            policy_ms: ms,
                        });
                    }
                    _ => {}
                }
                if queue.is_empty() {
                    // Nothing to do (waiting for a person, or the policy has finished): hold still.
                    queue.push_back(world.commanded());
                }
            }
            let action = queue.pop_front().expect("queue filled above");
            world.step(&action)?;
            if cfg.realtime {
                let due = started
                    + std::time::Duration::from_secs_f64(world.tick() as f64 / sim::CONTROL_HZ);
                if let Some(ahead) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(ahead);
                }
            }
            // Read the privileged state once per tick: progress, then the score.
            let state = world.task_state();
            if let Some(a) = active.as_mut() {
                let mark = progress_mark(&state);
                if (mark - a.progress_mark).abs() > 0.01 {
                    a.progress_mark = mark;
                    a.progress_tick = world.tick();
                }
            }
            let score = world.layout().score(&state);
            if (score - last_score).abs() > 1e-9 {
                last_score = score;
                observer.event(&Event::Progress {
                    tick: world.tick(),
                    score,
                });
            }
        };
        Ok(end)
    })();
    let (end, error) = match outcome {
        Ok(end) => (end, None),
        Err(e) => (EndReason::Failed, Some(e)),
    };
    let why = if error.is_some() {
        "error"
    } else {
        "episode_end"
    };
    close(&world, &mut active, &mut log, why, &mut observer);
    let score = world.score();
    observer.event(&Event::Finished {
        tick: world.tick(),
        score,
        end: end.clone(),
    });
    let judged: Vec<&CommandLog> = log.iter().filter(|c| c.outcome.is_some()).collect();
    let language_following = (!judged.is_empty()).then(|| {
        judged
            .iter()
            .filter(|c| c.outcome == Some(Outcome::Done))
            .count() as f64
            / judged.len() as f64
    });
    let report = EpisodeReport {
        config: cfg.clone(),
        prompt,
        policy: policy.name(),
        commands: log,
        score,
        language_following,
        ticks: world.tick(),
        chunks,
        end,
        wall_s: started.elapsed().as_secs_f64(),
        policy_ms_mean: if chunks > 0 {
            policy_ms / chunks as f64
        } else {
            0.0
        },
    };
    match error {
        None => Ok(report),
        Some(error) => Err(anyhow::Error::new(EpisodeFailed {
            report: Box::new(report),
            error,
        })),
    }
}

/// The predicate's outcome of the active command, if its text is a command of the task.
fn predicate(world: &World, a: &Active) -> Option<Outcome> {
    let cmd = world.layout().parse_command(&a.text).ok()?;
    Some(world.outcome(&cmd, &a.start_state))
}

/// A scalar that changes whenever an object or the gripper moves noticeably (in cm).
fn progress_mark(s: &TaskState) -> f64 {
    let objects: f64 = s
        .objects
        .iter()
        .map(|o| (o.pos[0] + o.pos[1] + o.pos[2]) * 100.0)
        .sum();
    objects + (s.gripper_pos[0] + s.gripper_pos[1] + s.gripper_pos[2]) * 100.0
}

fn close(
    world: &World,
    active: &mut Option<Active>,
    log: &mut Vec<CommandLog>,
    why: &str,
    observer: &mut impl EpisodeObserver,
) {
    let Some(a) = active.take() else { return };
    let outcome = predicate(world, &a);
    let entry = CommandLog {
        text: a.text,
        source: a.source,
        start_tick: a.start_tick,
        end_tick: world.tick(),
        outcome,
        ended_by: why.to_string(),
    };
    let ev = Event::CommandEnded {
        tick: entry.end_tick,
        text: entry.text.clone(),
        source: entry.source.clone(),
        start_tick: entry.start_tick,
        outcome: entry.outcome.clone(),
        ended_by: entry.ended_by.clone(),
    };
    log.push(entry);
    observer.event(&ev);
}

/// A stop flag shared with whoever may end the episode early.
pub fn stop_flag() -> Arc<AtomicBool> {
    Arc::new(AtomicBool::new(false))
}
