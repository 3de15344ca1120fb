//! Training the VLM with π0's machinery (`low_level::train::optim`: AdamW, warmup + cosine,
//! clipping, EMA; the same `metrics.jsonl` lines): next-token cross-entropy on the answer,
//! checkpoints every K steps that resume exactly (weights, EMA, moments, step, RNG). Two kinds
//! of data: the planner's (demonstrations, the answer the segment's command) and the
//! pre-training mixture from the simulator (`mixture`: detection, pointing, VQA, next command).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use low_level::model::nn::Mode;
use low_level::model::weights::{MapSource, RandomSource};
use low_level::train::optim::{self, AdamW, AdamWConfig, Ema};
use low_level::train::{Progress, StepLog, TrainingRun};
use low_level::WeightDtype;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::checkpoint;
use super::config::VlmConfig;
use super::data::PlannerData;
use super::mixture::MixtureData;
use super::model::Vlm;
use super::text::PlannerTokenizer;
use super::{Result, VlmError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannerTrainConfig {
    pub steps: u64,
    pub batch: usize,
    pub peak_lr: f64,
    pub end_lr: f64,
    pub warmup: u64,
    pub adamw: AdamWConfig,
    pub clip_norm: f64,
    pub ema_decay: f64,
    pub save_every: u64,
    pub val_every: u64,
    pub val_batches: usize,
    pub val_fraction: f64,
    pub augment: bool,
    /// Share of training examples shown with blank cameras, so that the planner learns what
    /// the prompt says instead of memorising scenes (the datasets hold only a few hundred).
    #[serde(default)]
    pub image_dropout: f64,
    pub seed: u64,
    /// A folder whose vision tower a run from random weights starts from (`pi0 probe-vision
    /// --save`, or any VLM folder), every other weight random as without it. Kept for the
    /// record: a resumed or fine-tuned run has its own weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_tower: Option<PathBuf>,
    /// Train everything but the vision tower, which keeps the weights it starts with.
    #[serde(default)]
    pub freeze_tower: bool,
    /// Weight of the grounding loss ([`Vlm::losses`](super::Vlm::losses)) beside the answer's;
    /// 0 trains on the answers alone. The logged and validated losses stay the answer's, so
    /// that runs with and without it compare.
    #[serde(default)]
    pub grounding_weight: f64,
}

impl Default for PlannerTrainConfig {
    fn default() -> Self {
        PlannerTrainConfig {
            steps: 2000,
            batch: 16,
            peak_lr: 1e-3,
            end_lr: 1e-4,
            warmup: 100,
            adamw: AdamWConfig::default(),
            clip_norm: 1.0,
            ema_decay: 0.99,
            save_every: 500,
            val_every: 100,
            val_batches: 4,
            val_fraction: 0.05,
            augment: true,
            image_dropout: 0.0,
            seed: 0,
            init_tower: None,
            freeze_tower: false,
            grounding_weight: 0.0,
        }
    }
}

/// What a run trains on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum DataSpec {
    /// Demonstration datasets with per-frame annotations: the planner's next command.
    Planner(Vec<PathBuf>),
    /// The pre-training mixture (`pi0 mixture`), validated on a held-out one.
    Mixture {
        train: PathBuf,
        val: Option<PathBuf>,
        /// PaliGemma location bins.
        bins: usize,
        /// The skills asked (all when empty): the planner fine-tunes on `next` and the
        /// progress questions of the same frames.
        #[serde(default)]
        skills: Vec<super::mixture::Skill>,
    },
}

/// The examples of a run, opened from its [`DataSpec`].
pub enum RunData {
    Planner(PlannerData),
    Mixture {
        train: Box<MixtureData>,
        val: Option<Box<MixtureData>>,
    },
}

impl RunData {
    fn open(spec: &DataSpec, val_fraction: f64, seed: u64) -> Result<RunData> {
        Ok(match spec {
            DataSpec::Planner(roots) => {
                RunData::Planner(PlannerData::open(roots, val_fraction, seed)?)
            }
            DataSpec::Mixture {
                train,
                val,
                bins,
                skills,
            } => RunData::Mixture {
                train: Box::new(MixtureData::open(train, *bins, skills, seed)?),
                val: val
                    .as_deref()
                    .map(|v| MixtureData::open(v, *bins, skills, seed ^ 0x7a1).map(Box::new))
                    .transpose()?,
            },
        })
    }

    pub fn train_len(&self) -> usize {
        match self {
            RunData::Planner(d) => d.train.len(),
            RunData::Mixture { train, .. } => train.examples.len(),
        }
    }

    pub fn val_len(&self) -> usize {
        match self {
            RunData::Planner(d) => d.val.len(),
            RunData::Mixture { val, .. } => val.as_ref().map_or(0, |v| v.examples.len()),
        }
    }

    fn cameras(&self) -> Vec<String> {
        match self {
            RunData::Planner(d) => d.datasets[0]
                .image_keys()
                .iter()
                .map(|k| {
                    k.strip_prefix(low_level::lerobot::dataset::IMAGE_PREFIX)
                        .unwrap_or(k)
                        .to_string()
                })
                .collect(),
            RunData::Mixture { train, .. } => train.cameras(),
        }
    }

    fn corpus(&self) -> Vec<String> {
        match self {
            RunData::Planner(d) => d.corpus(),
            RunData::Mixture { train, val } => {
                let mut corpus = train.corpus();
                corpus.extend(val.iter().flat_map(|v| v.corpus()));
                corpus
            }
        }
    }

    fn tokenizer(&self, out: &Path) -> Result<PlannerTokenizer> {
        match self {
            RunData::Planner(_) => PlannerTokenizer::train(&self.corpus(), out),
            RunData::Mixture { train, .. } => {
                let added = super::locations::tokens(train.bins);
                PlannerTokenizer::train_with_added(&self.corpus(), &added, out)
            }
        }
    }

    /// A training batch of `n` examples.
    fn train_batch(
        &self,
        n: usize,
        cfg: &VlmConfig,
        tok: &PlannerTokenizer,
        train: &PlannerTrainConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<super::model::VlmInputs> {
        match self {
            RunData::Planner(d) => {
                let picks = d.draw(n, rng);
                let examples: Vec<_> = picks.iter().map(|&i| &d.train[i]).collect();
                d.batch(&examples, cfg, tok, train.augment, train.image_dropout, rng)
            }
            RunData::Mixture { train: m, .. } => {
                let examples: Vec<_> = (0..n)
                    .map(|_| &m.examples[rand::Rng::gen_range(rng, 0..m.examples.len())])
                    .collect();
                m.batch(&examples, cfg, tok)
            }
        }
    }

    /// A held-out batch, drawn from `rng`.
    fn val_batch(
        &self,
        n: usize,
        cfg: &VlmConfig,
        tok: &PlannerTokenizer,
        rng: &mut ChaCha8Rng,
    ) -> Result<super::model::VlmInputs> {
        match self {
            RunData::Planner(d) => {
                let examples: Vec<_> = (0..n)
                    .map(|_| &d.val[rand::Rng::gen_range(rng, 0..d.val.len())])
                    .collect();
                d.batch(&examples, cfg, tok, false, 0.0, rng)
            }
            RunData::Mixture { val, .. } => {
                let v = val
                    .as_ref()
                    .ok_or_else(|| VlmError::Input("no held-out mixture".into()))?;
                let examples: Vec<_> = (0..n)
                    .map(|_| &v.examples[rand::Rng::gen_range(rng, 0..v.examples.len())])
                    .collect();
                v.batch(&examples, cfg, tok)
            }
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    step: u64,
    rng_seed: u64,
    rng_word_pos: u128,
    config: PlannerTrainConfig,
    /// The planner's datasets (runs from before `data`).
    #[serde(default)]
    datasets: Vec<PathBuf>,
    #[serde(default)]
    data: Option<DataSpec>,
}

pub struct PlannerRun {
    pub cfg: PlannerTrainConfig,
    pub model_cfg: VlmConfig,
    pub data: RunData,
    spec: DataSpec,
    pub out: PathBuf,
    model: Vlm,
    vars: Vec<(String, Var)>,
    opt: AdamW,
    ema: Ema,
    tok: PlannerTokenizer,
    rng: ChaCha8Rng,
    pub step: u64,
}

/// `model` with its vision tower's weights as constants, so that no gradient flows into or
/// through the tower, and the training variables without them.
fn without_tower_grads(model: &Vlm, vars: Vec<(String, Var)>) -> Result<(Vlm, Vec<(String, Var)>)> {
    let is_tower = |k: &str| k.starts_with(super::model::VISION);
    let tensors: HashMap<String, Tensor> = vars
        .iter()
        .map(|(k, v)| {
            let t = v.as_tensor();
            (k.clone(), if is_tower(k) { t.detach() } else { t.clone() })
        })
        .collect();
    let model = Vlm::new(&model.cfg, &mut MapSource { tensors }, super::model::LM)?;
    Ok((
        model,
        vars.into_iter().filter(|(k, _)| !is_tower(k)).collect(),
    ))
}

fn io(path: &Path, e: std::io::Error) -> VlmError {
    VlmError::Io(path.to_path_buf(), e)
}

impl PlannerRun {
    /// A new run: random weights of `model_cfg` (its vocabulary sized to a tokenizer trained on
    /// the data, its cameras the data's) or `init`, a VLM checkpoint to fine-tune: its
    /// tokenizer, with the words of the data it lacks added (their embedding rows new), and
    /// the larger of its and `model_cfg`'s prompt and answer budgets.
    pub fn new(
        cfg: PlannerTrainConfig,
        mut model_cfg: VlmConfig,
        spec: DataSpec,
        out: &Path,
        init: Option<&Path>,
    ) -> Result<PlannerRun> {
        std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
        let data = RunData::open(&spec, cfg.val_fraction, cfg.seed)?;
        let tok_path = out.join("tokenizer.json");
        let base = match init {
            Some(dir) => {
                let from = dir.join("tokenizer.json");
                let tok = PlannerTokenizer::extended(&from, &data.corpus(), &tok_path)?;
                let mut base = checkpoint::load(dir, &low_level::device::default())?.0;
                if tok.vocab_size() > base.cfg.vocab_size {
                    base = base.with_vocab(tok.vocab_size(), cfg.seed)?;
                }
                base.cfg.max_prompt_len = base.cfg.max_prompt_len.max(model_cfg.max_prompt_len);
                base.cfg.max_target_len = base.cfg.max_target_len.max(model_cfg.max_target_len);
                base
            }
            None => {
                // The VLM looks at the cameras the data has (the preset's names are
                // PaliGemma-era defaults).
                model_cfg.cameras = data.cameras();
                let tok = data.tokenizer(&tok_path)?;
                model_cfg.vocab_size = tok.vocab_size();
                let dev = low_level::device::default();
                let mut random = RandomSource::new(cfg.seed, WeightDtype::F32, &dev);
                match &cfg.init_tower {
                    None => Vlm::new(&model_cfg, &mut random, super::model::LM)?,
                    Some(dir) => {
                        let mut src = checkpoint::WithTower::open(dir, random, &dev)?;
                        let vlm = Vlm::new(&model_cfg, &mut src, super::model::LM)?;
                        src.check_all_taken()?;
                        vlm
                    }
                }
            }
        };
        let tok = PlannerTokenizer::from_file(&tok_path)?;
        let (mut model, mut vars) = base.to_trainable()?;
        if cfg.freeze_tower {
            (model, vars) = without_tower_grads(&model, vars)?;
        }
        let opt = AdamW::new(cfg.adamw, &vars)?;
        let ema = Ema::new(cfg.ema_decay, &vars)?;
        Ok(PlannerRun {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            model_cfg: model.cfg.clone(),
            cfg,
            data,
            spec,
            out: out.to_path_buf(),
            model,
            vars,
            opt,
            ema,
            tok,
            step: 0,
        })
    }

    /// Continues the run saved in `out/latest`.
    pub fn resume(out: &Path) -> Result<PlannerRun> {
        let dir = out.join("latest");
        let state_path = dir.join("train_state.json");
        let text = std::fs::read_to_string(&state_path).map_err(|e| io(&state_path, e))?;
        let st: TrainState = serde_json::from_str(&text)
            .map_err(|e| VlmError::Input(format!("{}: {e}", state_path.display())))?;
        let (model, _) = checkpoint::load(&dir, &Device::Cpu)?;
        let spec = st
            .data
            .clone()
            .unwrap_or(DataSpec::Planner(st.datasets.clone()));
        let mut run = PlannerRun::new(st.config.clone(), model.cfg.clone(), spec, out, Some(&dir))?;
        let dev = run.model.device().clone();
        let (ema, _) = checkpoint::load(&dir.join("ema"), &dev)?;
        let ema: HashMap<String, Tensor> = ema.params()?.into_iter().collect();
        for (i, (k, _)) in run.vars.iter().enumerate() {
            run.ema.weights[i] = ema
                .get(k)
                .ok_or_else(|| VlmError::Input(format!("{}: EMA lacks {k}", dir.display())))?
                .clone();
        }
        let opt_path = dir.join("optimizer.safetensors");
        let state = candle_core::safetensors::load(&opt_path, &dev)?;
        run.opt.restore(&run.vars, &state, st.step, &opt_path)?;
        run.rng = ChaCha8Rng::seed_from_u64(st.rng_seed);
        run.rng.set_word_pos(st.rng_word_pos);
        run.step = st.step;
        Ok(run)
    }

    pub fn tokenizer(&self) -> &PlannerTokenizer {
        &self.tok
    }

    pub fn model(&self) -> &Vlm {
        &self.model
    }

    pub fn step_once(&mut self) -> Result<StepLog> {
        let t0 = Instant::now();
        let mut rng = self.rng.clone();
        let inputs = self
            .data
            .train_batch(
                self.cfg.batch,
                &self.model_cfg,
                &self.tok,
                &self.cfg,
                &mut rng,
            )?
            .to_device(self.model.device())?;
        self.rng = rng;
        // The grounding scores only where they are trained: a run without them logs what it
        // did before.
        let (loss, grounding) = if self.cfg.grounding_weight > 0.0 {
            let l = self.model.losses(&inputs, Mode::Train)?;
            (l.answer, l.grounding)
        } else {
            (self.model.loss(&inputs, Mode::Train)?, None)
        };
        let grads = match &grounding {
            Some(g) => (&loss + (g * self.cfg.grounding_weight)?)?.backward()?,
            None => loss.backward()?,
        };
        let (norm, scale) = optim::clip_scale(&self.vars, &grads, self.cfg.clip_norm)?;
        let lr = optim::learning_rate(
            self.step,
            self.cfg.warmup,
            self.cfg.steps,
            self.cfg.peak_lr,
            self.cfg.end_lr,
        );
        self.opt.update(&self.vars, &grads, scale, lr)?;
        self.ema.update(&self.vars)?;
        self.step += 1;
        Ok(StepLog {
            step: self.step,
            loss: loss.to_scalar::<f32>()? as f64,
            lr,
            grad_norm: norm,
            samples_per_s: self.cfg.batch as f64 / t0.elapsed().as_secs_f64(),
            val_loss: None,
            aux_loss: grounding
                .map(|g| g.to_scalar::<f32>().map(f64::from))
                .transpose()?,
        })
    }

    /// Mean loss over held-out examples, the same ones every time.
    pub fn validate(&self) -> Result<Option<f64>> {
        if self.data.val_len() == 0 || self.cfg.val_batches == 0 {
            return Ok(None);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ 0x5eed_0fa1);
        let mut total = 0.0;
        for _ in 0..self.cfg.val_batches {
            let inputs = self
                .data
                .val_batch(self.cfg.batch, &self.model_cfg, &self.tok, &mut rng)?
                .to_device(self.model.device())?;
            total += self.model.loss(&inputs, Mode::Infer)?.to_scalar::<f32>()? as f64;
        }
        Ok(Some(total / self.cfg.val_batches as f64))
    }

    /// `out/step_N`, and `out/latest` as links to it.
    pub fn save(&self) -> Result<PathBuf> {
        let dir = self.out.join(format!("step_{:06}", self.step));
        self.save_into(&dir)?;
        low_level::train::publish_latest(&self.out, &dir)?;
        Ok(dir)
    }

    fn save_into(&self, dir: &Path) -> Result<()> {
        checkpoint::save(dir, &self.model, self.tok.path())?;
        // The weights that do not train (a frozen tower) are their own average.
        let mut ema: HashMap<String, Tensor> = self.model.params()?.into_iter().collect();
        ema.extend(
            self.vars
                .iter()
                .zip(&self.ema.weights)
                .map(|((k, _), w)| (k.clone(), w.clone())),
        );
        let ema = Vlm::new(
            &self.model_cfg,
            &mut MapSource { tensors: ema },
            super::model::LM,
        )?;
        checkpoint::save(&dir.join("ema"), &ema, self.tok.path())?;
        let opt_path = dir.join("optimizer.safetensors");
        candle_core::safetensors::save(&self.opt.state(&self.vars)?, &opt_path)?;
        let st = TrainState {
            step: self.step,
            rng_seed: self.cfg.seed,
            rng_word_pos: self.rng.get_word_pos(),
            config: self.cfg.clone(),
            datasets: match &self.spec {
                DataSpec::Planner(roots) => roots.clone(),
                DataSpec::Mixture { .. } => Vec::new(),
            },
            data: Some(self.spec.clone()),
        };
        let p = dir.join("train_state.json");
        std::fs::write(&p, serde_json::to_string_pretty(&st).expect("serializes"))
            .map_err(|e| io(&p, e))
    }

    /// Trains to `stop_at` (at most `cfg.steps`) with π0's loop
    /// (`low_level::train::train_until`).
    pub fn run_until(&mut self, stop_at: u64, on_step: impl FnMut(&StepLog)) -> Result<()> {
        low_level::train::train_until(self, stop_at, on_step)
    }
}

impl TrainingRun for PlannerRun {
    type Error = VlmError;
    fn progress(&self) -> Progress<'_> {
        Progress {
            step: self.step,
            total_steps: self.cfg.steps,
            val_every: self.cfg.val_every,
            save_every: self.cfg.save_every,
            out: &self.out,
        }
    }
    fn step_once(&mut self) -> Result<StepLog> {
        PlannerRun::step_once(self)
    }
    fn validate(&self) -> Result<Option<f64>> {
        PlannerRun::validate(self)
    }
    fn save(&self) -> Result<PathBuf> {
        PlannerRun::save(self)
    }
}
