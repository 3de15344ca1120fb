//! The robot-facing policy: model + pre/post-processing + norm stats + tokenizer.
//! `infer(observation) -> action chunk [H][action_dim]`, unnormalized and cut to the robot's dims.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::lerobot::checkpoint;
use crate::lerobot::dataset::LeRobotDataset;
use crate::model::flow;
use crate::model::{ModelInputs, Pi0Model};
use crate::transforms::normalize::{NormMode, NormStats};
use crate::transforms::preprocess::{self, Image};
use crate::transforms::tokenize::PromptTokenizer;

/// One observation from the robot (or the simulator).
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Camera name (as in `Pi0Config::cameras`, optionally with lerobot's `observation.images.`
    /// prefix) -> image of any size; a camera the model expects but that is absent is masked.
    pub images: BTreeMap<String, Image>,
    /// The raw (unnormalized) proprio state, `state_dim` long.
    pub state: Vec<f32>,
    pub prompt: String,
}

impl Observation {
    /// Frame `i` of a recorded dataset as the robot saw it: every camera decoded, the state,
    /// and the segment's annotation as the prompt (the episode's task where it has none).
    pub fn from_frame(ds: &LeRobotDataset, i: usize) -> Result<Observation> {
        if i >= ds.len() {
            return Err(Error::Input(format!(
                "frame {i} is past the dataset's {} frames",
                ds.len()
            )));
        }
        let mut images = BTreeMap::new();
        for (c, key) in ds.image_keys().iter().enumerate() {
            let (data, (h, w)) = ds.image(c, i).map_err(|e| Error::Input(e.to_string()))?;
            images.insert(
                key.clone(),
                Image::U8 {
                    height: h as usize,
                    width: w as usize,
                    data,
                },
            );
        }
        let prompt = match ds.annotation(i) {
            "" => ds.task(i),
            a => a,
        };
        Ok(Observation {
            images,
            state: ds.state(i).to_vec(),
            prompt: prompt.to_string(),
        })
    }

    /// An observation kept as files, the form `tools/check_lerobot_export.py` reads too: one
    /// `<camera>.png` per camera present (any size) and `observation.json` holding
    /// `{"state": [...], "prompt": "..."}`. `cameras` are the names to look for.
    pub fn from_folder(dir: &Path, cameras: &[String]) -> Result<Observation> {
        let path = dir.join("observation.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        #[derive(serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Fields {
            state: Vec<f32>,
            prompt: String,
        }
        let f: Fields = serde_json::from_str(&text).map_err(|e| Error::json(&path, e))?;
        let mut images = BTreeMap::new();
        for cam in cameras {
            let png = dir.join(format!("{cam}.png"));
            if !png.is_file() {
                continue;
            }
            let bytes = std::fs::read(&png).map_err(|e| Error::io(&png, e))?;
            let (data, (h, w)) = crate::lerobot::dataset::decode_png(&bytes)
                .map_err(|e| Error::Input(format!("{}: {e}", png.display())))?;
            images.insert(
                cam.clone(),
                Image::U8 {
                    height: h as usize,
                    width: w as usize,
                    data,
                },
            );
        }
        if images.is_empty() {
            return Err(Error::Input(format!(
                "{} holds no image of the cameras {cameras:?} (`<camera>.png`)",
                dir.display()
            )));
        }
        Ok(Observation {
            images,
            state: f.state,
            prompt: f.prompt,
        })
    }
}

/// H actions of `action_dim` each, in the robot's units.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    pub actions: Vec<Vec<f32>>,
}

/// What local and remote π0 policies share: an observation in, an action chunk out, and what
/// the caller must know to build observations.
pub trait ChunkPolicy: Send {
    fn infer_chunk(&mut self, obs: &Observation) -> Result<ActionChunk>;
    /// The square image size the model wants (`None` when the server does not say).
    fn image_size(&self) -> Option<usize>;
    /// The cameras the model takes, by name (`None` when the server does not say).
    fn cameras(&self) -> Option<Vec<String>>;
}

impl ChunkPolicy for Policy {
    fn infer_chunk(&mut self, obs: &Observation) -> Result<ActionChunk> {
        self.infer(obs, None)
    }
    fn image_size(&self) -> Option<usize> {
        Some(self.model.cfg.image_size)
    }
    fn cameras(&self) -> Option<Vec<String>> {
        Some(self.model.cfg.cameras.clone())
    }
}

/// One loaded policy shared by several episodes (`infer` takes `&self`).
impl ChunkPolicy for std::sync::Arc<Policy> {
    fn infer_chunk(&mut self, obs: &Observation) -> Result<ActionChunk> {
        self.infer(obs, None)
    }
    fn image_size(&self) -> Option<usize> {
        Some(self.model.cfg.image_size)
    }
    fn cameras(&self) -> Option<Vec<String>> {
        Some(self.model.cfg.cameras.clone())
    }
}

/// A shared policy that draws each chunk's flow noise from a generator of its own, seeded: an
/// episode run again with the same seed gets the same chunks, so closed-loop evaluations
/// repeat.
pub struct SeededPolicy {
    policy: std::sync::Arc<Policy>,
    rng: rand_chacha::ChaCha8Rng,
}

impl SeededPolicy {
    pub fn new(policy: std::sync::Arc<Policy>, seed: u64) -> SeededPolicy {
        use rand::SeedableRng;
        SeededPolicy {
            policy,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl ChunkPolicy for SeededPolicy {
    fn infer_chunk(&mut self, obs: &Observation) -> Result<ActionChunk> {
        let noise = flow::noise_values(&self.policy.model.cfg, 1, &mut self.rng);
        self.policy.infer(obs, Some(&noise))
    }
    fn image_size(&self) -> Option<usize> {
        Some(self.policy.model.cfg.image_size)
    }
    fn cameras(&self) -> Option<Vec<String>> {
        Some(self.policy.model.cfg.cameras.clone())
    }
}

pub struct Policy {
    pub model: Pi0Model,
    pub norm_stats: Option<NormStats>,
    pub state_norm: NormMode,
    pub action_norm: NormMode,
    tokenizer: Option<PromptTokenizer>,
    tokenizer_path: Option<PathBuf>,
}

impl Policy {
    /// `tokenizer_json` is needed to run text prompts; without norm stats state and actions
    /// pass through unnormalized. Stats are z-scores (π0's MEAN_STD).
    pub fn new(
        model: Pi0Model,
        norm_stats: Option<NormStats>,
        tokenizer_json: Option<&Path>,
    ) -> Result<Self> {
        let norm = norm_stats.map(|ns| (ns, NormMode::MeanStd, NormMode::MeanStd));
        Policy::with_norm(model, norm, tokenizer_json)
    }

    /// [`Policy::new`] with the state's and the actions' normalization modes given.
    pub fn with_norm(
        mut model: Pi0Model,
        norm: Option<(NormStats, NormMode, NormMode)>,
        tokenizer_json: Option<&Path>,
    ) -> Result<Self> {
        let cfg = &model.cfg;
        if let Some((ns, sm, am)) = &norm {
            ns.validate(
                (cfg.state_dim, cfg.max_state_dim, *sm),
                (cfg.action_dim, cfg.max_action_dim, *am),
            )?;
        }
        let packed = crate::exec::prepare(&mut model)?;
        if packed > 0 {
            tracing::debug!("packed {} MiB of weights for CPU inference", packed >> 20);
        }
        let tokenizer = tokenizer_json
            .map(|p| PromptTokenizer::from_file(p, model.cfg.max_token_len))
            .transpose()?;
        let (norm_stats, state_norm, action_norm) = match norm {
            Some((ns, sm, am)) => (Some(ns), sm, am),
            None => (None, NormMode::MeanStd, NormMode::MeanStd),
        };
        Ok(Policy {
            model,
            norm_stats,
            state_norm,
            action_norm,
            tokenizer,
            tokenizer_path: tokenizer_json.map(Path::to_path_buf),
        })
    }

    /// Loads a checkpoint folder: `model.safetensors` + `config.json` (lerobot's or ours), the
    /// norm stats of `norm_stats.json` (openpi's layout, z-scores) or else of a lerobot folder's
    /// processor files (with their modes), and `tokenizer.json` when present.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let mut model = checkpoint::load_model(dir, device)?;
        let lerobot_steps = crate::lerobot::processor::lerobot_processor_steps(dir)?;
        let step = |name| crate::lerobot::processor::lerobot_step(&lerobot_steps, name);
        if let Some(step) = step("relative_actions_processor") {
            let c = &step["config"];
            if c["enabled"].as_bool() == Some(true) {
                let names = c.get("action_names");
                model
                    .cfg
                    .set_relative_actions(c.get("exclude_joints"), names)?;
            } else {
                model.cfg.delta_action_mask.clear();
            }
        }
        let ns_path = dir.join("norm_stats.json");
        let norm = if ns_path.is_file() {
            Some((
                NormStats::load(&ns_path)?,
                NormMode::MeanStd,
                NormMode::MeanStd,
            ))
        } else {
            let lerobot = match step("normalizer_processor") {
                Some(s) => NormStats::from_lerobot_normalizer(dir, s)?,
                None => None,
            };
            if lerobot.is_none() {
                tracing::warn!(
                    "{} has no norm_stats.json, nor a lerobot policy_preprocessor.json with a \
                     normalizer step: state and actions are not normalized",
                    dir.display()
                );
            }
            lerobot
        };
        let tok = crate::transforms::tokenize::for_checkpoint(dir, model.cfg.vocab_size);
        match &tok {
            None => tracing::warn!(
                "{} has no tokenizer.json: the policy will refuse prompts (a model with \
                 PaliGemma's vocabulary uses the one scripts/setup.sh installs)",
                dir.display()
            ),
            Some(t) if !t.starts_with(dir) => {
                tracing::info!("{}: prompts tokenized with {}", dir.display(), t.display())
            }
            Some(_) => {}
        }
        Policy::with_norm(model, norm, tok.as_deref())
    }

    /// Writes the project's checkpoint layout, whose `norm_stats.json` (openpi's) holds z-score
    /// stats: a policy normalized otherwise (a lerobot folder's MIN_MAX, say) is refused rather
    /// than saved into a file that would load as z-scores.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let z = NormMode::MeanStd;
        if self.norm_stats.is_some() && (self.state_norm != z || self.action_norm != z) {
            return Err(Error::Config(format!(
                "this policy normalizes the state as {:?} and the actions as {:?}; norm_stats.json \
                 holds z-score stats only, so it cannot be saved in this layout",
                self.state_norm, self.action_norm
            )));
        }
        checkpoint::save(
            dir,
            &self.model,
            self.norm_stats.as_ref(),
            self.tokenizer_path.as_deref(),
        )
    }

    /// Writes the policy as a lerobot `PI0Policy` folder (`crate::lerobot::export`);
    /// `action_names` are the robot's action features, needed when some actions are deltas.
    pub fn export_lerobot(
        &self,
        out: &Path,
        action_names: Option<&[String]>,
    ) -> Result<crate::lerobot::export::Exported> {
        let parts = crate::lerobot::export::Parts {
            model: &self.model,
            norm: self
                .norm_stats
                .as_ref()
                .map(|ns| (ns, self.state_norm, self.action_norm)),
            tokenizer_json: self.tokenizer_path.as_deref(),
        };
        crate::lerobot::export::export(parts, out, action_names)
    }

    /// Refuses a prompt longer than the model's token budget (which `infer` would truncate).
    pub fn check_prompt(&self, prompt: &str) -> Result<()> {
        let tok = self.tokenizer.as_ref().ok_or_else(|| {
            Error::Input(
                "the policy has no tokenizer.json, so it cannot tokenize the prompt".into(),
            )
        })?;
        let n = tok.count(prompt)?;
        if n > self.model.cfg.max_token_len {
            return Err(Error::Input(format!(
                "the prompt has {n} tokens; the model takes at most {}",
                self.model.cfg.max_token_len
            )));
        }
        Ok(())
    }

    /// The model inputs for a batch of one.
    pub fn prepare(&self, obs: &Observation) -> Result<ModelInputs> {
        let cfg = &self.model.cfg;
        let dev = self.model.device();
        for name in obs.images.keys() {
            let bare = name.strip_prefix("observation.images.").unwrap_or(name);
            if !cfg.cameras.iter().any(|c| c == bare) {
                return Err(Error::Input(format!(
                    "observation has camera `{name}`, which the model does not use (it expects {:?})",
                    cfg.cameras
                )));
            }
        }
        let s = cfg.image_size;
        let (mut images, mut image_masks) = (Vec::new(), Vec::new());
        for cam in &cfg.cameras {
            let img = obs
                .images
                .get(cam)
                .or_else(|| obs.images.get(&format!("observation.images.{cam}")));
            let (data, valid) = match img {
                Some(img) => (preprocess::image_to_model(img, cam, s)?, true),
                None => (preprocess::missing_image(s), false),
            };
            images.push(Tensor::from_vec(data, (1, 3, s, s), dev)?);
            image_masks.push(vec![valid]);
        }
        if obs.state.len() != cfg.state_dim {
            return Err(Error::Input(format!(
                "state has {} dims, the model's robot has {}",
                obs.state.len(),
                cfg.state_dim
            )));
        }
        if let Some(i) = obs.state.iter().position(|x| !x.is_finite()) {
            return Err(Error::Input(format!(
                "state[{i}] is {}: the state must be finite",
                obs.state[i]
            )));
        }
        let mut state = obs.state.clone();
        if let Some(ns) = &self.norm_stats {
            ns.state.normalize("state", &mut state, self.state_norm)?;
        }
        let state = preprocess::pad_vector(&state, cfg.max_state_dim, "state")?;
        let tok = self.tokenizer.as_ref().ok_or_else(|| {
            Error::Input(
                "the policy has no tokenizer.json, so it cannot tokenize the prompt".into(),
            )
        })?;
        let t = tok.encode(&obs.prompt)?;
        Ok(ModelInputs {
            images,
            image_masks,
            tokens: Tensor::from_vec(t.ids, (1, cfg.max_token_len), dev)?,
            token_masks: vec![t.mask],
            state: Tensor::from_vec(state, (1, cfg.max_state_dim), dev)?,
        })
    }

    /// Samples one action chunk. `noise` (chunk_size x max_action_dim, row-major) fixes the
    /// starting point for reproducible results; otherwise it is drawn fresh.
    pub fn infer(&self, obs: &Observation, noise: Option<&[f32]>) -> Result<ActionChunk> {
        let cfg = &self.model.cfg;
        let inputs = self.prepare(obs)?;
        let (h, d) = (cfg.chunk_size, cfg.max_action_dim);
        let noise = match noise {
            Some(n) if n.len() == h * d => {
                Tensor::from_vec(n.to_vec(), (1, h, d), self.model.device())?
            }
            Some(n) => {
                return Err(Error::Input(format!(
                    "noise has {} values, expected chunk_size x max_action_dim = {h} x {d}",
                    n.len()
                )))
            }
            None => flow::sample_noise(cfg, 1, &mut rand::thread_rng(), self.model.device())?,
        };
        let x = flow::sample_actions(&self.model, &inputs, &noise)?;
        let rows: Vec<Vec<f32>> = x.get(0)?.to_dtype(candle_core::DType::F32)?.to_vec2()?;
        let mut actions = Vec::with_capacity(h);
        for row in rows {
            let mut a = row[..cfg.action_dim].to_vec();
            if let Some(ns) = &self.norm_stats {
                ns.actions
                    .unnormalize("actions", &mut a, self.action_norm)?;
            }
            preprocess::absolute_actions(&cfg.delta_action_mask, &obs.state, &mut a);
            actions.push(a);
        }
        // Never hand a robot a NaN: a diverged model or broken stats fail here, loudly.
        if let Some((t, row)) = actions
            .iter()
            .enumerate()
            .find(|(_, r)| r.iter().any(|x| !x.is_finite()))
        {
            return Err(Error::Numerical(format!(
                "the policy produced a non-finite action at step {t} of the chunk: {row:?}"
            )));
        }
        Ok(ActionChunk { actions })
    }
}
