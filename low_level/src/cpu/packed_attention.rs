//! Attention for f32 inference on the CPU, a block of query rows at a time: the block's scores
//! against every key, their masked softmax and their product with the values, on `packed`'s
//! micro-kernel with K and V laid out in its panels once per call.
//!
//! candle's gemm packs both operands of both products on every call, and at π0's head sizes
//! the scores' product is short in k. Here a block's scores never leave L1 between the three
//! steps, and the row blocks are spread over the pool (`docs/perf.md`). The result is the same
//! sum as the unfused path's, in another order of additions.

use candle_core::{DType, Tensor};
use rayon::prelude::*;

use crate::cpu::buffer::{OutAt, OutPtr};
use crate::cpu::ops::masked_softmax_row;
use crate::cpu::packed::{block, Ks, Panel, KC, MR, NR};
use crate::error::{Error, Result};

/// Multiply-adds under which the attention stays on the calling thread.
const PAR_MIN_FMAS: usize = 1 << 20;

/// `softmax(q kᵀ * scale + mask) v` with grouped K/V: q (B, H, Lq, hd), k and v
/// (B, Hkv, Lk, hd), the additive mask (B, 1, Lq, Lk); returns (B, Lq, H * hd). `None` where
/// this does not run (another dtype or device, no AVX-512, tensors that record a graph).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: &Tensor,
    scale: f32,
) -> Result<Option<Tensor>> {
    let all = [q, k, v, mask];
    if !crate::cpu::packed::available()
        || all
            .iter()
            .any(|t| t.dtype() != DType::F32 || !crate::device::native(t.device()) || t.track_op())
    {
        return Ok(None);
    }
    crate::device::guard_cpu_kernel("packed attention")?;
    let (b, h, lq, hd) = q.dims4()?;
    let (kb, hkv, lk, khd) = k.dims4()?;
    if (kb, khd) != (b, hd) || v.dims() != k.dims() || hkv == 0 || !h.is_multiple_of(hkv) {
        return Err(Error::Input(format!(
            "attention: queries {:?} do not fit keys {:?} and values {:?}",
            q.dims(),
            k.dims(),
            v.dims()
        )));
    }
    if mask.dims() != [b, 1, lq, lk] {
        return Err(Error::Input(format!(
            "attention: mask {:?} does not fit scores ({b}, {h}, {lq}, {lk})",
            mask.dims()
        )));
    }
    let (q, k, v, mask) = (
        q.contiguous()?,
        k.contiguous()?,
        v.contiguous()?,
        mask.contiguous()?,
    );
    let shape = Shape {
        b,
        h,
        hkv,
        lq,
        lk,
        hd,
    };
    let guards = [&q, &k, &v, &mask].map(|t| t.storage_and_layout());
    let [q_values, k_values, v_values, m_values] =
        [0, 1, 2, 3].map(|i| crate::cpu::ops::cpu_values(&guards[i].0, guards[i].1, "attention"));
    let out = run(&shape, q_values?, k_values?, v_values?, m_values?, scale);
    drop(guards);
    Ok(Some(Tensor::from_vec(out, (b, lq, h * hd), q.device())?))
}

#[derive(Clone, Copy)]
struct Shape {
    b: usize,
    h: usize,
    hkv: usize,
    lq: usize,
    lk: usize,
    hd: usize,
}

/// One K/V group's operands as panels: the keys as the scores' weight (`[Lk, hd]`), the values
/// transposed as the output's (`[hd, Lk]`).
pub(crate) struct Group {
    keys: Vec<f32>,
    values: Vec<f32>,
}

impl Group {
    /// From `lk` keys and values of `hd` values each, `key(i)` and `value(i)` giving the i-th.
    pub(crate) fn pack<'a>(
        lk: usize,
        hd: usize,
        key: impl Fn(usize) -> &'a [f32],
        value: impl Fn(usize) -> &'a [f32],
    ) -> Self {
        let mut keys = vec![0f32; lk.div_ceil(NR) * hd * NR];
        for j in 0..lk {
            let (p, c) = (j / NR, j % NR);
            let panel = &mut keys[p * hd * NR..(p + 1) * hd * NR];
            for (d, &x) in key(j)[..hd].iter().enumerate() {
                panel[d * NR + c] = x;
            }
        }
        let mut values = vec![0f32; hd.div_ceil(NR) * lk * NR];
        for j in 0..lk {
            for (p, cols) in value(j)[..hd].chunks(NR).enumerate() {
                let at = (p * lk + j) * NR;
                values[at..at + cols.len()].copy_from_slice(cols);
            }
        }
        Group { keys, values }
    }
}

fn run(s: &Shape, q: &[f32], k: &[f32], v: &[f32], mask: &[f32], scale: f32) -> Vec<f32> {
    let Shape {
        b,
        h,
        hkv,
        lq,
        lk,
        hd,
    } = *s;
    let groups = h / hkv;
    let kv = |bi: usize, g: usize| (bi * hkv + g) * lk * hd;
    let packed: Vec<Group> = (0..b * hkv)
        .map(|i| {
            let at = kv(i / hkv, i % hkv);
            let (k, v) = (&k[at..at + lk * hd], &v[at..at + lk * hd]);
            Group::pack(
                lk,
                hd,
                |j| &k[j * hd..(j + 1) * hd],
                |j| &v[j * hd..(j + 1) * hd],
            )
        })
        .collect();
    // A group's query heads are contiguous rows of q: `groups * lq` rows of hd values.
    let rows = groups * lq;
    let blocks = rows.div_ceil(MR);
    let mut out = crate::cpu::buffer::uninit_vec::<f32>(b * lq * h * hd);
    let dst = OutPtr(out.as_mut_ptr().cast(), out.len());
    let task = |scratch: &mut Scratch, t: usize| {
        let (bg, blk) = (t / blocks, t % blocks);
        let (bi, g) = (bg / hkv, bg % hkv);
        let r0 = blk * MR;
        let n = (rows - r0).min(MR);
        let q0 = ((bi * h + g * groups) * lq + r0) * hd;
        let m0 = bi * lq * lk;
        let mask_row = |r: usize| {
            let qi = (r0 + r) % lq;
            &mask[m0 + qi * lk..m0 + (qi + 1) * lk]
        };
        scratch.block(
            &q[q0..q0 + n * hd],
            n,
            &packed[bg],
            (lk, hd),
            mask_row,
            scale,
        );
        for r in 0..n {
            let (head, qi) = (g * groups + (r0 + r) / lq, (r0 + r) % lq);
            let at = ((bi * lq + qi) * h + head) * hd;
            // SAFETY: row (bi, qi)'s head `head` is written by this task alone, and the
            // offset plus hd lies inside the b * lq * h * hd output.
            unsafe {
                std::ptr::copy_nonoverlapping(scratch.out[r * hd..].as_ptr(), dst.at(at).0, hd)
            };
        }
    };
    let tasks = b * hkv * blocks;
    if b * h * lq * lk * hd * 2 >= PAR_MIN_FMAS && rayon::current_num_threads() > 1 {
        (0..tasks)
            .into_par_iter()
            .with_min_len(4)
            .for_each_init(|| Scratch::new(lk, hd), task);
    } else {
        let mut scratch = Scratch::new(lk, hd);
        (0..tasks).for_each(|t| task(&mut scratch, t));
    }
    // SAFETY: every (sample, row, head) run of hd values was written by the task of its row
    // block, and the tasks cover every row block of every group.
    unsafe { crate::cpu::buffer::init_vec(out) }
}

/// One task's buffers: a row block's raw scores, probabilities and outputs.
pub(crate) struct Scratch {
    scores: Vec<f32>,
    probs: Vec<f32>,
    pub(crate) out: Vec<f32>,
}

impl Scratch {
    pub(crate) fn new(lk: usize, hd: usize) -> Self {
        Scratch {
            scores: vec![0.0; MR * lk],
            probs: vec![0.0; MR * lk],
            out: vec![0.0; MR * hd],
        }
    }

    /// `n` (<= MR) query rows through the scores, the masked softmax and the values, into
    /// `out` (n x hd).
    pub(crate) fn block<'m>(
        &mut self,
        q: &[f32],
        n: usize,
        group: &Group,
        (lk, hd): (usize, usize),
        mask_row: impl Fn(usize) -> &'m [f32],
        scale: f32,
    ) {
        product(q, n, &group.keys, lk, hd, &mut self.scores);
        for r in 0..n {
            masked_softmax_row(
                &self.scores[r * lk..(r + 1) * lk],
                mask_row(r),
                scale,
                &mut self.probs[r * lk..(r + 1) * lk],
            );
        }
        product(&self.probs, n, &group.values, hd, lk, &mut self.out);
    }
}

/// `y[n_rows, cols] = x[n_rows, k] Wᵀ` for a packed `[cols, k]` weight, into `y` of row stride
/// `cols`.
fn product(x: &[f32], rows: usize, panels: &[f32], cols: usize, k: usize, y: &mut [f32]) {
    assert!(y.len() >= rows * cols && x.len() >= rows * k);
    let y_ptr = y.as_mut_ptr();
    for p in 0..cols.div_ceil(NR) {
        let panel = Panel {
            values: &panels[p * k * NR..(p + 1) * k * NR],
            k,
            cols: (cols - p * NR).min(NR),
            bias: None,
        };
        for k0 in (0..k).step_by(KC) {
            let kc = (k - k0).min(KC);
            let ks = Ks {
                k0,
                kc,
                first: k0 == 0,
                last: k0 + kc == k,
            };
            let at = OutAt(y_ptr.wrapping_add(p * NR), y.len() - p * NR);
            block(x, rows, &panel, &ks, at, cols);
        }
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::*;

    /// A masked score as the model writes it (`model::nn::MASK_VALUE`, lerobot's).
    const MASK_VALUE: f32 = -2.381_976_3e38;

    /// Against the unfused path (candle's products around the masked softmax) on the shapes π0
    /// runs (the small preset's suffix and prefix, a 3.3B-like head size of 256), ragged ones
    /// (row blocks and key panels cut short, several key blocks of KC), with masked keys and a
    /// fully masked query row.
    #[test]
    fn packed_attention_matches_the_unfused_products() {
        if !crate::cpu::packed::available() {
            eprintln!("no AVX-512 on this CPU: the packed attention is not used");
            return;
        }
        let dev = Device::Cpu;
        for (b, h, hkv, lq, lk, hd) in [
            (1, 8, 1, 51, 195, 32),
            (2, 8, 1, 144, 144, 32),
            (1, 4, 2, 13, 300, 20),
            (1, 8, 1, 9, 600, 256),
            (1, 2, 2, 1, 1, 8),
        ] {
            let q = Tensor::randn(0f32, 1.0, (b, h, lq, hd), &dev).unwrap();
            let k = Tensor::randn(0f32, 1.0, (b, hkv, lk, hd), &dev).unwrap();
            let v = Tensor::randn(0f32, 1.0, (b, hkv, lk, hd), &dev).unwrap();
            let mut m = vec![0f32; b * lq * lk];
            for (i, x) in m.iter_mut().enumerate() {
                let (qi, ki) = ((i / lk) % lq, i % lk);
                if (qi + ki) % 3 == 0 || qi == lq / 2 {
                    *x = MASK_VALUE;
                }
            }
            let mask = Tensor::from_vec(m, (b, 1, lq, lk), &dev).unwrap();
            let scale = (hd as f64).powf(-0.5) as f32;
            let got = attention(&q, &k, &v, &mask, scale).unwrap().unwrap();
            let want = unfused_products(&q, &k, &v, &mask, scale as f64);
            assert_eq!(got.dims(), &[b, lq, h * hd]);
            let diff = crate::compare::max_abs_diff("attention", &got, &want).unwrap();
            assert!(diff < 1e-5, "{b}x{h}/{hkv}x{lq}x{lk}x{hd}: {diff}");
        }
        let q = Tensor::zeros((1, 2, 3, 4), DType::F32, &dev).unwrap();
        let k = Tensor::zeros((1, 1, 5, 4), DType::F32, &dev).unwrap();
        let bad_mask = Tensor::zeros((1, 1, 3, 4), DType::F32, &dev).unwrap();
        let err = attention(&q, &k, &k, &bad_mask, 1.0)
            .unwrap_err()
            .to_string();
        assert!(err.contains("mask"), "{err}");
    }

    /// The composition: candle's products around the masked softmax, heads repeated.
    fn unfused_products(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor, scale: f64) -> Tensor {
        let (b, h, lq, hd) = q.dims4().unwrap();
        let hkv = k.dim(1).unwrap();
        let rep = |t: &Tensor| {
            let (_, _, l, d) = t.dims4().unwrap();
            t.unsqueeze(2)
                .unwrap()
                .expand((b, hkv, h / hkv, l, d))
                .unwrap()
                .reshape((b, h, l, d))
                .unwrap()
        };
        let scores = (q.matmul(&rep(k).t().unwrap()).unwrap() * scale)
            .unwrap()
            .broadcast_add(mask)
            .unwrap();
        let p = candle_nn::ops::softmax_last_dim(&scores).unwrap();
        p.matmul(&rep(v))
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, lq, h * hd))
            .unwrap()
    }
}
