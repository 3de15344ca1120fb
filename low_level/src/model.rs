//! The π0 network: vision tower + projector, the PaliGemma backbone and the action expert that
//! share attention, and the suffix embedding; the prefix pass (filling the KV cache) and one
//! denoising step.

use candle_core::{DType, Device, Tensor};

use crate::checkpoint::{keys, WeightSource};
use crate::config::Pi0Config;
use crate::embed::{Suffix, SuffixEmbedding};
use crate::error::{Error, Result};
use crate::gemma::{forward_shared, GemmaStack, KvCache, Want};
use crate::mask::{self, TokenFlags};
use crate::nn::{cast, Mode, Rope};
use crate::siglip::VisionTower;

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
    /// `pack_for_inference` has run (a second call does nothing).
    packed_for_inference: bool,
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
            packed_for_inference: false,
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
        let model = Pi0Model::new(&self.cfg, &mut crate::checkpoint::MapSource { tensors })?;
        Ok((model, vars))
    }

    /// The same model with its weights and activations in `dtype`.
    pub fn with_compute_dtype(&self, dtype: DType) -> Result<Self> {
        let tensors = self
            .params()?
            .into_iter()
            .map(|(k, t)| Ok((k, t.to_dtype(dtype)?)))
            .collect::<Result<_>>()?;
        let mut m = Pi0Model::new(&self.cfg, &mut crate::checkpoint::MapSource { tensors })?;
        m.compute = dtype;
        Ok(m)
    }

    /// Lays the weights out for the CPU inference matmuls, where this CPU runs them: the action
    /// expert and suffix projections always (they run at every denoising step), the vision
    /// tower and backbone too when all their panels together stay under the larger of 256 MiB
    /// and 15% of the weights' bytes. The f32 panels (`packed`) take the place of the rows
    /// (bf16 rows are widened into them); the budget keeps the 3.3B preset's vision tower and
    /// backbone, whose hundreds of rows candle's gemm multiplies faster than the panels, on
    /// their rows. On CPUs with AMX large bf16 weights go to the tile kernel (`amx`) instead
    /// (and a stack's small bf16 weights with them): the backbone's laid out as tiles in place
    /// of the rows, the expert's read where they lie, and a bf16 model's f32 vision tower gets
    /// bf16 tile copies. Neither kernel records a gradient; inputs that do take candle's matmul
    /// over rebuilt rows. `Linear::weight` rebuilds any weight as it was. Returns the bytes of
    /// the panels and tile copies.
    pub fn pack_for_inference(&mut self) -> Result<usize> {
        if !crate::device::native(&self.device) || !crate::packed::available() {
            return Ok(0);
        }
        if self.packed_for_inference {
            return Ok(0);
        }
        self.packed_for_inference = true;
        let params = self.params()?;
        let weight_bytes: usize = params
            .iter()
            .map(|(_, t)| t.elem_count() * t.dtype().size_in_bytes())
            .sum();
        let any_bf16 = params.iter().any(|(_, t)| t.dtype() == DType::BF16);
        // These hold the weights: the rows `tile_in_place` replaces are freed only without them.
        drop(params);
        let budget_bytes = (256usize << 20).max(weight_bytes / 100 * 15);
        let mut added = 0;
        // A stack whose large weights go to the tile units sends its small bf16 ones (the
        // single-head K/V projections) there too: at the 3.3B preset's row counts the tiles beat
        // f32 panels at every size, while the small preset, all of whose weights are small,
        // stays on the panels.
        let on_tiles = |stack: &GemmaStack| {
            stack
                .layers
                .first()
                .is_some_and(|l| !l.q_proj.packs_in_f32())
        };
        let (lm_tiles, expert_tiles) = (on_tiles(&self.lm), on_tiles(&self.expert));
        if any_bf16 {
            let mut vision_tiles = 0;
            for l in self.vision.linears_mut() {
                vision_tiles += l.pack_tiles()?;
            }
            added += vision_tiles;
            // Where a part's weights go to the tile units, so do its attention products,
            // rounded to bf16 like the weights' inputs: lerobot's bf16 model multiplies q kᵀ and
            // p v in bf16 too. At the 3.3B preset's sizes the tiles take a layer's two products
            // from 21.4 to 4.9 ms over the prefix and from 2.0 to 0.7 ms in a denoising step,
            // the cached prefix keys and values converted again at each step included
            // (`packed_matmul -- attention`).
            if vision_tiles > 0 {
                self.vision.set_bf16_attention(true);
            }
            if lm_tiles {
                self.lm.set_bf16_attention(true);
            }
            // The backbone only ever multiplies the prefix's many rows, for which the tile
            // kernel lays each weight out as B tiles per pass; laid out once here, in place of
            // the rows, the 3.3B prefix's products take ~10% less time (`packed_matmul --
            // stream prefix`, docs/perf.md). The expert's 51 rows read its weights in place.
            for l in self.lm.linears_mut() {
                if lm_tiles || !l.packs_in_f32() {
                    l.tile_in_place()?;
                }
            }
            if expert_tiles {
                self.expert.set_bf16_attention(true);
            }
        }
        let bf16 = |l: &crate::nn::Linear| l.weight_dtype() == DType::BF16;
        let expert = self
            .expert
            .linears_mut()
            .into_iter()
            .filter(|l| !(expert_tiles && bf16(l)));
        for l in expert.chain(self.suffix.linears_mut()) {
            added += l.pack()?;
        }
        let mut rest: Vec<&mut crate::nn::Linear> = self.vision.linears_mut();
        rest.extend(
            self.lm
                .linears_mut()
                .into_iter()
                .filter(|l| !(lm_tiles && bf16(l))),
        );
        if added + rest.iter().map(|l| l.pack_bytes()).sum::<usize>() <= budget_bytes {
            for l in rest {
                added += l.pack()?;
            }
        }
        Ok(added)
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

    /// One stream through `forward_shared`, or for inference where its projections have f32
    /// panels through `fused_stack`, which computes the same as one parallel region.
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
            if let Some((out, kv)) = crate::fused_stack::forward(stack, x, cache, mask, rope, want)?
            {
                return Ok((out.into_iter().collect(), kv));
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
        let flags = crate::embed::suffix_flags(b, self.cfg.chunk_size);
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
