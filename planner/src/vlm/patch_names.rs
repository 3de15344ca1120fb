//! Which object is where, patch by patch: each image token of a camera labelled with the name
//! of the object whose centre falls in its patch, `no object` where no object's box reaches, and
//! a linear head on the vision tower's tokens trained to say it (`probe`).
//!
//! It asks the tower alone what the mixture's questions ask through the whole VLM: can it tell
//! a blue cup from a red bowl at this image and patch size? No decoder runs, so a step costs a
//! fraction of a VLM step, and every patch of a frame is an answer where a question is one
//! token. Trained from random weights it measures what the tower can learn to resolve; frozen
//! (`freeze`), what a pre-trained tower already holds, linearly.
//!
//! Named for what is still to put away (`PatchNames::to_put_away`), the labels leave out what
//! the bin, the bag or the gripper already holds, and the trained tower and head read a scene
//! for the planner ([`super::scene_reader`]).

use candle_core::{DType, Device, Tensor, Var, D};
use low_level::model::nn::Mode;
use low_level::train::optim::{self, AdamW, AdamWConfig};
use low_level::transforms::preprocess::image_to_model;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::mixture::{FrameFacts, MixtureData};
use super::model::{Vlm, VISION};
use super::{Result, VlmError};

/// The class of a patch that no object's box reaches.
pub const NO_OBJECT: u32 = 0;
/// A patch left out of the loss and the scores: part of an object's box without its centre
/// (neither clearly that object nor clearly empty), two objects' centres, or a name the
/// training frames never show.
pub const IGNORED: u32 = u32::MAX;

/// The row-major index of the patch of a `side` x `side` grid that holds `[y, x]` (fractions of
/// the image), `None` outside the image.
pub fn patch_index([y, x]: [f64; 2], side: usize) -> Option<usize> {
    if !(0.0..1.0).contains(&y) || !(0.0..1.0).contains(&x) || side == 0 {
        return None;
    }
    let cell = |v: f64| ((v * side as f64) as usize).min(side - 1);
    Some(cell(y) * side + cell(x))
}

/// The object names a probe tells apart; class `k + 1` is `names[k]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PatchNames {
    pub names: Vec<String>,
    /// Name only the objects still to put away, on every patch they cover: a scene reader
    /// takes an object's presence from whichever of its patches is surest, so each of them is
    /// trained. One at its destination or in the gripper is `no object` there.
    #[serde(default)]
    pub to_put_away: bool,
}

impl PatchNames {
    /// Every object name in `facts`, sorted.
    pub fn of<'a>(facts: impl IntoIterator<Item = &'a FrameFacts>) -> PatchNames {
        let mut names: Vec<String> = facts
            .into_iter()
            .flat_map(|f| f.objects.iter().map(|o| o.name.clone()))
            .collect();
        names.sort();
        names.dedup();
        PatchNames {
            names,
            to_put_away: false,
        }
    }

    /// The same names, labelled only where their object is still to put away.
    pub fn to_put_away(self) -> PatchNames {
        PatchNames {
            to_put_away: true,
            ..self
        }
    }

    /// The name of class `c`, `None` for `no object` and out-of-range classes.
    pub fn name(&self, c: u32) -> Option<&str> {
        let k = (c as usize).checked_sub(1)?;
        self.names.get(k).map(String::as_str)
    }

    /// Classes including `no object`.
    pub fn classes(&self) -> usize {
        self.names.len() + 1
    }

    /// Row-major labels of the `side` x `side` patches of `camera` in frame `f`.
    pub fn labels(&self, f: &FrameFacts, camera: &str, side: usize) -> Vec<u32> {
        if self.to_put_away {
            return self.cover_labels(f, camera, side);
        }
        let mut out = vec![NO_OBJECT; side * side];
        let n = side as f64;
        // Boxes first: every patch a box overlaps is unsure ...
        for o in &f.objects {
            let Some(Some([y0, x0, y1, x1])) = o.boxes.get(camera) else {
                continue;
            };
            for r in 0..side {
                for c in 0..side {
                    let (py, px) = (r as f64 / n, c as f64 / n);
                    if *y0 < py + 1.0 / n && *y1 > py && *x0 < px + 1.0 / n && *x1 > px {
                        out[r * side + c] = IGNORED;
                    }
                }
            }
        }
        // ... except the one its centre falls in, which is named, unless two centres share it.
        let mut centres = vec![0u32; side * side];
        for o in &f.objects {
            let Some(Some(centre)) = o.centres.get(camera) else {
                continue;
            };
            let Some(i) = patch_index(*centre, side) else {
                continue;
            };
            centres[i] += 1;
            out[i] = match self.names.binary_search(&o.name) {
                Ok(k) if centres[i] == 1 => k as u32 + 1,
                _ => IGNORED,
            };
        }
        out
    }

    /// [`labels`](Self::labels) for what is still to put away: a patch is an object's where
    /// its box holds the patch's centre or its centre falls in the patch, and no other object
    /// claims the patch so; it is the object's name if the object is still to put away, and
    /// `no object` if not. A patch two objects claim, or that boxes only graze, is left out.
    fn cover_labels(&self, f: &FrameFacts, camera: &str, side: usize) -> Vec<u32> {
        let n = side as f64;
        let mut reach = vec![0u32; side * side];
        let mut claims = vec![0u32; side * side];
        let mut claim: Vec<Option<usize>> = vec![None; side * side];
        for (j, o) in f.objects.iter().enumerate() {
            let Some(Some([y0, x0, y1, x1])) = o.boxes.get(camera) else {
                continue;
            };
            let centre = o
                .centres
                .get(camera)
                .copied()
                .flatten()
                .and_then(|c| patch_index(c, side));
            for r in 0..side {
                for c in 0..side {
                    let (py, px) = (r as f64 / n, c as f64 / n);
                    if !(*y0 < py + 1.0 / n && *y1 > py && *x0 < px + 1.0 / n && *x1 > px) {
                        continue;
                    }
                    let i = r * side + c;
                    reach[i] += 1;
                    let (cy, cx) = (py + 0.5 / n, px + 0.5 / n);
                    let holds = *y0 <= cy && cy < *y1 && *x0 <= cx && cx < *x1;
                    if holds || centre == Some(i) {
                        claims[i] += 1;
                        claim[i] = Some(j);
                    }
                }
            }
        }
        (0..side * side)
            .map(|i| match (reach[i], claims[i], claim[i]) {
                (0, _, _) => NO_OBJECT,
                (_, 1, Some(j)) => {
                    let o = &f.objects[j];
                    if !f.is_to_put_away(o) {
                        NO_OBJECT
                    } else {
                        match self.names.binary_search(&o.name) {
                            Ok(k) => k as u32 + 1,
                            Err(_) => IGNORED,
                        }
                    }
                }
                _ => IGNORED,
            })
            .collect()
    }
}

/// A linear classifier of the tower's tokens.
pub struct PatchHead {
    pub weight: Var,
    pub bias: Var,
}

impl PatchHead {
    /// Small seeded uniform weights (PyTorch's `Linear` default), zero bias.
    pub fn new(width: usize, classes: usize, seed: u64, dev: &Device) -> Result<PatchHead> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9a7c_4ead);
        let a = 1.0 / (width as f32).sqrt();
        let w: Vec<f32> = (0..classes * width).map(|_| rng.gen_range(-a..a)).collect();
        Ok(PatchHead {
            weight: Var::from_tensor(&Tensor::from_vec(w, (classes, width), dev)?)?,
            bias: Var::zeros(classes, DType::F32, dev)?,
        })
    }

    /// (B, N, width) tokens -> (B * N, classes) logits.
    pub fn logits(&self, tokens: &Tensor) -> Result<Tensor> {
        let (b, n, w) = tokens.dims3()?;
        let flat = tokens.reshape((b * n, w))?;
        Ok(flat
            .matmul(&self.weight.as_tensor().t()?)?
            .broadcast_add(self.bias.as_tensor())?)
    }

    /// Cross-entropy over the labelled patches, half its weight on the `no object` ones and
    /// half on the named ones: most patches are empty, and a head that learned only that would
    /// score well on the mean while naming nothing.
    pub fn loss(&self, tokens: &Tensor, labels: &[u32]) -> Result<Tensor> {
        let logits = self.logits(tokens)?;
        let n_empty = labels.iter().filter(|&&l| l == NO_OBJECT).count();
        let n_named = labels
            .iter()
            .filter(|&&l| l != NO_OBJECT && l != IGNORED)
            .count();
        let share = |n: usize, other: usize| match (n, other) {
            (0, _) => 0.0,
            (n, 0) => 1.0 / n as f32,
            (n, _) => 0.5 / n as f32,
        };
        let (w_empty, w_named) = (share(n_empty, n_named), share(n_named, n_empty));
        let weights: Vec<f32> = labels
            .iter()
            .map(|&l| match l {
                NO_OBJECT => w_empty,
                IGNORED => 0.0,
                _ => w_named,
            })
            .collect();
        let picks: Vec<u32> = labels
            .iter()
            .map(|&l| if l == IGNORED { 0 } else { l })
            .collect();
        let dev = logits.device();
        let picks = Tensor::from_vec(picks, (labels.len(), 1), dev)?;
        let weights = Tensor::from_vec(weights, labels.len(), dev)?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let picked = logp.gather(&picks, 1)?.squeeze(1)?;
        Ok(((picked * weights)?.sum_all()? * -1.0)?)
    }

    /// The most likely class of every patch.
    pub fn predict(&self, tokens: &Tensor) -> Result<Vec<u32>> {
        Ok(self.logits(tokens)?.argmax(D::Minus1)?.to_vec1::<u32>()?)
    }

    /// Per image of (B, N, width) tokens, each name's presence: the most probability any of
    /// its N patches gives it. Row `b` holds `classes - 1` values, class 1 first.
    pub fn presence(&self, tokens: &Tensor) -> Result<Vec<Vec<f32>>> {
        let (b, n, _) = tokens.dims3()?;
        let p = candle_nn::ops::softmax(&self.logits(tokens)?, D::Minus1)?;
        let classes = p.dim(1)?;
        let best = p
            .reshape((b, n, classes))?
            .max(1)?
            .narrow(1, 1, classes - 1)?;
        Ok(best.to_vec2::<f32>()?)
    }
}

/// The presence a name needs to be read as in the scene.
pub const SEEN: f32 = 0.5;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeConfig {
    /// The camera whose patches are named.
    pub camera: String,
    pub steps: u64,
    pub batch: usize,
    pub peak_lr: f64,
    pub warmup: u64,
    /// Train the head alone on the tower's tokens as they are.
    pub freeze: bool,
    /// Score the held-out frames every so many steps (and at the end).
    pub eval_every: u64,
    /// Held-out frames scored, spread evenly over the mixture (all when 0).
    pub eval_frames: usize,
    pub seed: u64,
    /// Name only what is still to put away ([`PatchNames::to_put_away`]).
    #[serde(default)]
    pub to_put_away: bool,
}

/// Held-out figures at one step, over the patches the labels settle.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ProbeScores {
    pub step: u64,
    pub seconds: f64,
    /// Mean training loss since the last scores.
    pub train_loss: f64,
    /// Patches holding one object's centre.
    pub named_patches: usize,
    /// ... whose name the head gives exactly,
    pub named_right: usize,
    /// ... whose colour (a name's first word) it gives,
    pub colour_right: usize,
    /// ... whose kind (the rest) it gives,
    pub kind_right: usize,
    /// ... where it says `no object`.
    pub said_none: usize,
    /// Patches no box reaches, and of them those it calls `no object`.
    pub empty_patches: usize,
    pub empty_right: usize,
    /// The share of named patches the commonest name has: what one answer everywhere scores.
    pub commonest: f64,
    /// Frame by frame, what the head reads the scene to hold (a name is read where its
    /// presence reaches [`SEEN`]), against the objects the labels name (in view of the camera):
    /// frames with one or more, and of them those whose most present name is one of them;
    pub frames_named: usize,
    pub top_named: usize,
    /// ... the named objects, and of them those read;
    pub objects_named: usize,
    pub objects_read: usize,
    /// ... names read that the frame does not name;
    pub read_wrongly: usize,
    /// ... frames naming none, and of them those where no name is read.
    pub frames_clear: usize,
    pub clear_read: usize,
}

impl ProbeScores {
    fn pct(n: usize, of: usize) -> f64 {
        100.0 * n as f64 / of.max(1) as f64
    }

    pub fn summary(&self) -> String {
        format!(
            "step {}: name {:.1}% (colour {:.1}%, kind {:.1}%, said none {:.1}%) of {} object \
             patches, commonest name {:.1}%; empty patches called empty {:.1}% of {}; train loss {:.3}",
            self.step,
            Self::pct(self.named_right, self.named_patches),
            Self::pct(self.colour_right, self.named_patches),
            Self::pct(self.kind_right, self.named_patches),
            Self::pct(self.said_none, self.named_patches),
            self.named_patches,
            self.commonest,
            Self::pct(self.empty_right, self.empty_patches),
            self.empty_patches,
            self.train_loss,
        )
    }

    /// The frame-level reading, as a scene reader's user meets it.
    pub fn scene_summary(&self) -> String {
        format!(
            "scenes: most present name right {:.1}% of {} frames; {:.1}% of {} objects read, \
             {} wrong names read; nothing read on {:.1}% of {} frames with nothing",
            Self::pct(self.top_named, self.frames_named),
            self.frames_named,
            Self::pct(self.objects_read, self.objects_named),
            self.objects_named,
            self.read_wrongly,
            Self::pct(self.clear_read, self.frames_clear),
            self.frames_clear,
        )
    }
}

fn colour_and_kind(name: &str) -> (&str, &str) {
    name.split_once(' ').unwrap_or(("", name))
}

/// The camera's images of `frames` (each a mixture's frame) as one (B, 3, S, S) batch.
fn images(frames: &[(&MixtureData, usize)], camera: &str, size: usize) -> Result<Tensor> {
    let mut v = Vec::with_capacity(frames.len() * 3 * size * size);
    for &(data, frame) in frames {
        let img = data.image(camera, frame)?.ok_or_else(|| {
            VlmError::Input(format!(
                "{}: no camera {camera} (it has {})",
                data.root.display(),
                data.cameras().join(", ")
            ))
        })?;
        v.extend(image_to_model(&img, camera, size)?);
    }
    Ok(Tensor::from_vec(
        v,
        (frames.len(), 3, size, size),
        &Device::Cpu,
    )?)
}

/// What a probe leaves: its scorings, and the tower's weights after it.
pub struct Probed {
    pub scores: Vec<ProbeScores>,
    /// The vision tower under PaliGemma's keys (`vision_tower.vision_model.…`), the weights a
    /// VLM can start from (`pi0 pretrain-vlm --init-tower`).
    pub tower: Vec<(String, Tensor)>,
    /// The head and the names of its classes.
    pub head: PatchHead,
    pub names: PatchNames,
}

/// Trains a head (and, unless frozen, the tower of `vlm`) to name each patch of
/// `cfg.camera` in the frames of the `train` mixtures, scoring `val`'s every `eval_every`
/// steps; `on_scores` sees each scoring as it is made. The decoder of `vlm` is not used.
pub fn probe(
    vlm: &Vlm,
    train: &[MixtureData],
    val: &MixtureData,
    cfg: &ProbeConfig,
    mut on_scores: impl FnMut(&ProbeScores),
) -> Result<Probed> {
    if cfg.batch == 0 {
        return Err(VlmError::Config(
            "a probe needs a batch of at least 1 frame".into(),
        ));
    }
    let names = PatchNames::of(train.iter().flat_map(|d| &d.facts));
    let names = if cfg.to_put_away {
        names.to_put_away()
    } else {
        names
    };
    if names.names.is_empty() {
        let roots: Vec<String> = train.iter().map(|d| d.root.display().to_string()).collect();
        return Err(VlmError::Input(format!(
            "{}: their frames name no objects",
            roots.join(", ")
        )));
    }
    let size = vlm.cfg.image_size;
    let patch = vlm.cfg.vision.patch_size;
    let side = size / patch;
    let dev = vlm.device().clone();
    let (model, vars) = vlm.to_trainable()?;
    let head = PatchHead::new(vlm.cfg.vision.hidden_size, names.classes(), cfg.seed, &dev)?;
    let mut trained: Vec<(String, Var)> = if cfg.freeze {
        Vec::new()
    } else {
        vars.into_iter()
            .filter(|(k, _)| k.starts_with(VISION))
            .collect()
    };
    trained.push(("probe.weight".into(), head.weight.clone()));
    trained.push(("probe.bias".into(), head.bias.clone()));
    let mut opt = AdamW::new(AdamWConfig::default(), &trained)?;
    let encode = |images: &Tensor, mode: Mode| -> Result<Tensor> {
        let t = model.vision.encode(&images.to_device(&dev)?, mode)?;
        Ok(if cfg.freeze { t.detach() } else { t })
    };

    let held_out: Vec<usize> = match cfg.eval_frames {
        0 => (0..val.facts.len()).collect(),
        n => {
            let n = n.min(val.facts.len());
            (0..n).map(|i| i * val.facts.len() / n).collect()
        }
    };
    let score = |step: u64, seconds: f64, train_loss: f64| -> Result<ProbeScores> {
        let mut s = ProbeScores {
            step,
            seconds,
            train_loss,
            ..ProbeScores::default()
        };
        let mut counts = vec![0usize; names.classes()];
        for chunk in held_out.chunks(cfg.batch) {
            let facts: Vec<&FrameFacts> = chunk.iter().map(|&i| &val.facts[i]).collect();
            let frames: Vec<(&MixtureData, usize)> = facts.iter().map(|f| (val, f.frame)).collect();
            let tokens = encode(&images(&frames, &cfg.camera, size)?, Mode::Infer)?;
            let said = head.predict(&tokens)?;
            let labels: Vec<Vec<u32>> = facts
                .iter()
                .map(|f| names.labels(f, &cfg.camera, side))
                .collect();
            for (presence, labels) in head.presence(&tokens)?.iter().zip(&labels) {
                let mut named: Vec<u32> = labels
                    .iter()
                    .copied()
                    .filter(|&l| l != NO_OBJECT && l != IGNORED)
                    .collect();
                named.sort_unstable();
                named.dedup();
                let read: Vec<u32> = (1..names.classes() as u32)
                    .filter(|&c| presence[c as usize - 1] >= SEEN)
                    .collect();
                if named.is_empty() {
                    s.frames_clear += 1;
                    s.clear_read += usize::from(read.is_empty());
                } else {
                    s.frames_named += 1;
                    let top = (0..presence.len())
                        .max_by(|&a, &b| presence[a].total_cmp(&presence[b]))
                        .map(|k| k as u32 + 1);
                    s.top_named += usize::from(top.is_some_and(|t| named.contains(&t)));
                }
                s.objects_named += named.len();
                s.objects_read += named.iter().filter(|c| read.contains(c)).count();
                s.read_wrongly += read.iter().filter(|c| !named.contains(c)).count();
            }
            let truth = labels.into_iter().flatten();
            for (t, p) in truth.zip(said) {
                match t {
                    IGNORED => {}
                    NO_OBJECT => {
                        s.empty_patches += 1;
                        s.empty_right += usize::from(p == NO_OBJECT);
                    }
                    t => {
                        s.named_patches += 1;
                        counts[t as usize] += 1;
                        let truth = colour_and_kind(names.name(t).unwrap_or_default());
                        match p {
                            NO_OBJECT => s.said_none += 1,
                            p => {
                                let said = colour_and_kind(names.name(p).unwrap_or_default());
                                s.named_right += usize::from(p == t);
                                s.colour_right += usize::from(said.0 == truth.0);
                                s.kind_right += usize::from(said.1 == truth.1);
                            }
                        }
                    }
                }
            }
        }
        s.commonest = ProbeScores::pct(counts.iter().copied().max().unwrap_or(0), s.named_patches);
        Ok(s)
    };

    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let t0 = std::time::Instant::now();
    let (mut out, mut loss_sum, mut losses) = (Vec::new(), 0.0, 0usize);
    // Every training frame of every mixture, drawn alike.
    let pool: Vec<(&MixtureData, &FrameFacts)> = train
        .iter()
        .flat_map(|d| d.facts.iter().map(move |f| (d, f)))
        .collect();
    for step in 0..cfg.steps {
        let drawn: Vec<(&MixtureData, &FrameFacts)> = (0..cfg.batch)
            .map(|_| pool[rng.gen_range(0..pool.len())])
            .collect();
        let frames: Vec<(&MixtureData, usize)> = drawn.iter().map(|(d, f)| (*d, f.frame)).collect();
        let labels: Vec<u32> = drawn
            .iter()
            .flat_map(|(_, f)| names.labels(f, &cfg.camera, side))
            .collect();
        let tokens = encode(&images(&frames, &cfg.camera, size)?, Mode::Train)?;
        let loss = head.loss(&tokens, &labels)?;
        let grads = loss.backward()?;
        let (_, scale) = optim::clip_scale(&trained, &grads, 1.0)?;
        let lr = optim::learning_rate(step, cfg.warmup, cfg.steps, cfg.peak_lr, cfg.peak_lr * 0.1);
        opt.update(&trained, &grads, scale, lr)?;
        loss_sum += loss.to_scalar::<f32>()? as f64;
        losses += 1;
        let done = step + 1;
        if done == cfg.steps || (cfg.eval_every > 0 && done % cfg.eval_every == 0) {
            let s = score(done, t0.elapsed().as_secs_f64(), loss_sum / losses as f64)?;
            on_scores(&s);
            out.push(s);
            (loss_sum, losses) = (0.0, 0);
        }
    }
    let tower = model
        .params()?
        .into_iter()
        .filter(|(k, _)| k.starts_with(VISION))
        .collect();
    Ok(Probed {
        scores: out,
        tower,
        head,
        names,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vlm::mixture::ObjectFacts;

    fn object(name: &str, b: [f64; 4]) -> ObjectFacts {
        let cam = "base_1_rgb".to_string();
        ObjectFacts {
            name: name.into(),
            boxes: [(cam.clone(), Some(b))].into(),
            centres: [(cam, Some([(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0]))].into(),
            at: None,
        }
    }

    fn frame(objects: Vec<ObjectFacts>) -> FrameFacts {
        FrameFacts {
            frame: 0,
            task: "bus the table".into(),
            seed: 0,
            tick: 0,
            objects,
            absent: Vec::new(),
            gripper: [("base_1_rgb".to_string(), None)].into(),
            held: None,
            nearest: None,
            issued: Vec::new(),
            decision: false,
            last: None,
            next: "done".into(),
            destinations: Vec::new(),
        }
    }

    #[test]
    fn a_point_falls_in_the_patch_that_holds_it_and_nowhere_outside_the_image() {
        assert_eq!(patch_index([0.0, 0.0], 6), Some(0));
        assert_eq!(patch_index([0.5, 0.99], 6), Some(3 * 6 + 5));
        assert_eq!(patch_index([0.2, 0.2], 6), Some(6 + 1));
        assert_eq!(patch_index([1.0, 0.5], 6), None);
        assert_eq!(patch_index([0.5, -0.01], 6), None);
    }

    #[test]
    fn a_patch_is_named_by_the_centre_in_it_and_empty_only_clear_of_every_box() {
        // 4 x 4 patches of a quarter each: the cup's box spans the top-left two by two patches
        // with its centre in patch (1, 1); the bowl sits inside patch (3, 2).
        let f = frame(vec![
            object("blue cup", [0.1, 0.1, 0.4, 0.4]),
            object("red bowl", [0.8, 0.55, 0.9, 0.7]),
        ]);
        let names = PatchNames::of(std::slice::from_ref(&f));
        assert_eq!(names.names, ["blue cup", "red bowl"]);
        let l = names.labels(&f, "base_1_rgb", 4);
        let (i, cup, bowl) = (IGNORED, 1, 2);
        #[rustfmt::skip]
        let want = vec![
            i, i,   0, 0,
            i, cup, 0, 0,
            0, 0,   0, 0,
            0, 0,   bowl, 0,
        ];
        assert_eq!(l, want);
        // Another camera has no boxes: every patch is empty.
        assert!(names
            .labels(&f, "wrist_0_rgb", 4)
            .iter()
            .all(|&c| c == NO_OBJECT));
        // Two centres in one patch name neither; an unknown name is not guessed.
        let g = frame(vec![
            object("blue cup", [0.3, 0.3, 0.45, 0.45]),
            object("red bowl", [0.3, 0.3, 0.46, 0.46]),
            object("green can", [0.8, 0.8, 0.9, 0.9]),
        ]);
        let l = names.labels(&g, "base_1_rgb", 4);
        assert_eq!((l[5], l[15]), (IGNORED, IGNORED));
    }

    #[test]
    fn named_for_what_is_left_an_object_names_the_patches_it_covers_unless_put_away_or_held() {
        let mut f = frame(vec![
            object("blue cup", [0.1, 0.1, 0.4, 0.4]),
            object("red bowl", [0.8, 0.55, 0.9, 0.7]),
            object("green can", [0.55, 0.8, 0.7, 0.95]),
        ]);
        f.objects[1].at = Some("dish bin".into());
        f.held = Some("green can".into());
        let all = PatchNames::of(std::slice::from_ref(&f));
        let left = all.clone().to_put_away();
        let (every, only) = (
            all.labels(&f, "base_1_rgb", 4),
            left.labels(&f, "base_1_rgb", 4),
        );
        let (i, cup, bowl, can) = (IGNORED, 1, 3, 2);
        assert_eq!((every[5], every[14], every[11]), (cup, bowl, can));
        // The cup's box holds the centres of the top-left two by two patches and grazes
        // none; the bowl is in the bin and the can in the gripper.
        #[rustfmt::skip]
        let want = vec![
            cup, cup, 0, 0,
            cup, cup, 0, 0,
            0,   0,   0, 0,
            0,   0,   0, 0,
        ];
        assert_eq!(only, want);
        // A patch two objects claim, or that a box only grazes, is left out; one that another
        // box grazes stays its claimant's.
        let g = frame(vec![
            object("blue cup", [0.3, 0.3, 0.45, 0.45]),
            object("red bowl", [0.3, 0.3, 0.46, 0.46]),
            object("green can", [0.55, 0.55, 0.8, 0.7]),
            object("pink cup", [0.45, 0.45, 0.52, 0.52]),
        ]);
        let l = left.labels(&g, "base_1_rgb", 4);
        assert_eq!((l[5], l[10], l[14], l[11]), (i, can, i, 0));
        assert_eq!(left.name(cup), Some("blue cup"));
        assert_eq!((left.name(NO_OBJECT), left.name(9)), (None, None));
    }

    #[test]
    fn a_name_is_as_present_as_its_most_confident_patch() {
        let dev = Device::Cpu;
        // Classes: no object, then two names; logits are the tokens themselves.
        let head = PatchHead {
            weight: Var::from_tensor(&Tensor::eye(3, DType::F32, &dev).unwrap()).unwrap(),
            bias: Var::zeros(3, DType::F32, &dev).unwrap(),
        };
        let tokens = Tensor::new(
            &[
                [[9f32, 0.0, 0.0], [0.0, 9.0, 0.0]],
                [[9.0, 0.0, 0.0], [9.0, 0.0, 0.0]],
            ],
            &dev,
        )
        .unwrap();
        let p = head.presence(&tokens).unwrap();
        assert_eq!(p.len(), 2);
        assert!(p[0][0] > 0.99 && p[0][1] < 0.01, "{p:?}");
        assert!(p[1].iter().all(|&v| v < SEEN), "{p:?}");
    }

    #[test]
    fn the_loss_weighs_empty_and_named_patches_alike_and_skips_the_unsure() {
        let dev = Device::Cpu;
        let head = PatchHead {
            weight: Var::from_tensor(&Tensor::new(&[[1f32, 0.0], [0.0, 1.0]], &dev).unwrap())
                .unwrap(),
            bias: Var::zeros(2, DType::F32, &dev).unwrap(),
        };
        // Four tokens: three empty (class 0 likely), one named (class 1 likely), one unsure.
        let tokens = Tensor::new(
            &[[[2f32, 0.0], [2.0, 0.0], [2.0, 0.0], [0.0, 2.0], [5.0, -5.0]]],
            &dev,
        )
        .unwrap();
        let labels = [NO_OBJECT, NO_OBJECT, NO_OBJECT, 1, IGNORED];
        let got = head
            .loss(&tokens, &labels)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // Every labelled token has p = sigmoid(2) for its class: the balanced mean is its
        // -log, whatever the split, and the unsure token adds nothing.
        let want = -(1.0 / (1.0 + (-2f32).exp())).ln();
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        assert_eq!(head.predict(&tokens).unwrap(), [0, 0, 0, 1, 0]);
    }
}
