//! Low-level policies behind one trait: the scripted expert (a privileged stand-in until a trained
//! checkpoint exists), a local π0 checkpoint, and a remote policy server speaking openpi's
//! websocket protocol. Each turns (observation, command) into a chunk of joint-position actions.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use sim::expert::{Expert, ExpertStatus};
use sim::{Observation, World, ACTION_DIM};

pub type Action = [f32; ACTION_DIM];

pub trait LowLevelPolicy {
    /// Recorded in episode reports ("expert", "pi0:checkpoints/pi0_sim").
    fn name(&self) -> String;
    /// The image size the policy wants its observations at.
    fn image_size(&self) -> u32;
    /// Up to `horizon` actions for `command` from this observation. The caller executes the
    /// first `executes` of them and then asks again, so a stateful policy must not consume more
    /// than that. An empty chunk means the policy considers the command finished.
    fn chunk(
        &mut self,
        world: &World,
        obs: &Observation,
        command: &str,
        horizon: usize,
        executes: usize,
    ) -> anyhow::Result<Vec<Action>>;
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

impl LowLevelPolicy for ExpertPolicy {
    fn name(&self) -> String {
        "expert".into()
    }

    fn image_size(&self) -> u32 {
        // The expert reads privileged state; observations are rendered for the record only.
        96
    }

    fn chunk(
        &mut self,
        world: &World,
        _obs: &Observation,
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
            // Whole-task prompt: keep taking the oracle's next command.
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

/// π0 as the low-level policy: a checkpoint run in-process on the CPU, or a policy server
/// (this project's `pi0 serve-policy`, or openpi's own) over the websocket protocol.
pub struct Pi0Policy {
    policy: Box<dyn low_level::ChunkPolicy>,
    label: String,
    image_size: u32,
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

    fn new(policy: Box<dyn low_level::ChunkPolicy>, label: String) -> Pi0Policy {
        // openpi's own servers send no image size: render at the model's usual 224.
        let size = policy.image_size().unwrap_or(224);
        Pi0Policy {
            image_size: (size as u32).clamp(1, sim::scene::MAX_IMAGE_SIZE),
            policy,
            label,
        }
    }
}

impl LowLevelPolicy for Pi0Policy {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn image_size(&self) -> u32 {
        self.image_size
    }

    fn chunk(
        &mut self,
        _world: &World,
        obs: &Observation,
        command: &str,
        horizon: usize,
        _executes: usize,
    ) -> anyhow::Result<Vec<Action>> {
        let chunk = self.policy.infer_chunk(&model_observation(obs, command))?;
        robot_actions(&chunk, horizon)
    }
}

/// The sim's observation as the model's: camera images by name, state, the command as prompt.
fn model_observation(obs: &Observation, command: &str) -> low_level::Observation {
    let images: BTreeMap<String, low_level::Image> = obs
        .images
        .iter()
        .map(|(name, img)| {
            (
                name.clone(),
                low_level::Image::U8 {
                    height: img.height as usize,
                    width: img.width as usize,
                    data: img.data.clone(),
                },
            )
        })
        .collect();
    low_level::Observation {
        images,
        state: obs.state.to_vec(),
        prompt: command.to_string(),
    }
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

/// Picks a policy by name: `expert`, `pi0:DIR` for a checkpoint folder, or `ws://HOST:PORT`
/// for a policy server.
pub fn from_spec(spec: &str) -> anyhow::Result<Box<dyn LowLevelPolicy>> {
    match spec {
        "expert" => Ok(Box::new(ExpertPolicy::new())),
        s if s.starts_with("pi0:") => Ok(Box::new(Pi0Policy::load(Path::new(&s[4..]))?)),
        s if s.starts_with("ws://") => Ok(Box::new(Pi0Policy::connect(s)?)),
        other => anyhow::bail!(
            "unknown policy {other:?}: use `expert`, `pi0:CHECKPOINT_DIR` or `ws://HOST:PORT`"
        ),
    }
}

/// Checks a policy spec without loading it, so a typo fails a request or a command up front and
/// not each episode.
pub fn check_spec(spec: &str) -> Result<(), String> {
    match spec {
        "expert" => Ok(()),
        s if s.starts_with("pi0:") => {
            let dir = Path::new(&s[4..]);
            if dir.join("config.json").is_file() {
                Ok(())
            } else {
                Err(format!(
                    "{}: no config.json there, so not a π0 checkpoint folder",
                    dir.display()
                ))
            }
        }
        s if s.starts_with("ws://") && s.len() > 5 => Ok(()),
        other => Err(format!(
            "unknown policy {other:?}: use \"expert\", \"pi0:CHECKPOINT_DIR\" or \"ws://HOST:PORT\""
        )),
    }
}
