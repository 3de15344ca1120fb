//! Planner examples from the demonstration datasets: at every frame the target is the segment
//! command being carried out (its `annotation`), the prompt built from the task and the commands
//! issued before it with their durations (the one in force with its time so far); at the first
//! frame of a segment the prompt holds only the ones before it, and after an episode's last
//! segment the target is `done`. Those frames are where the planner is asked in an episode, so
//! half of each batch is drawn from them. The targets are the demonstrations' own order: train
//! on datasets collected in the house order for a planner that follows it.

use std::path::PathBuf;

use low_level::lerobot::dataset::{LeRobotDataset, IMAGE_PREFIX};
use low_level::transforms::preprocess::{image_to_model, Image};
use rand::Rng;

use super::config::VlmConfig;
use super::model::VlmInputs;
use super::text::{self, PlannerTokenizer, DONE};
use super::{Result, VlmError};
use crate::Issued;

/// One example: a frame of a dataset, what was finished before it, and the answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Example {
    pub dataset: usize,
    pub frame: usize,
    pub task: String,
    pub issued: Vec<Issued>,
    pub target: String,
    /// The first frame of a segment (or the `done` frame): a decision point.
    pub decision: bool,
}

pub struct PlannerData {
    pub roots: Vec<PathBuf>,
    pub datasets: Vec<LeRobotDataset>,
    pub train: Vec<Example>,
    pub val: Vec<Example>,
    /// Indices into `train` of the decision points.
    decisions: Vec<usize>,
}

/// Every example of one episode (frames `from..to` of `ds`).
fn episode_examples(ds: &LeRobotDataset, d: usize, from: usize, to: usize) -> Vec<Example> {
    let fps = ds.info.fps.max(1) as f64;
    let mut out = Vec::with_capacity(to - from + 1);
    // (command, its first frame)
    let mut segments: Vec<(String, usize)> = Vec::new();
    // Every segment of a demonstration finished; the last one only at a decision frame.
    let issued_until = |segments: &[(String, usize)], i: usize, decision: bool| -> Vec<Issued> {
        segments
            .iter()
            .enumerate()
            .map(|(k, (text, start))| {
                let end = segments.get(k + 1).map_or(i, |s| s.1);
                Issued {
                    text: text.clone(),
                    seconds: (end - start) as f64 / fps,
                    finished: k + 1 < segments.len() || decision,
                }
            })
            .collect()
    };
    for i in from..to {
        let a = ds.annotation(i).to_string();
        let decision = segments.last().map(|s| s.0.as_str()) != Some(a.as_str());
        if decision {
            out.push(Example {
                dataset: d,
                frame: i,
                task: ds.task(i).to_string(),
                issued: issued_until(&segments, i, true),
                target: a.clone(),
                decision: true,
            });
            segments.push((a, i));
        } else {
            out.push(Example {
                dataset: d,
                frame: i,
                task: ds.task(i).to_string(),
                issued: issued_until(&segments, i, false),
                target: a,
                decision: false,
            });
        }
    }
    if to > from && !segments.is_empty() {
        out.push(Example {
            dataset: d,
            frame: to - 1,
            task: ds.task(to - 1).to_string(),
            issued: issued_until(&segments, to, true),
            target: DONE.to_string(),
            decision: true,
        });
    }
    out
}

impl PlannerData {
    /// Opens the datasets; `val_fraction` of each one's episodes (a seeded choice) are held out.
    pub fn open(roots: &[PathBuf], val_fraction: f64, seed: u64) -> Result<PlannerData> {
        if roots.is_empty() {
            return Err(VlmError::Input(
                "no datasets to train the planner on".into(),
            ));
        }
        let (mut datasets, mut train, mut val) = (Vec::new(), Vec::new(), Vec::new());
        for (d, root) in roots.iter().enumerate() {
            let ds = LeRobotDataset::open(root)
                .map_err(|e| VlmError::Input(format!("{}: {e}", root.display())))?;
            let n = ds.episodes.len();
            let n_val = if n > 1 {
                ((n as f64 * val_fraction).ceil() as usize).min(n - 1)
            } else {
                0
            };
            let mut order: Vec<usize> = (0..n).collect();
            let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(
                seed ^ (d as u64) << 32,
            );
            for i in (1..n).rev() {
                order.swap(i, rng.gen_range(0..=i));
            }
            for (e, ep) in ds.episodes.iter().enumerate() {
                let ex = episode_examples(&ds, d, ep.from, ep.to);
                if order[..n_val].contains(&e) {
                    val.extend(ex);
                } else {
                    train.extend(ex);
                }
            }
            datasets.push(ds);
        }
        if train.is_empty() {
            return Err(VlmError::Input("the datasets hold no frames".into()));
        }
        let decisions = (0..train.len()).filter(|&i| train[i].decision).collect();
        Ok(PlannerData {
            roots: roots.to_vec(),
            datasets,
            train,
            val,
            decisions,
        })
    }

    /// Every prompt and target text, for training a tokenizer.
    pub fn corpus(&self) -> Vec<String> {
        let mut c: Vec<String> = self
            .train
            .iter()
            .chain(&self.val)
            .flat_map(|e| [text::prompt(&e.task, &e.issued), e.target.clone()])
            .chain(text::prompt_words())
            .collect();
        c.sort();
        c.dedup();
        c
    }

    /// Half uniform over frames, half over decision points.
    pub fn draw<R: Rng>(&self, n: usize, rng: &mut R) -> Vec<usize> {
        let decisions = &self.decisions;
        (0..n)
            .map(|_| {
                if !decisions.is_empty() && rng.gen_bool(0.5) {
                    decisions[rng.gen_range(0..decisions.len())]
                } else {
                    rng.gen_range(0..self.train.len())
                }
            })
            .collect()
    }

    /// The camera images of an example, HWC RGB with their size, in the planner's camera order
    /// (`None` where the dataset has no such camera).
    pub fn images(&self, ex: &Example, cfg: &VlmConfig) -> Result<Vec<Option<Image>>> {
        self.frame_images(ex.dataset, ex.frame, cfg)
    }

    /// [`images`](Self::images) of frame `frame` of dataset `dataset`.
    pub fn frame_images(
        &self,
        dataset: usize,
        frame: usize,
        cfg: &VlmConfig,
    ) -> Result<Vec<Option<Image>>> {
        let ds = &self.datasets[dataset];
        cfg.cameras
            .iter()
            .map(|cam| {
                let Some(c) = ds
                    .image_keys()
                    .iter()
                    .position(|k| k.strip_prefix(IMAGE_PREFIX).unwrap_or(k) == cam)
                else {
                    return Ok(None);
                };
                let (rgb, (h, w)) = ds
                    .image(c, frame)
                    .map_err(|e| VlmError::Input(e.to_string()))?;
                Ok(Some(Image::U8 {
                    height: h as usize,
                    width: w as usize,
                    data: rgb,
                }))
            })
            .collect()
    }

    /// A batch of examples as model inputs; `augment` applies openpi's image augmentation, and
    /// blanks all of an example's cameras with probability `image_dropout`.
    pub fn batch<R: Rng>(
        &self,
        examples: &[&Example],
        cfg: &VlmConfig,
        tok: &PlannerTokenizer,
        augment: bool,
        image_dropout: f64,
        rng: &mut R,
    ) -> Result<VlmInputs> {
        let (b, s) = (examples.len(), cfg.image_size);
        let mut images = vec![Vec::with_capacity(b * 3 * s * s); cfg.cameras.len()];
        let mut rows = Vec::with_capacity(b);
        for ex in examples {
            let blank = image_dropout > 0.0 && rng.gen_bool(image_dropout.min(1.0));
            for (c, img) in self.images(ex, cfg)?.into_iter().enumerate() {
                let img = if blank { None } else { img };
                let cam = &cfg.cameras[c];
                match img {
                    Some(Image::U8 {
                        height,
                        width,
                        mut data,
                    }) => {
                        if augment {
                            low_level::train::augment::augment(&mut data, height, width, cam, rng);
                        }
                        let img = Image::U8 {
                            height,
                            width,
                            data,
                        };
                        images[c].extend(image_to_model(&img, cam, s)?);
                    }
                    _ => images[c].extend(low_level::transforms::preprocess::missing_image(s)),
                }
            }
            let prompt = text::prompt(&ex.task, &ex.issued);
            let row = tok.row(&prompt, &ex.target, cfg.max_prompt_len, cfg.max_target_len)?;
            rows.push(row);
        }
        VlmInputs::assemble(images, rows, s)
    }
}
