//! One episode, the loop of `docs/architecture.md`'s data flow. Every control tick the robot
//! observes; when the action queue is empty the command source may be asked for a command
//! ([`Episode::decide`]: when the current command is done, stalled, or the re-plan period is
//! up), the low level gives a chunk for the command in force ([`Episode::chunk`]) and its first
//! `n_exec` actions run open loop, one per tick ([`Episode::tick`]: 16 of 50 at 20 Hz, as the
//! paper). Each command records its source, its ticks and the task predicate's outcome.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;

use planner::vlm::progress::ProgressJudge;
use planner::{Flat, Human, HumanQueue, Issued, Oracle, PlanContext, Privileged, Proposal, Source};
use serde::{Deserialize, Serialize};
use sim::{Command, Observation, Outcome, TaskState, World};

use crate::models::Models;
use crate::planners::PlannerSpec;
use crate::policies::{Action, LowLevel};
use crate::segment::{Motion, MotionTracker, SegmentCounts};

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
    /// `planner` is the planner, loaded through `models`.
    pub fn source(
        self,
        person: Option<HumanQueue>,
        planner: &PlannerSpec,
        models: &Models,
    ) -> anyhow::Result<Source> {
        Ok(match (self, person) {
            (Condition::Flat, _) => Flat.into(),
            (Condition::Human, Some(queue)) => Human::new(queue).into(),
            (Condition::Human, None) => Oracle::as_human().into(),
            (Condition::Hl, _) => planner.source(models)?,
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

#[derive(Debug, Clone, Serialize, Deserialize)]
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
    /// What decides that the command in force is finished. Stored by name only: a worker
    /// rebuilds the judge from the spec it is queued with.
    #[serde(skip_deserializing)]
    pub progress: Progress,
}

/// What decides that the command in force is finished: the task's predicates on the world's
/// state, or a VLM's answers from the cameras (`--progress vlm`, the default under `hl`: the
/// planner then decides from observations alone). Under `vlm` the predicates are still
/// evaluated beside it, for the report's disagreement count and for scoring.
#[derive(Clone, Default)]
pub enum Progress {
    #[default]
    Privileged,
    Vlm(Arc<ProgressJudge>),
}

impl Progress {
    pub fn name(&self) -> String {
        match self {
            Progress::Privileged => "privileged".into(),
            Progress::Vlm(j) => j.name(),
        }
    }
}

impl std::fmt::Debug for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

impl Serialize for Progress {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.name())
    }
}

/// How the progress judge did: its checks and how often the privileged predicates disagreed.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct ProgressCounts {
    /// `privileged` or the VLM that judged.
    pub judge: String,
    /// Decision points at which the command in force was judged.
    pub checks: usize,
    /// The judge said finished, the predicate not.
    pub early: usize,
    /// The predicate said finished, the judge not.
    pub late: usize,
}

impl ProgressCounts {
    pub fn disagreements(&self) -> usize {
        self.early + self.late
    }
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
            progress: Progress::Privileged,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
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

/// Why a command stopped being the one in force.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndedBy {
    /// Its predicate said done (or the low level finished it).
    Done,
    /// Nothing moved towards the goal for `stall_ticks`.
    Stalled,
    /// The re-plan period came and the source gave another command.
    Replanned,
    /// The source gave another command before it was done.
    Replaced,
    /// The episode ended with it in force.
    EpisodeEnd,
    /// A part failed with it in force.
    Error,
}

impl EndedBy {
    pub fn as_str(self) -> &'static str {
        match self {
            EndedBy::Done => "done",
            EndedBy::Stalled => "stalled",
            EndedBy::Replanned => "replanned",
            EndedBy::Replaced => "replaced",
            EndedBy::EpisodeEnd => "episode_end",
            EndedBy::Error => "error",
        }
    }
}

impl std::fmt::Display for EndedBy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A command from its start to its end: the report's entry, carried whole by the
/// `command_ended` event and stored from it as the `commands` row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CommandLog {
    pub text: String,
    pub source: String,
    pub start_tick: u64,
    pub end_tick: u64,
    /// The task predicate's verdict; `None` for text outside the task's vocabulary (the flat
    /// condition's whole-task prompt).
    pub outcome: Option<Outcome>,
    pub ended_by: EndedBy,
    /// What the arm did about the named object (`None` where the text names none).
    pub motion: Option<Motion>,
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
    /// What the commanded segments did: approaches, grasps, lifts, drops, places, time-outs.
    pub segments: SegmentCounts,
    /// Whether the source reads the world's state (the oracle) or decides from observations.
    pub source_privileged: bool,
    pub progress: ProgressCounts,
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
    /// The command's whole log (the event's tick is its `end_tick`: every event has a tick).
    CommandEnded {
        tick: u64,
        #[serde(flatten)]
        command: CommandLog,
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

/// The command in force.
struct Active {
    text: String,
    /// The text as a command of the task, if it is one.
    command: Option<Command>,
    source: String,
    start_tick: u64,
    start_state: TaskState,
    motion: Option<MotionTracker>,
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
    policy: &mut LowLevel,
    source: &mut Source,
    stop: &AtomicBool,
    on_event: impl FnMut(&Event),
) -> anyhow::Result<EpisodeReport> {
    run_observed(cfg, policy, source, stop, on_event)
}

/// [`run`] with an observer that may also take camera frames.
pub fn run_observed(
    cfg: &EpisodeConfig,
    policy: &mut LowLevel,
    source: &mut Source,
    stop: &AtomicBool,
    mut observer: impl EpisodeObserver,
) -> anyhow::Result<EpisodeReport> {
    let mut episode = Episode::start(cfg, policy, source, &mut observer)?;
    // The loop's errors end the episode, but after its commands are closed and reported.
    let end = episode.run_to_end(stop, &mut observer);
    episode.finish(end, &mut observer)
}

/// Camera images rendered for the VLMs at one tick, for the next of them to ask at that tick.
struct Rendered {
    tick: u64,
    size: u32,
    cameras: Vec<String>,
    images: BTreeMap<String, low_level::Image>,
}

/// An episode under way: the world, the two levels, and what has happened so far.
pub struct Episode<'a> {
    cfg: &'a EpisodeConfig,
    world: World,
    policy: &'a mut LowLevel,
    source: &'a mut Source,
    started: Instant,
    prompt: String,
    /// The size observations are rendered at for the low level.
    image_size: u32,
    /// The cameras rendered for the low level (and the observers' frames), in its order.
    cameras: Vec<String>,
    replan_chunks: usize,
    log: Vec<CommandLog>,
    active: Option<Active>,
    /// The rest of the chunk being executed.
    queue: std::collections::VecDeque<Action>,
    chunks: usize,
    policy_ms: f64,
    last_score: f64,
    /// A `waiting` event has been sent since the last command.
    waiting: bool,
    segments: SegmentCounts,
    progress: ProgressCounts,
    /// This tick's cameras for the VLMs.
    rendered: Option<Rendered>,
}

impl<'a> Episode<'a> {
    /// A fresh layout of the task, announced to the observer.
    pub fn start(
        cfg: &'a EpisodeConfig,
        policy: &'a mut LowLevel,
        source: &'a mut Source,
        observer: &mut impl EpisodeObserver,
    ) -> anyhow::Result<Episode<'a>> {
        let started = Instant::now();
        let world = World::new(&cfg.task, cfg.seed)?;
        let prompt = world.prompt().to_string();
        observer.event(&Event::Started {
            task: world.task().name().into(),
            condition: cfg.condition,
            seed: cfg.seed,
            prompt: prompt.clone(),
        });
        let replan_chunks = if cfg.replan_chunks > 0 {
            cfg.replan_chunks
        } else {
            source.replan_chunks()
        };
        Ok(Episode {
            cfg,
            image_size: policy.image_size(),
            cameras: policy.cameras(),
            last_score: world.score(),
            world,
            policy,
            source,
            started,
            prompt,
            replan_chunks,
            log: Vec::new(),
            active: None,
            queue: Default::default(),
            chunks: 0,
            policy_ms: 0.0,
            waiting: false,
            segments: SegmentCounts::default(),
            progress: ProgressCounts {
                judge: cfg.progress.name(),
                ..Default::default()
            },
            rendered: None,
        })
    }

    /// Ticks until the episode ends, or a part fails.
    pub fn run_to_end(
        &mut self,
        stop: &AtomicBool,
        observer: &mut impl EpisodeObserver,
    ) -> anyhow::Result<EndReason> {
        loop {
            if let Some(end) = self.ended(stop) {
                return Ok(end);
            }
            let frame = self.frame(observer)?;
            if self.queue.is_empty() {
                // A decision point: between chunks.
                if let Some(end) = self.decide(observer)? {
                    return Ok(end);
                }
                self.chunk(frame, observer)?;
            }
            self.tick(observer)?;
        }
    }

    /// Whether the episode is over before this tick.
    fn ended(&self, stop: &AtomicBool) -> Option<EndReason> {
        if stop.load(Ordering::Relaxed) {
            Some(EndReason::Stopped)
        } else if self.last_score >= 1.0 {
            Some(EndReason::Completed)
        } else if self.world.tick() >= self.cfg.max_steps {
            Some(EndReason::StepLimit)
        } else {
            None
        }
    }

    /// The camera frames of this tick, for an observer that wants them now; the observation
    /// is kept for the policy if it is asked at this tick.
    fn frame(
        &mut self,
        observer: &mut impl EpisodeObserver,
    ) -> anyhow::Result<Option<Observation>> {
        let every = observer.frame_every();
        if every == 0 || !self.world.tick().is_multiple_of(every) {
            return Ok(None);
        }
        let obs = self
            .world
            .observe_cameras(&self.cameras, self.image_size, self.image_size)?;
        observer.frame(self.world.tick(), &obs);
        observer.event(&Event::Frame {
            tick: self.world.tick(),
            cameras: obs.images.iter().map(|(name, _)| name.clone()).collect(),
        });
        Ok(Some(obs))
    }

    /// Asks the command source when the command in force is done, stalled or due for a
    /// re-plan (or there is none yet), and acts on its answer; `Some` when it says the task is
    /// finished.
    pub fn decide(
        &mut self,
        observer: &mut impl EpisodeObserver,
    ) -> anyhow::Result<Option<EndReason>> {
        let policy_finished = self.active.as_ref().is_some_and(|a| a.policy_finished);
        let done = policy_finished || self.judge_finished()?;
        let (stalled, replan) = match &self.active {
            None => (false, false),
            Some(a) => (
                self.world.tick() - a.progress_tick >= self.cfg.stall_ticks,
                self.replan_chunks > 0 && a.chunks >= self.replan_chunks,
            ),
        };
        if !(self.active.is_none() || done || stalled || replan) {
            return Ok(None);
        }
        let proposal = match &mut *self.source {
            Source::Oracle(o) => o.propose(&Privileged {
                next: self.world.oracle_next().map(|c| c.to_string()),
            }),
            Source::Observing(_) => {
                let images = match self.source.image_size() {
                    Some(size) => {
                        let names = crate::policies::scene_cameras(self.source.cameras());
                        self.cameras(&names, size)?
                    }
                    None => BTreeMap::new(),
                };
                let ctx = plan_context(
                    &self.world,
                    &self.prompt,
                    &self.log,
                    self.active.as_ref(),
                    images,
                    done,
                );
                let Source::Observing(s) = &mut *self.source else {
                    unreachable!("matched as observing above")
                };
                s.propose(&ctx)
                    .with_context(|| format!("the {} command source", s.name()))?
            }
        };
        match proposal {
            Proposal::Command(text) => {
                let same = self.active.as_ref().is_some_and(|a| a.text == text);
                if same && !done {
                    // Hi Robot: the same command again lets the low level continue.
                    if let Some(a) = self.active.as_mut() {
                        a.chunks = 0;
                        a.progress_tick = self.world.tick();
                    }
                } else {
                    let why = if done {
                        EndedBy::Done
                    } else if stalled {
                        EndedBy::Stalled
                    } else if replan {
                        EndedBy::Replanned
                    } else {
                        EndedBy::Replaced
                    };
                    self.close(why, observer);
                    self.begin(text, observer);
                }
            }
            // Nothing new: the low level goes on with the current command (finishing its
            // motion) until a new one arrives.
            Proposal::Wait => {
                let finished = self.active.as_ref().is_none_or(|a| a.policy_finished);
                if finished && !self.waiting {
                    self.waiting = true;
                    observer.event(&Event::Waiting {
                        tick: self.world.tick(),
                        after: self.active.as_ref().map(|a| a.text.clone()),
                    });
                }
            }
            Proposal::Done => return Ok(Some(EndReason::SourceDone)),
        }
        Ok(None)
    }

    /// Whether the command in force is finished, by the episode's progress judge; under a VLM
    /// judge the predicate's verdict is counted beside it.
    fn judge_finished(&mut self) -> anyhow::Result<bool> {
        let Some(a) = &self.active else {
            return Ok(false);
        };
        let predicate_done = predicate(&self.world, a) == Some(Outcome::Done);
        let judge = match &self.cfg.progress {
            Progress::Privileged => return Ok(predicate_done),
            Progress::Vlm(j) => j.clone(),
        };
        if judge.check(&a.text).is_none() {
            // Not a command the judge can check (the task prompt under `flat`).
            return Ok(predicate_done);
        }
        let text = a.text.clone();
        let names = crate::policies::scene_cameras(Some(judge.cameras()));
        let images = self.cameras(&names, judge.image_size())?;
        let done = judge
            .finished(&text, &images)
            .context("the progress judge")?
            .unwrap_or(predicate_done);
        let p = &mut self.progress;
        p.checks += 1;
        p.early += (done && !predicate_done) as usize;
        p.late += (!done && predicate_done) as usize;
        Ok(done)
    }

    /// `names` now at `size` px as the VLMs take them, rendered once per tick, size and
    /// cameras (the judge and the planner ask at the same decision point).
    fn cameras(
        &mut self,
        names: &[String],
        size: u32,
    ) -> anyhow::Result<BTreeMap<String, low_level::Image>> {
        let tick = self.world.tick();
        if let Some(r) = &self.rendered {
            if (r.tick, r.size, r.cameras.as_slice()) == (tick, size, names) {
                return Ok(r.images.clone());
            }
        }
        let images = crate::policies::model_images(self.world.observe_cameras(names, size, size)?);
        self.rendered = Some(Rendered {
            tick,
            size,
            cameras: names.to_vec(),
            images: images.clone(),
        });
        Ok(images)
    }

    /// Puts `text` in force.
    fn begin(&mut self, text: String, observer: &mut impl EpisodeObserver) {
        self.waiting = false;
        let now = self.world.task_state();
        observer.event(&Event::Command {
            tick: self.world.tick(),
            text: text.clone(),
            source: self.source.name().into(),
        });
        let command = self.world.layout().parse_command(&text).ok();
        self.active = Some(Active {
            motion: command.as_ref().and_then(|c| MotionTracker::new(c, &now)),
            command,
            text,
            source: self.source.name().to_string(),
            start_tick: self.world.tick(),
            progress_mark: progress_mark(&now),
            start_state: now,
            progress_tick: self.world.tick(),
            chunks: 0,
            policy_finished: false,
        });
    }

    /// Asks the low level for a chunk of the command in force (unless it has finished it);
    /// with nothing to do, the arm holds still for a tick. `frame` is this tick's observation
    /// when one was rendered already.
    pub fn chunk(
        &mut self,
        frame: Option<Observation>,
        observer: &mut impl EpisodeObserver,
    ) -> anyhow::Result<()> {
        if let Some(a) = self.active.as_mut().filter(|a| !a.policy_finished) {
            let obs = match frame {
                Some(obs) => obs,
                None => {
                    self.world
                        .observe_cameras(&self.cameras, self.image_size, self.image_size)?
                }
            };
            let t0 = Instant::now();
            let chunk =
                self.policy
                    .chunk(&self.world, obs, &a.text, self.cfg.horizon, self.cfg.n_exec)?;
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            self.policy_ms += ms;
            self.chunks += 1;
            a.chunks += 1;
            if chunk.is_empty() {
                a.policy_finished = true;
            }
            self.queue.extend(chunk.into_iter().take(self.cfg.n_exec));
            observer.event(&Event::Chunk {
                tick: self.world.tick(),
                actions: self.queue.len(),
                policy_ms: ms,
            });
        }
        if self.queue.is_empty() {
            // Nothing to do (waiting for a person, or the policy has finished): hold still.
            self.queue.push_back(self.world.commanded());
        }
        Ok(())
    }

    /// Executes the next action, paced at 20 Hz if asked, and records what moved.
    pub fn tick(&mut self, observer: &mut impl EpisodeObserver) -> anyhow::Result<()> {
        let action = self
            .queue
            .pop_front()
            .ok_or_else(|| anyhow::anyhow!("no action to execute at tick {}", self.world.tick()))?;
        self.world.step(&action)?;
        if self.cfg.realtime {
            let due = self.started
                + std::time::Duration::from_secs_f64(self.world.tick() as f64 / sim::CONTROL_HZ);
            if let Some(ahead) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(ahead);
            }
        }
        // Read the privileged state once per tick: progress, then the score.
        let state = self.world.task_state();
        if let Some(a) = self.active.as_mut() {
            if let Some(m) = a.motion.as_mut() {
                m.observe(&state);
            }
            let mark = progress_mark(&state);
            if (mark - a.progress_mark).abs() > 0.01 {
                a.progress_mark = mark;
                a.progress_tick = self.world.tick();
            }
        }
        let score = self.world.layout().score(&state);
        if (score - self.last_score).abs() > 1e-9 {
            self.last_score = score;
            observer.event(&Event::Progress {
                tick: self.world.tick(),
                score,
            });
        }
        Ok(())
    }

    /// Closes the command in force, logs it and tells the observer.
    fn close(&mut self, why: EndedBy, observer: &mut impl EpisodeObserver) {
        let Some(a) = self.active.take() else { return };
        let outcome = predicate(&self.world, &a);
        let motion = a.motion.map(|m| m.finish(outcome.as_ref()));
        if let (Some(m), Some(cmd)) = (&motion, &a.command) {
            self.segments.add(m, cmd, outcome.as_ref(), why);
        }
        let entry = CommandLog {
            outcome,
            text: a.text,
            source: a.source,
            start_tick: a.start_tick,
            end_tick: self.world.tick(),
            ended_by: why,
            motion,
        };
        observer.event(&Event::CommandEnded {
            tick: entry.end_tick,
            command: entry.clone(),
        });
        self.log.push(entry);
    }

    /// Closes the last command and reports; a failed episode's report rides on its error.
    pub fn finish(
        mut self,
        end: anyhow::Result<EndReason>,
        observer: &mut impl EpisodeObserver,
    ) -> anyhow::Result<EpisodeReport> {
        let (end, error) = match end {
            Ok(end) => (end, None),
            Err(e) => (EndReason::Failed, Some(e)),
        };
        let why = match error {
            Some(_) => EndedBy::Error,
            None => EndedBy::EpisodeEnd,
        };
        self.close(why, observer);
        let score = self.world.score();
        observer.event(&Event::Finished {
            tick: self.world.tick(),
            score,
            end: end.clone(),
        });
        let judged: Vec<&CommandLog> = self.log.iter().filter(|c| c.outcome.is_some()).collect();
        let language_following = (!judged.is_empty()).then(|| {
            judged
                .iter()
                .filter(|c| c.outcome == Some(Outcome::Done))
                .count() as f64
                / judged.len() as f64
        });
        let report = EpisodeReport {
            config: self.cfg.clone(),
            prompt: self.prompt,
            policy: self.policy.name(),
            commands: self.log,
            score,
            language_following,
            ticks: self.world.tick(),
            chunks: self.chunks,
            end,
            wall_s: self.started.elapsed().as_secs_f64(),
            policy_ms_mean: if self.chunks > 0 {
                self.policy_ms / self.chunks as f64
            } else {
                0.0
            },
            segments: self.segments,
            source_privileged: self.source.is_privileged(),
            progress: self.progress,
        };
        match error {
            None => Ok(report),
            Some(error) => Err(anyhow::Error::new(EpisodeFailed {
                report: Box::new(report),
                error,
            })),
        }
    }
}

/// What an observing command source is shown at a decision point: the task, the commands
/// issued with how long each ran, the cameras (if it looks), the judge's verdict. Nothing of the
/// world's state.
fn plan_context(
    world: &World,
    prompt: &str,
    log: &[CommandLog],
    active: Option<&Active>,
    images: BTreeMap<String, low_level::Image>,
    current_finished: bool,
) -> PlanContext {
    let seconds = |from: u64, to: u64| to.saturating_sub(from) as f64 / sim::CONTROL_HZ;
    let mut issued: Vec<Issued> = log
        .iter()
        .map(|c| Issued {
            text: c.text.clone(),
            seconds: seconds(c.start_tick, c.end_tick),
            finished: c.ended_by == EndedBy::Done,
        })
        .collect();
    if let Some(a) = active {
        issued.push(Issued {
            text: a.text.clone(),
            seconds: seconds(a.start_tick, world.tick()),
            finished: current_finished,
        });
    }
    PlanContext {
        task_prompt: prompt.to_string(),
        issued,
        images,
    }
}

/// The predicate's outcome of the active command, if its text is a command of the task.
fn predicate(world: &World, a: &Active) -> Option<Outcome> {
    Some(world.outcome(a.command.as_ref()?, &a.start_state))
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

/// A stop flag shared with whoever may end the episode early.
pub fn stop_flag() -> Arc<AtomicBool> {
    Arc::new(AtomicBool::new(false))
}
