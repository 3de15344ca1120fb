//! The planner network, PaliGemma's: each camera through the SigLIP tower and the linear
//! projector, then `[image tokens ; BOS prompt "\n" ; command EOS]` through one Gemma decoder,
//! the image and prompt tokens attending each other both ways (prefix-LM) and the command's
//! tokens causally, and the token embedding as the language-model head. The blocks are
//! `low_level`'s: the same tower, decoder layers, masks and RoPE as π0's backbone.
//!
//! Weights are kept under the Hugging Face PaliGemma names (`vision_tower.vision_model.…`,
//! `multi_modal_projector.linear`, `language_model.model.…`), so a PaliGemma checkpoint and the
//! project's own planner load through the same code.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, D};
use candle_transformers::generation::{LogitsProcessor, Sampling};
use low_level::model::gemma::{forward_shared, GemmaStack, KvCache, Want};
use low_level::model::mask::{self, TokenFlags};
use low_level::model::nn::{Mode, Rope};
use low_level::model::siglip::VisionTower;
use low_level::model::weights::{keys, WeightSource};

use super::config::VlmConfig;
use super::Result;

/// The decoder's key prefix; the embedding is `{LM}embed_tokens.weight`.
pub const LM: &str = "language_model.model.";
/// The vision tower's key prefix (the projector is not the tower's).
pub const VISION: &str = "vision_tower.vision_model.";
const PROJECTOR: &str = "multi_modal_projector.linear";

/// π0's tower asks for its weights under lerobot's names; the planner stores PaliGemma's.
fn pi0_to_paligemma(key: &str) -> String {
    if let Some(rest) = key.strip_prefix(keys::VISION) {
        format!("{VISION}{rest}")
    } else if let Some(rest) = key.strip_prefix(keys::PROJECTOR) {
        format!("{PROJECTOR}{rest}")
    } else {
        key.to_string()
    }
}

/// Serves the tower's requests from a source keyed by PaliGemma names.
struct Renamed<'a> {
    inner: &'a mut dyn WeightSource,
}

impl WeightSource for Renamed<'_> {
    fn get(&mut self, key: &str, shape: &[usize]) -> low_level::Result<Tensor> {
        self.inner.get(&pi0_to_paligemma(key), shape)
    }
}

fn no_cache() -> super::VlmError {
    super::VlmError::Input("the decoder returned no KV cache".into())
}

/// One batch: images per camera, and the text rows already laid out by `text::layout`.
#[derive(Debug, Clone)]
pub struct VlmInputs {
    /// Per camera (B, 3, S, S) in [-1, 1].
    pub images: Vec<Tensor>,
    /// (B, L) u32.
    pub tokens: Tensor,
    /// `[b][l]`: real token (false for padding).
    pub valid: Vec<Vec<bool>>,
    /// `[b][l]`: the token belongs to the generated command (causal) rather than the prompt.
    pub is_target: Vec<Vec<bool>>,
    /// `[b]`: for a question that names an object in one camera's view (detect, point, name),
    /// the image token whose patch holds its centre, counted over all cameras in prefix order.
    /// The grounding loss (`grounding`) asks the prompt's last token to pick it out.
    pub referents: Vec<Option<usize>>,
}

impl VlmInputs {
    /// A CPU batch from each camera's images, concatenated CHW `S` x `S` per example, and each
    /// example's text row laid out by `PlannerTokenizer::row`.
    pub fn assemble(
        images: Vec<Vec<f32>>,
        rows: Vec<super::text::TextRow>,
        image_size: usize,
    ) -> Result<VlmInputs> {
        let (b, s) = (rows.len(), image_size);
        let l = rows.first().map_or(0, |r| r.ids.len());
        let dev = Device::Cpu;
        let (mut ids, mut valid, mut is_target) = (Vec::new(), Vec::new(), Vec::new());
        for row in rows {
            ids.extend(row.ids);
            valid.push(row.valid);
            is_target.push(row.is_target);
        }
        Ok(VlmInputs {
            images: images
                .into_iter()
                .map(|v| Tensor::from_vec(v, (b, 3, s, s), &dev))
                .collect::<candle_core::Result<_>>()?,
            tokens: Tensor::from_vec(ids, (b, l), &dev)?,
            valid,
            is_target,
            referents: vec![None; b],
        })
    }

    pub fn to_device(&self, dev: &Device) -> Result<VlmInputs> {
        Ok(VlmInputs {
            images: low_level::device::moved(&self.images, dev)?,
            tokens: self.tokens.to_device(dev)?,
            valid: self.valid.clone(),
            is_target: self.is_target.clone(),
            referents: self.referents.clone(),
        })
    }
}

#[derive(Debug, Clone)]
pub struct Vlm {
    pub cfg: VlmConfig,
    pub vision: VisionTower,
    pub embed_tokens: Tensor,
    pub decoder: GemmaStack,
    device: Device,
}

impl Vlm {
    /// Builds the model from `src`, keyed by PaliGemma's names with the decoder under `lm`
    /// ([`LM`] in the hub files and the project's; `language_model.` in newer transformers
    /// exports, whose `model.` root the safetensors source adds).
    pub fn new(cfg: &VlmConfig, src: &mut dyn WeightSource, lm: &str) -> Result<Vlm> {
        cfg.validate()?;
        let mut renamed = Renamed { inner: src };
        let vision =
            VisionTower::new(&cfg.vision, cfg.image_size, cfg.decoder.width, &mut renamed)?;
        let embed_tokens = src.get(
            &format!("{lm}embed_tokens.weight"),
            &[cfg.vocab_size, cfg.decoder.width],
        )?;
        let decoder = GemmaStack::new(&cfg.decoder, src, lm)?;
        Ok(Vlm {
            cfg: cfg.clone(),
            device: embed_tokens.device().clone(),
            vision,
            embed_tokens,
            decoder,
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every weight under its PaliGemma key.
    pub fn params(&self) -> Result<Vec<(String, Tensor)>> {
        let mut tower = Vec::new();
        self.vision.params(&mut tower)?;
        let mut out: Vec<(String, Tensor)> = tower
            .into_iter()
            .map(|(k, t)| (pi0_to_paligemma(&k), t))
            .collect();
        out.push((
            format!("{LM}embed_tokens.weight"),
            self.embed_tokens.clone(),
        ));
        self.decoder.params(LM, &mut out)?;
        Ok(out)
    }

    pub fn num_params(&self) -> Result<usize> {
        Ok(self.params()?.iter().map(|(_, t)| t.elem_count()).sum())
    }

    /// A copy with a vocabulary of `size` tokens: rows past the current ones start at the mean
    /// of the current embedding plus noise of a tenth of its spread (seeded), so that a
    /// fine-tune can add words (durations, say) to a pre-trained model.
    pub fn with_vocab(&self, size: usize, seed: u64) -> Result<Vlm> {
        let (n, w) = self.embed_tokens.dims2()?;
        if size < n {
            return Err(super::VlmError::Config(format!(
                "cannot shrink the vocabulary from {n} to {size} tokens"
            )));
        }
        let e = self.embed_tokens.to_dtype(DType::F32)?;
        let mean = e.mean_keepdim(0)?;
        let spread = e.broadcast_sub(&mean)?.sqr()?.mean_all()?.sqrt()?;
        let spread = spread.to_scalar::<f32>()? as f64;
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed);
        let noise: Vec<f32> = (0..(size - n) * w)
            .map(|_| {
                // Box-Muller: one normal draw per pair of uniforms.
                let (u, v): (f64, f64) = (rand::Rng::gen(&mut rng), rand::Rng::gen(&mut rng));
                ((-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos() * 0.1 * spread)
                    as f32
            })
            .collect();
        let new = Tensor::from_vec(noise, (size - n, w), &self.device)?.broadcast_add(&mean)?;
        let embed = Tensor::cat(&[&e, &new], 0)?.to_dtype(self.embed_tokens.dtype())?;
        let mut tensors: HashMap<String, Tensor> = self.params()?.into_iter().collect();
        tensors.insert(format!("{LM}embed_tokens.weight"), embed);
        let mut cfg = self.cfg.clone();
        cfg.vocab_size = size;
        Vlm::new(
            &cfg,
            &mut low_level::model::weights::MapSource { tensors },
            LM,
        )
    }

    /// A copy whose weights are training variables, with them by key.
    pub fn to_trainable(&self) -> Result<(Vlm, Vec<(String, candle_core::Var)>)> {
        let mut vars = Vec::new();
        let mut tensors = HashMap::new();
        for (k, t) in self.params()? {
            let v = candle_core::Var::from_tensor(&t.to_dtype(DType::F32)?)?;
            tensors.insert(k.clone(), v.as_tensor().clone());
            vars.push((k, v));
        }
        let m = Vlm::new(
            &self.cfg,
            &mut low_level::model::weights::MapSource { tensors },
            LM,
        )?;
        Ok((m, vars))
    }

    fn embed_text(&self, tokens: &Tensor) -> Result<Tensor> {
        let (b, l) = tokens.dims2()?;
        let ids = tokens.flatten_all()?;
        let w = self.cfg.decoder.width;
        let e = self
            .embed_tokens
            .index_select(&ids, 0)?
            .to_dtype(DType::F32)?;
        Ok((e.reshape((b, l, w))? * (w as f64).sqrt())?)
    }

    fn embed_images(&self, images: &[Tensor], mode: Mode) -> Result<Tensor> {
        let b = images.first().map_or(Ok(0), |t| t.dim(0))?;
        let all = Tensor::cat(images, 0)?.to_dtype(DType::F32)?;
        let emb = self.vision.project(&self.vision.encode(&all, mode)?)?;
        let parts = (0..images.len())
            .map(|c| emb.narrow(0, c * b, b))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Tensor::cat(&parts, 1)?)
    }

    /// Logits over the vocabulary: the decoder output times the token embedding (tied head).
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        let (b, l, w) = hidden.dims3()?;
        let e = self.embed_tokens.to_dtype(DType::F32)?;
        Ok(hidden
            .reshape((b * l, w))?
            .matmul(&e.t()?)?
            .reshape((b, l, self.cfg.vocab_size))?)
    }

    /// The full sequence at once (training and checks): the decoder's output over the text
    /// positions, (B, L, width).
    pub fn forward_text(&self, inputs: &VlmInputs, mode: Mode) -> Result<Tensor> {
        Ok(self.forward_all(inputs, mode)?.1)
    }

    /// The decoder's output over the image positions (B, N, width) and the text ones (B, L,
    /// width).
    pub fn forward_all(&self, inputs: &VlmInputs, mode: Mode) -> Result<(Tensor, Tensor)> {
        let img = self.embed_images(&inputs.images, mode)?;
        let (b, n_img, _) = img.dims3()?;
        let text = self.embed_text(&inputs.tokens)?;
        let l = text.dim(1)?;
        let flags = TokenFlags {
            pad: inputs
                .valid
                .iter()
                .map(|v| {
                    std::iter::repeat_n(true, n_img)
                        .chain(v.iter().copied())
                        .collect()
                })
                .collect(),
            ar: inputs
                .is_target
                .iter()
                .map(|t| {
                    std::iter::repeat_n(false, n_img)
                        .chain(t.iter().copied())
                        .collect()
                })
                .collect(),
        };
        let total = n_img + l;
        let m = mask::additive(&mask::block_mask(&flags), b, total, total, &self.device)?;
        let c = &self.cfg.decoder;
        let rope = Rope::new(
            &mask::positions(&flags.pad),
            c.head_dim,
            c.rope_theta,
            DType::F32,
            &self.device,
        )?;
        let x = Tensor::cat(&[&img, &text], 1)?;
        let (mut outs, _) =
            forward_shared(&[&self.decoder], &[x], None, &m, &rope, mode, Want::OUTPUTS)?;
        let out = outs.remove(0);
        Ok((out.narrow(1, 0, n_img)?, out.narrow(1, n_img, l)?))
    }

    /// Mean cross-entropy of each next token where the next token is part of the command.
    pub fn loss(&self, inputs: &VlmInputs, mode: Mode) -> Result<Tensor> {
        self.answer_loss(&self.forward_text(inputs, mode)?, inputs)
    }

    pub(super) fn answer_loss(&self, hidden: &Tensor, inputs: &VlmInputs) -> Result<Tensor> {
        let (b, l, _) = hidden.dims3()?;
        let ids = inputs.tokens.to_vec2::<u32>()?;
        let (mut labels, mut weights) = (Vec::with_capacity(b * l), Vec::with_capacity(b * l));
        for (r, row) in ids.iter().enumerate() {
            for p in 0..l {
                let next = p + 1 < l && inputs.is_target[r][p + 1] && inputs.valid[r][p + 1];
                labels.push(if next { row[p + 1] } else { 0 });
                weights.push(if next { 1f32 } else { 0.0 });
            }
        }
        let n: f32 = weights.iter().sum();
        let labels = Tensor::from_vec(labels, (b, l, 1), &self.device)?;
        let weights = Tensor::from_vec(weights, (b, l), &self.device)?;
        let logp = candle_nn::ops::log_softmax(&self.logits(hidden)?, D::Minus1)?;
        let picked = logp.gather(&labels, 2)?.squeeze(2)?;
        Ok(((picked * weights)?.sum_all()? * (-1.0 / n.max(1.0) as f64))?)
    }

    /// Greedy decoding for one observation: the prefix (images and prompt, no padding) goes
    /// through the decoder once into a KV cache, then one token at a time until `eos` or the
    /// length bound. Returns the generated ids without the stop token.
    pub fn generate(&self, images: &[Tensor], prompt: &[u32], eos: u32) -> Result<Vec<u32>> {
        self.generate_within(images, prompt, eos, None)
    }

    /// [`generate`](Self::generate), each step's token taken only among those that continue
    /// one of `allowed` (token sequences ending in `eos`) when it is given: the answer is then
    /// always one of them.
    pub fn generate_within(
        &self,
        images: &[Tensor],
        prompt: &[u32],
        eos: u32,
        allowed: Option<&[Vec<u32>]>,
    ) -> Result<Vec<u32>> {
        let mut greedy = LogitsProcessor::from_sampling(0, Sampling::ArgMax);
        self.generate_with(images, prompt, eos, allowed, &mut greedy)
    }

    /// [`generate_within`](Self::generate_within) with each token drawn by `sampler`
    /// (candle-transformers' temperature, top-k and top-p sampling, or argmax).
    pub fn generate_with(
        &self,
        images: &[Tensor],
        prompt: &[u32],
        eos: u32,
        allowed: Option<&[Vec<u32>]>,
        sampler: &mut LogitsProcessor,
    ) -> Result<Vec<u32>> {
        let img = self.embed_images(images, Mode::Infer)?;
        let ids = Tensor::from_vec(prompt.to_vec(), (1, prompt.len()), &self.device)?;
        let x = Tensor::cat(&[&img, &self.embed_text(&ids)?], 1)?;
        let lp = x.dim(1)?;
        let c = &self.cfg.decoder;
        let zeros = Tensor::zeros((1, 1, lp, lp), DType::F32, &self.device)?;
        let rope = Rope::new(
            &[(0..lp as i64).collect()],
            c.head_dim,
            c.rope_theta,
            DType::F32,
            &self.device,
        )?;
        let (mut outs, cache) = forward_shared(
            &[&self.decoder],
            &[x],
            None,
            &zeros,
            &rope,
            Mode::Infer,
            Want::OUTPUTS_AND_KV,
        )?;
        let mut cache: KvCache = cache.ok_or_else(no_cache)?;
        let mut last = outs.remove(0).narrow(1, lp - 1, 1)?;
        let mut out = Vec::new();
        for step in 0..self.cfg.max_target_len {
            let logits = self.logits(&last)?.flatten_all()?;
            let next = match allowed {
                None => sampler.sample(&logits)?,
                Some(seqs) => {
                    // The tokens that continue an allowed sequence; the others cannot be drawn.
                    let mut open = vec![false; logits.dim(0)?];
                    for s in seqs
                        .iter()
                        .filter(|s| s.len() > step && s[..step] == out[..])
                    {
                        if let Some(o) = open.get_mut(s[step] as usize) {
                            *o = true;
                        }
                    }
                    if open.iter().any(|&o| o) {
                        let masked: Vec<f32> = logits
                            .to_vec1::<f32>()?
                            .into_iter()
                            .zip(&open)
                            .map(|(v, &o)| if o { v } else { f32::NEG_INFINITY })
                            .collect();
                        sampler.sample(&Tensor::new(masked, &self.device)?)?
                    } else {
                        // Nothing allowed continues this prefix: stop here.
                        eos
                    }
                }
            };
            if next == eos || step + 1 == self.cfg.max_target_len {
                if next != eos {
                    out.push(next);
                }
                break;
            }
            out.push(next);
            let pos = (lp + step) as i64;
            let tok = Tensor::from_vec(vec![next], (1, 1), &self.device)?;
            let keys = lp + step + 1;
            let m = Tensor::zeros((1, 1, 1, keys), DType::F32, &self.device)?;
            let rope = Rope::new(
                &[vec![pos]],
                c.head_dim,
                c.rope_theta,
                DType::F32,
                &self.device,
            )?;
            let (mut o, new) = forward_shared(
                &[&self.decoder],
                &[self.embed_text(&tok)?],
                Some(&cache),
                &m,
                &rope,
                Mode::Infer,
                Want::OUTPUTS_AND_KV,
            )?;
            let new = new.ok_or_else(no_cache)?;
            for (i, (k, v)) in new.k.iter().zip(&new.v).enumerate() {
                cache.k[i] = Tensor::cat(&[&cache.k[i], k], 2)?;
                cache.v[i] = Tensor::cat(&[&cache.v[i], v], 2)?;
            }
            last = o.remove(0);
        }
        Ok(out)
    }
}
