//! A Gemma stack's layers for f32 inference on the CPU as one parallel region (`stages`) over
//! plain buffers, instead of ~30 candle ops a layer, each its own hand-off to the thread pool:
//! the expert over the suffix at each denoising step, attending the cached prefix, and the
//! backbone over the prefix, filling that cache.
//!
//! It computes what `gemma::forward_shared` computes for one stream, with the same kernels and
//! roundings (the packed products, RMSNorm, RoPE, GeGLU, the residual adds), the attention as
//! `packed_attention` does it; the two paths agree up to the order of the attention's
//! additions. It runs where every projection of the stack has f32 panels (`Linear::pack`): f32
//! models whose packed copies fit the budget, and bf16 ones whose weights are too small for
//! the tile unit.

use std::sync::OnceLock;

use candle_core::{DType, Tensor};

use crate::cpu::ops::{geglu_into_up, rms_norm_row};
use crate::cpu::packed::{PackedWeight, MR, NR};
use crate::cpu::packed_attention::{Group, Scratch};
use crate::cpu::stages::{Shared, Stage};
use crate::error::{Error, Result};
use crate::model::gemma::{GemmaStack, KvCache, StackExecutor, Want};
use crate::model::nn::Rope;

/// Rows per chunk of the row-wise stages (norms, residual adds, RoPE).
const ROWS: usize = 8;

/// The fused stack as the model's [`StackExecutor`].
#[derive(Debug, Clone, Copy, Default)]
pub struct FusedStack;

impl StackExecutor for FusedStack {
    fn forward(
        &self,
        stack: &GemmaStack,
        x: &Tensor,
        cache: Option<&KvCache>,
        mask: &Tensor,
        rope: &Rope,
        want: Want,
    ) -> Result<Option<(Option<Tensor>, Option<KvCache>)>> {
        forward(stack, x, cache, mask, rope, want)
    }
}

/// `forward_shared` for the one stream `stack` over `x` (B, L, width), attending `[cache ; x]`
/// under `mask` (B, 1, L, Lc + L) with `rope` at x's positions, reading back what `want` asks
/// (`outputs_from` 0 or past the one stream); `None` where this path does not run (a
/// projection without f32 panels, another dtype or device, inputs that record a graph).
pub fn forward(
    stack: &GemmaStack,
    x: &Tensor,
    cache: Option<&KvCache>,
    mask: &Tensor,
    rope: &Rope,
    want: Want,
) -> Result<Option<(Option<Tensor>, Option<KvCache>)>> {
    let Some(weights) = stack
        .layers
        .iter()
        .map(|l| {
            Some(Weights {
                q: l.q_proj.packed()?,
                k: l.k_proj.packed()?,
                v: l.v_proj.packed()?,
                o: l.o_proj.packed()?,
                gate: l.gate_proj.packed()?,
                up: l.up_proj.packed()?,
                down: l.down_proj.packed()?,
            })
        })
        .collect::<Option<Vec<_>>>()
    else {
        return Ok(None);
    };
    let (cos, sin) = rope.halves();
    let f32_cpu =
        |t: &Tensor| t.dtype() == DType::F32 && crate::device::native(t.device()) && !t.track_op();
    let cached = cache.map_or(&[][..], |c| &c.k[..]).iter();
    let cached = cached.chain(cache.map_or(&[][..], |c| &c.v[..]));
    if weights.is_empty()
        || !crate::cpu::packed::available()
        || ![x, mask, cos, sin].into_iter().all(f32_cpu)
        || !cached.clone().all(f32_cpu)
    {
        return Ok(None);
    }
    crate::device::guard_cpu_kernel("fused stack")?;
    let outputs = want.outputs_from == 0;
    let c = &stack.cfg;
    let (b, l, w) = x.dims3()?;
    let dims = Dims {
        b,
        l,
        lc: match cache {
            Some(c) => c.k.first().map_or(Ok(0), |k| k.dim(2))?,
            None => 0,
        },
        w,
        nh: c.num_heads,
        nkv: c.num_kv_heads,
        hd: c.head_dim,
        f: c.mlp_dim,
    };
    dims.check(&weights, cache, mask, cos)?;
    let norms = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.to_dtype(DType::F32)?.to_vec1()?) };
    let input_norms = stack
        .layers
        .iter()
        .map(|l| norms(&l.input_layernorm))
        .collect::<Result<Vec<_>>>()?;
    let post_norms = stack
        .layers
        .iter()
        .map(|l| norms(&l.post_attention_layernorm))
        .collect::<Result<Vec<_>>>()?;
    let final_norm = norms(&stack.norm)?;
    let values = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1()?) };
    let inputs = Inputs {
        mask: values(mask)?,
        cos: values(cos)?,
        sin: values(sin)?,
        eps: c.rms_norm_eps as f32,
    };
    // The cache is read where it lies: at the 3.3B preset it is tens of MB per step.
    let contiguous = |ts: &[Tensor]| -> Result<Vec<Tensor>> {
        Ok(ts
            .iter()
            .map(|t| t.contiguous())
            .collect::<candle_core::Result<_>>()?)
    };
    let (ks, vs) = match cache {
        Some(c) => (contiguous(&c.k)?, contiguous(&c.v)?),
        None => (Vec::new(), Vec::new()),
    };
    let guards: Vec<_> = ks
        .iter()
        .chain(&vs)
        .map(|t| t.storage_and_layout())
        .collect();
    let cached_values = guards
        .iter()
        .map(|(s, l)| crate::cpu::ops::cpu_values(s, l, "fused stack cache"))
        .collect::<Result<Vec<_>>>()?;
    let (cache_k, cache_v) = cached_values.split_at(ks.len());

    let depth = weights.len();
    let m = b * l;
    let (qd, kd) = (dims.nh * dims.hd, dims.nkv * dims.hd);
    let kv_len = if want.kv { b * kd * l } else { 0 };
    let mut bufs = Buffers {
        x: values(x)?,
        hn: vec![0.0; m * w],
        q: vec![0.0; m * qd],
        k: vec![0.0; m * kd],
        v: vec![0.0; m * kd],
        att: vec![0.0; m * qd],
        tmp: vec![0.0; m * w],
        gate: vec![0.0; m * dims.f],
        up: vec![0.0; m * dims.f],
        out: vec![0.0; if outputs { m * w } else { 0 }],
        kv: (0..2 * depth).map(|_| vec![0.0; kv_len]).collect(),
    };
    let (sh, kv_sh) = (bufs.shared(), bufs.shared_kv());
    let groups: Vec<Vec<OnceLock<Group>>> = (0..depth)
        .map(|_| (0..b * dims.nkv).map(|_| OnceLock::new()).collect())
        .collect();
    let step = Step {
        d: dims,
        inputs: &inputs,
        sh,
    };
    let mut stages = vec![step.norm_stage(None, &input_norms[0], sh.hn)];
    for (i, lw) in weights.iter().enumerate() {
        let last = i + 1 == depth;
        // Without outputs the last layer stops at its keys and values.
        let queried = outputs || !last;
        let from_cache = match cache {
            Some(_) => (cache_k[i], cache_v[i]),
            None => (&[][..], &[][..]),
        };
        let kv_out = want.kv.then(|| (kv_sh[2 * i], kv_sh[2 * i + 1]));
        stages.push(step.qkv_stage(lw, queried));
        stages.push(step.rope_stage(from_cache, &groups[i], kv_out, queried));
        if !queried {
            break;
        }
        stages.push(step.attention_stage(&groups[i]));
        stages.push(product_stage(lw.o, sh.att, sh.tmp, m));
        stages.push(step.norm_stage(Some(sh.tmp), &post_norms[i], sh.hn));
        stages.push(step.mlp_input_stage(lw));
        stages.push(product_stage(lw.down, sh.up, sh.tmp, m));
        let (next, dst) = match last {
            true => (&final_norm, sh.out),
            false => (&input_norms[i + 1], sh.hn),
        };
        stages.push(step.norm_stage(Some(sh.tmp), next, dst));
    }
    crate::cpu::stages::run(&stages);
    drop(stages);
    let dev = x.device();
    let out = match outputs {
        true => Some(Tensor::from_vec(
            std::mem::take(&mut bufs.out),
            (b, l, w),
            dev,
        )?),
        false => None,
    };
    let kv = match want.kv {
        true => {
            let mut cache = KvCache {
                k: Vec::with_capacity(depth),
                v: Vec::with_capacity(depth),
            };
            let shape = (b, dims.nkv, l, dims.hd);
            for (i, t) in bufs.kv.drain(..).enumerate() {
                let t = Tensor::from_vec(t, shape, dev)?;
                match i % 2 {
                    0 => cache.k.push(t),
                    _ => cache.v.push(t),
                }
            }
            Some(cache)
        }
        false => None,
    };
    Ok(Some((out, kv)))
}

/// A layer's projections as f32 panels.
struct Weights<'a> {
    q: &'a PackedWeight,
    k: &'a PackedWeight,
    v: &'a PackedWeight,
    o: &'a PackedWeight,
    gate: &'a PackedWeight,
    up: &'a PackedWeight,
    down: &'a PackedWeight,
}

#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    /// The stream's tokens, and the cached ones it attends before them.
    l: usize,
    lc: usize,
    w: usize,
    nh: usize,
    nkv: usize,
    hd: usize,
    f: usize,
}

impl Dims {
    fn check(
        &self,
        weights: &[Weights],
        cache: Option<&KvCache>,
        mask: &Tensor,
        cos: &Tensor,
    ) -> Result<()> {
        let (qd, kd) = (self.nh * self.hd, self.nkv * self.hd);
        let bad = |what: String| Err(Error::Input(format!("fused stack: {what}")));
        if self.nkv == 0 || !self.nh.is_multiple_of(self.nkv) || !self.hd.is_multiple_of(2) {
            return bad(format!(
                "{} heads over {} K/V heads of {}",
                self.nh, self.nkv, self.hd
            ));
        }
        for (i, l) in weights.iter().enumerate() {
            let want = [
                (l.q, (qd, self.w)),
                (l.k, (kd, self.w)),
                (l.v, (kd, self.w)),
                (l.o, (self.w, qd)),
                (l.gate, (self.f, self.w)),
                (l.up, (self.f, self.w)),
                (l.down, (self.w, self.f)),
            ];
            if let Some((p, shape)) = want.iter().find(|(p, shape)| p.dims() != *shape) {
                return bad(format!(
                    "layer {i}: a projection of {:?}, expected {shape:?}",
                    p.dims()
                ));
            }
        }
        if let Some(cache) = cache {
            if cache.k.len() != weights.len() || cache.v.len() != weights.len() {
                return bad(format!(
                    "a cache of {} layers for {}",
                    cache.k.len(),
                    weights.len()
                ));
            }
            let kv = [self.b, self.nkv, self.lc, self.hd];
            if let Some(t) = cache.k.iter().chain(&cache.v).find(|t| t.dims() != kv) {
                return bad(format!("cached K/V {:?}, expected {kv:?}", t.dims()));
            }
        }
        if mask.dims() != [self.b, 1, self.l, self.lc + self.l] {
            return bad(format!(
                "mask {:?} for {} + {} keys",
                mask.dims(),
                self.lc,
                self.l
            ));
        }
        if cos.dims() != [self.b, self.l, self.hd / 2] {
            return bad(format!("rope tables {:?}", cos.dims()));
        }
        Ok(())
    }
}

/// What every stage reads besides the buffers.
struct Inputs {
    mask: Vec<f32>,
    cos: Vec<f32>,
    sin: Vec<f32>,
    eps: f32,
}

/// The pass's activations, `m = B * L` rows each, and with `Want::kv` each layer's K and V
/// (B, Hkv, L, hd), K after RoPE.
struct Buffers {
    /// The residual stream.
    x: Vec<f32>,
    /// The normed input of the attention or of the MLP.
    hn: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    att: Vec<f32>,
    /// A product before its residual add.
    tmp: Vec<f32>,
    gate: Vec<f32>,
    /// The MLP's up product, then its hidden state (GeGLU in place).
    up: Vec<f32>,
    out: Vec<f32>,
    kv: Vec<Vec<f32>>,
}

#[derive(Clone, Copy)]
struct SharedBuffers {
    x: Shared,
    hn: Shared,
    q: Shared,
    k: Shared,
    v: Shared,
    att: Shared,
    tmp: Shared,
    gate: Shared,
    up: Shared,
    out: Shared,
}

impl Buffers {
    fn shared(&mut self) -> SharedBuffers {
        SharedBuffers {
            x: Shared::new(&mut self.x),
            hn: Shared::new(&mut self.hn),
            q: Shared::new(&mut self.q),
            k: Shared::new(&mut self.k),
            v: Shared::new(&mut self.v),
            att: Shared::new(&mut self.att),
            tmp: Shared::new(&mut self.tmp),
            gate: Shared::new(&mut self.gate),
            up: Shared::new(&mut self.up),
            out: Shared::new(&mut self.out),
        }
    }

    fn shared_kv(&mut self) -> Vec<Shared> {
        self.kv.iter_mut().map(|t| Shared::new(t)).collect()
    }
}

/// `dst`'s rows of `row(j)`'s values.
fn copy_rows<'x>(row: &impl Fn(usize) -> &'x [f32], dst: &mut [f32]) {
    let hd = row(0).len();
    for (j, out) in dst.chunks_exact_mut(hd).enumerate() {
        out.copy_from_slice(row(j));
    }
}

/// `dst = src Wᵀ`, one panel of output columns per chunk.
fn product_stage<'a>(w: &'a PackedWeight, src: Shared, dst: Shared, m: usize) -> Stage<'a> {
    Stage::new(w.num_panels(), move |p| {
        // SAFETY: no chunk of this stage writes `src`; chunk p writes panel p's columns of
        // `dst` alone.
        let x = unsafe { src.get(0, src.len()) };
        w.panel_product(x, m, p, dst.out());
    })
}

/// The stages' shared view of one step.
struct Step<'a> {
    d: Dims,
    inputs: &'a Inputs,
    sh: SharedBuffers,
}

impl<'a> Step<'a> {
    fn row_chunks(&self) -> usize {
        (self.d.b * self.d.l).div_ceil(ROWS)
    }

    fn rows(&self, chunk: usize) -> std::ops::Range<usize> {
        let m = self.d.b * self.d.l;
        chunk * ROWS..((chunk + 1) * ROWS).min(m)
    }

    /// `x += add` (a residual), then `dst = rms_norm(x) (1 + weight)`, per row.
    fn norm_stage(&self, add: Option<Shared>, weight: &'a [f32], dst: Shared) -> Stage<'a> {
        let (w, eps, x) = (self.d.w, self.inputs.eps, self.sh.x);
        let rows: Vec<_> = (0..self.row_chunks()).map(|c| self.rows(c)).collect();
        Stage::new(rows.len(), move |c| {
            for r in rows[c].clone() {
                // SAFETY: this chunk's rows of x, the residual and dst are its own.
                let (xr, out) = unsafe { (x.get_mut(r * w, w), dst.get_mut(r * w, w)) };
                if let Some(add) = add {
                    // SAFETY: as above.
                    let a = unsafe { add.get(r * w, w) };
                    xr.iter_mut().zip(a).for_each(|(x, &a)| *x += a);
                }
                rms_norm_row(xr, weight, eps, 1.0, out);
            }
        })
    }

    /// q (where `queried`), k and v of the normed input, one panel of one of them per chunk.
    fn qkv_stage(&self, l: &Weights<'a>, queried: bool) -> Stage<'a> {
        let (m, sh) = (self.d.b * self.d.l, self.sh);
        let (q, k, v) = (l.q, l.k, l.v);
        let (nq, nk) = (if queried { q.num_panels() } else { 0 }, k.num_panels());
        Stage::new(nq + 2 * nk, move |c| {
            // SAFETY: no chunk of this stage writes hn; chunk c writes one panel of one output.
            let x = unsafe { sh.hn.get(0, sh.hn.len()) };
            match c {
                c if c < nq => q.panel_product(x, m, c, sh.q.out()),
                c if c < nq + nk => k.panel_product(x, m, c - nq, sh.k.out()),
                c => v.panel_product(x, m, c - nq - nk, sh.v.out()),
            }
        })
    }

    /// RoPE on the stream's keys, and each K/V group's keys and values (cached, then the
    /// stream's) laid out as panels where `queried`, copied out to `kv_out` where asked; RoPE
    /// on the queries where `queried`, a block of rows per chunk.
    fn rope_stage(
        &self,
        (cache_k, cache_v): (&'a [f32], &'a [f32]),
        groups: &'a [OnceLock<Group>],
        kv_out: Option<(Shared, Shared)>,
        queried: bool,
    ) -> Stage<'a> {
        let Dims {
            l, lc, nh, nkv, hd, ..
        } = self.d;
        let (inputs, sh) = (self.inputs, self.sh);
        let (qd, kd, half) = (nh * hd, nkv * hd, hd / 2);
        let n_groups = groups.len();
        let rows: Vec<_> = match queried {
            true => (0..self.row_chunks()).map(|c| self.rows(c)).collect(),
            false => Vec::new(),
        };
        let rotate = move |x: &mut [f32], row: usize| {
            let (cos, sin) = (
                &inputs.cos[row * half..(row + 1) * half],
                &inputs.sin[row * half..(row + 1) * half],
            );
            // Candle's fused kernel (`Rope::apply`): the same products and sums, in order.
            let (x1, x2) = x.split_at_mut(half);
            for (((a, b), &c), &s) in x1.iter_mut().zip(x2.iter_mut()).zip(cos).zip(sin) {
                let (u, v) = (*a, *b);
                *a = u * c - v * s;
                *b = u * s + v * c;
            }
        };
        Stage::new(n_groups + rows.len(), move |c| {
            if c >= n_groups {
                for r in rows[c - n_groups].clone() {
                    for h in 0..nh {
                        // SAFETY: this chunk's query rows are its own.
                        rotate(unsafe { sh.q.get_mut(r * qd + h * hd, hd) }, r);
                    }
                }
                return;
            }
            let (bi, g) = (c / nkv, c % nkv);
            for t in 0..l {
                let r = bi * l + t;
                // SAFETY: group (bi, g)'s columns of the stream's keys are this chunk's alone.
                rotate(unsafe { sh.k.get_mut(r * kd + g * hd, hd) }, r);
            }
            let own = |s: Shared| {
                move |j: usize| {
                    // SAFETY: as above; written before this read, by this chunk (keys) or by
                    // the stage before (values).
                    unsafe { s.get((bi * l + j) * kd + g * hd, hd) }
                }
            };
            let (sk, sv) = (own(sh.k), own(sh.v));
            if let Some((k_out, v_out)) = kv_out {
                // SAFETY: group (bi, g)'s (L, hd) blocks of this layer's outputs are this
                // chunk's alone.
                unsafe {
                    copy_rows(&sk, k_out.get_mut(c * l * hd, l * hd));
                    copy_rows(&sv, v_out.get_mut(c * l * hd, l * hd));
                }
            }
            if !queried {
                return;
            }
            let cached = |t: &'a [f32]| move |j: usize| &t[(c * lc + j) * hd..][..hd];
            let (ck, cv) = (cached(cache_k), cached(cache_v));
            let group = Group::pack(
                lc + l,
                hd,
                |j| if j < lc { ck(j) } else { sk(j - lc) },
                |j| if j < lc { cv(j) } else { sv(j - lc) },
            );
            // Each group's cell is set once, by its own chunk.
            let _ = groups[c].set(group);
        })
    }

    /// The attention of each K/V group's query rows (its heads' rows, head by head), a block
    /// of `MR` rows per chunk.
    fn attention_stage(&self, groups: &'a [OnceLock<Group>]) -> Stage<'a> {
        let Dims {
            l, lc, nh, nkv, hd, ..
        } = self.d;
        let (inputs, sh) = (self.inputs, self.sh);
        let (qd, lk, per_group) = (nh * hd, lc + l, nh / nkv);
        let blocks = (per_group * l).div_ceil(MR);
        let scale = (hd as f64).powf(-0.5) as f32;
        Stage::new(groups.len() * blocks, move |c| {
            let (bg, r0) = (c / blocks, (c % blocks) * MR);
            let (bi, g) = (bg / nkv, bg % nkv);
            let n = (per_group * l - r0).min(MR);
            // (offset in q, token row) of the block's i-th row: heads in order, each over the
            // stream's tokens.
            let at = |i: usize| {
                let (h, t) = (g * per_group + (r0 + i) / l, (r0 + i) % l);
                ((bi * l + t) * qd + h * hd, bi * l + t)
            };
            let mut rows = vec![0f32; n * hd];
            for (i, dst) in rows.chunks_exact_mut(hd).enumerate() {
                // SAFETY: no chunk of this stage writes q.
                dst.copy_from_slice(unsafe { sh.q.get(at(i).0, hd) });
            }
            let group = groups[bg]
                .get()
                .expect("the RoPE stage packs every group before the attention");
            let mask_row = |i: usize| {
                let row = at(i).1;
                &inputs.mask[row * lk..(row + 1) * lk]
            };
            let mut scratch = Scratch::new(lk, hd);
            scratch.block(&rows, n, group, (lk, hd), mask_row, scale);
            for i in 0..n {
                // SAFETY: row i's head is this chunk's alone.
                let dst = unsafe { sh.att.get_mut(at(i).0, hd) };
                dst.copy_from_slice(&scratch.out[i * hd..(i + 1) * hd]);
            }
        })
    }

    /// The MLP's gate and up products and their GeGLU, one panel of columns per chunk.
    fn mlp_input_stage(&self, l: &Weights<'a>) -> Stage<'a> {
        let (m, f, sh) = (self.d.b * self.d.l, self.d.f, self.sh);
        let (gate, up) = (l.gate, l.up);
        Stage::new(gate.num_panels(), move |p| {
            // SAFETY: no chunk of this stage writes hn; chunk p writes panel p's columns of
            // gate and up alone.
            let x = unsafe { sh.hn.get(0, sh.hn.len()) };
            gate.panel_product(x, m, p, sh.gate.out());
            up.panel_product(x, m, p, sh.up.out());
            let (c0, c1) = (p * NR, ((p + 1) * NR).min(f));
            for r in 0..m {
                // SAFETY: as above.
                let (g, u) = unsafe {
                    (
                        sh.gate.get(r * f + c0, c1 - c0),
                        sh.up.get_mut(r * f + c0, c1 - c0),
                    )
                };
                geglu_into_up(g, u);
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;
    use crate::model::config::{Pi0Config, WeightDtype};
    use crate::model::gemma::forward_shared;
    use crate::model::nn::Mode;
    use crate::model::weights::RandomSource;
    use crate::model::Pi0Model;

    fn diff(what: &str, got: &Tensor, want: &Tensor) -> f32 {
        crate::compare::max_abs_diff(what, got, want).unwrap()
    }

    /// Against `forward_shared` over the same packed weights, on the small preset and on a
    /// variant with two K/V heads of 48 values and a batch of two with padded prefixes: the
    /// expert's denoising step over a cache, and the backbone's prefill with and without its
    /// output (the last layer then stops at its keys and values).
    #[test]
    fn the_fused_stack_matches_the_shared_forward() {
        if !crate::cpu::packed::available() {
            eprintln!("no AVX-512 on this CPU: the fused stack is not used");
            return;
        }
        let dev = Device::Cpu;
        let mut wide = Pi0Config::small();
        for g in [&mut wide.expert, &mut wide.backbone] {
            g.num_kv_heads = 2;
            g.head_dim = 48;
        }
        for (cfg, b) in [(Pi0Config::small(), 1), (wide, 2)] {
            let mut model =
                Pi0Model::new(&cfg, &mut RandomSource::new(3, WeightDtype::F32, &dev)).unwrap();
            crate::exec::prepare(&mut model).unwrap();
            let lp = 40;
            let pad: Vec<Vec<bool>> = (0..b)
                .map(|i| (0..lp).map(|j| j < lp - 7 * i).collect())
                .collect();
            // A causal block at the end as well, so the mask is not all one block.
            let flags = crate::model::mask::TokenFlags {
                pad: pad.clone(),
                ar: (0..b).map(|_| (0..lp).map(|j| j >= 30).collect()).collect(),
            };
            let c = &cfg.backbone;
            let mask = crate::model::mask::additive(
                &crate::model::mask::block_mask(&flags),
                b,
                lp,
                lp,
                &dev,
            )
            .unwrap();
            let positions = crate::model::mask::positions(&pad);
            let rope = Rope::new(&positions, c.head_dim, c.rope_theta, DType::F32, &dev).unwrap();
            let x = Tensor::randn(0f32, 1.0, (b, lp, c.width), &dev).unwrap();
            for want in [Want::KV, Want::OUTPUTS_AND_KV] {
                let (out, kv) = forward(&model.lm, &x, None, &mask, &rope, want)
                    .unwrap()
                    .expect("every backbone projection is packed");
                let (outs, cache) = forward_shared(
                    &[&model.lm],
                    std::slice::from_ref(&x),
                    None,
                    &mask,
                    &rope,
                    Mode::Infer,
                    want,
                )
                .unwrap();
                let (kv, cache) = (kv.unwrap(), cache.unwrap());
                for (i, (k, v)) in kv.k.iter().zip(&kv.v).enumerate() {
                    assert!(diff("k", k, &cache.k[i]) < 1e-5, "layer {i} keys");
                    assert!(diff("v", v, &cache.v[i]) < 1e-5, "layer {i} values");
                }
                match out {
                    Some(out) => assert!(diff("prefix", &out, &outs[0]) < 1e-5),
                    None => assert!(want == Want::KV && outs.is_empty()),
                }
            }
            let cache = model
                .prefill(
                    &crate::model::Prefix {
                        embs: x.clone(),
                        flags: flags.clone(),
                        vision_hidden: Vec::new(),
                        image_embs: Vec::new(),
                        lang_emb: x.clone(),
                    },
                    Mode::Infer,
                )
                .unwrap();
            let ctx = model.step_context(&pad).unwrap();
            let ls = cfg.chunk_size + 1;
            let x = Tensor::randn(0f32, 1.0, (b, ls, cfg.expert.width), &dev).unwrap();
            let (got, _) = forward(
                &model.expert,
                &x,
                Some(&cache),
                &ctx.mask,
                &ctx.rope,
                Want::OUTPUTS,
            )
            .unwrap()
            .expect("every expert projection is packed");
            let (want, _) = forward_shared(
                &[&model.expert],
                std::slice::from_ref(&x),
                Some(&cache),
                &ctx.mask,
                &ctx.rope,
                Mode::Infer,
                Want::OUTPUTS,
            )
            .unwrap();
            let d = diff("expert", &got.unwrap(), &want[0]);
            assert!(d < 1e-5, "batch {b}: {d}");
        }
    }
}
