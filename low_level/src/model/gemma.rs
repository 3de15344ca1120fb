//! Gemma decoder stacks and the π0 shared attention: the backbone and the action expert keep
//! their own q/k/v/o projections, norms and MLPs, and meet only inside one attention over the
//! concatenated sequence.

use candle_core::Tensor;

use crate::error::{Error, Result};
use crate::model::config::GemmaConfig;
use crate::model::nn::{attention, gelu_tanh, gemma_rms_norm, Linear, Mode, Rope};
use crate::model::weights::WeightSource;

#[derive(Debug, Clone)]
pub struct GemmaLayer {
    pub input_layernorm: Tensor,
    pub q_proj: Linear,
    pub k_proj: Linear,
    pub v_proj: Linear,
    pub o_proj: Linear,
    pub post_attention_layernorm: Tensor,
    pub gate_proj: Linear,
    pub up_proj: Linear,
    pub down_proj: Linear,
}

/// One stream: its layers and its final norm (no token embedding: the callers embed).
#[derive(Debug, Clone)]
pub struct GemmaStack {
    pub cfg: GemmaConfig,
    pub layers: Vec<GemmaLayer>,
    pub norm: Tensor,
    /// bf16 attention products: mixed-precision training (`set_bf16_products`) or a bf16
    /// model's inference (`set_bf16_attention`).
    bf16_attention: bool,
}

/// The prefix keys (after RoPE) and values of every backbone layer, each (B, Hkv, Lp, hd).
#[derive(Debug, Clone)]
pub struct KvCache {
    pub k: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl GemmaStack {
    /// `prefix` is e.g. `paligemma_with_expert.gemma_expert.model.`.
    pub fn new(cfg: &GemmaConfig, src: &mut dyn WeightSource, prefix: &str) -> Result<Self> {
        let (w, f) = (cfg.width, cfg.mlp_dim);
        let (qd, kd) = (
            cfg.num_heads * cfg.head_dim,
            cfg.num_kv_heads * cfg.head_dim,
        );
        let mut layers = Vec::new();
        for i in 0..cfg.depth {
            let p = format!("{prefix}layers.{i}.");
            let mut lin = |name: &str, out: usize, inp: usize| -> Result<Linear> {
                Ok(Linear::new(
                    src.get(&format!("{p}{name}.weight"), &[out, inp])?,
                    None,
                ))
            };
            let q_proj = lin("self_attn.q_proj", qd, w)?;
            let k_proj = lin("self_attn.k_proj", kd, w)?;
            let v_proj = lin("self_attn.v_proj", kd, w)?;
            let o_proj = lin("self_attn.o_proj", w, qd)?;
            let gate_proj = lin("mlp.gate_proj", f, w)?;
            let up_proj = lin("mlp.up_proj", f, w)?;
            let down_proj = lin("mlp.down_proj", w, f)?;
            layers.push(GemmaLayer {
                input_layernorm: src.get(&format!("{p}input_layernorm.weight"), &[w])?,
                post_attention_layernorm: src
                    .get(&format!("{p}post_attention_layernorm.weight"), &[w])?,
                q_proj,
                k_proj,
                v_proj,
                o_proj,
                gate_proj,
                up_proj,
                down_proj,
            });
        }
        Ok(GemmaStack {
            cfg: cfg.clone(),
            layers,
            norm: src.get(&format!("{prefix}norm.weight"), &[w])?,
            bf16_attention: false,
        })
    }

    /// The shared attention's two products alone in bf16 on AMX, where this stack comes first
    /// in `forward_shared` (a bf16 model's inference, as lerobot's bf16 PI0 multiplies them).
    pub fn set_bf16_attention(&mut self, on: bool) {
        self.bf16_attention = on;
    }

    /// Products in bf16 on AMX for training (`Pi0Model::set_bf16_products`): the projections',
    /// and the shared attention's where this stack comes first in `forward_shared`.
    pub fn set_bf16_products(&mut self, on: bool) {
        self.bf16_attention = on;
        for l in self.linears_mut() {
            l.set_bf16_products(on);
        }
    }

    /// Every projection, for `crate::exec::InferencePlan`.
    pub fn linears_mut(&mut self) -> Vec<&mut Linear> {
        let mut out = Vec::new();
        for l in &mut self.layers {
            out.extend([
                &mut l.q_proj,
                &mut l.k_proj,
                &mut l.v_proj,
                &mut l.o_proj,
                &mut l.gate_proj,
                &mut l.up_proj,
                &mut l.down_proj,
            ]);
        }
        out
    }

    pub fn params(&self, prefix: &str, out: &mut Vec<(String, Tensor)>) -> Result<()> {
        for (i, l) in self.layers.iter().enumerate() {
            let p = format!("{prefix}layers.{i}.");
            for (name, t) in [
                ("input_layernorm.weight", &l.input_layernorm),
                (
                    "post_attention_layernorm.weight",
                    &l.post_attention_layernorm,
                ),
            ] {
                out.push((format!("{p}{name}"), t.clone()));
            }
            for (name, lin) in [
                ("self_attn.q_proj.weight", &l.q_proj),
                ("self_attn.k_proj.weight", &l.k_proj),
                ("self_attn.v_proj.weight", &l.v_proj),
                ("self_attn.o_proj.weight", &l.o_proj),
                ("mlp.gate_proj.weight", &l.gate_proj),
                ("mlp.up_proj.weight", &l.up_proj),
                ("mlp.down_proj.weight", &l.down_proj),
            ] {
                out.push((format!("{p}{name}"), lin.weight()?));
            }
        }
        out.push((format!("{prefix}norm.weight"), self.norm.clone()));
        Ok(())
    }
}

impl GemmaLayer {
    fn mlp(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let no_bias = self.gate_proj.bias.is_none() && self.up_proj.bias.is_none();
        if mode == Mode::Infer && no_bias {
            if let (Some(g), Some(u)) = (self.gate_proj.tile_operand(), self.up_proj.tile_operand())
            {
                if let Some(h) = crate::cpu::amx::geglu_linear(x, g, u)? {
                    return self.down_proj.forward(&h);
                }
            }
        }
        let gate = self.gate_proj.forward(x)?;
        let up = self.up_proj.forward(x)?;
        let h = if crate::model::nn::fused(mode, &gate) {
            crate::cpu::ops::geglu(&gate, &up)?
        } else {
            (gelu_tanh(&gate, mode)? * up)?
        };
        self.down_proj.forward(&h)
    }
}

/// (B, L, H*hd) -> (B, H, L, hd)
fn heads(x: &Tensor, n: usize, hd: usize) -> Result<Tensor> {
    let (b, l, _) = x.dims3()?;
    crate::model::nn::swap_heads(&x.reshape((b, l, n, hd))?)
}

/// What a caller of [`forward_shared`] reads back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Want {
    /// The streams before this index only feed the later ones and the cache: their last layer
    /// computes its keys and values and stops there. Nothing downstream of a stream's last-layer
    /// queries, attention output, MLP and final norm reaches another stream, so skipping them
    /// changes no other result (π0's prefix: the expert reads the backbone's K/V, never its
    /// hidden states).
    pub outputs_from: usize,
    /// Return the K/V every layer produced.
    pub kv: bool,
}

impl Want {
    /// Every stream's output, no cache.
    pub const OUTPUTS: Want = Want {
        outputs_from: 0,
        kv: false,
    };
    /// Every stream's output and the cache.
    pub const OUTPUTS_AND_KV: Want = Want {
        outputs_from: 0,
        kv: true,
    };
    /// The cache alone.
    pub const KV: Want = Want {
        outputs_from: usize::MAX,
        kv: true,
    };
}

/// A faster way to run one stream's layers at inference, computing what [`forward_shared`]
/// computes for that stream alone: `crate::exec::fused_stack` on CPUs that have its kernels,
/// installed by `crate::exec::InferencePlan`.
pub trait StackExecutor: std::fmt::Debug + Send + Sync {
    /// `stack` over `x` (B, L, width), attending `[cache ; x]` under `mask`, with `rope` at
    /// x's positions; `None` where it does not take this stack or these inputs.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        stack: &GemmaStack,
        x: &Tensor,
        cache: Option<&KvCache>,
        mask: &Tensor,
        rope: &Rope,
        want: Want,
    ) -> Result<Option<(Option<Tensor>, Option<KvCache>)>>;
}

/// Runs the paired layers of several streams over one shared attention.
///
/// `xs[s]` (B, L_s, width_s) are the stream inputs, in sequence order; `rope` and `mask` cover
/// the concatenation of all streams' tokens as queries, and as keys `[cached prefix ; streams]`
/// when `prefix_kv` is given. Returns the output after its final norm of each stream from
/// `want.outputs_from` on, and with `want.kv` the K/V the streams produced (K after RoPE) per
/// layer.
pub fn forward_shared(
    stacks: &[&GemmaStack],
    xs: &[Tensor],
    prefix_kv: Option<&KvCache>,
    mask: &Tensor,
    rope: &Rope,
    mode: Mode,
    want: Want,
) -> Result<(Vec<Tensor>, Option<KvCache>)> {
    let first = stacks
        .first()
        .ok_or_else(|| Error::Input("forward_shared needs at least one stream".into()))?;
    if stacks.len() != xs.len() {
        return Err(Error::Input(format!(
            "forward_shared: {} stacks but {} inputs",
            stacks.len(),
            xs.len()
        )));
    }
    let (nh, nkv, hd) = (
        first.cfg.num_heads,
        first.cfg.num_kv_heads,
        first.cfg.head_dim,
    );
    let depth = first.layers.len();
    let lens: Vec<usize> = xs
        .iter()
        .map(|x| x.dim(1))
        .collect::<candle_core::Result<_>>()?;
    let mut xs: Vec<Tensor> = xs.to_vec();
    let mut cache = KvCache {
        k: Vec::new(),
        v: Vec::new(),
    };
    let from = want.outputs_from.min(stacks.len());
    for i in 0..depth {
        // In the last layer the streams before `from` give keys and values only.
        let queried = if i + 1 == depth { from } else { 0 };
        let (mut qs, mut ks, mut vs) = (Vec::new(), Vec::new(), Vec::new());
        for (s, (stack, x)) in stacks.iter().zip(&xs).enumerate() {
            let layer = &stack.layers[i];
            let h = gemma_rms_norm(x, &layer.input_layernorm, stack.cfg.rms_norm_eps, mode)?;
            if s >= queried {
                qs.push(heads(&layer.q_proj.forward(&h)?, nh, hd)?);
            }
            ks.push(heads(&layer.k_proj.forward(&h)?, nkv, hd)?);
            vs.push(heads(&layer.v_proj.forward(&h)?, nkv, hd)?);
        }
        let join = |t: Vec<Tensor>| -> Result<Tensor> {
            let mut t = t;
            Ok(if t.len() == 1 {
                t.remove(0)
            } else {
                Tensor::cat(&t, 2)?
            })
        };
        let k = rope.apply(&join(ks)?, mode)?;
        let v = join(vs)?;
        let att = if qs.is_empty() {
            None
        } else {
            let (q_start, q_len) = (lens[..queried].iter().sum(), lens[queried..].iter().sum());
            let (q_rope, q_mask);
            let (rope_q, mask_q) = if queried == 0 {
                (rope, mask)
            } else {
                q_rope = rope.narrow(q_start, q_len)?;
                q_mask = mask.narrow(2, q_start, q_len)?.contiguous()?;
                (&q_rope, &q_mask)
            };
            let q = rope_q.apply(&join(qs)?, mode)?;
            let (k_all, v_all) = match prefix_kv {
                Some(c) => (
                    Tensor::cat(&[&c.k[i], &k], 2)?,
                    Tensor::cat(&[&c.v[i], &v], 2)?,
                ),
                None => (k.clone(), v.clone()),
            };
            Some(attention(
                &q,
                &k_all,
                &v_all,
                mask_q,
                mode,
                first.bf16_attention,
            )?)
        };
        if want.kv {
            cache.k.push(k);
            cache.v.push(v);
        }
        let Some(att) = att else { continue };
        let mut start = 0;
        for (s, stack) in stacks.iter().enumerate().skip(queried) {
            let layer = &stack.layers[i];
            let a = att.narrow(1, start, lens[s])?;
            start += lens[s];
            let h = (&xs[s] + layer.o_proj.forward(&a)?)?;
            let n = gemma_rms_norm(
                &h,
                &layer.post_attention_layernorm,
                stack.cfg.rms_norm_eps,
                mode,
            )?;
            xs[s] = (&h + layer.mlp(&n, mode)?)?;
        }
    }
    let outs = stacks
        .iter()
        .zip(&xs)
        .skip(from)
        .map(|(stack, x)| gemma_rms_norm(x, &stack.norm, stack.cfg.rms_norm_eps, mode))
        .collect::<Result<Vec<_>>>()?;
    Ok((outs, want.kv.then_some(cache)))
}
