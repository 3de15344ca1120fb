//! Inference matmul `y = x Wᵀ + b` against a weight packed once, for the CPU.
//!
//! A general gemm packs its operands on every call. π0's denoising steps multiply the same
//! weights by 51 rows ten times per chunk, and at that size packing the weight costs about a
//! third of the multiply itself (23% of a small-preset step in a profile). Here the weight is
//! laid out once in panels of `NR` output columns, `[panel][k][NR]` (zero-padded), and an
//! AVX-512 micro-kernel keeps an `MR x NR` block of outputs in registers while it walks k:
//! each step loads one panel row and broadcasts one value of each of the `MR` input rows, and
//! walks k in blocks of `KC` so a panel's block stays in L1 for every row block. Each output is
//! one fused multiply-add chain over k, in order, so the result does not depend on the thread
//! count. CPUs without AVX-512, other dtypes and training use candle's matmul.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::buffer::{bias_values, check_width, init_vec, uninit_vec, OutAt, OutPtr};
use crate::error::Result;

/// Output columns per panel: two 16-lane registers.
pub(crate) const NR: usize = 32;
/// Input rows per micro-kernel call: 2 x 8 accumulators, 2 panel loads and a broadcast fit the
/// 32 vector registers.
pub(crate) const MR: usize = 8;
/// The k values of a panel walked at a time: 256 x NR values (32 KB) stay in L1 while every
/// row block uses them.
pub(crate) const KC: usize = 256;
/// Multiply-adds under which a matmul stays on the calling thread.
const PAR_MIN_FMAS: usize = 1 << 20;

/// A `[n, k]` weight (PyTorch's `[out, in]`) in panels, with its optional bias.
#[derive(Debug)]
pub struct PackedWeight {
    n: usize,
    k: usize,
    /// `ceil(n / NR)` panels of `k * NR` values.
    panels: Vec<f32>,
    bias: Option<Vec<f32>>,
}

impl PackedWeight {
    /// Packs an f32 or bf16 `[n, k]` weight (widened to f32 once, here, not per call), or returns
    /// `None` where the micro-kernel cannot run (no AVX-512 on this CPU).
    pub fn new(weight: &Tensor, bias: Option<&Tensor>) -> Result<Option<Self>> {
        if !available() {
            return Ok(None);
        }
        let (n, k) = weight.dims2()?;
        if n == 0 || k == 0 {
            // Nothing to lay out; candle's matmul handles the empty product.
            return Ok(None);
        }
        let w: Vec<f32> = weight
            .to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let panels = pack_nk(&w, n, k);
        let bias = bias_values(bias, n)?;
        Ok(Some(PackedWeight { n, k, panels, bias }))
    }

    /// `x Wᵀ + b` for f32 `x` of shape `(..., k)` on the CPU; `None` for any other input.
    pub fn forward(&self, x: &Tensor) -> Result<Option<Tensor>> {
        if x.dtype() != candle_core::DType::F32
            || !crate::device::native(x.device())
            || x.track_op()
        {
            return Ok(None);
        }
        check_width(x, self.k)?;
        Ok(Some(x.contiguous()?.apply_op1_no_bwd(&Apply(self))?))
    }

    pub fn size_bytes(&self) -> usize {
        (self.panels.len() + self.bias.as_ref().map_or(0, Vec::len)) * 4
    }

    /// The `[n, k]` f32 rows back (for saving and listing parameters; not a fast path).
    pub fn to_tensor(&self, device: &candle_core::Device) -> Result<Tensor> {
        let (n, k) = (self.n, self.k);
        let mut w = vec![0f32; n * k];
        w.par_chunks_mut(k).enumerate().for_each(|(j, row)| {
            let (p, c) = (j / NR, j % NR);
            let panel = &self.panels[p * k * NR..(p + 1) * k * NR];
            for (kk, v) in row.iter_mut().enumerate() {
                *v = panel[kk * NR + c];
            }
        });
        Ok(Tensor::from_vec(w, (n, k), device)?)
    }
}

/// Panels of an `[n, k]` row-major weight.
fn pack_nk(w: &[f32], n: usize, k: usize) -> Vec<f32> {
    let mut panels = vec![0f32; n.div_ceil(NR) * k * NR];
    for (j, row) in w.chunks_exact(k).take(n).enumerate() {
        let (p, c) = (j / NR, j % NR);
        let panel = &mut panels[p * k * NR..(p + 1) * k * NR];
        for (kk, &v) in row.iter().enumerate() {
            panel[kk * NR + c] = v;
        }
    }
    panels
}

/// Whether this CPU runs the packed kernel.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

struct Apply<'a>(&'a PackedWeight);

impl CustomOp1 for Apply<'_> {
    fn name(&self) -> &'static str {
        "pi0-packed-linear"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        crate::device::guard_cpu_kernel("packed linear")?;
        let w = self.0;
        let CpuStorage::F32(data) = s else {
            candle_core::bail!("packed linear: f32 input only")
        };
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("packed linear: input must be contiguous")
        };
        let x = &data[a..b];
        let m = x.len() / w.k;
        let mut y = uninit_vec(m * w.n);
        matmul(w, x, m, &mut y);
        // SAFETY: `matmul` writes every output: each panel's first k range stores its columns
        // of every row block, and the panels and row blocks cover all m x n.
        let y: Vec<f32> = unsafe { init_vec(y) };
        let mut dims = l.dims().to_vec();
        if let Some(last) = dims.last_mut() {
            *last = w.n;
        }
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }
}

/// `y[m, n] = x[m, k] Wᵀ + b`, panel by panel: each panel (k x NR values) is loaded into L1
/// once and used for every block of `MR` rows before the next. Panels are split over the
/// thread pool when the product is large.
fn matmul(w: &PackedWeight, x: &[f32], m: usize, y: &mut [std::mem::MaybeUninit<f32>]) {
    let np = w.num_panels();
    let out = OutPtr(y.as_mut_ptr().cast(), y.len());
    let panel = |p: usize| w.panel_product(x, m, p, out);
    // With a one-thread pool the calling thread would only hand the work over and wait.
    if m * w.n * w.k >= PAR_MIN_FMAS && np > 1 && rayon::current_num_threads() > 1 {
        (0..np).into_par_iter().for_each(panel);
    } else {
        (0..np).for_each(panel);
    }
}

impl PackedWeight {
    /// `(n, k)`: outputs and inputs.
    pub(crate) fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    pub(crate) fn num_panels(&self) -> usize {
        self.n.div_ceil(NR)
    }

    /// Panel `p`'s columns of `y = x Wᵀ + b` for the `m` rows of `x`, into `y` (`m x n`, row
    /// stride n); the other columns are not touched.
    pub(crate) fn panel_product(&self, x: &[f32], m: usize, p: usize, y: OutPtr) {
        assert!(x.len() >= m * self.k && y.1 >= m * self.n && p < self.num_panels());
        let cols = (self.n - p * NR).min(NR);
        let panel = Panel {
            values: &self.panels[p * self.k * NR..(p + 1) * self.k * NR],
            k: self.k,
            cols,
            bias: self.bias.as_ref().map(|b| &b[p * NR..p * NR + cols]),
        };
        for k0 in (0..self.k).step_by(KC) {
            let kc = (self.k - k0).min(KC);
            let ks = Ks {
                k0,
                kc,
                first: k0 == 0,
                last: k0 + kc == self.k,
            };
            for r0 in (0..m).step_by(MR) {
                let rows = (m - r0).min(MR);
                let xb = &x[r0 * self.k..(r0 + rows) * self.k];
                let yb = y.at(r0 * self.n + p * NR);
                block(xb, rows, &panel, &ks, yb, self.n);
            }
        }
    }
}

/// One panel of a packed weight: `k x NR` values of which the first `cols` columns are real,
/// and their bias.
pub(crate) struct Panel<'a> {
    pub(crate) values: &'a [f32],
    pub(crate) k: usize,
    pub(crate) cols: usize,
    pub(crate) bias: Option<&'a [f32]>,
}

/// The k range one micro-kernel call covers: the first one starts the outputs from zero, the
/// others add to them, the last adds the bias.
pub(crate) struct Ks {
    pub(crate) k0: usize,
    pub(crate) kc: usize,
    pub(crate) first: bool,
    pub(crate) last: bool,
}

/// One `rows x cols` block (rows <= MR, cols <= NR) of the output over one k range, written at
/// `y` with row stride `ldy`; `x` holds the block's rows with stride `k`. Only the block's own
/// elements of `y` are read or written.
pub(crate) fn block(x: &[f32], rows: usize, panel: &Panel, ks: &Ks, y: OutAt, ldy: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: `PackedWeight::new` only packs where `available()` saw AVX-512F, and the
        // slices' bounds are checked inside.
        unsafe {
            match rows {
                8 => avx512::block::<8>(x, panel, ks, y, ldy),
                7 => avx512::block::<7>(x, panel, ks, y, ldy),
                6 => avx512::block::<6>(x, panel, ks, y, ldy),
                5 => avx512::block::<5>(x, panel, ks, y, ldy),
                4 => avx512::block::<4>(x, panel, ks, y, ldy),
                3 => avx512::block::<3>(x, panel, ks, y, ldy),
                2 => avx512::block::<2>(x, panel, ks, y, ldy),
                _ => avx512::block::<1>(x, panel, ks, y, ldy),
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (x, rows, panel, ks, y, ldy);
        unreachable!("packed weights are only built on x86-64 with AVX-512");
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{Ks, Panel, NR};
    use crate::cpu::buffer::OutAt;

    /// `R` rows of `x` (row stride k) times one panel over the k range `ks`. Asserts the slice
    /// bounds once, then reads and writes without further checks.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block<const R: usize>(
        x: &[f32],
        panel: &Panel,
        ks: &Ks,
        y: OutAt,
        ldy: usize,
    ) {
        let (k, cols) = (panel.k, panel.cols);
        assert!(x.len() >= R * k && panel.values.len() >= k * NR && cols <= NR && cols > 0);
        assert!(ks.k0 + ks.kc <= k && y.1 >= (R - 1) * ldy + cols);
        let (m0, m1) = lane_masks(cols);
        let yp = y.0;
        let mut acc = [[_mm512_setzero_ps(); 2]; R];
        if !ks.first {
            for (r, a) in acc.iter_mut().enumerate() {
                // SAFETY: row r's first `cols` outputs lie in y (asserted above) and belong to
                // this block alone; the masks stop the loads there, as for the stores below.
                unsafe {
                    a[0] = _mm512_maskz_loadu_ps(m0, yp.wrapping_add(r * ldy));
                    a[1] = _mm512_maskz_loadu_ps(m1, yp.wrapping_add(r * ldy + 16));
                }
            }
        }
        let (xp, pp) = (x.as_ptr(), panel.values.as_ptr());
        for kk in ks.k0..ks.k0 + ks.kc {
            // SAFETY: kk < k, so the panel row kk*NR..kk*NR+NR and x[r*k + kk] are in bounds.
            unsafe {
                let b0 = _mm512_loadu_ps(pp.add(kk * NR));
                let b1 = _mm512_loadu_ps(pp.add(kk * NR + 16));
                for (r, a) in acc.iter_mut().enumerate() {
                    let xv = _mm512_set1_ps(*xp.add(r * k + kk));
                    a[0] = _mm512_fmadd_ps(xv, b0, a[0]);
                    a[1] = _mm512_fmadd_ps(xv, b1, a[1]);
                }
            }
        }
        let (b0, b1) = match panel.bias.filter(|_| ks.last) {
            // SAFETY: the bias slice holds `cols` values; the masked loads read no more.
            Some(b) => unsafe {
                (
                    _mm512_maskz_loadu_ps(m0, b.as_ptr()),
                    _mm512_maskz_loadu_ps(m1, b.as_ptr().add(16.min(b.len()))),
                )
            },
            None => (_mm512_setzero_ps(), _mm512_setzero_ps()),
        };
        for (r, a) in acc.iter().enumerate() {
            // SAFETY: row r's first `cols` outputs lie in y (asserted above) and belong to this
            // block alone; the masks stop the stores at `cols` (an all-off mask touches no
            // memory, so the second half's address may lie past the end).
            unsafe {
                let out = yp.wrapping_add(r * ldy);
                _mm512_mask_storeu_ps(out, m0, _mm512_add_ps(a[0], b0));
                _mm512_mask_storeu_ps(out.wrapping_add(16), m1, _mm512_add_ps(a[1], b1));
            }
        }
    }

    /// Lane masks for the first `cols` (<= 32) of two 16-lane registers.
    fn lane_masks(cols: usize) -> (__mmask16, __mmask16) {
        let bits = |n: usize| -> __mmask16 {
            if n >= 16 {
                0xffff
            } else {
                ((1u32 << n) - 1) as __mmask16
            }
        };
        (bits(cols), bits(cols.saturating_sub(16)))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::*;

    /// Every edge of the blocking (row remainders 1..8, a partial last panel, k not a multiple
    /// of anything and past one k block, with and without bias, one and several threads' worth
    /// of work) against candle's matmul.
    #[test]
    fn packed_linear_matches_candle_matmul() {
        if !available() {
            eprintln!("no AVX-512 on this CPU: the packed kernel is not used, nothing to test");
            return;
        }
        let dev = Device::Cpu;
        for (m, k, n, with_bias) in [
            (1, 3, 1, false),
            (7, 17, 33, true),
            (51, 128, 512, false),
            (51, 128, 32, true),
            (13, 64, 70, true),
            (9, 600, 40, true),
            (51, 512, 128, false),
            (144, 256, 1024, false),
        ] {
            let x = Tensor::randn(0f32, 1.0, (1, m, k), &dev).unwrap();
            let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let packed = PackedWeight::new(&w, with_bias.then_some(&b))
                .unwrap()
                .unwrap();
            let got = packed.forward(&x).unwrap().unwrap();
            let mut want = x.reshape((m, k)).unwrap().matmul(&w.t().unwrap()).unwrap();
            if with_bias {
                want = want.broadcast_add(&b).unwrap();
            }
            assert_eq!(got.dims(), &[1, m, n]);
            let got = got.reshape((m, n)).unwrap();
            let diff = crate::compare::max_abs_diff("packed", &got, &want).unwrap();
            assert!(diff < 1e-4 * (k as f32).sqrt(), "{m}x{k}x{n}: {diff}");
        }
        let w = Tensor::zeros((4, 8), candle_core::DType::F32, &dev).unwrap();
        let packed = PackedWeight::new(&w, None).unwrap().unwrap();
        let bad = Tensor::zeros((2, 5), candle_core::DType::F32, &dev).unwrap();
        let err = packed.forward(&bad).unwrap_err().to_string();
        assert!(err.contains("width 8"), "{err}");
    }
}
