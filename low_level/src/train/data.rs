//! The training data: LeRobot datasets mixed with weights proportional to frames^0.43, split by
//! episode into training and held-out sets, turned into model batches (images resized with pad
//! to the model's size in [-1, 1], state and actions normalized and zero-padded to the max dims,
//! the prompt tokenized, and the action chunk's validity mask).

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use rand::Rng;

use super::TrainConfig;
use crate::error::{Error, Result};
use crate::lerobot::dataset::IMAGE_PREFIX;
use crate::lerobot::dataset::{LeRobotDataset, PromptSource};
use crate::model::ModelInputs;
use crate::transforms::normalize::{NormMode, NormStats, Stats};
use crate::transforms::preprocess::{self, Image};
use crate::transforms::tokenize::PromptTokenizer;
use crate::Pi0Config;

/// Chunk offsets between the delta actions that enter the norm stats.
const DELTA_STATS_STRIDE: usize = 7;

pub struct Mixture {
    pub roots: Vec<PathBuf>,
    pub datasets: Vec<LeRobotDataset>,
    /// Sampling weight per dataset (sums to 1).
    pub weights: Vec<f64>,
    train: Vec<Vec<usize>>,
    val: Vec<Vec<usize>>,
    annotation_prob: f64,
    horizon: usize,
}

/// A model batch.
pub struct Batch {
    pub inputs: ModelInputs,
    /// (B, H, max_action_dim), normalized.
    pub actions: Tensor,
    /// (B, H, 1): 1 where the chunk's step is inside the episode.
    pub mask: Tensor,
}

impl Batch {
    pub fn to_device(&self, dev: &Device) -> Result<Batch> {
        Ok(Batch {
            inputs: self.inputs.to_device(dev)?,
            actions: self.actions.to_device(dev)?,
            mask: self.mask.to_device(dev)?,
        })
    }
}

fn dataset_err(e: crate::lerobot::dataset::DatasetError) -> Error {
    Error::Input(e.to_string())
}

impl Mixture {
    pub fn open(roots: &[PathBuf], cfg: &TrainConfig, model: &Pi0Config) -> Result<Mixture> {
        if roots.is_empty() {
            return Err(Error::Input("no datasets to train on".into()));
        }
        let mut datasets = Vec::new();
        let (mut train, mut val) = (Vec::new(), Vec::new());
        for (d, root) in roots.iter().enumerate() {
            // A changed file is refused before any step trains on it.
            crate::lerobot::dataset::checksums::verify(root).map_err(dataset_err)?;
            let ds = LeRobotDataset::open(root).map_err(dataset_err)?;
            // Whole episodes are held out, chosen by a seeded shuffle.
            let n_ep = ds.episodes.len();
            let n_val = if n_ep > 1 {
                ((n_ep as f64 * cfg.val_fraction).ceil() as usize).min(n_ep - 1)
            } else {
                0
            };
            let order = super::shuffled(n_ep, cfg.val_seed.unwrap_or(cfg.seed) ^ d as u64);
            let held: std::collections::BTreeSet<usize> = order[..n_val].iter().copied().collect();
            let (mut tr, mut va) = (Vec::new(), Vec::new());
            for (e, ep) in ds.episodes.iter().enumerate() {
                let frames = ep.from..ep.to;
                if held.contains(&e) {
                    va.extend(frames);
                } else {
                    tr.extend(frames);
                }
            }
            if tr.is_empty() {
                return Err(Error::Input(format!(
                    "{}: no frames to train on",
                    root.display()
                )));
            }
            train.push(tr);
            val.push(va);
            datasets.push(ds);
        }
        let raw: Vec<f64> = train
            .iter()
            .map(|t| (t.len() as f64).powf(cfg.mixture_exponent))
            .collect();
        let sum: f64 = raw.iter().sum();
        Ok(Mixture {
            roots: roots.to_vec(),
            weights: raw.iter().map(|w| w / sum).collect(),
            datasets,
            train,
            val,
            annotation_prob: cfg.annotation_prob,
            horizon: model.chunk_size,
        })
    }

    /// The datasets must fit the model: their state/action dims and cameras.
    pub fn check_model(&self, cfg: &Pi0Config) -> Result<()> {
        for (ds, root) in self.datasets.iter().zip(&self.roots) {
            if ds.state_dim() != cfg.state_dim || ds.action_dim() != cfg.action_dim {
                return Err(Error::Input(format!(
                    "{}: state/action dims {}/{}, the model's robot has {}/{}",
                    root.display(),
                    ds.state_dim(),
                    ds.action_dim(),
                    cfg.state_dim,
                    cfg.action_dim
                )));
            }
            for key in ds.image_keys() {
                let cam = key.strip_prefix(IMAGE_PREFIX).unwrap_or(key);
                if !cfg.cameras.iter().any(|c| c == cam) {
                    return Err(Error::Input(format!(
                        "{}: camera {cam} is not one of the model's {:?}",
                        root.display(),
                        cfg.cameras
                    )));
                }
            }
        }
        Ok(())
    }

    /// Every prompt a sample can get (tasks and annotations): the tokenizer's corpus.
    pub fn prompts(&self) -> Vec<String> {
        let mut out = Vec::new();
        for ds in &self.datasets {
            out.extend(ds.tasks.iter().cloned());
            for i in 0..ds.len() {
                let a = ds.annotation(i);
                if !a.is_empty() && out.last().map(String::as_str) != Some(a) {
                    out.push(a.to_string());
                }
            }
        }
        out.sort();
        out.dedup();
        out
    }

    /// Mean and std (and 1%/99% quantiles) of state and actions over the training frames, the
    /// actions as the model sees them: deltas from the chunk's first state on `delta_mask`'s dims.
    pub fn norm_stats(&self, delta_mask: &[bool]) -> NormStats {
        let collect = |get: &dyn Fn(&LeRobotDataset, usize) -> Vec<f32>| {
            let mut rows = Vec::new();
            for (ds, frames) in self.datasets.iter().zip(&self.train) {
                for &i in frames {
                    rows.push(get(ds, i));
                }
            }
            stats(&rows)
        };
        if delta_mask.is_empty() {
            return NormStats {
                state: collect(&|ds, i| ds.state(i).to_vec()),
                actions: collect(&|ds, i| ds.action(i).to_vec()),
            };
        }
        // Delta actions depend on how far into the chunk they are, so their stats are taken over
        // chunks, as openpi's (every DELTA_STATS_STRIDE-th offset, to bound the memory).
        let mut rows = Vec::new();
        for (ds, frames) in self.datasets.iter().zip(&self.train) {
            for &i in frames {
                for k in (0..self.horizon).step_by(DELTA_STATS_STRIDE) {
                    let mut a = ds.chunk_action(i, k).0.to_vec();
                    preprocess::delta_actions(delta_mask, ds.state(i), &mut a);
                    rows.push(a);
                }
            }
        }
        NormStats {
            state: collect(&|ds, i| ds.state(i).to_vec()),
            actions: stats(&rows),
        }
    }

    fn pick<R: Rng>(&self, sets: &[Vec<usize>], rng: &mut R) -> (usize, usize) {
        let mut u: f64 = rng.gen();
        let mut d = 0;
        while d + 1 < self.weights.len() && (u >= self.weights[d] || sets[d].is_empty()) {
            u -= self.weights[d];
            d += 1;
        }
        let frames = &sets[d];
        (d, frames[rng.gen_range(0..frames.len())])
    }

    pub fn draw_train<R: Rng>(&self, n: usize, rng: &mut R) -> Vec<(usize, usize)> {
        (0..n).map(|_| self.pick(&self.train, rng)).collect()
    }

    /// `None` when nothing is held out.
    /// The held-out frames of each dataset (indices into its frames).
    pub fn val_frames(&self) -> &[Vec<usize>] {
        &self.val
    }

    pub fn draw_val<R: Rng>(&self, n: usize, rng: &mut R) -> Option<Vec<(usize, usize)>> {
        if self.val.iter().all(Vec::is_empty) {
            return None;
        }
        Some((0..n).map(|_| self.pick(&self.val, rng)).collect())
    }

    pub fn batch<R: Rng>(
        &self,
        picks: &[(usize, usize)],
        cfg: &Pi0Config,
        tok: &PromptTokenizer,
        norm: &NormStats,
        augment: bool,
        rng: &mut R,
    ) -> Result<Batch> {
        let dev = Device::Cpu;
        let (b, h, s) = (picks.len(), cfg.chunk_size, cfg.image_size);
        let mut images = vec![Vec::with_capacity(b * 3 * s * s); cfg.cameras.len()];
        let mut image_masks = vec![Vec::with_capacity(b); cfg.cameras.len()];
        let (mut ids, mut token_masks) = (Vec::new(), Vec::new());
        let (mut state, mut actions, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        for &(d, i) in picks {
            let ds = &self.datasets[d];
            let sample = ds
                .sample(
                    i,
                    self.horizon,
                    PromptSource {
                        annotation_prob: self.annotation_prob,
                    },
                    rng,
                )
                .map_err(dataset_err)?;
            for (c, cam) in cfg.cameras.iter().enumerate() {
                let found = sample
                    .images
                    .iter()
                    .find(|(k, ..)| k.strip_prefix(IMAGE_PREFIX).unwrap_or(k) == cam);
                match found {
                    Some(&(_, ref rgb, (hh, w))) => {
                        let mut rgb = rgb.clone();
                        if augment {
                            super::augment::augment(&mut rgb, hh as usize, w as usize, cam, rng);
                        }
                        let img = Image::U8 {
                            height: hh as usize,
                            width: w as usize,
                            data: rgb,
                        };
                        images[c].extend(preprocess::image_to_model(&img, cam, s)?);
                        image_masks[c].push(true);
                    }
                    None => {
                        images[c].extend(preprocess::missing_image(s));
                        image_masks[c].push(false);
                    }
                }
            }
            let t = tok.encode(&sample.prompt)?;
            ids.extend(t.ids);
            token_masks.push(t.mask);
            let mut st = sample.state.clone();
            norm.state.normalize("state", &mut st, NormMode::MeanStd)?;
            state.extend(preprocess::pad_vector(&st, cfg.max_state_dim, "state")?);
            for (a, valid) in sample.actions.iter().zip(&sample.action_mask) {
                let mut a = a.clone();
                preprocess::delta_actions(&cfg.delta_action_mask, &sample.state, &mut a);
                norm.actions
                    .normalize("actions", &mut a, NormMode::MeanStd)?;
                actions.extend(preprocess::pad_vector(&a, cfg.max_action_dim, "actions")?);
                mask.push(if *valid { 1f32 } else { 0.0 });
            }
        }
        let images = images
            .into_iter()
            .map(|v| Tensor::from_vec(v, (b, 3, s, s), &dev))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Batch {
            inputs: ModelInputs {
                images,
                image_masks,
                tokens: Tensor::from_vec(ids, (b, cfg.max_token_len), &dev)?,
                token_masks,
                state: Tensor::from_vec(state, (b, cfg.max_state_dim), &dev)?,
            },
            actions: Tensor::from_vec(actions, (b, h, cfg.max_action_dim), &dev)?,
            mask: Tensor::from_vec(mask, (b, h, 1), &dev)?,
        })
    }
}

/// The loss over the robot's real action dims and the valid chunk steps.
pub fn masked_mean(per_element: &Tensor, mask: &Tensor, action_dim: usize) -> Result<Tensor> {
    let real = per_element.narrow(2, 0, action_dim)?;
    let mask = mask.to_dtype(real.dtype())?;
    let total = real.broadcast_mul(&mask)?.sum_all()?;
    let count = (mask.sum_all()? * action_dim as f64)?;
    Ok((total / count.maximum(1.0)?)?)
}

fn stats(rows: &[Vec<f32>]) -> Stats {
    let dims = rows.first().map_or(0, Vec::len);
    let n = rows.len().max(1) as f64;
    let mut mean = vec![0f64; dims];
    for r in rows {
        for (m, v) in mean.iter_mut().zip(r) {
            *m += *v as f64 / n;
        }
    }
    let mut var = vec![0f64; dims];
    for r in rows {
        for ((s, v), m) in var.iter_mut().zip(r).zip(&mean) {
            *s += (*v as f64 - m).powi(2) / n;
        }
    }
    let quantile = |q: f64| -> Vec<f32> {
        (0..dims)
            .map(|d| {
                let mut col: Vec<f32> = rows.iter().map(|r| r[d]).collect();
                col.sort_by(f32::total_cmp);
                col.get(((col.len() as f64 - 1.0) * q).round() as usize)
                    .copied()
                    .unwrap_or(0.0)
            })
            .collect()
    };
    Stats {
        mean: mean.iter().map(|&m| m as f32).collect(),
        std: var.iter().map(|&v| v.sqrt() as f32).collect(),
        q01: Some(quantile(0.01)),
        q99: Some(quantile(0.99)),
        min: None,
        max: None,
    }
}
