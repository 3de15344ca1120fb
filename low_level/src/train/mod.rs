//! Training π0 on LeRobot datasets, the paper's recipe at the scale of these machines: several
//! datasets mixed with weights proportional to n^0.43, each sample's prompt the task name or the
//! segment annotation, H-step action chunks with their validity mask at episode ends, the
//! flow-matching loss over the robot's real action dims, AdamW with warmup + cosine decay,
//! clipping at a global norm of 1, an EMA of the weights, a held-out split of episodes with a
//! validation loss, and checkpoints that resume exactly (weights, EMA, optimizer moments, step,
//! RNG position).

pub mod augment;
pub mod data;
pub mod optim;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::lerobot::checkpoint;
use crate::model::flow;
use crate::model::nn::Mode;
use crate::model::weights::{keys, MapSource};
use crate::model::Pi0Model;
use crate::transforms::normalize::NormStats;
use crate::Pi0Config;
use data::Mixture;
use optim::{AdamW, AdamWConfig, Ema};

/// Which weights train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Trainable {
    #[default]
    All,
    /// Everything but the SigLIP tower (the projector still trains).
    FreezeVision,
    /// The action expert and the state/action/time projections only.
    ExpertOnly,
}

impl Trainable {
    fn includes(self, key: &str) -> bool {
        match self {
            Trainable::All => true,
            Trainable::FreezeVision => !key.starts_with(keys::VISION),
            Trainable::ExpertOnly => {
                key.starts_with(keys::EXPERT) || !key.starts_with("paligemma_with_expert.")
            }
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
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
    /// Share of each dataset's episodes held out for validation.
    pub val_fraction: f64,
    /// Probability that a sample's prompt is its segment annotation rather than the task.
    pub annotation_prob: f64,
    /// Dataset weights are proportional to frames^exponent (the paper's 0.43).
    pub mixture_exponent: f64,
    /// openpi's image augmentation on training batches (never on validation ones).
    #[serde(default = "yes")]
    pub augment: bool,
    /// Mixed precision: the linear layers' and attention's products round their operands to
    /// bf16 on AMX (`amx_train`), as torch's autocast does; weights, gradients and the
    /// optimizer stay f32. Without AMX on the CPU it has no effect.
    #[serde(default)]
    pub bf16_products: bool,
    pub trainable: Trainable,
    pub seed: u64,
    /// The seed of the held-out split (`seed` when unset). A fine-tune of a checkpoint trained
    /// on the same data passes that run's seed here, so its validation episodes stay unseen.
    #[serde(default)]
    pub val_seed: Option<u64>,
    /// (noise, flow time) draws per observation in a training step, sharing one prefix pass
    /// (`flow::loss_draws`); 1 is the joint forward over [prefix ; suffix] lerobot runs.
    #[serde(default = "one")]
    pub draws: usize,
    /// A fresh run's VLM part (vision tower, projector, embedding, backbone) and tokenizer from
    /// this pre-trained VLM folder (`pi0 pretrain-vlm`, or a PaliGemma one), the action expert
    /// fresh, as π0 starts from PaliGemma. Unused when fine-tuning or resuming a checkpoint.
    #[serde(default)]
    pub init_vlm: Option<PathBuf>,
}

fn one() -> usize {
    1
}

impl Default for TrainConfig {
    /// Values for the small presets on CPU; openpi's π0 uses peak 2.5e-5 over 30k steps.
    fn default() -> Self {
        TrainConfig {
            steps: 1000,
            batch: 8,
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
            annotation_prob: 0.5,
            mixture_exponent: 0.43,
            augment: true,
            bf16_products: false,
            trainable: Trainable::All,
            seed: 0,
            val_seed: None,
            draws: 1,
            init_vlm: None,
        }
    }
}

fn yes() -> bool {
    true
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StepLog {
    pub step: u64,
    pub loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
    pub samples_per_s: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub val_loss: Option<f64>,
    /// A second objective's training loss beside `loss`, where the run has one (the VLM's
    /// grounding loss).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aux_loss: Option<f64>,
}

/// What is saved beside the weights so that a run resumes exactly.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    step: u64,
    rng_seed: u64,
    rng_word_pos: u128,
    config: TrainConfig,
    datasets: Vec<PathBuf>,
}

pub struct Run {
    pub cfg: TrainConfig,
    pub model_cfg: Pi0Config,
    pub data: Mixture,
    pub out: PathBuf,
    model: Pi0Model,
    vars: Vec<(String, Var)>,
    /// Indices into `vars` of the weights that train.
    train_idx: Vec<usize>,
    opt: AdamW,
    ema: Ema,
    norm: NormStats,
    tokenizer: PathBuf,
    tok: crate::transforms::tokenize::PromptTokenizer,
    rng: ChaCha8Rng,
    pub step: u64,
}

fn io(path: &Path, e: std::io::Error) -> Error {
    Error::io(path, e)
}

impl Run {
    /// A new run over `datasets`: from `init` (a checkpoint to fine-tune; `model_cfg`'s
    /// `delta_action_mask`, when set, replaces its own) or random weights of `model_cfg`; norm
    /// stats from the training episodes; the tokenizer given, or one trained on the datasets'
    /// tasks and annotations.
    pub fn new(
        cfg: TrainConfig,
        model_cfg: Pi0Config,
        datasets: &[PathBuf],
        out: &Path,
        init: Option<&Path>,
        tokenizer: Option<&Path>,
    ) -> Result<Run> {
        std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
        let dev = crate::device::default();
        // A fine-tune's shapes (its chunk length above all) are the checkpoint's.
        let init_model = init
            .map(|dir| -> Result<Pi0Model> {
                let mut base = checkpoint::load_model(dir, &dev)?;
                // Fine-tuning may switch to delta actions; it never silently drops them.
                if !model_cfg.delta_action_mask.is_empty() {
                    base.cfg.delta_action_mask = model_cfg.delta_action_mask.clone();
                    base.cfg.validate()?;
                }
                Ok(base)
            })
            .transpose()?;
        let data = Mixture::open(
            datasets,
            &cfg,
            init_model.as_ref().map_or(&model_cfg, |m| &m.cfg),
        )?;
        let tok = out.join("tokenizer.json");
        let prompts = data.prompts();
        // A VLM start brings its tokenizer, as π0 takes PaliGemma's.
        let vlm_tokenizer = match (&init_model, &cfg.init_vlm) {
            (None, Some(dir)) if tokenizer.is_none() => Some(dir.join("tokenizer.json")),
            _ => None,
        };
        match tokenizer.or(vlm_tokenizer.as_deref()) {
            Some(t) if t != tok => {
                std::fs::copy(t, &tok).map_err(|e| io(t, e))?;
            }
            Some(_) => {}
            None => crate::transforms::tokenize::train_word_level(&prompts, &tok)?,
        }
        let base = match init_model {
            Some(base) => base,
            None => {
                // A fresh model's token budget fits the longest prompt of the data (the text
                // positions carry no weights, so this changes no shapes).
                let mut model_cfg = model_cfg;
                let counter =
                    crate::transforms::tokenize::PromptTokenizer::from_file(&tok, usize::MAX)?;
                let longest = prompts
                    .iter()
                    .map(|p| counter.count(p))
                    .collect::<Result<Vec<_>>>()?
                    .into_iter()
                    .max()
                    .unwrap_or(0);
                if longest > model_cfg.max_token_len {
                    tracing::info!(
                        "max_token_len {} -> {longest} to fit the data's prompts",
                        model_cfg.max_token_len
                    );
                    model_cfg.max_token_len = longest;
                }
                let fresh = crate::model::weights::RandomSource::new(
                    cfg.seed,
                    crate::WeightDtype::F32,
                    &dev,
                );
                match &cfg.init_vlm {
                    None => {
                        let mut fresh = fresh;
                        Pi0Model::new(&model_cfg, &mut fresh)?
                    }
                    Some(dir) => {
                        let weights = dir.join("model.safetensors");
                        let mut src =
                            crate::model::weights::VlmInitSource::open(&weights, fresh, &dev)?;
                        model_cfg.vocab_size = src.vocab_size()?;
                        let model = Pi0Model::new(&model_cfg, &mut src)?;
                        tracing::info!(
                            "{} tensors from the VLM in {}, {} fresh (the action expert and \
                             projections)",
                            src.from_vlm.len(),
                            dir.display(),
                            src.fresh_keys.len()
                        );
                        model
                    }
                }
            }
        };
        let model_cfg = base.cfg.clone();
        data.check_model(&model_cfg)?;
        let norm = data.norm_stats(&model_cfg.delta_action_mask);
        let (mut model, vars) = base.to_trainable()?;
        if cfg.bf16_products && !crate::cpu::amx::available() {
            tracing::warn!("bf16 products asked for, but this CPU has no AMX: training in f32");
        }
        model.set_bf16_products(cfg.bf16_products);
        let train_idx = (0..vars.len())
            .filter(|&i| cfg.trainable.includes(&vars[i].0))
            .collect::<Vec<_>>();
        let trained: Vec<(String, Var)> = train_idx.iter().map(|&i| vars[i].clone()).collect();
        let opt = AdamW::new(cfg.adamw, &trained)?;
        let ema = Ema::new(cfg.ema_decay, &vars)?;
        let prompt_tok =
            crate::transforms::tokenize::PromptTokenizer::from_file(&tok, model_cfg.max_token_len)?;
        Ok(Run {
            tok: prompt_tok,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            model_cfg,
            data,
            out: out.to_path_buf(),
            model,
            vars,
            train_idx,
            opt,
            ema,
            norm,
            tokenizer: tok,
            step: 0,
        })
    }

    /// Continues the run saved in `out/latest`.
    pub fn resume(out: &Path) -> Result<Run> {
        let dir = out.join("latest");
        let state_path = dir.join("train_state.json");
        let text = std::fs::read_to_string(&state_path).map_err(|e| io(&state_path, e))?;
        let st: TrainState =
            serde_json::from_str(&text).map_err(|e| Error::json(&state_path, e))?;
        let mut run = Run::new(
            st.config.clone(),
            checkpoint::load_model(&dir, &Device::Cpu)?.cfg,
            &st.datasets,
            out,
            Some(&dir),
            Some(&dir.join("tokenizer.json")),
        )?;
        run.norm = NormStats::load(&dir.join("norm_stats.json"))?;
        let dev = run.model.device().clone();
        let ema = checkpoint::load_model(&dir.join("ema"), &dev)?;
        let ema_params: HashMap<String, Tensor> = ema.params()?.into_iter().collect();
        for (i, (k, _)) in run.vars.iter().enumerate() {
            run.ema.weights[i] = ema_params
                .get(k)
                .ok_or_else(|| Error::Input(format!("{}: EMA weights lack {k}", dir.display())))?
                .to_dtype(DType::F32)?;
        }
        let opt_path = dir.join("optimizer.safetensors");
        let opt_state = candle_core::safetensors::load(&opt_path, &dev)?;
        let trained = run.trained_vars();
        run.opt.restore(&trained, &opt_state, st.step, &opt_path)?;
        run.rng = ChaCha8Rng::seed_from_u64(st.rng_seed);
        run.rng.set_word_pos(st.rng_word_pos);
        run.step = st.step;
        Ok(run)
    }

    fn trained_vars(&self) -> Vec<(String, Var)> {
        self.train_idx
            .iter()
            .map(|&i| self.vars[i].clone())
            .collect()
    }

    fn loss_on(
        &self,
        picks: &[(usize, usize)],
        rng: &mut ChaCha8Rng,
        mode: Mode,
    ) -> Result<Tensor> {
        let augment = self.cfg.augment && mode == Mode::Train;
        let b = self
            .data
            .batch(picks, &self.model_cfg, &self.tok, &self.norm, augment, rng)?
            .to_device(self.model.device())?;
        let draws = if mode == Mode::Train {
            self.cfg.draws
        } else {
            1
        };
        if draws <= 1 {
            let noise = flow::sample_noise(&self.model_cfg, picks.len(), rng, self.model.device())?;
            let t = flow::sample_time(&self.model_cfg, picks.len(), rng)?;
            let out = flow::loss(&self.model, &b.inputs, &b.actions, &noise, &t, mode)?;
            return data::masked_mean(&out.per_element, &b.mask, self.model_cfg.action_dim);
        }
        let draws = (0..draws)
            .map(|_| {
                Ok(flow::Draw {
                    noise: flow::sample_noise(
                        &self.model_cfg,
                        picks.len(),
                        rng,
                        self.model.device(),
                    )?,
                    t: flow::sample_time(&self.model_cfg, picks.len(), rng)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let losses = flow::loss_draws(&self.model, &b.inputs, &b.actions, &draws, mode)?
            .iter()
            .map(|per_element| data::masked_mean(per_element, &b.mask, self.model_cfg.action_dim))
            .collect::<Result<Vec<_>>>()?;
        Ok((Tensor::stack(&losses, 0)?.mean_all())?)
    }

    /// One optimizer step; returns its log line (without validation).
    pub fn step_once(&mut self) -> Result<StepLog> {
        let t0 = Instant::now();
        let mut rng = self.rng.clone();
        let picks = self.data.draw_train(self.cfg.batch, &mut rng);
        let loss = self.loss_on(&picks, &mut rng, Mode::Train)?;
        self.rng = rng;
        let grads = loss.backward()?;
        let trained = self.trained_vars();
        let (norm, scale) = optim::clip_scale(&trained, &grads, self.cfg.clip_norm)?;
        let lr = optim::learning_rate(
            self.step,
            self.cfg.warmup,
            self.cfg.steps,
            self.cfg.peak_lr,
            self.cfg.end_lr,
        );
        self.opt.update(&trained, &grads, scale, lr)?;
        self.ema.update(&self.vars)?;
        self.step += 1;
        Ok(StepLog {
            step: self.step,
            loss: loss.to_scalar::<f32>()? as f64,
            lr,
            grad_norm: norm,
            samples_per_s: self.cfg.batch as f64 / t0.elapsed().as_secs_f64(),
            val_loss: None,
            aux_loss: None,
        })
    }

    /// Mean loss over held-out batches drawn with a fixed seed (the same batches every time).
    pub fn validate(&self) -> Result<Option<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ 0x5eed_0fa1);
        let mut total = 0f64;
        for _ in 0..self.cfg.val_batches {
            let Some(picks) = self.data.draw_val(self.cfg.batch, &mut rng) else {
                return Ok(None);
            };
            total += self
                .loss_on(&picks, &mut rng, Mode::Infer)?
                .to_scalar::<f32>()? as f64;
        }
        Ok((self.cfg.val_batches > 0).then(|| total / self.cfg.val_batches as f64))
    }

    /// Saves weights, EMA weights, optimizer state and run state into `out/step_N` and
    /// `out/latest` (written aside, then swapped in, so a crash leaves the previous one).
    pub fn save(&self) -> Result<PathBuf> {
        let dir = self.out.join(format!("step_{:06}", self.step));
        self.save_into(&dir)?;
        // Hard links, so a 3.3B run does not write 13 GB twice.
        publish_latest(&self.out, &dir)?;
        Ok(dir)
    }

    fn save_into(&self, dir: &Path) -> Result<()> {
        checkpoint::save(dir, &self.model, Some(&self.norm), Some(&self.tokenizer))?;
        let ema: HashMap<String, Tensor> = self
            .vars
            .iter()
            .zip(&self.ema.weights)
            .map(|((k, _), w)| (k.clone(), w.clone()))
            .collect();
        let ema_model = Pi0Model::new(&self.model_cfg, &mut MapSource { tensors: ema })?;
        checkpoint::save(
            &dir.join("ema"),
            &ema_model,
            Some(&self.norm),
            Some(&self.tokenizer),
        )?;
        let opt_path = dir.join("optimizer.safetensors");
        candle_core::safetensors::save(&self.opt.state(&self.trained_vars())?, &opt_path)?;
        let st = TrainState {
            step: self.step,
            rng_seed: self.cfg.seed,
            rng_word_pos: self.rng.get_word_pos(),
            config: self.cfg.clone(),
            datasets: self.data.roots.clone(),
        };
        let p = dir.join("train_state.json");
        std::fs::write(
            &p,
            serde_json::to_string_pretty(&st).expect("state serializes"),
        )
        .map_err(|e| io(&p, e))
    }

    /// Runs to `cfg.steps`, validating and saving on their periods and at the end, appending
    /// to `metrics.jsonl`; `on_step` sees every log line.
    pub fn run(&mut self, on_step: impl FnMut(&StepLog)) -> Result<()> {
        self.run_until(self.cfg.steps, on_step)
    }

    /// As [`run`](Self::run), but stops (saved) at `stop_at` if that comes first, to be
    /// continued by [`resume`](Self::resume) with the same schedule.
    pub fn run_until(&mut self, stop_at: u64, on_step: impl FnMut(&StepLog)) -> Result<()> {
        train_until(self, stop_at, on_step)
    }
}

/// Where a run stands, as the shared loop reads it.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    /// Steps taken, and the schedule's length.
    pub step: u64,
    pub total_steps: u64,
    pub val_every: u64,
    pub save_every: u64,
    /// The run's folder (`metrics.jsonl` goes there).
    pub out: &'a Path,
}

/// A training run as the shared loop ([`train_until`]) drives it: π0's [`Run`] and the
/// planner's.
pub trait TrainingRun {
    type Error: From<Error>;
    fn progress(&self) -> Progress<'_>;
    fn step_once(&mut self) -> std::result::Result<StepLog, Self::Error>;
    fn validate(&self) -> std::result::Result<Option<f64>, Self::Error>;
    fn save(&self) -> std::result::Result<PathBuf, Self::Error>;
}

impl TrainingRun for Run {
    type Error = Error;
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
        Run::step_once(self)
    }
    fn validate(&self) -> Result<Option<f64>> {
        Run::validate(self)
    }
    fn save(&self) -> Result<PathBuf> {
        Run::save(self)
    }
}

/// Trains to `stop_at` (at most the schedule's length), validating and saving on their periods
/// and at the end (and at `stop_at`, so that a resume continues there), appending each step's
/// line to `metrics.jsonl`; `on_step` sees every line.
pub fn train_until<T: TrainingRun>(
    run: &mut T,
    stop_at: u64,
    mut on_step: impl FnMut(&StepLog),
) -> std::result::Result<(), T::Error> {
    let p = run.progress();
    let (total, val_every, save_every) = (p.total_steps, p.val_every, p.save_every);
    let stop_at = stop_at.min(total);
    let metrics = p.out.join("metrics.jsonl");
    drop_lines_after(&metrics, p.step).map_err(|e| io(&metrics, e))?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics)
        .map_err(|e| io(&metrics, e))?;
    while run.progress().step < stop_at {
        let mut log = run.step_once()?;
        if !log.loss.is_finite() {
            return Err(
                Error::Input(format!("the loss is {} at step {}", log.loss, log.step)).into(),
            );
        }
        let step = run.progress().step;
        let last = step == total;
        let every = |n: u64| n > 0 && step.is_multiple_of(n);
        if every(val_every) || last {
            log.val_loss = run.validate()?;
        }
        use std::io::Write;
        writeln!(
            f,
            "{}",
            serde_json::to_string(&log).expect("log serializes")
        )
        .map_err(|e| io(&metrics, e))?;
        on_step(&log);
        if every(save_every) || last || step == stop_at {
            run.save()?;
        }
    }
    Ok(())
}

/// Removes the lines of steps after `step` from a metrics file: those a run stopped without a
/// save logged, which its resume from the last save logs again.
fn drop_lines_after(metrics: &Path, step: u64) -> std::io::Result<()> {
    let text = match std::fs::read_to_string(metrics) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| serde_json::from_str::<StepLog>(l).map_or(true, |log| log.step <= step))
        .collect();
    if kept.len() < text.lines().count() {
        let mut out = kept.join("\n");
        out.push('\n');
        std::fs::write(metrics, out)?;
    }
    Ok(())
}

/// Makes `out/latest` the files of `dir` (hard links, a copy where the filesystem has none),
/// written aside and then swapped in, so a crash leaves the previous one.
pub fn publish_latest(out: &Path, dir: &Path) -> Result<()> {
    let latest = out.join("latest");
    let tmp = out.join(".latest.tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    link_tree(dir, &tmp)?;
    let _ = std::fs::remove_dir_all(&latest);
    std::fs::rename(&tmp, &latest).map_err(|e| io(&latest, e))
}

fn link_tree(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).map_err(|e| io(to, e))?;
    for entry in std::fs::read_dir(from).map_err(|e| io(from, e))? {
        let entry = entry.map_err(|e| io(from, e))?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if src.is_dir() {
            link_tree(&src, &dst)?;
        } else if std::fs::hard_link(&src, &dst).is_err() {
            std::fs::copy(&src, &dst).map_err(|e| io(&src, e))?;
        }
    }
    Ok(())
}

/// A random draw that is the same for a seed: used by `Mixture` for the episode split.
pub(crate) fn shuffled(n: usize, seed: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        v.swap(i, rng.gen_range(0..=i));
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run killed after its step-4 save but past step 6 resumes at 4: the lines of 5 and 6,
    /// which it logs again, go.
    #[test]
    fn a_resume_drops_the_metrics_of_unsaved_steps() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let line = |step| {
            serde_json::to_string(&StepLog {
                step,
                loss: 1.0 / step as f64,
                lr: 1e-4,
                grad_norm: 1.0,
                samples_per_s: 10.0,
                val_loss: None,
                aux_loss: None,
            })
            .unwrap()
        };
        let all: Vec<String> = (1..=6).map(line).collect();
        std::fs::write(&path, all.join("\n") + "\n").unwrap();
        drop_lines_after(&path, 6).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            all.join("\n") + "\n"
        );
        drop_lines_after(&path, 4).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            all[..4].join("\n") + "\n"
        );
        drop_lines_after(&dir.path().join("absent.jsonl"), 0).unwrap();
    }
}
