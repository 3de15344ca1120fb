//! The episode manager behind the API: a bounded queue of submitted episodes, at most
//! `max_running` of them simulated at once (each on a blocking thread, since an episode is CPU
//! work), their events written to the store in order as they happen, and the live state a
//! running episode exposes (tick, current command, a person's command queue, the stop flag).
//!
//! On a shared store (PostgreSQL) the queue is the database's: a submission is a `queued` row,
//! and [`Manager::work`] takes rows for this process's runners, as `pi0 worker` does, while
//! other processes take theirs. An episode a person drives is pinned to the server it was
//! submitted to, where its commands are typed.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use planner::HumanQueue;
use serde::Serialize;
use sim::Observation;
use tokio::sync::{mpsc, watch, OwnedSemaphorePermit, Semaphore};

use crate::episode::{self, Condition, EndReason, EpisodeConfig, EpisodeObserver, Event};
use crate::episode_video::EpisodeVideo;
use crate::models::Models;
use crate::planners::PlannerSpec;
use crate::policies::PolicySpec;
use crate::store::{Claimed, EpisodeStatus, QueuedEpisode, Store};

/// How often a worker tells the store it is alive, and its episodes' heartbeats.
pub const HEARTBEAT: std::time::Duration = std::time::Duration::from_secs(2);
/// How long a queue waits between looks when it found nothing to take.
const IDLE_POLL: std::time::Duration = std::time::Duration::from_millis(250);

/// How many episodes may wait and run, and how they are recorded.
#[derive(Debug, Clone)]
pub struct ManagerConfig {
    pub max_running: usize,
    /// Episodes accepted beyond those running; more are refused with 429.
    pub max_queued: usize,
    /// Policy for requests that name none.
    pub default_policy: PolicySpec,
    /// The `hl` planner for requests that name none; `None` when the default one is not here.
    pub default_planner: Option<PlannerSpec>,
    /// Ticks between saved camera frames (0: none).
    pub frame_every: u64,
    /// Policies a request may name besides `expert` and the default. A spec is a folder to read
    /// or a server to connect to (with `PI0_POLICY_API_KEY`), so only the operator picks them.
    pub allowed_policies: Vec<PolicySpec>,
    /// Planners a request may name besides `oracle` and the default, for the same reason.
    pub allowed_planners: Vec<PlannerSpec>,
}

impl ManagerConfig {
    /// The policies a request may name.
    pub fn policies_offered(&self) -> Vec<PolicySpec> {
        offered(
            PolicySpec::Expert,
            &self.default_policy,
            &self.allowed_policies,
        )
    }

    pub fn planners_offered(&self) -> Vec<PlannerSpec> {
        let default = self
            .default_planner
            .as_ref()
            .unwrap_or(&PlannerSpec::Oracle);
        offered(PlannerSpec::Oracle, default, &self.allowed_planners)
    }
}

fn offered<S: Clone + PartialEq>(builtin: S, default: &S, extra: &[S]) -> Vec<S> {
    let mut all = vec![builtin];
    for s in std::iter::once(default).chain(extra) {
        if !all.contains(s) {
            all.push(s.clone());
        }
    }
    all
}

/// A validated request to run an episode.
#[derive(Debug, Clone)]
pub struct Submission {
    pub config: EpisodeConfig,
    pub policy: PolicySpec,
    /// The planner under `hl`.
    pub planner: Option<PlannerSpec>,
    /// Under `human`: a person posts the commands (true) or the oracle plays the expert human.
    pub person: bool,
    /// What judges a command finished.
    pub progress: crate::planners::ProgressSpec,
}

/// What a running episode shows besides its stored events.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LiveState {
    pub tick: u64,
    pub score: f64,
    pub command: Option<String>,
    pub source: Option<String>,
    /// Commands the episode has taken so far.
    pub commands_issued: usize,
    /// A person's commands not yet taken by the episode.
    pub pending_commands: usize,
    pub waiting_for_command: bool,
    pub last_frame_tick: Option<u64>,
}

pub struct Live {
    pub condition: Condition,
    stop: Arc<AtomicBool>,
    /// Wakes an episode still waiting for a runner when it is stopped.
    stopped: tokio::sync::Notify,
    person: Option<HumanQueue>,
    state: Mutex<LiveState>,
    /// The seq of the last stored event, and whether the episode has ended and all its events
    /// are stored: what a live event stream waits on.
    progress: watch::Sender<(i64, bool)>,
}

impl Live {
    fn new(condition: Condition, person: Option<HumanQueue>) -> Live {
        Live {
            condition,
            stop: episode::stop_flag(),
            stopped: tokio::sync::Notify::new(),
            person,
            state: Mutex::new(LiveState::default()),
            progress: watch::Sender::new((0, false)),
        }
    }

    pub fn state(&self) -> LiveState {
        let mut s = lock(&self.state).clone();
        s.pending_commands = self.person.as_ref().map_or(0, HumanQueue::pending);
        s
    }

    pub fn subscribe(&self) -> watch::Receiver<(i64, bool)> {
        self.progress.subscribe()
    }

    /// Queues a person's command; `None` if this episode takes no typed commands.
    pub fn say(&self, text: &str) -> Option<usize> {
        let q = self.person.as_ref()?;
        q.push(text);
        Some(q.pending())
    }

    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
        // A stored permit if nobody waits yet, so a stop just before the wait is not missed.
        self.stopped.notify_one();
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

pub struct Manager {
    pub store: Store,
    pub cfg: ManagerConfig,
    /// Checkpoints loaded for earlier episodes, kept for later ones.
    pub models: Arc<Models>,
    live: Mutex<HashMap<String, Arc<Live>>>,
    /// Permits for queued + running episodes.
    slots: Arc<Semaphore>,
    running: Arc<Semaphore>,
    /// Set once the server shuts down: new episodes are refused.
    draining: AtomicBool,
}

/// Why a submission was refused.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error("{queued} episodes are queued or running, the most this server takes; retry later")]
    Full { queued: usize },
    #[error("the server is shutting down and takes no more episodes")]
    ShuttingDown,
    #[error(
        "an episode a person drives runs on the server its commands are typed to, and this one \
         runs no episodes (--max-running 0)"
    )]
    NoRunner,
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
}

impl Manager {
    pub fn new(store: Store, cfg: ManagerConfig) -> Arc<Manager> {
        Arc::new(Manager {
            slots: Arc::new(Semaphore::new(cfg.max_running + cfg.max_queued)),
            running: Arc::new(Semaphore::new(cfg.max_running.max(1))),
            live: Mutex::new(HashMap::new()),
            draining: AtomicBool::new(false),
            models: Arc::new(Models::new()),
            store,
            cfg,
        })
    }

    pub fn live(&self, id: &str) -> Option<Arc<Live>> {
        lock(&self.live).get(id).cloned()
    }

    /// Episodes queued or running now.
    pub fn active(&self) -> usize {
        lock(&self.live).len()
    }

    /// Accepts an episode into the queue and returns its id; it starts when a runner is free.
    pub async fn submit(self: &Arc<Self>, sub: Submission) -> Result<String, SubmitError> {
        if self.draining.load(Ordering::SeqCst) {
            return Err(SubmitError::ShuttingDown);
        }
        if self.store.shared() {
            return self.enqueue(sub).await;
        }
        let permit = self
            .slots
            .clone()
            .try_acquire_owned()
            .map_err(|_| SubmitError::Full {
                queued: self.active(),
            })?;
        let id = new_id();
        self.store
            .create_episode(&id, &sub.config, &sub.policy.to_string())
            .await?;
        let person = (sub.config.condition == Condition::Human && sub.person).then(HumanQueue::new);
        let live = Arc::new(Live::new(sub.config.condition, person));
        // Checked again under the lock `stop_all` takes, so an episode is either in the list it
        // stops or refused here.
        let refused = {
            let mut all = lock(&self.live);
            let draining = self.draining.load(Ordering::SeqCst);
            if !draining {
                all.insert(id.clone(), live.clone());
            }
            draining
        };
        if refused {
            let why = "the server shut down before the episode started";
            self.store
                .finish_episode(&id, EpisodeStatus::Stopped, None, Some(why))
                .await?;
            return Err(SubmitError::ShuttingDown);
        }
        tokio::spawn(self.clone().drive(id.clone(), sub, live, permit, false));
        Ok(id)
    }

    /// A submission to a shared store: a queued row for the first free worker (this server's
    /// runners among them), or for this server's alone when a person drives it.
    async fn enqueue(self: &Arc<Self>, sub: Submission) -> Result<String, SubmitError> {
        let queued = self.store.queued().await?;
        if queued >= self.cfg.max_queued as i64 {
            return Err(SubmitError::Full {
                queued: queued as usize,
            });
        }
        let person = (sub.config.condition == Condition::Human && sub.person).then(HumanQueue::new);
        if person.is_some() && self.cfg.max_running == 0 {
            return Err(SubmitError::NoRunner);
        }
        let id = new_id();
        let pinned = person.is_some().then(|| self.store.owner().to_string());
        if let Some(person) = person {
            // Registered before the row exists, so the claim finds it and a person's first
            // commands, typed while it is queued, are kept.
            let live = Arc::new(Live::new(sub.config.condition, Some(person)));
            lock(&self.live).insert(id.clone(), live);
        }
        let stored = self
            .store
            .enqueue(
                &id,
                &QueuedEpisode {
                    config: &sub.config,
                    policy: sub.policy.to_string(),
                    planner: sub.planner.as_ref().map(ToString::to_string),
                    progress: Some(sub.progress.to_string()),
                    pinned_to: pinned,
                },
            )
            .await;
        if let Err(e) = stored {
            lock(&self.live).remove(&id);
            return Err(e.into());
        }
        Ok(id)
    }

    /// Takes episodes from a shared store's queue, `slots` at a time, until `quit` turns true;
    /// meanwhile tells the store every [`HEARTBEAT`] that this process is attached, and sweeps
    /// for workers that died (silent for `dead_after_s`). Returns once nothing of it runs.
    pub async fn work(
        self: Arc<Self>,
        slots: usize,
        dead_after_s: f64,
        mut quit: watch::Receiver<bool>,
    ) -> anyhow::Result<()> {
        self.store.attach(slots).await?;
        // Aborted on every way out, an early error's included.
        let beat = AbortOnDrop(Some({
            let store = self.store.clone();
            tokio::spawn(async move {
                loop {
                    tokio::time::sleep(HEARTBEAT).await;
                    if let Err(e) = store.attach(slots).await {
                        tracing::warn!("queue heartbeat: {e}");
                    }
                    match store.sweep(dead_after_s).await {
                        Ok(s) => {
                            for id in &s.requeued {
                                tracing::warn!(episode = %id, "its worker stopped sending heartbeats: requeued");
                            }
                            for id in &s.interrupted {
                                tracing::warn!(episode = %id, "given up by the sweep (its error says why): interrupted");
                            }
                        }
                        Err(e) => tracing::warn!("sweeping for dead workers: {e}"),
                    }
                }
            })
        }));
        let runners = Arc::new(Semaphore::new(slots));
        loop {
            if *quit.borrow() || self.draining.load(Ordering::SeqCst) {
                break;
            }
            let permit = tokio::select! {
                p = runners.clone().acquire_owned() => p?,
                _ = quit.changed() => break,
            };
            match self.store.claim().await {
                Ok(Some(c)) => {
                    tokio::spawn(self.clone().run_claimed(c, permit));
                    continue;
                }
                Ok(None) => {}
                Err(e) => tracing::warn!("taking an episode from the queue: {e}"),
            }
            drop(permit);
            tokio::select! {
                _ = tokio::time::sleep(IDLE_POLL) => {}
                _ = quit.changed() => break,
            }
        }
        // The running ones end in their own time (or by `stop_all`), each giving back its
        // runner; then this process leaves.
        let _all = runners.acquire_many(slots as u32).await?;
        drop(beat);
        self.store.detach().await?;
        Ok(())
    }

    /// Runs an episode taken from the queue; one that cannot even be read is stored `failed`.
    async fn run_claimed(self: Arc<Self>, c: Claimed, permit: OwnedSemaphorePermit) {
        let sub = match submission(&c) {
            Ok(sub) => sub,
            Err(e) => {
                let why = format!("the queued episode cannot be run here: {e:#}");
                tracing::warn!(episode = %c.id, "{why}");
                if let Err(e) = self
                    .store
                    .finish_episode(&c.id, EpisodeStatus::Failed, None, Some(&why))
                    .await
                {
                    tracing::error!(episode = %c.id, "storing the end of the episode: {e}");
                }
                return;
            }
        };
        let live = {
            let mut all = lock(&self.live);
            all.entry(c.id.clone())
                .or_insert_with(|| Arc::new(Live::new(sub.config.condition, None)))
                .clone()
        };
        tracing::info!(episode = %c.id, attempt = c.attempts, "taken from the queue");
        self.drive(c.id, sub, live, permit, true).await;
    }

    /// Refuses new episodes, asks every live one to stop and waits (up to `patience`) for them
    /// to be stored. Those still running then (an episode blocked in a planner or policy call)
    /// are stored as `interrupted`, so none is left `running` by a server that has gone.
    pub async fn stop_all(&self, patience: std::time::Duration) {
        let all: Vec<Arc<Live>> = {
            let live = lock(&self.live);
            self.draining.store(true, Ordering::SeqCst);
            live.values().cloned().collect()
        };
        for l in &all {
            l.stop();
        }
        let deadline = tokio::time::Instant::now() + patience;
        while self.active() > 0 && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        let left: Vec<(String, Arc<Live>)> = lock(&self.live)
            .iter()
            .map(|(id, l)| (id.clone(), l.clone()))
            .collect();
        for (id, live) in left {
            let why = format!(
                "server stopped: it shut down while the episode was still running ({} s after \
                 asking it to stop)",
                patience.as_secs()
            );
            match self.store.interrupt(&id, &why).await {
                Ok(true) => tracing::warn!(episode = %id, "{why}"),
                Ok(false) => {} // it ended, and was stored, just now
                Err(e) => tracing::error!(episode = %id, "storing the end of the episode: {e}"),
            }
            // A person's episode still in a shared queue has no task that would remove it.
            lock(&self.live).remove(&id);
            live.progress.send_modify(|p| p.1 = true);
        }
    }

    async fn drive(
        self: Arc<Self>,
        id: String,
        sub: Submission,
        live: Arc<Live>,
        _slot: OwnedSemaphorePermit,
        claimed: bool,
    ) {
        let result = self.run_one(&id, sub, &live, claimed).await;
        let (status, report, error) = match result {
            Ok(None) => (EpisodeStatus::Stopped, None, None),
            Ok(Some(report)) => {
                let status = if report.end == EndReason::Stopped {
                    EpisodeStatus::Stopped
                } else {
                    EpisodeStatus::Finished
                };
                (status, Some(report), None)
            }
            Err(e) => {
                tracing::warn!(episode = %id, "episode failed: {e:#}");
                let partial = e
                    .downcast_ref::<episode::EpisodeFailed>()
                    .map(|f| (*f.report).clone());
                (EpisodeStatus::Failed, partial, Some(format!("{e:#}")))
            }
        };
        if let Err(e) = self
            .store
            .finish_episode(&id, status, report.as_ref(), error.as_deref())
            .await
        {
            tracing::error!(episode = %id, "storing the end of the episode: {e}");
        }
        if let Some(r) = &report {
            tracing::info!(episode = %id, task = %r.config.task, condition = r.config.condition.name(),
                score = r.score, ticks = r.ticks, wall_s = r.wall_s, "episode {status}");
        }
        lock(&self.live).remove(&id);
        live.progress.send_modify(|p| p.1 = true);
    }

    /// Waits for a runner, then simulates the episode; `None` if it was stopped while queued.
    /// A `claimed` one has its runner already, and is `running` in the store.
    async fn run_one(
        &self,
        id: &str,
        sub: Submission,
        live: &Arc<Live>,
        claimed: bool,
    ) -> anyhow::Result<Option<episode::EpisodeReport>> {
        let _runner = if claimed {
            None
        } else {
            let permit = tokio::select! {
                permit = self.running.clone().acquire_owned() => permit?,
                _ = live.stopped.notified() => return Ok(None),
            };
            if live.stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            self.store.set_running(id).await?;
            Some(permit)
        };
        // On a shared store the episode's heartbeat says this process still runs it; its
        // answer carries a stop asked of another server, or a sweep that gave it to another.
        let heartbeat = self.store.shared().then(|| {
            let (store, id, live) = (self.store.clone(), id.to_string(), live.clone());
            tokio::spawn(async move {
                loop {
                    tokio::time::sleep(HEARTBEAT).await;
                    match store.heartbeat(&id).await {
                        Ok(true) => live.stop(),
                        Ok(false) => {}
                        Err(e) => tracing::warn!(episode = %id, "heartbeat: {e}"),
                    }
                }
            })
        });
        let _heartbeat = AbortOnDrop(heartbeat);

        // Events go from the simulation thread to one writer, which stores them in order and
        // then tells the subscribers.
        let (tx, mut rx) = mpsc::unbounded_channel::<Event>();
        let store = self.store.clone();
        let writer_live = live.clone();
        let writer_id = id.to_string();
        let writer = tokio::spawn(async move {
            let mut seq = 0i64;
            while let Some(ev) = rx.recv().await {
                seq += 1;
                if let Err(e) = store.append_event(&writer_id, seq, &ev).await {
                    tracing::error!(episode = %writer_id, "storing event {seq}: {e}");
                }
                writer_live.progress.send_modify(|p| p.0 = seq);
            }
        });

        let recorder = Recorder {
            tx,
            store: self.store.clone(),
            id: id.to_string(),
            frame_every: self.cfg.frame_every,
            live: live.clone(),
            video: (self.cfg.frame_every > 0)
                .then(|| EpisodeVideo::new(&self.store.video_path(id), self.cfg.frame_every)),
        };
        let sim_live = live.clone();
        let models = self.models.clone();
        let report = tokio::task::spawn_blocking(move || {
            let mut policy = sub.policy.low_level(&models, sub.config.seed)?;
            let planner = sub.planner.unwrap_or(PlannerSpec::Oracle);
            let mut source =
                sub.config
                    .condition
                    .source(sim_live.person.clone(), &planner, &models)?;
            let mut config = sub.config;
            config.progress = sub.progress.progress(&planner, &models)?;
            episode::run_observed(&config, &mut policy, &mut source, &sim_live.stop, recorder)
        })
        .await;
        // The recorder (and its sender) is gone with the thread: the writer drains and ends.
        let _ = writer.await;
        match report {
            Ok(r) => r.map(Some),
            Err(join) => anyhow::bail!("the episode thread panicked: {join}"),
        }
    }
}

/// Ends a background task with the scope that started it.
struct AbortOnDrop(Option<tokio::task::JoinHandle<()>>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        if let Some(t) = &self.0 {
            t.abort();
        }
    }
}

/// A queued row as the submission it was made from.
fn submission(c: &Claimed) -> anyhow::Result<Submission> {
    let config: EpisodeConfig =
        serde_json::from_str(&c.config_json).map_err(|e| anyhow::anyhow!("its config: {e}"))?;
    let policy: PolicySpec = c
        .policy
        .parse()
        .map_err(|e| anyhow::anyhow!("its policy: {e}"))?;
    let planner: Option<PlannerSpec> = c
        .planner
        .as_deref()
        .map(|p| p.parse().map_err(|e| anyhow::anyhow!("its planner: {e}")))
        .transpose()?;
    let progress = match c.progress.as_deref() {
        Some(p) => p
            .parse()
            .map_err(|e| anyhow::anyhow!("its progress judge: {e}"))?,
        None => crate::planners::ProgressSpec::default_for(
            config.condition,
            planner.as_ref().unwrap_or(&PlannerSpec::Oracle),
        ),
    };
    Ok(Submission {
        // Only the server it is pinned to takes a person's episode, with that person's queue.
        person: false,
        config,
        policy,
        planner,
        progress,
    })
}

/// The observer of a server-run episode: events to the writer and the live state, frames to PNG
/// files in the store.
struct Recorder {
    tx: mpsc::UnboundedSender<Event>,
    store: Store,
    id: String,
    frame_every: u64,
    live: Arc<Live>,
    /// `episode.mp4` beside the frames, closed when the episode finishes.
    video: Option<EpisodeVideo>,
}

impl EpisodeObserver for Recorder {
    fn event(&mut self, ev: &Event) {
        if let Some(v) = &mut self.video {
            v.event(ev);
        }
        if matches!(ev, Event::Finished { .. }) {
            if let Some(v) = self.video.take() {
                if let Err(e) = v.finish() {
                    tracing::warn!(episode = %self.id, "no episode video: {e:#}");
                }
            }
        }
        {
            let mut s = lock(&self.live.state);
            s.tick = ev.tick();
            match ev {
                Event::Command { text, source, .. } => {
                    s.command = Some(text.clone());
                    s.source = Some(source.clone());
                    s.commands_issued += 1;
                    s.waiting_for_command = false;
                }
                Event::Waiting { .. } => s.waiting_for_command = true,
                Event::Progress { score, .. } | Event::Finished { score, .. } => s.score = *score,
                Event::Frame { tick, .. } => s.last_frame_tick = Some(*tick),
                _ => {}
            }
        }
        // The writer outlives the episode thread, so the channel is open.
        let _ = self.tx.send(ev.clone());
    }

    fn frame_every(&self) -> u64 {
        self.frame_every
    }

    fn frame(&mut self, tick: u64, obs: &Observation) {
        if let Some(v) = &mut self.video {
            v.frame(tick, obs);
        }
        for (camera, image) in &obs.images {
            if let Err(e) = self
                .store
                .save_frame(&self.id, tick, camera, &image.to_png())
            {
                tracing::warn!(episode = %self.id, "saving a frame: {e}");
            }
        }
    }
}

/// Episode ids: time-ordered and unguessable enough for a lab server ("ep_18c2f3a1b_7f3a9c").
pub fn new_id() -> String {
    use rand::Rng;
    let ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    format!(
        "ep_{ms:x}_{:06x}",
        rand::thread_rng().gen::<u32>() & 0xff_ffff
    )
}

/// Whether `id` could be one of ours (and is safe inside a path).
pub fn plausible_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}
