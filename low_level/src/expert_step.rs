//! One denoising step of the action expert for f32 inference on the CPU: every layer over the
//! suffix tokens, attending the cached prefix, as one parallel region (`stages`) over plain
//! buffers instead of ~30 candle ops a layer, each its own hand-off to the thread pool.
//!
//! It computes what `gemma::forward_shared` computes for the expert alone with a prefix cache,
//! with the same kernels and roundings (the packed products, RMSNorm, RoPE, GeGLU, the residual
//! adds), the attention as `packed_attention` does it; the two paths agree up to the order of
//! the attention's additions. It runs where every projection of the stack has f32 panels
//! (`Linear::pack`): f32 models, and bf16 ones whose weights are too small for the tile unit.

use std::sync::OnceLock;

use candle_core::{DType, Layout, Storage, Tensor};

use crate::error::{Error, Result};
use crate::gemma::{GemmaStack, KvCache};
use crate::kernels::{geglu_into_up, rms_norm_row};
use crate::nn::Rope;
use crate::packed::{PackedWeight, MR, NR};
use crate::packed_attention::{Group, Scratch};
use crate::stages::{Shared, Stage};

/// Rows per chunk of the row-wise stages (norms, residual adds, RoPE).
const ROWS: usize = 8;

/// The expert's output after its final norm, (B, Ls, width), for the suffix embeddings `x`
/// (B, Ls, width), the prefix `cache` and the step's `mask` (B, 1, Ls, Lp + Ls) and `rope`
/// (suffix positions); `None` where this path does not run (a projection without f32 panels,
/// another dtype or device, inputs that record a graph).
pub fn forward(
    stack: &GemmaStack,
    x: &Tensor,
    cache: &KvCache,
    mask: &Tensor,
    rope: &Rope,
) -> Result<Option<Tensor>> {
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
    let f32_cpu = |t: &Tensor| t.dtype() == DType::F32 && t.device().is_cpu() && !t.track_op();
    if weights.is_empty()
        || !crate::packed::available()
        || ![x, mask, cos, sin].into_iter().all(f32_cpu)
        || !cache.k.iter().chain(&cache.v).all(f32_cpu)
    {
        return Ok(None);
    }
    let c = &stack.cfg;
    let (b, ls, w) = x.dims3()?;
    let dims = Dims {
        b,
        ls,
        lp: cache.k.first().map_or(Ok(0), |k| k.dim(2))?,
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
    let (ks, vs): (Vec<Tensor>, Vec<Tensor>) = (
        cache
            .k
            .iter()
            .map(|t| t.contiguous())
            .collect::<candle_core::Result<_>>()?,
        cache
            .v
            .iter()
            .map(|t| t.contiguous())
            .collect::<candle_core::Result<_>>()?,
    );
    let (kg, vg): (Vec<_>, Vec<_>) = (
        ks.iter().map(|t| t.storage_and_layout()).collect(),
        vs.iter().map(|t| t.storage_and_layout()).collect(),
    );
    let prefix_k = kg
        .iter()
        .map(|(s, l)| f32_values(s, l))
        .collect::<Result<Vec<_>>>()?;
    let prefix_v = vg
        .iter()
        .map(|(s, l)| f32_values(s, l))
        .collect::<Result<Vec<_>>>()?;

    let m = b * ls;
    let (qd, kd) = (dims.nh * dims.hd, dims.nkv * dims.hd);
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
        out: vec![0.0; m * w],
    };
    let sh = bufs.shared();
    let groups: Vec<Vec<OnceLock<Group>>> = (0..weights.len())
        .map(|_| (0..b * dims.nkv).map(|_| OnceLock::new()).collect())
        .collect();
    let step = Step {
        d: dims,
        inputs: &inputs,
        sh,
    };
    let mut stages = vec![step.norm_stage(None, &input_norms[0], sh.hn)];
    for (i, lw) in weights.iter().enumerate() {
        let prefix = (prefix_k[i], prefix_v[i]);
        stages.push(step.qkv_stage(lw));
        stages.push(step.rope_stage(prefix, &groups[i]));
        stages.push(step.attention_stage(&groups[i]));
        stages.push(product_stage(lw.o, sh.att, sh.tmp, m));
        stages.push(step.norm_stage(Some(sh.tmp), &post_norms[i], sh.hn));
        stages.push(step.mlp_input_stage(lw));
        stages.push(product_stage(lw.down, sh.up, sh.tmp, m));
        let last = i + 1 == weights.len();
        let (next, dst) = match last {
            true => (&final_norm, sh.out),
            false => (&input_norms[i + 1], sh.hn),
        };
        stages.push(step.norm_stage(Some(sh.tmp), next, dst));
    }
    crate::stages::run(&stages);
    drop(stages);
    Ok(Some(Tensor::from_vec(
        std::mem::take(&mut bufs.out),
        (b, ls, w),
        x.device(),
    )?))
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
    /// Suffix and prefix tokens.
    ls: usize,
    lp: usize,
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
        cache: &KvCache,
        mask: &Tensor,
        cos: &Tensor,
    ) -> Result<()> {
        let (qd, kd) = (self.nh * self.hd, self.nkv * self.hd);
        let bad = |what: String| Err(Error::Input(format!("expert step: {what}")));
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
        if cache.k.len() != weights.len() || cache.v.len() != weights.len() {
            return bad(format!(
                "a cache of {} layers for {}",
                cache.k.len(),
                weights.len()
            ));
        }
        let kv = [self.b, self.nkv, self.lp, self.hd];
        if let Some(t) = cache.k.iter().chain(&cache.v).find(|t| t.dims() != kv) {
            return bad(format!("cached K/V {:?}, expected {kv:?}", t.dims()));
        }
        if mask.dims() != [self.b, 1, self.ls, self.lp + self.ls] {
            return bad(format!(
                "mask {:?} for {} + {} keys",
                mask.dims(),
                self.lp,
                self.ls
            ));
        }
        if cos.dims() != [self.b, self.ls, self.hd / 2] {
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

/// The step's activations, `m = B * Ls` rows each.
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
}

fn f32_values<'a>(s: &'a Storage, l: &Layout) -> Result<&'a [f32]> {
    let Storage::Cpu(candle_core::CpuStorage::F32(data)) = s else {
        return Err(Error::Input("expert step: f32 CPU cache only".into()));
    };
    let (start, end) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::Input("expert step: the cache must be contiguous".into()))?;
    Ok(&data[start..end])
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
        (self.d.b * self.d.ls).div_ceil(ROWS)
    }

    fn rows(&self, chunk: usize) -> std::ops::Range<usize> {
        let m = self.d.b * self.d.ls;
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

    /// q, k and v of the normed input, one panel of one of them per chunk.
    fn qkv_stage(&self, l: &Weights<'a>) -> Stage<'a> {
        let (m, sh) = (self.d.b * self.d.ls, self.sh);
        let (q, k, v) = (l.q, l.k, l.v);
        let (nq, nk) = (q.num_panels(), k.num_panels());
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

    /// RoPE on the suffix keys, and each K/V group's keys and values (cached prefix, then
    /// suffix) laid out as panels; RoPE on the queries, a block of rows per chunk.
    fn rope_stage(
        &self,
        (prefix_k, prefix_v): (&'a [f32], &'a [f32]),
        groups: &'a [OnceLock<Group>],
    ) -> Stage<'a> {
        let Dims {
            ls,
            lp,
            nh,
            nkv,
            hd,
            ..
        } = self.d;
        let (inputs, sh) = (self.inputs, self.sh);
        let (qd, kd, half) = (nh * hd, nkv * hd, hd / 2);
        let n_groups = groups.len();
        let rows: Vec<_> = (0..self.row_chunks()).map(|c| self.rows(c)).collect();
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
            for t in 0..ls {
                let r = bi * ls + t;
                // SAFETY: group (bi, g)'s columns of the suffix keys are this chunk's alone.
                rotate(unsafe { sh.k.get_mut(r * kd + g * hd, hd) }, r);
            }
            let cached = |t: &'a [f32]| move |j: usize| &t[((bi * nkv + g) * lp + j) * hd..][..hd];
            let suffix = |s: Shared| {
                move |j: usize| {
                    // SAFETY: as above; written before this read, by this chunk (keys) or by
                    // the stage before (values).
                    unsafe { s.get((bi * ls + j) * kd + g * hd, hd) }
                }
            };
            let (pk, pv, sk, sv) = (
                cached(prefix_k),
                cached(prefix_v),
                suffix(sh.k),
                suffix(sh.v),
            );
            let group = Group::pack(
                lp + ls,
                hd,
                |j| if j < lp { pk(j) } else { sk(j - lp) },
                |j| if j < lp { pv(j) } else { sv(j - lp) },
            );
            // Each group's cell is set once, by its own chunk.
            let _ = groups[c].set(group);
        })
    }

    /// The attention of each K/V group's query rows (its heads' rows, head by head), a block
    /// of `MR` rows per chunk.
    fn attention_stage(&self, groups: &'a [OnceLock<Group>]) -> Stage<'a> {
        let Dims {
            ls,
            lp,
            nh,
            nkv,
            hd,
            ..
        } = self.d;
        let (inputs, sh) = (self.inputs, self.sh);
        let (qd, lk, per_group) = (nh * hd, lp + ls, nh / nkv);
        let blocks = (per_group * ls).div_ceil(MR);
        let scale = (hd as f64).powf(-0.5) as f32;
        Stage::new(groups.len() * blocks, move |c| {
            let (bg, r0) = (c / blocks, (c % blocks) * MR);
            let (bi, g) = (bg / nkv, bg % nkv);
            let n = (per_group * ls - r0).min(MR);
            // (row of q, head) of the block's i-th row: heads in order, each over the suffix.
            let at = |i: usize| {
                let (h, t) = (g * per_group + (r0 + i) / ls, (r0 + i) % ls);
                ((bi * ls + t) * qd + h * hd, bi * ls + t)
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
        let (m, f, sh) = (self.d.b * self.d.ls, self.d.f, self.sh);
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
    use crate::checkpoint::RandomSource;
    use crate::config::{Pi0Config, WeightDtype};
    use crate::gemma::{forward_shared, Want};
    use crate::model::Pi0Model;
    use crate::nn::Mode;

    /// The fused step against `forward_shared` over the same packed weights, on the small
    /// preset's expert and on one with several K/V heads and a batch of two, with padded
    /// prefixes.
    #[test]
    fn the_fused_expert_step_matches_the_shared_forward() {
        if !crate::packed::available() {
            eprintln!("no AVX-512 on this CPU: the fused step is not used");
            return;
        }
        let dev = Device::Cpu;
        let mut wide = Pi0Config::small();
        wide.expert.num_kv_heads = 2;
        wide.expert.head_dim = 48;
        wide.backbone.num_kv_heads = 2;
        wide.backbone.head_dim = 48;
        for (cfg, b) in [(Pi0Config::small(), 1), (wide, 2)] {
            let mut model =
                Pi0Model::new(&cfg, &mut RandomSource::new(3, WeightDtype::F32, &dev)).unwrap();
            model.pack_for_inference().unwrap();
            let lp = 40;
            let c = &cfg.backbone;
            let kv = || {
                (0..c.depth)
                    .map(|_| {
                        Tensor::randn(0f32, 1.0, (b, c.num_kv_heads, lp, c.head_dim), &dev).unwrap()
                    })
                    .collect::<Vec<_>>()
            };
            let cache = KvCache { k: kv(), v: kv() };
            let pad: Vec<Vec<bool>> = (0..b)
                .map(|i| (0..lp).map(|j| j < lp - 7 * i).collect())
                .collect();
            let ctx = model.step_context(&pad).unwrap();
            let ls = cfg.chunk_size + 1;
            let x = Tensor::randn(0f32, 1.0, (b, ls, cfg.expert.width), &dev).unwrap();
            let got = forward(&model.expert, &x, &cache, &ctx.mask, &ctx.rope)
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
            let diff = crate::reference::max_abs_diff("expert", &got, &want[0]).unwrap();
            assert!(diff < 1e-5, "batch {b}: {diff}");
        }
    }
}
