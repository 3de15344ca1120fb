//! The low levels an episode can drive, each turning a command into a chunk of joint-position
//! actions: π0 (a local checkpoint, or a policy server speaking openpi's websocket protocol),
//! which observes as a robot would, and the scripted expert, which reads the world's privileged
//! state. [`LowLevel`] keeps the two apart in the type, so no learned policy is handed the world.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use sim::expert::{Expert, ExpertStatus};
use sim::{Observation, World, ACTION_DIM};

pub type Action = [f32; ACTION_DIM];

/// A low level that reads the world's privileged state instead of observing it: the scripted
/// expert, which labels demonstrations and stands in where no trained policy is wanted.
pub trait PrivilegedPolicy: Send {
    fn name(&self) -> String;
    /// Up to `horizon` actions for `command`, planned from the world itself. The caller executes
    /// the first `executes` of them and then asks again, so a stateful policy must not consume
    /// more than that. An empty chunk means the policy considers the command finished.
    fn chunk(
        &mut self,
        world: &World,
        command: &str,
        horizon: usize,
        executes: usize,
    ) -> anyhow::Result<Vec<Action>>;
}

/// What the episode loop drives: the type says which kind of low level may read the world.
pub enum LowLevel {
    /// π0, which sees what a robot would (the cameras, the proprio state) and the command.
    Learned(Pi0Policy),
    Privileged(Box<dyn PrivilegedPolicy>),
}

impl LowLevel {
    /// The scripted expert.
    pub fn expert() -> LowLevel {
        LowLevel::Privileged(Box::new(ExpertPolicy::new()))
    }

    pub fn name(&self) -> String {
        match self {
            LowLevel::Learned(p) => p.name(),
            LowLevel::Privileged(p) => p.name(),
        }
    }

    /// The size observations are rendered at: the learned policy's, or 96 px for the record
    /// where the expert reads privileged state.
    pub fn image_size(&self) -> u32 {
        match self {
            LowLevel::Learned(p) => p.image_size(),
            LowLevel::Privileged(_) => 96,
        }
    }

    /// The cameras observations hold: the learned policy's, or the default pair for the record.
    pub fn cameras(&self) -> Vec<String> {
        match self {
            LowLevel::Learned(p) => p.cameras().to_vec(),
            LowLevel::Privileged(_) => scene_cameras(None),
        }
    }

    /// The next chunk: a learned policy from `obs`, a privileged one from `world`.
    pub fn chunk(
        &mut self,
        world: &World,
        obs: Observation,
        command: &str,
        horizon: usize,
        executes: usize,
    ) -> anyhow::Result<Vec<Action>> {
        match self {
            LowLevel::Learned(p) => p.chunk(obs, command, horizon),
            LowLevel::Privileged(p) => p.chunk(world, command, horizon, executes),
        }
    }
}

/// The scripted expert. A command from the task's vocabulary is carried out as given; any other
/// text (the flat condition's task prompt) is read as "do the task", one oracle command at a time.
pub struct ExpertPolicy {
    expert: Option<Expert>,
    /// The text the expert's current motion was started for.
    current: Option<String>,
}

impl ExpertPolicy {
    pub fn new() -> ExpertPolicy {
        ExpertPolicy {
            expert: None,
            current: None,
        }
    }
}

impl Default for ExpertPolicy {
    fn default() -> Self {
        Self::new()
    }
}

impl PrivilegedPolicy for ExpertPolicy {
    fn name(&self) -> String {
        "expert".into()
    }

    fn chunk(
        &mut self,
        world: &World,
        command: &str,
        horizon: usize,
        executes: usize,
    ) -> anyhow::Result<Vec<Action>> {
        let expert = self.expert.get_or_insert_with(|| Expert::new(world));
        let parsed = world.layout().parse_command(command).ok();
        let idle = !matches!(expert.status(), ExpertStatus::Running);
        let new_text = self.current.as_deref() != Some(command);
        match parsed {
            Some(cmd) => {
                if new_text {
                    expert.set_command(cmd);
                    self.current = Some(command.to_string());
                }
            }
            // A command this scene cannot carry out (an object it does not hold): the expert
            // stands in for a low level that does what it is told, so it holds the arm still.
            // Nothing moves towards the goal, the command stalls out, and the command source
            // decides again: a wrong command costs the episode's time, as it would a robot's.
            None if !is_task_prompt(command, world) => {
                self.current = Some(command.to_string());
                return Ok(vec![world.commanded(); executes.min(horizon)]);
            }
            // The whole-task prompt (the flat condition): keep taking the oracle's next command.
            None => {
                if new_text || idle {
                    match world.oracle_next() {
                        Some(next) => expert.set_command(next),
                        None => return Ok(Vec::new()),
                    }
                    self.current = Some(command.to_string());
                }
            }
        }
        // The expert's plan is open loop between stage boundaries: hand out only what will run.
        Ok(expert.next_chunk(world, executes.min(horizon)))
    }
}

/// Whether `text` is the world's whole-task prompt ("bus the table"), however it is cased.
fn is_task_prompt(text: &str, world: &World) -> bool {
    let norm = |s: &str| {
        s.trim()
            .trim_end_matches('.')
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
            .to_lowercase()
    };
    norm(text) == norm(world.prompt())
}

/// π0 as the low-level policy: a checkpoint run in-process on the CPU, or a policy server
/// (this project's `pi0 serve-policy`, or openpi's own) over the websocket protocol.
pub struct Pi0Policy {
    policy: Box<dyn low_level::ChunkPolicy>,
    label: String,
    image_size: u32,
    cameras: Vec<String>,
}

impl Pi0Policy {
    pub fn load(dir: &Path) -> anyhow::Result<Pi0Policy> {
        let policy = low_level::Policy::load(dir, &low_level::device::default())
            .with_context(|| format!("loading the π0 checkpoint in {}", dir.display()))?;
        Ok(Pi0Policy::new(
            Box::new(policy),
            format!("pi0:{}", dir.display()),
        ))
    }

    /// A policy server; the API key comes from `PI0_POLICY_API_KEY`. `ws://HOST:PORT?robot=libero`
    /// (or `aloha`) sends that robot's dict, base camera first, for servers that expect one.
    pub fn connect(url: &str) -> anyhow::Result<Pi0Policy> {
        let key = std::env::var("PI0_POLICY_API_KEY")
            .ok()
            .filter(|k| !k.is_empty());
        let (addr, robot) = match url.split_once("?robot=") {
            Some((addr, r)) => (
                addr,
                r.parse()
                    .map_err(|e: String| anyhow::anyhow!("{url}: {e}"))?,
            ),
            None => (url, low_level::serving::Robot::Native),
        };
        let cameras = sim::scene::CAMERAS.iter().map(|c| c.to_string()).collect();
        let remote =
            low_level::serving::RemotePolicy::connect_as(addr, key.as_deref(), robot, cameras)?;
        Ok(Pi0Policy::new(Box::new(remote), url.to_string()))
    }

    pub fn new(policy: Box<dyn low_level::ChunkPolicy>, label: String) -> Pi0Policy {
        // openpi's own servers send no image size: render at the model's usual 224.
        let size = policy.image_size().unwrap_or(224);
        Pi0Policy {
            image_size: (size as u32).clamp(1, sim::scene::MAX_IMAGE_SIZE),
            cameras: scene_cameras(policy.cameras()),
            policy,
            label,
        }
    }
}

impl Pi0Policy {
    /// Recorded in episode reports ("pi0:checkpoints/pi0", "ws://127.0.0.1:8000").
    pub fn name(&self) -> String {
        self.label.clone()
    }

    /// The image size the policy wants its observations at.
    pub fn image_size(&self) -> u32 {
        self.image_size
    }

    /// The scene's cameras the policy takes, in its order: only these are rendered for it.
    pub fn cameras(&self) -> &[String] {
        &self.cameras
    }

    /// Up to `horizon` actions for `command` from this observation (a chunk of the model's
    /// length, cut to `horizon`); the caller executes the first ones and asks again.
    pub fn chunk(
        &mut self,
        obs: Observation,
        command: &str,
        horizon: usize,
    ) -> anyhow::Result<Vec<Action>> {
        let chunk = self.policy.infer_chunk(&model_observation(obs, command))?;
        robot_actions(&chunk, horizon)
    }
}

/// The scene cameras among those a model names, or the default pair when it names none of them
/// (a server that does not say; a camera of another robot stays masked as it always was).
pub fn scene_cameras(named: Option<Vec<String>>) -> Vec<String> {
    let mut cams: Vec<String> = named
        .unwrap_or_default()
        .into_iter()
        .filter(|c| sim::scene::ALL_CAMERAS.contains(&c.as_str()))
        .collect();
    if cams.is_empty() {
        cams = sim::scene::CAMERAS.iter().map(|c| c.to_string()).collect();
    }
    cams
}

/// The sim's observation as the model's: camera images by name (their pixels moved, not
/// copied), state, the command as prompt.
fn model_observation(obs: Observation, command: &str) -> low_level::Observation {
    low_level::Observation {
        state: obs.state.to_vec(),
        images: model_images(obs),
        prompt: command.to_string(),
    }
}

/// The sim's camera images as the policy's and the planner's image type, by name.
pub fn model_images(obs: Observation) -> BTreeMap<String, low_level::Image> {
    obs.images
        .into_iter()
        .map(|(name, img)| {
            let image = low_level::Image::U8 {
                height: img.height as usize,
                width: img.width as usize,
                data: img.data,
            };
            (name, image)
        })
        .collect()
}

fn robot_actions(chunk: &low_level::ActionChunk, horizon: usize) -> anyhow::Result<Vec<Action>> {
    chunk
        .actions
        .iter()
        .take(horizon)
        .map(|a| {
            a.as_slice().try_into().map_err(|_| {
                anyhow::anyhow!(
                    "the policy produces {}-dim actions; this robot takes {ACTION_DIM}",
                    a.len()
                )
            })
        })
        .collect()
}

/// A low-level policy as a user names it (`--policy`, the API's `policy`), parsed once where
/// it comes in: `expert`, `pi0:DIR` for a checkpoint folder, or `ws://HOST:PORT[?robot=R]` for
/// a policy server.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum PolicySpec {
    Expert,
    Checkpoint(PathBuf),
    Server(String),
}

impl std::str::FromStr for PolicySpec {
    type Err = String;

    /// Checks the spec without loading it (a folder must hold a `config.json`), so a typo fails
    /// a request or a command up front and not each episode.
    fn from_str(spec: &str) -> Result<PolicySpec, String> {
        match spec {
            "expert" => Ok(PolicySpec::Expert),
            s if s.starts_with("pi0:") => {
                let dir = Path::new(&s[4..]);
                if dir.join("config.json").is_file() {
                    Ok(PolicySpec::Checkpoint(dir.to_path_buf()))
                } else {
                    Err(format!(
                        "{}: no config.json there, so not a π0 checkpoint folder",
                        dir.display()
                    ))
                }
            }
            s if s.starts_with("ws://") && s.len() > 5 => Ok(PolicySpec::Server(s.to_string())),
            other => Err(format!(
                "unknown policy {other:?}: use \"expert\", \"pi0:CHECKPOINT_DIR\" or \"ws://HOST:PORT\""
            )),
        }
    }
}

impl std::fmt::Display for PolicySpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PolicySpec::Expert => write!(f, "expert"),
            PolicySpec::Checkpoint(dir) => write!(f, "pi0:{}", dir.display()),
            PolicySpec::Server(url) => write!(f, "{url}"),
        }
    }
}

impl PolicySpec {
    /// A fresh low level for one episode: checkpoints come from `models`, loaded once and
    /// shared, and draw their flow noise from `noise_seed` (the episode's layout seed, so that
    /// an evaluation repeats); a server gets a connection of its own, and draws its own.
    pub fn low_level(
        &self,
        models: &crate::models::Models,
        noise_seed: u64,
    ) -> anyhow::Result<LowLevel> {
        Ok(match self {
            PolicySpec::Expert => LowLevel::expert(),
            PolicySpec::Checkpoint(dir) => {
                let policy = low_level::SeededPolicy::new(models.policy(dir)?, noise_seed);
                LowLevel::Learned(Pi0Policy::new(Box::new(policy), self.to_string()))
            }
            PolicySpec::Server(url) => LowLevel::Learned(Pi0Policy::connect(url)?),
        })
    }
}
