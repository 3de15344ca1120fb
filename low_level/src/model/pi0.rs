//! The π0 network: vision tower + projector, the PaliGemma backbone and the action expert that
//! share attention, and the suffix embedding; the prefix pass (filling the KV cache) and one
//! denoising step.

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use crate::model::config::Pi0Config;
use crate::model::embed::{Suffix, SuffixEmbedding};
use crate::model::gemma::{forward_shared, GemmaStack, KvCache, StackExecutor, Want};
use crate::model::mask::{self, TokenFlags};
use crate::model::nn::{cast, Mode, Rope};
use crate::model::siglip::VisionTower;
use crate::model::weights::{keys, WeightSource};

/// One batch as the model sees it: already resized, scaled, padded and tokenized.
#[derive(Debug, Clone)]
pub struct ModelInputs {
    /// Per camera, (B, 3, S, S) in [-1, 1], in `Pi0Config::cameras` order.
    pub images: Vec<Tensor>,
    /// `[camera][b]`: false for a missing camera (its image is ignored).
    pub image_masks: Vec<Vec<bool>>,
    /// (B, L) u32 token ids.
    pub tokens: Tensor,
    /// `[b][l]`: false for padding slots.
    pub token_masks: Vec<Vec<bool>>,
    /// (B, max_state_dim), normalized and zero-padded.
    pub state: Tensor,
}

impl ModelInputs {
    pub fn batch(&self) -> usize {
        self.token_masks.len()
    }

    /// The same inputs on `dev` (made on the host, they move to a GPU model's device).
    pub fn to_device(&self, dev: &Device) -> Result<ModelInputs> {
        Ok(ModelInputs {
            images: crate::device::moved(&self.images, dev)?,
            image_masks: self.image_masks.clone(),
            tokens: self.tokens.to_device(dev)?,
            token_masks: self.token_masks.clone(),
            state: self.state.to_device(dev)?,
        })
    }
}

/// The prefix ([images ; language]) embedded, with its flags.
#[derive(Debug, Clone)]
pub struct Prefix {
    /// (B, Lp, backbone width)
    pub embs: Tensor,
    pub flags: TokenFlags,
    /// Per camera embedded (every camera, but for `embed_prefix_attended`): the vision tower
    /// output (B, N, vision width) and the projected tokens.
    pub vision_hidden: Vec<Tensor>,
    pub image_embs: Vec<Tensor>,
    /// (B, L, width): token embeddings times sqrt(width).
    pub lang_emb: Tensor,
}

/// Which prefix slots [`Pi0Model::embed_prefix_slots`] embeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slots {
    All,
    /// Only those some sample of the batch attends.
    Attended,
}

/// candle's CPU matmul asks for the thread count on every call, and without
/// `RAYON_NUM_THREADS` that re-reads /proc/cpuinfo each time (about 15% of a small model's
/// chunk). Fixing the variable once, before any model runs, makes it a lookup.
fn pin_thread_count() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            let n = candle_core::utils::get_num_threads();
            // Done once, at the first model construction, before inference starts threads.
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
    });
}

/// What every denoising step of one chunk shares.
#[derive(Debug, Clone)]
pub struct StepContext {
    pub mask: Tensor,
    pub rope: Rope,
}

#[derive(Debug, Clone)]
pub struct Pi0Model {
    pub cfg: Pi0Config,
    pub vision: VisionTower,
    pub embed_tokens: Tensor,
    pub lm: GemmaStack,
    pub expert: GemmaStack,
    pub suffix: SuffixEmbedding,
    /// The activation dtype: f32, or f64 for reference checks that should not add rounding
    /// error of their own.
    pub compute: DType,
    device: Device,
    /// A faster forward for a Gemma stack at inference, installed by `crate::exec`'s plan;
    /// `None`: the stacks run [`forward_shared`].
    stack_executor: Option<Arc<dyn StackExecutor>>,
}

impl Pi0Model {
    pub fn new(cfg: &Pi0Config, src: &mut dyn WeightSource) -> Result<Self> {
        cfg.validate()?;
        pin_thread_count();
        let vision = VisionTower::new(&cfg.vision, cfg.image_size, cfg.backbone.width, src)?;
        let embed_tokens = src.get(
            &format!("{}embed_tokens.weight", keys::LM),
            &[cfg.vocab_size, cfg.backbone.width],
        )?;
        let device = embed_tokens.device().clone();
        let lm = GemmaStack::new(&cfg.backbone, src, keys::LM)?;
        let expert = GemmaStack::new(&cfg.expert, src, keys::EXPERT)?;
        let suffix = SuffixEmbedding::new(cfg, src)?;
        Ok(Pi0Model {
            cfg: cfg.clone(),
            vision,
            embed_tokens,
            lm,
            expert,
            suffix,
            compute: DType::F32,
            device,
            stack_executor: None,
        })
    }

    /// A copy whose every weight is a fresh f32 training variable (returned with its key), so
    /// `loss.backward()` reaches all of them.
    pub fn to_trainable(&self) -> Result<(Pi0Model, Vec<(String, candle_core::Var)>)> {
        let mut vars = Vec::new();
        let mut tensors = std::collections::HashMap::new();
        for (k, t) in self.params()? {
            let v = candle_core::Var::from_tensor(&t.to_dtype(DType::F32)?)?;
            tensors.insert(k.clone(), v.as_tensor().clone());
            vars.push((k, v));
        }
        let model = Pi0Model::new(&self.cfg, &mut crate::model::weights::MapSource { tensors })?;
        Ok((model, vars))
    }

    /// The same model with its weights and activations in `dtype`.
    pub fn with_compute_dtype(&self, dtype: DType) -> Result<Self> {
        let tensors = self
            .params()?
            .into_iter()
            .map(|(k, t)| Ok((k, t.to_dtype(dtype)?)))
            .collect::<Result<_>>()?;
        let mut m = Pi0Model::new(&self.cfg, &mut crate::model::weights::MapSource { tensors })?;
        m.compute = dtype;
        Ok(m)
    }

    /// Mixed-precision training: every linear layer's products (forward and backward) in bf16
    /// on AMX where this CPU has it (`amx_train`), and the attention's two products; `false`
    /// returns them to f32. Norms, softmax, activations and the optimizer stay f32 either way.
    pub fn set_bf16_products(&mut self, on: bool) {
        self.vision.set_bf16_products(on);
        self.lm.set_bf16_products(on);
        self.expert.set_bf16_products(on);
        for l in self.suffix.linears_mut() {
            l.set_bf16_products(on);
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Installs a faster forward for the stacks at inference (`crate::exec::InferencePlan`).
    pub fn set_stack_executor(&mut self, exec: Arc<dyn StackExecutor>) {
        self.stack_executor = Some(exec);
    }

    pub fn stack_executor(&self) -> Option<&Arc<dyn StackExecutor>> {
        self.stack_executor.as_ref()
    }

    /// Every weight with its key (relative to lerobot's `PI0Pytorch`, no `model.` prefix).
    pub fn params(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        self.vision.params(&mut out)?;
        out.push((
            format!("{}embed_tokens.weight", keys::LM),
            self.embed_tokens.clone(),
        ));
        self.lm.params(keys::LM, &mut out)?;
        self.expert.params(keys::EXPERT, &mut out)?;
        self.suffix.params(&mut out)?;
        Ok(out)
    }

    pub fn num_params(&self) -> Result<usize> {
        Ok(self.params()?.iter().map(|(_, t)| t.elem_count()).sum())
    }

    /// (B, L) u32 ids -> (B, L, width) scaled by sqrt(width) (Gemma's scaled embedding).
    pub fn embed_language(&self, tokens: &Tensor) -> Result<Tensor> {
        let (b, l) = tokens.dims2()?;
        let ids = tokens.to_dtype(DType::U32)?.flatten_all()?;
        let max = ids.max(0)?.to_scalar::<u32>()? as usize;
        if max >= self.cfg.vocab_size {
            return Err(Error::Input(format!(
                "token id {max} is outside the vocabulary of {}",
                self.cfg.vocab_size
            )));
        }
        let e = cast(&self.embed_tokens.index_select(&ids, 0)?, self.compute)?;
        let w = self.cfg.backbone.width;
        Ok((e.reshape((b, l, w))? * (w as f32).sqrt() as f64)?)
    }

    /// [images ; language] embedded over every slot of the inputs, as lerobot lays it out.
    pub fn embed_prefix(&self, inputs: &ModelInputs, mode: Mode) -> Result<Prefix> {
        self.embed_prefix_slots(inputs, mode, Slots::All)
    }

    /// The prefix sampling needs: a camera missing from every sample of the batch skips the
    /// vision tower, and a token slot padded in every sample is left out. Padding is masked out
    /// as a key and does not advance the positions, so each kept token attends the same keys at
    /// the same positions as over every slot, and the actions are the same; only the prefix and
    /// its KV cache are shorter. `vision_hidden` and `image_embs` hold the cameras kept.
    pub fn embed_prefix_attended(&self, inputs: &ModelInputs) -> Result<Prefix> {
        self.embed_prefix_slots(inputs, Mode::Infer, Slots::Attended)
    }

    fn embed_prefix_slots(&self, inputs: &ModelInputs, mode: Mode, slots: Slots) -> Result<Prefix> {
        let b = inputs.batch();
        if inputs.images.len() != self.cfg.cameras.len()
            || inputs.image_masks.len() != inputs.images.len()
        {
            return Err(Error::Input(format!(
                "the model has {} cameras ({:?}); got {} images and {} image masks",
                self.cfg.cameras.len(),
                self.cfg.cameras,
                inputs.images.len(),
                inputs.image_masks.len()
            )));
        }
        for m in &inputs.image_masks {
            if m.len() != b {
                return Err(Error::Input(format!(
                    "image mask has {} entries for a batch of {b}",
                    m.len()
                )));
            }
        }
        let n_tokens = inputs.tokens.dim(1)?;
        for tm in &inputs.token_masks {
            if tm.len() != n_tokens {
                return Err(Error::Input(format!(
                    "token mask has {} entries for {n_tokens} tokens",
                    tm.len()
                )));
            }
        }
        let cams: Vec<usize> = (0..inputs.images.len())
            .filter(|&c| slots == Slots::All || inputs.image_masks[c].iter().any(|&v| v))
            .collect();
        let mut token_slots: Vec<usize> = (0..n_tokens)
            .filter(|&j| slots == Slots::All || inputs.token_masks.iter().any(|m| m[j]))
            .collect();
        // A prompt padded in every sample keeps one slot: a masked key changes nothing, and an
        // empty language block would not embed.
        if token_slots.is_empty() && n_tokens > 0 {
            token_slots.push(0);
        }

        let mut pad: Vec<Vec<bool>> = vec![Vec::new(); b];
        let (mut vision_hidden, mut image_embs) = (
            Vec::with_capacity(cams.len()),
            Vec::with_capacity(cams.len()),
        );
        if !cams.is_empty() {
            // The cameras go through the tower as one batch: bigger matmuls, same per-image result.
            let kept: Vec<&Tensor> = cams.iter().map(|&c| &inputs.images[c]).collect();
            let all = Tensor::cat(&kept, 0)?;
            let hidden = self.vision.encode(&cast(&all, self.compute)?, mode)?;
            let emb = self.vision.project(&hidden)?;
            let n = emb.dim(1)?;
            for (i, &c) in cams.iter().enumerate() {
                for (row, &valid) in pad.iter_mut().zip(&inputs.image_masks[c]) {
                    row.extend(std::iter::repeat_n(valid, n));
                }
                vision_hidden.push(hidden.narrow(0, i * b, b)?);
                image_embs.push(emb.narrow(0, i * b, b)?);
            }
        }
        let tokens = if token_slots.len() == n_tokens {
            inputs.tokens.clone()
        } else {
            let idx = Tensor::from_vec(
                token_slots.iter().map(|&j| j as u32).collect::<Vec<_>>(),
                token_slots.len(),
                inputs.tokens.device(),
            )?;
            inputs.tokens.index_select(&idx, 1)?
        };
        let lang_emb = self.embed_language(&tokens)?;
        for (row, tm) in pad.iter_mut().zip(&inputs.token_masks) {
            row.extend(token_slots.iter().map(|&j| tm[j]));
        }
        let mut parts: Vec<&Tensor> = image_embs.iter().collect();
        parts.push(&lang_emb);
        let embs = Tensor::cat(&parts, 1)?;
        let l = embs.dim(1)?;
        Ok(Prefix {
            embs,
            flags: TokenFlags {
                pad,
                ar: vec![vec![false; l]; b],
            },
            vision_hidden,
            image_embs,
            lang_emb,
        })
    }

    /// The backbone alone over the prefix: the KV cache the denoising steps attend. Its last
    /// layer stops at its keys and values, since sampling reads nothing after them.
    pub fn prefill(&self, prefix: &Prefix, mode: Mode) -> Result<KvCache> {
        let (_, cache) = self.run_prefix(prefix, mode, Want::KV)?;
        Ok(cache)
    }

    /// [`Pi0Model::prefill`] run to the end: also the backbone's final-norm output over the
    /// prefix (lerobot computes it, so the golden intermediates hold it).
    pub fn prefill_with_output(&self, prefix: &Prefix, mode: Mode) -> Result<(Tensor, KvCache)> {
        let (mut outs, cache) = self.run_prefix(prefix, mode, Want::OUTPUTS_AND_KV)?;
        Ok((outs.remove(0), cache))
    }

    fn run_prefix(
        &self,
        prefix: &Prefix,
        mode: Mode,
        want: Want,
    ) -> Result<(Vec<Tensor>, KvCache)> {
        let (b, l, _) = prefix.embs.dims3()?;
        let allowed = mask::block_mask(&prefix.flags);
        let m = mask::additive(&allowed, b, l, l, &self.device)?.to_dtype(self.compute)?;
        let c = &self.cfg.backbone;
        let rope = Rope::new(
            &mask::positions(&prefix.flags.pad),
            c.head_dim,
            c.rope_theta,
            self.compute,
            &self.device,
        )?;
        let (outs, cache) = self.run_stack(&self.lm, &prefix.embs, None, &m, &rope, mode, want)?;
        let cache = cache.ok_or_else(|| Error::Input("prefill produced no cache".into()))?;
        Ok((outs, cache))
    }

    /// One stream through [`forward_shared`], or for inference through the installed
    /// [`StackExecutor`] where it takes the stack (it computes the same).
    #[allow(clippy::too_many_arguments)]
    fn run_stack(
        &self,
        stack: &GemmaStack,
        x: &Tensor,
        cache: Option<&KvCache>,
        mask: &Tensor,
        rope: &Rope,
        mode: Mode,
        want: Want,
    ) -> Result<(Vec<Tensor>, Option<KvCache>)> {
        if mode == Mode::Infer {
            if let Some(exec) = &self.stack_executor {
                if let Some((out, kv)) = exec.forward(stack, x, cache, mask, rope, want)? {
                    return Ok((out.into_iter().collect(), kv));
                }
            }
        }
        forward_shared(
            &[stack],
            std::slice::from_ref(x),
            cache,
            mask,
            rope,
            mode,
            want,
        )
    }

    /// The suffix mask over [prefix ; suffix] keys and the suffix positions: the same at every
    /// denoising step, so built once per chunk.
    pub fn step_context(&self, prefix_pad: &[Vec<bool>]) -> Result<StepContext> {
        let b = prefix_pad.len();
        let flags = crate::model::embed::suffix_flags(b, self.cfg.chunk_size);
        let ls = flags.len();
        let lp = prefix_pad.first().map_or(0, |r| r.len());
        let allowed = mask::suffix_mask(prefix_pad, &flags);
        let mask =
            mask::additive(&allowed, b, ls, lp + ls, &self.device)?.to_dtype(self.compute)?;
        let c = &self.cfg.expert;
        let pos = mask::suffix_positions(prefix_pad, &flags.pad);
        let rope = Rope::new(&pos, c.head_dim, c.rope_theta, self.compute, &self.device)?;
        Ok(StepContext { mask, rope })
    }

    /// One Euler-step evaluation: the expert alone over the suffix, attending the cached prefix.
    /// Returns the velocity (B, H, max_action_dim), the suffix and the expert's final norm.
    pub fn denoise_step(
        &self,
        state: &Tensor,
        ctx: &StepContext,
        cache: &KvCache,
        x_t: &Tensor,
        t: &[f32],
        mode: Mode,
    ) -> Result<(Tensor, Suffix, Tensor)> {
        let suffix = self.embed_suffix(state, x_t, t)?;
        let out = self
            .run_stack(
                &self.expert,
                &suffix.embs,
                Some(cache),
                &ctx.mask,
                &ctx.rope,
                mode,
                Want::OUTPUTS,
            )?
            .0
            .remove(0);
        let v = self.suffix.velocity(&out, self.cfg.chunk_size)?;
        Ok((v, suffix, out))
    }

    /// The suffix embedding, with the inputs cast to the compute dtype.
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Suffix> {
        self.suffix
            .forward(&cast(state, self.compute)?, &cast(x_t, self.compute)?, t)
    }

    /// The joint forward over [prefix ; suffix] used for training: returns the velocity and the
    /// expert's final-norm output.
    pub fn joint_velocity(
        &self,
        prefix: &Prefix,
        suffix: &Suffix,
        mode: Mode,
    ) -> Result<(Tensor, Tensor)> {
        let flags = prefix.flags.concat(&suffix.flags)?;
        let (b, l) = (flags.batch(), flags.len());
        let m = mask::additive(&mask::block_mask(&flags), b, l, l, &self.device)?
            .to_dtype(self.compute)?;
        let c = &self.cfg.backbone;
        let rope = Rope::new(
            &mask::positions(&flags.pad),
            c.head_dim,
            c.rope_theta,
            self.compute,
            &self.device,
        )?;
        let (mut outs, _) = forward_shared(
            &[&self.lm, &self.expert],
            &[prefix.embs.clone(), suffix.embs.clone()],
            None,
            &m,
            &rope,
            mode,
            // The backbone's own outputs are never read: the expert reads its K/V.
            Want {
                outputs_from: 1,
                kv: false,
            },
        )?;
        let out = outs.remove(0);
        Ok((self.suffix.velocity(&out, self.cfg.chunk_size)?, out))
    }
}
