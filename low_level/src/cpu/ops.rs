//! Fused f32 CPU kernels for inference that round like PyTorch's CPU kernels (softmax as
//! `exp(x - max) * (1 / sum)`, RMSNorm as `x * rsqrt(mean + eps)`, LayerNorm as
//! `(x * rstd - mean * rstd) * w + b`, tanh-GELU as `0.5x(1 + tanh(c(x + k x³)))`), which
//! candle's own fused kernels do not; one pass instead of the five or six ops of the composed
//! forms. The inference kernels record no graph; the `*_train` ones have the same forward and a
//! fused backward (candle's own fused softmax and norms have none, and their compositions cost a
//! pass and an allocation per op in both directions).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::Result;

/// Rows are processed in parallel only when there is enough work to beat the thread hand-off,
/// and in pieces of at least `PAR_PIECE` values so a task is never a single short row.
const PAR_MIN: usize = 1 << 16;
const PAR_PIECE: usize = 1 << 14;

/// An output of `len` values that `fill` writes in full before anything reads it. Zeroing it
/// first (`vec![0.0; len]`) was a serial memset on the calling thread while the pool waited:
/// ~35 ms of each 3.3B chunk in the prefix's softmax alone (`docs/perf.md`).
fn written_in_full(len: usize, fill: impl FnOnce(&mut [f32])) -> Vec<f32> {
    let mut v = crate::cpu::buffer::uninit_vec::<f32>(len);
    // SAFETY: `MaybeUninit<f32>` has f32's layout. `fill` stores into the values and reads
    // none: each caller's row function writes every value of its piece of `dst`, whose pieces
    // match those of its inputs (their shapes checked by the op).
    fill(unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast::<f32>(), len) });
    // SAFETY: as above, every value was written.
    unsafe { crate::cpu::buffer::init_vec(v) }
}

/// Defines a function whose body is compiled three times (AVX-512, AVX2 + FMA, baseline
/// x86-64) and runs the widest version this CPU supports. The crate targets baseline x86-64,
/// where the row loops below vectorise four lanes wide at best; the body and the small
/// `#[inline(always)]` helpers it calls are inlined into functions with the wider instruction
/// sets enabled. (A closure handed to such a function is not reliably inlined, hence named
/// functions.)
macro_rules! multiversion {
    ($(#[$attr:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$attr])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma")]
                fn v4($($arg: $ty),*) {
                    imp($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn v3($($arg: $ty),*) {
                    imp($($arg),*)
                }
                match simd_level() {
                    // SAFETY: `simd_level` detected these features on this CPU.
                    SimdLevel::V4 => return unsafe { v4($($arg),*) },
                    // SAFETY: as above.
                    SimdLevel::V3 => return unsafe { v3($($arg),*) },
                    SimdLevel::Baseline => {}
                }
            }
            imp($($arg),*)
        }
    };
}

#[derive(Clone, Copy, PartialEq, Eq)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
enum SimdLevel {
    V4,
    V3,
    Baseline,
}

#[cfg(target_arch = "x86_64")]
fn simd_level() -> SimdLevel {
    static LEVEL: std::sync::OnceLock<SimdLevel> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx512f") && has!("avx512vl") && has!("avx512bw") && has!("avx512dq") {
            SimdLevel::V4
        } else if has!("avx2") && has!("fma") {
            SimdLevel::V3
        } else {
            SimdLevel::Baseline
        }
    })
}

/// Partial sums in this many lanes: a sequential float sum cannot be vectorised (its rounding
/// depends on the order), a fixed lane split can and is as deterministic. PyTorch's CPU
/// reductions split the same way.
const LANES: usize = 16;

/// The lanes' total by halving (16 -> 8 -> 4 -> 2 -> 1), which stays in vector registers; a
/// left-to-right sum of the lanes stores the vector and reloads it a lane at a time.
#[inline(always)]
fn lanes_total(mut a: [f32; LANES], op: impl Fn(f32, f32) -> f32) -> f32 {
    let mut w = LANES / 2;
    while w > 0 {
        for i in 0..w {
            a[i] = op(a[i], a[i + w]);
        }
        w /= 2;
    }
    a[0]
}

#[inline(always)]
fn sum_map(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    for (a, &v) in acc.iter_mut().zip(chunks.remainder()) {
        *a += f(v);
    }
    lanes_total(acc, |a, b| a + b)
}

#[inline(always)]
fn sum_map2(x: &[f32], y: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [0f32; LANES];
    let (mut cx, mut cy) = (x.chunks_exact(LANES), y.chunks_exact(LANES));
    for (a, b) in (&mut cx).zip(&mut cy) {
        for ((s, &u), &v) in acc.iter_mut().zip(a).zip(b) {
            *s += f(u, v);
        }
    }
    for ((s, &u), &v) in acc.iter_mut().zip(cx.remainder()).zip(cy.remainder()) {
        *s += f(u, v);
    }
    lanes_total(acc, |a, b| a + b)
}

#[inline(always)]
fn sum_map3(x: &[f32], y: &[f32], z: &[f32], f: impl Fn(f32, f32, f32) -> f32) -> f32 {
    let mut acc = [0f32; LANES];
    let (mut cx, mut cy, mut cz) = (
        x.chunks_exact(LANES),
        y.chunks_exact(LANES),
        z.chunks_exact(LANES),
    );
    for ((a, b), c) in (&mut cx).zip(&mut cy).zip(&mut cz) {
        for (((s, &u), &v), &w) in acc.iter_mut().zip(a).zip(b).zip(c) {
            *s += f(u, v, w);
        }
    }
    let rest = cx
        .remainder()
        .iter()
        .zip(cy.remainder())
        .zip(cz.remainder());
    for (s, ((&u, &v), &w)) in acc.iter_mut().zip(rest) {
        *s += f(u, v, w);
    }
    lanes_total(acc, |a, b| a + b)
}

#[inline(always)]
fn max_of(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = x.chunks_exact(LANES);
    // An unconditional write per lane keeps the accumulators in registers (a conditional one
    // becomes a masked store to memory and a store-forwarding stall per chunk).
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    for (a, &v) in acc.iter_mut().zip(chunks.remainder()) {
        *a = a.max(v);
    }
    lanes_total(acc, f32::max)
}

/// The constants of one AdamW step (see `train::optim::AdamW::update`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct AdamWStep {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// `1 - lr * weight_decay`
    pub decay: f32,
    pub lr: f32,
    /// The gradient-clipping factor.
    pub grad_scale: f32,
    /// `1 / (1 - beta1^t)`, `1 / (1 - beta2^t)`
    pub c1: f32,
    pub c2: f32,
}

multiversion! {
    /// One AdamW step of a tensor in place: its weights `w`, moments `m` and `v`, gradient `g`.
    pub(crate) fn adamw_slice(s: &AdamWStep, g: &[f32], m: &mut [f32], v: &mut [f32], w: &mut [f32]) {
        let rows = w.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g);
        for (((w, m), v), &g) in rows {
            let gj = g * s.grad_scale;
            *m = s.beta1 * *m + (1.0 - s.beta1) * gj;
            *v = s.beta2 * *v + (1.0 - s.beta2) * gj * gj;
            *w = *w * s.decay - s.lr * (*m * s.c1) / ((*v * s.c2).sqrt() + s.eps);
        }
    }
}

/// `f(src, dst)` over pieces of `src`, on the thread pool when it is large.
fn map_pieces(src: &[f32], f: fn(&[f32], &mut [f32])) -> Vec<f32> {
    written_in_full(src.len(), |dst| {
        if src.len() >= PAR_MIN {
            dst.par_chunks_mut(PAR_PIECE)
                .zip(src.par_chunks(PAR_PIECE))
                .for_each(|(d, s)| f(s, d));
        } else {
            f(src, dst);
        }
    })
}

/// `map_pieces` over two inputs of the same length.
fn map_pieces2(a: &[f32], b: &[f32], f: fn(&[f32], &[f32], &mut [f32])) -> Vec<f32> {
    assert_eq!(a.len(), b.len(), "map_pieces2: inputs of different lengths");
    written_in_full(a.len(), |dst| {
        if a.len() >= PAR_MIN {
            dst.par_chunks_mut(PAR_PIECE)
                .zip(a.par_chunks(PAR_PIECE).zip(b.par_chunks(PAR_PIECE)))
                .for_each(|(d, (a, b))| f(a, b, d));
        } else {
            f(a, b, dst);
        }
    })
}

/// `exp` by range reduction to [-ln2/2, ln2/2] and Cephes' polynomial (~1 ulp), written
/// branch-free so the row loops vectorise; libm's scalar `expf` was the largest cost of the
/// small model's softmax and GELU. Inputs below -87 (masked scores) give exactly 0, as expf does
/// after underflow.
#[inline(always)]
fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let xc = x.clamp(-87.0, 88.0);
    let kr = xc * LOG2E + ROUND;
    let k = kr - ROUND;
    let r = (xc - k * LN2_HI) - k * LN2_LO;
    // Cephes' expf minimax polynomial.
    let p = ((((((1.987_569_2e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2)
        * r
        + 1.666_666_5e-1)
        * r
        + 5.0e-1)
        * r)
        * r
        + r
        + 1.0;
    // k as an integer from the bits of `kr` (ROUND's bits plus k): `k as i32` is a saturating
    // conversion that does not vectorise.
    let ki = (kr.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let scale = f32::from_bits((ki.wrapping_add(127) << 23) as u32);
    if x < -87.0 {
        0.0
    } else {
        p * scale
    }
}

fn rows_map(src: &[f32], dim: usize, f: impl Fn(&[f32], &mut [f32]) + Sync) -> Vec<f32> {
    written_in_full(src.len(), |dst| {
        if src.len() >= PAR_MIN {
            dst.par_chunks_mut(dim)
                .zip(src.par_chunks(dim))
                .with_min_len((PAR_PIECE / dim.max(1)).max(1))
                .for_each(|(d, s)| f(s, d));
        } else {
            dst.chunks_mut(dim)
                .zip(src.chunks(dim))
                .for_each(|(d, s)| f(s, d));
        }
    })
}

/// `rows_map` over two inputs of the same shape, row by row.
fn rows_map2(
    a: &[f32],
    b: &[f32],
    dim: usize,
    f: impl Fn(&[f32], &[f32], &mut [f32]) + Sync,
) -> Vec<f32> {
    assert_eq!(a.len(), b.len(), "rows_map2: inputs of different lengths");
    written_in_full(a.len(), |dst| {
        if a.len() >= PAR_MIN {
            dst.par_chunks_mut(dim)
                .zip(a.par_chunks(dim).zip(b.par_chunks(dim)))
                .with_min_len((PAR_PIECE / dim.max(1)).max(1))
                .for_each(|(d, (a, b))| f(a, b, d));
        } else {
            dst.chunks_mut(dim)
                .zip(a.chunks(dim).zip(b.chunks(dim)))
                .for_each(|(d, (a, b))| f(a, b, d));
        }
    })
}

pub(crate) fn contiguous<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    crate::device::guard_cpu_kernel(what)?;
    let data = match s {
        CpuStorage::F32(v) => v,
        _ => candle_core::bail!("{what}: f32 only"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: input must be contiguous"),
    }
}

/// The same for a tensor's storage as `Tensor::storage_and_layout` gives it, for the kernels
/// that read several tensors at once outside a custom op.
pub(crate) fn cpu_values<'a>(
    s: &'a candle_core::Storage,
    l: &Layout,
    what: &str,
) -> Result<&'a [f32]> {
    match s {
        candle_core::Storage::Cpu(c) => Ok(contiguous(c, l, what)?),
        _ => Err(crate::error::Error::Input(format!(
            "{what}: CPU tensors only"
        ))),
    }
}

/// The two same-shape f32 inputs of a row-wise gradient op (`first` and the incoming gradient),
/// with their row length.
fn grad_pair<'a>(
    first: (&'a CpuStorage, &Layout),
    grad: (&'a CpuStorage, &Layout),
    what: &str,
) -> candle_core::Result<(&'a [f32], &'a [f32], usize)> {
    let a = contiguous(first.0, first.1, what)?;
    let g = contiguous(grad.0, grad.1, what)?;
    let dims = first.1.dims();
    let dim = dims.last().copied().unwrap_or(0);
    if a.len() != g.len() || dim == 0 {
        candle_core::bail!("{what}: shapes {:?} {:?}", dims, grad.1.dims());
    }
    Ok((a, g, dim))
}

multiversion! {
    fn softmax_row(x: &[f32], y: &mut [f32]) {
        let max = max_of(x);
        y.iter_mut()
            .zip(x)
            .for_each(|(o, &v)| *o = fast_exp(v - max));
        let inv = 1.0 / sum_map(y, |v| v);
        y.iter_mut().for_each(|o| *o *= inv);
    }
}

multiversion! {
    /// `y = softmax(x * scale + mask_row)`.
    pub(crate) fn masked_softmax_row(x: &[f32], mask_row: &[f32], scale: f32, y: &mut [f32]) {
        for ((o, &v), &mv) in y.iter_mut().zip(x).zip(mask_row) {
            *o = v * scale + mv;
        }
        let max = max_of(y);
        y.iter_mut().for_each(|o| *o = fast_exp(*o - max));
        let inv = 1.0 / sum_map(y, |v| v);
        y.iter_mut().for_each(|o| *o *= inv);
    }
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "pi0-softmax"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let src = contiguous(s, l, "softmax")?;
        let dim = l.dims()[l.dims().len() - 1];
        let dst = rows_map(src, dim, softmax_row);
        Ok((CpuStorage::F32(dst), l.shape().clone()))
    }
}

/// `softmax(scores * scale + mask)` over the last dim; scores (B, H, Lq, Lk), mask (B, 1, Lq, Lk)
/// shared by the heads. The roundings are those of scale-multiply, mask-add, then softmax.
struct MaskedSoftmax {
    scale: f32,
}

impl CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "pi0-masked-softmax"
    }
    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        l: &Layout,
        m: &CpuStorage,
        ml: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let src = contiguous(s, l, "masked softmax")?;
        let mask = contiguous(m, ml, "masked softmax mask")?;
        let [b, h, lq, lk] = l.dims() else {
            candle_core::bail!("masked softmax: scores must be 4-D, got {:?}", l.dims())
        };
        let (b, h, lq, lk) = (*b, *h, *lq, *lk);
        if ml.dims() != [b, 1, lq, lk] {
            candle_core::bail!(
                "masked softmax: mask {:?} does not fit scores {:?}",
                ml.dims(),
                l.dims()
            );
        }
        let scale = self.scale;
        let row = |r: usize, x: &[f32], y: &mut [f32]| {
            // row r of (B, H, Lq) -> mask row (b, q)
            let (bi, qi) = (r / (h * lq), r % lq);
            let mrow = &mask[(bi * lq + qi) * lk..(bi * lq + qi + 1) * lk];
            masked_softmax_row(x, mrow, scale, y);
        };
        let dst = written_in_full(src.len(), |dst| {
            if src.len() >= PAR_MIN {
                dst.par_chunks_mut(lk)
                    .zip(src.par_chunks(lk))
                    .with_min_len((PAR_PIECE / lk.max(1)).max(1))
                    .enumerate()
                    .for_each(|(r, (y, x))| row(r, x, y));
            } else {
                dst.chunks_mut(lk)
                    .zip(src.chunks(lk))
                    .enumerate()
                    .for_each(|(r, (y, x))| row(r, x, y));
            }
        });
        Ok((CpuStorage::F32(dst), l.shape().clone()))
    }
}

multiversion! {
    /// `y = x rsqrt(mean(x²) + eps) (shift + w)`.
    pub(crate) fn rms_norm_row(x: &[f32], w: &[f32], eps: f32, shift: f32, y: &mut [f32]) {
        let ms = sum_map(x, |v| v * v) / x.len() as f32;
        let r = 1.0 / (ms + eps).sqrt();
        for ((o, &v), &w) in y.iter_mut().zip(x).zip(w) {
            *o = v * r * (shift + w);
        }
    }
}

multiversion! {
    fn layer_norm_row(x: &[f32], w: &[f32], b: &[f32], eps: f32, y: &mut [f32]) {
        let dim = x.len() as f32;
        let mean = sum_map(x, |v| v) / dim;
        let var = sum_map(x, |v| (v - mean) * (v - mean)) / dim;
        let rstd = 1.0 / (var.max(0.0) + eps).sqrt();
        let shift = -rstd * mean;
        for (((o, &v), &w), &b) in y.iter_mut().zip(x).zip(w).zip(b) {
            *o = (v * rstd + shift) * w + b;
        }
    }
}

/// `plus_one`: the weight is Gemma's zero-centred one, used as `(1 + w)` (rounded to f32 first,
/// as PyTorch does).
struct RmsNorm(f32, bool);

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "pi0-rms-norm"
    }
    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        l: &Layout,
        a: &CpuStorage,
        al: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let src = contiguous(s, l, "rms_norm")?;
        let alpha = contiguous(a, al, "rms_norm alpha")?;
        let dim = alpha.len();
        if l.dims().last() != Some(&dim) || dim == 0 {
            candle_core::bail!(
                "rms_norm: weight {:?} does not fit {:?}",
                al.dims(),
                l.dims()
            );
        }
        let (eps, shift) = (self.0, if self.1 { 1.0 } else { 0.0 });
        let dst = rows_map(src, dim, |x, y| rms_norm_row(x, alpha, eps, shift, y));
        Ok((CpuStorage::F32(dst), l.shape().clone()))
    }
}

struct LayerNorm(f32);

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "pi0-layer-norm"
    }
    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        l: &Layout,
        w: &CpuStorage,
        wl: &Layout,
        b: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let src = contiguous(s, l, "layer_norm")?;
        let (w, b) = (
            contiguous(w, wl, "layer_norm weight")?,
            contiguous(b, bl, "layer_norm bias")?,
        );
        let dim = w.len();
        if l.dims().last() != Some(&dim) || b.len() != dim || dim == 0 {
            candle_core::bail!(
                "layer_norm: weight {:?} and bias {:?} do not fit {:?}",
                wl.dims(),
                bl.dims(),
                l.dims()
            );
        }
        let eps = self.0;
        let dst = rows_map(src, dim, |x, y| layer_norm_row(x, w, b, eps, y));
        Ok((CpuStorage::F32(dst), l.shape().clone()))
    }
}

struct GeluTanh;

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "pi0-gelu-tanh"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let src = contiguous(s, l, "gelu")?;
        let dst = map_pieces(src, gelu_slice);
        Ok((CpuStorage::F32(dst), l.shape().clone()))
    }
}

multiversion! {
    fn gelu_slice(x: &[f32], y: &mut [f32]) {
        y.iter_mut().zip(x).for_each(|(y, &x)| *y = gelu_scalar(x));
    }
}

multiversion! {
    fn geglu_slice(gate: &[f32], up: &[f32], y: &mut [f32]) {
        for ((y, &g), &u) in y.iter_mut().zip(gate).zip(up) {
            *y = gelu_scalar(g) * u;
        }
    }
}

multiversion! {
    /// `up = gelu(gate) * up`, in place: the fused MLP input (`amx::geglu_linear`) keeps
    /// only its two products' column slices.
    pub(crate) fn geglu_into_up(gate: &[f32], up: &mut [f32]) {
        for (u, &g) in up.iter_mut().zip(gate) {
            *u *= gelu_scalar(g);
        }
    }
}

multiversion! {
    /// `x = gelu(x)`, in place (`amx::gelu_linear`'s column slices).
    pub(crate) fn gelu_in_place(x: &mut [f32]) {
        x.iter_mut().for_each(|v| *v = gelu_scalar(*v));
    }
}

multiversion! {
    /// `d = g gelu'(x)`.
    fn gelu_grad_slice(x: &[f32], g: &[f32], d: &mut [f32]) {
        const BETA: f32 = 0.797_884_6;
        const KAPPA: f32 = 0.044715;
        for ((d, &x), &g) in d.iter_mut().zip(x).zip(g) {
            let t = tanh(BETA * (x + KAPPA * x * x * x));
            *d = g * (0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * BETA * (1.0 + 3.0 * KAPPA * x * x));
        }
    }
}

#[inline(always)]
fn gelu_scalar(x: f32) -> f32 {
    const BETA: f32 = 0.797_884_6; // sqrt(2/pi)
    const KAPPA: f32 = 0.044715;
    let inner = BETA * (x + KAPPA * (x * x * x));
    0.5 * x * (1.0 + tanh(inner))
}

/// tanh through one `exp` (libm's `tanhf` is several times slower and dominated the GELU);
/// absolute error ~1e-7, which is what `1 + tanh` in the GELU sees.
#[inline(always)]
fn tanh(x: f32) -> f32 {
    let e = fast_exp(2.0 * x.abs().min(15.0));
    (1.0 - 2.0 / (e + 1.0)).copysign(x)
}

/// `(A, B, C, D) -> (A, C, B, D)`, contiguous: a layer's `(B, L, H, hd)` projections as
/// `(B, H, L, hd)` heads and back. candle copies a transposed tensor on the calling thread alone;
/// at the 3.3B preset those copies were ~2% of a chunk with the pool idle (`docs/perf.md`).
struct SwapMiddle;

impl CustomOp1 for SwapMiddle {
    fn name(&self) -> &'static str {
        "pi0-swap-middle"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s, l, "head transpose")?;
        let &[a, b, c, d] = l.dims() else {
            candle_core::bail!("head transpose: expected 4 dims, got {:?}", l.dims())
        };
        let shape = Shape::from((a, c, b, d));
        if x.is_empty() {
            return Ok((CpuStorage::F32(Vec::new()), shape));
        }
        // Output piece r = (i, j) holds rows (i, j, k) for every k, row (i, k, j) of x.
        let piece = |(r, out): (usize, &mut [f32])| {
            let (i, j) = (r / c, r % c);
            for (k, row) in out.chunks_exact_mut(d).enumerate() {
                let at = ((i * b + k) * c + j) * d;
                row.copy_from_slice(&x[at..at + d]);
            }
        };
        let dst = written_in_full(x.len(), |dst| {
            if x.len() >= PAR_MIN {
                dst.par_chunks_mut(b * d)
                    .with_min_len((PAR_PIECE / (b * d)).max(1))
                    .enumerate()
                    .for_each(piece);
            } else {
                dst.chunks_mut(b * d).enumerate().for_each(piece);
            }
        });
        Ok((CpuStorage::F32(dst), shape))
    }
}

/// [`SwapMiddle`] (no backward: inference only).
pub fn swap_middle(x: &Tensor) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op1_no_bwd(&SwapMiddle)?)
}

pub fn masked_softmax(scores: &Tensor, mask: &Tensor, scale: f64) -> Result<Tensor> {
    Ok(scores.contiguous()?.apply_op2_no_bwd(
        &mask.contiguous()?,
        &MaskedSoftmax {
            scale: scale as f32,
        },
    )?)
}

pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op1_no_bwd(&Softmax)?)
}

/// Gemma's RMSNorm with the stored zero-centred weight `w` (scale `1 + w`).
pub fn gemma_rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    Ok(x.contiguous()?
        .apply_op2_no_bwd(&w.contiguous()?, &RmsNorm(eps as f32, true))?)
}

/// `gelu_tanh(gate) * up` in one pass (Gemma's GeGLU), rounding as the two separate ops do.
pub fn geglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    Ok(gate
        .contiguous()?
        .apply_op2_no_bwd(&up.contiguous()?, &GeGlu)?)
}

struct GeGlu;

impl CustomOp2 for GeGlu {
    fn name(&self) -> &'static str {
        "pi0-geglu"
    }
    fn cpu_fwd(
        &self,
        g: &CpuStorage,
        gl: &Layout,
        u: &CpuStorage,
        ul: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let gate = contiguous(g, gl, "geglu gate")?;
        let up = contiguous(u, ul, "geglu up")?;
        if gl.dims() != ul.dims() {
            candle_core::bail!("geglu: gate {:?} and up {:?} differ", gl.dims(), ul.dims());
        }
        let dst = map_pieces2(gate, up, geglu_slice);
        Ok((CpuStorage::F32(dst), gl.shape().clone()))
    }
}

pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op3_no_bwd(
        &w.contiguous()?,
        &b.contiguous()?,
        &LayerNorm(eps as f32),
    )?)
}

pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op1_no_bwd(&GeluTanh)?)
}

/// The GELU of training: the same forward pass with a one-pass backward. As a composition of
/// tensor ops it was ~8 ops forward and ~12 backward, each a full pass and an allocation.
struct GeluTanhTrain;

impl CustomOp1 for GeluTanhTrain {
    fn name(&self) -> &'static str {
        "pi0-gelu-tanh-train"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        GeluTanh.cpu_fwd(s, l)
    }
    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &GeluTanhGrad,
        )?))
    }
}

/// `grad * gelu'(x)`, with gelu'(x) = (1 + t)/2 + x (1 - t²) β (1 + 3κx²)/2, t = tanh(β(x + κx³)).
struct GeluTanhGrad;

impl CustomOp2 for GeluTanhGrad {
    fn name(&self) -> &'static str {
        "pi0-gelu-tanh-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(s1, l1, "gelu grad x")?;
        let g = contiguous(s2, l2, "gelu grad")?;
        if x.len() != g.len() {
            candle_core::bail!("gelu grad: {} values and {} gradients", x.len(), g.len());
        }
        let dst = map_pieces2(x, g, gelu_grad_slice);
        Ok((CpuStorage::F32(dst), l1.shape().clone()))
    }
}

pub fn gelu_tanh_train(x: &Tensor) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op1(GeluTanhTrain)?)
}

/// Rows per block of `column_sums`.
const COL_BLOCK_ROWS: usize = 64;

/// Column sums of a per-row contribution (`f(row, acc)` adds row `row` into `acc`, `width` x
/// `dim` values): blocks of rows in parallel, their partial sums then added in block order, so
/// the result does not depend on the thread count or on scheduling, which the bit-exact resume
/// of training relies on.
fn column_sums(
    rows: usize,
    dim: usize,
    width: usize,
    f: impl Fn(usize, &mut [f32]) + Sync,
) -> Vec<f32> {
    let blocks: Vec<usize> = (0..rows.div_ceil(COL_BLOCK_ROWS)).collect();
    let partial = |&blk: &usize| {
        let mut acc = vec![0f32; width * dim];
        for r in blk * COL_BLOCK_ROWS..((blk + 1) * COL_BLOCK_ROWS).min(rows) {
            f(r, &mut acc);
        }
        acc
    };
    let parts: Vec<Vec<f32>> = if rows * dim >= PAR_MIN {
        blocks.par_iter().map(partial).collect()
    } else {
        blocks.iter().map(partial).collect()
    };
    let mut out = vec![0f32; width * dim];
    for p in parts {
        out.iter_mut().zip(p).for_each(|(o, v)| *o += v);
    }
    out
}

fn rms_rstd(x: &[f32], eps: f32) -> f32 {
    let ms = sum_map(x, |v| v * v) / x.len() as f32;
    1.0 / (ms + eps).sqrt()
}

/// Gemma's RMSNorm for training: `x r (1 + w)`, r = rsqrt(mean(x²) + eps).
struct RmsNormTrain(f32);

impl CustomOp2 for RmsNormTrain {
    fn name(&self) -> &'static str {
        "pi0-rms-norm-train"
    }
    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        l: &Layout,
        a: &CpuStorage,
        al: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        RmsNorm(self.0, true).cpu_fwd(s, l, a, al)
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (x, w, g) = (x.contiguous()?, w.contiguous()?, g.contiguous()?);
        let dx = x.apply_op3_no_bwd(&w, &g, &RmsNormGradX(self.0))?;
        let dw = x.apply_op2_no_bwd(&g, &RmsNormGradW(self.0))?;
        Ok((Some(dx), Some(dw)))
    }
}

/// dx = r (g a - x r² mean(g a x)), a = 1 + w.
struct RmsNormGradX(f32);

impl CustomOp3 for RmsNormGradX {
    fn name(&self) -> &'static str {
        "pi0-rms-norm-grad-x"
    }
    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(xs, xl, "rms_norm grad x")?;
        let w = contiguous(ws, wl, "rms_norm grad weight")?;
        let g = contiguous(gs, gl, "rms_norm grad")?;
        let dim = w.len();
        if x.len() != g.len() || dim == 0 || x.len() % dim != 0 {
            candle_core::bail!(
                "rms_norm grad: shapes {:?} {:?} {:?}",
                xl.dims(),
                wl.dims(),
                gl.dims()
            );
        }
        let eps = self.0;
        let dst = rows_map2(x, g, dim, |x, g, d| rms_norm_grad_x_row(x, w, g, eps, d));
        Ok((CpuStorage::F32(dst), xl.shape().clone()))
    }
}

multiversion! {
    fn rms_norm_grad_x_row(x: &[f32], w: &[f32], g: &[f32], eps: f32, d: &mut [f32]) {
        let r = rms_rstd(x, eps);
        let dot = sum_map3(x, g, w, |x, g, w| g * (1.0 + w) * x) / x.len() as f32;
        let c = r * r * dot;
        for (((d, &x), &g), &w) in d.iter_mut().zip(x).zip(g).zip(w) {
            *d = r * (g * (1.0 + w) - x * c);
        }
    }
}

multiversion! {
    /// `acc += g x rstd(x)` for one row.
    fn rms_norm_grad_w_row(x: &[f32], g: &[f32], eps: f32, acc: &mut [f32]) {
        let rs = rms_rstd(x, eps);
        for ((a, &x), &g) in acc.iter_mut().zip(x).zip(g) {
            *a += g * x * rs;
        }
    }
}

/// dw = Σ_rows g x r.
pub(crate) struct RmsNormGradW(pub(crate) f32);

impl CustomOp2 for RmsNormGradW {
    fn name(&self) -> &'static str {
        "pi0-rms-norm-grad-w"
    }
    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, g, dim) = grad_pair((xs, xl), (gs, gl), "rms_norm grad")?;
        let eps = self.0;
        let dw = column_sums(x.len() / dim, dim, 1, |r, acc| {
            let rows = r * dim..(r + 1) * dim;
            rms_norm_grad_w_row(&x[rows.clone()], &g[rows], eps, acc);
        });
        Ok((CpuStorage::F32(dw), Shape::from(dim)))
    }
}

/// Training's LayerNorm: the inference kernel's forward with a fused backward.
struct LayerNormTrain(f32);

impl CustomOp3 for LayerNormTrain {
    fn name(&self) -> &'static str {
        "pi0-layer-norm-train"
    }
    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        l: &Layout,
        w: &CpuStorage,
        wl: &Layout,
        b: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        LayerNorm(self.0).cpu_fwd(s, l, w, wl, b, bl)
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (x, w, g) = (x.contiguous()?, w.contiguous()?, g.contiguous()?);
        let dx = x.apply_op3_no_bwd(&w, &g, &LayerNormGradX(self.0))?;
        let dwb = x.apply_op2_no_bwd(&g, &LayerNormGradWb(self.0))?;
        Ok((Some(dx), Some(dwb.get(0)?), Some(dwb.get(1)?)))
    }
}

fn layer_norm_stats(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = sum_map(x, |v| v) / n;
    let var = sum_map(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var.max(0.0) + eps).sqrt())
}

/// dx = rstd (gw - mean(gw) - x̂ mean(gw x̂)), x̂ = (x - mean) rstd.
struct LayerNormGradX(f32);

impl CustomOp3 for LayerNormGradX {
    fn name(&self) -> &'static str {
        "pi0-layer-norm-grad-x"
    }
    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(xs, xl, "layer_norm grad x")?;
        let w = contiguous(ws, wl, "layer_norm grad weight")?;
        let g = contiguous(gs, gl, "layer_norm grad")?;
        let dim = w.len();
        if x.len() != g.len() || dim == 0 || x.len() % dim != 0 {
            candle_core::bail!(
                "layer_norm grad: shapes {:?} {:?} {:?}",
                xl.dims(),
                wl.dims(),
                gl.dims()
            );
        }
        let eps = self.0;
        let dst = rows_map2(x, g, dim, |x, g, d| layer_norm_grad_x_row(x, w, g, eps, d));
        Ok((CpuStorage::F32(dst), xl.shape().clone()))
    }
}

multiversion! {
    fn layer_norm_grad_x_row(x: &[f32], w: &[f32], g: &[f32], eps: f32, d: &mut [f32]) {
        let dim = x.len() as f32;
        let (mean, rstd) = layer_norm_stats(x, eps);
        let m1 = sum_map2(g, w, |g, w| g * w) / dim;
        let m2 = sum_map3(x, g, w, |x, g, w| g * w * (x - mean) * rstd) / dim;
        for (((d, &x), &g), &w) in d.iter_mut().zip(x).zip(g).zip(w) {
            let xh = (x - mean) * rstd;
            *d = rstd * (g * w - m1 - xh * m2);
        }
    }
}

multiversion! {
    /// `acc = [dw; db] += [g x̂; g]` for one row.
    fn layer_norm_grad_wb_row(x: &[f32], g: &[f32], eps: f32, acc: &mut [f32]) {
        let (mean, rstd) = layer_norm_stats(x, eps);
        let (dw, db) = acc.split_at_mut(x.len());
        for (((a, b), &x), &g) in dw.iter_mut().zip(db.iter_mut()).zip(x).zip(g) {
            *a += g * (x - mean) * rstd;
            *b += g;
        }
    }
}

/// [dw; db] = [Σ_rows g x̂; Σ_rows g], as a (2, dim) tensor.
struct LayerNormGradWb(f32);

impl CustomOp2 for LayerNormGradWb {
    fn name(&self) -> &'static str {
        "pi0-layer-norm-grad-wb"
    }
    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, g, dim) = grad_pair((xs, xl), (gs, gl), "layer_norm grad")?;
        let eps = self.0;
        let out = column_sums(x.len() / dim, dim, 2, |r, acc| {
            let rows = r * dim..(r + 1) * dim;
            layer_norm_grad_wb_row(&x[rows.clone()], &g[rows], eps, acc);
        });
        Ok((CpuStorage::F32(out), Shape::from((2, dim))))
    }
}

/// Training's masked softmax: the inference kernel's forward; d scores = scale p (g - Σ g p).
struct MaskedSoftmaxTrain {
    scale: f32,
}

impl CustomOp2 for MaskedSoftmaxTrain {
    fn name(&self) -> &'static str {
        "pi0-masked-softmax-train"
    }
    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        l: &Layout,
        m: &CpuStorage,
        ml: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        MaskedSoftmax { scale: self.scale }.cpu_fwd(s, l, m, ml)
    }
    fn bwd(
        &self,
        _scores: &Tensor,
        _mask: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let d = res
            .contiguous()?
            .apply_op2_no_bwd(&g.contiguous()?, &SoftmaxGrad(self.scale))?;
        Ok((Some(d), None))
    }
}

multiversion! {
    /// `d = scale p (g - Σ g p)`.
    fn softmax_grad_row(p: &[f32], g: &[f32], scale: f32, d: &mut [f32]) {
        let dot = sum_map2(p, g, |p, g| p * g);
        for ((d, &p), &g) in d.iter_mut().zip(p).zip(g) {
            *d = scale * p * (g - dot);
        }
    }
}

struct SoftmaxGrad(f32);

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "pi0-softmax-grad"
    }
    fn cpu_fwd(
        &self,
        ps: &CpuStorage,
        pl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (p, g, dim) = grad_pair((ps, pl), (gs, gl), "softmax grad")?;
        let scale = self.0;
        let dst = rows_map2(p, g, dim, |p, g, d| softmax_grad_row(p, g, scale, d));
        Ok((CpuStorage::F32(dst), pl.shape().clone()))
    }
}

/// Rotary embedding in the split-half layout: `y1 = x1 c - x2 s`, `y2 = x2 c + x1 s`, the
/// products and sums of candle's fused rope, which has no backward (and zeroes its output
/// first). The backward is the rotation by the opposite angle: the same kernel with
/// `sign = -1`.
struct Rotary {
    sign: f32,
}

multiversion! {
    /// One head's rows of `hd` values, each rotated by its row of the (L, hd/2) angle tables.
    fn rope_head(x: &[f32], cos: &[f32], sin: &[f32], hd: usize, sign: f32, d: &mut [f32]) {
        let half = hd / 2;
        let rows = x.chunks_exact(hd).zip(d.chunks_exact_mut(hd));
        for ((xr, dr), (c, s)) in rows.zip(cos.chunks_exact(half).zip(sin.chunks_exact(half))) {
            let (x1, x2) = xr.split_at(half);
            let (d1, d2) = dr.split_at_mut(half);
            for j in 0..half {
                let sj = sign * s[j];
                d1[j] = x1[j] * c[j] - x2[j] * sj;
                d2[j] = x2[j] * c[j] + x1[j] * sj;
            }
        }
    }
}

fn rope_cpu(
    x: &[f32],
    dims: &[usize],
    cos: &[f32],
    sin: &[f32],
    sign: f32,
) -> candle_core::Result<Vec<f32>> {
    let [b, h, l, hd] = dims else {
        candle_core::bail!("rope: x must be (B, H, L, hd), got {dims:?}")
    };
    let (b, h, l, hd) = (*b, *h, *l, *hd);
    let half = hd / 2;
    if hd % 2 != 0 || hd == 0 || cos.len() != b * l * half || sin.len() != cos.len() {
        candle_core::bail!("rope: tables of {} values do not fit x {dims:?}", cos.len());
    }
    // i indexes (b, h) pairs; each holds L rows of hd and uses its sample's tables.
    let head = |(i, (d, x)): (usize, (&mut [f32], &[f32]))| {
        let tab = (i / h) * l * half..(i / h + 1) * l * half;
        rope_head(x, &cos[tab.clone()], &sin[tab], hd, sign, d);
    };
    if l == 0 {
        return Ok(Vec::new());
    }
    Ok(written_in_full(x.len(), |dst| {
        if x.len() >= PAR_MIN {
            dst.par_chunks_mut(l * hd)
                .zip(x.par_chunks(l * hd))
                .enumerate()
                .for_each(head);
        } else {
            dst.chunks_mut(l * hd)
                .zip(x.chunks(l * hd))
                .enumerate()
                .for_each(head);
        }
    }))
}

impl CustomOp3 for Rotary {
    fn name(&self) -> &'static str {
        "pi0-rope"
    }
    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        cs: &CpuStorage,
        cl: &Layout,
        ss: &CpuStorage,
        sl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(xs, xl, "rope x")?;
        let cos = contiguous(cs, cl, "rope cos")?;
        let sin = contiguous(ss, sl, "rope sin")?;
        let dst = rope_cpu(x, xl.dims(), cos, sin, self.sign)?;
        Ok((CpuStorage::F32(dst), xl.shape().clone()))
    }
    fn bwd(
        &self,
        _x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dx = g.contiguous()?.apply_op3_no_bwd(
            &cos.contiguous()?,
            &sin.contiguous()?,
            &Rotary { sign: -self.sign },
        )?;
        Ok((Some(dx), None, None))
    }
}

/// `x` (B, H, L, hd); `cos`/`sin` (B, L, hd/2), the halves of the split-half tables.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    Ok(x.contiguous()?
        .apply_op3(&cos.contiguous()?, &sin.contiguous()?, Rotary { sign: 1.0 })?)
}

pub fn gemma_rms_norm_train(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    Ok(x.contiguous()?
        .apply_op2(&w.contiguous()?, RmsNormTrain(eps as f32))?)
}

pub fn layer_norm_train(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        LayerNormTrain(eps as f32),
    )?)
}

multiversion! {
    fn add_row(x: &[f32], b: &[f32], y: &mut [f32]) {
        for ((y, &x), &b) in y.iter_mut().zip(x).zip(b) {
            *y = x + b;
        }
    }
}

multiversion! {
    fn accumulate_row(g: &[f32], acc: &mut [f32]) {
        for (a, &g) in acc.iter_mut().zip(g) {
            *a += g;
        }
    }
}

/// `x + b` with `b` broadcast over the rows of `x` (a linear layer's bias), in one pass each
/// way: candle's broadcast add goes through its generic strided path and its backward through
/// a reduction per broadcast dim.
struct AddBias;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "pi0-add-bias"
    }
    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous(xs, xl, "bias add x")?;
        let b = contiguous(bs, bl, "bias add bias")?;
        let dim = b.len();
        if xl.dims().last() != Some(&dim) || dim == 0 {
            candle_core::bail!(
                "bias add: bias {:?} does not fit {:?}",
                bl.dims(),
                xl.dims()
            );
        }
        let dst = rows_map(x, dim, |x, y| add_row(x, b, y));
        Ok((CpuStorage::F32(dst), xl.shape().clone()))
    }
    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let db = g.contiguous()?.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(g.clone()), Some(db.reshape(b.shape())?)))
    }
}

/// Σ over the rows of a (..., dim) gradient: (dim,).
struct ColumnSum;

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "pi0-column-sum"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = contiguous(s, l, "column sum")?;
        let dim = l.dims().last().copied().unwrap_or(0);
        if dim == 0 {
            candle_core::bail!("column sum of {:?}", l.dims());
        }
        let out = column_sums(g.len() / dim, dim, 1, |r, acc| {
            accumulate_row(&g[r * dim..(r + 1) * dim], acc)
        });
        Ok((CpuStorage::F32(out), Shape::from(dim)))
    }
}

/// `x + b` over the last dim, differentiable in both (f32 on the CPU).
pub fn add_bias_train(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    Ok(x.contiguous()?.apply_op2(&b.contiguous()?, AddBias)?)
}

pub fn masked_softmax_train(scores: &Tensor, mask: &Tensor, scale: f64) -> Result<Tensor> {
    Ok(scores.contiguous()?.apply_op2(
        &mask.contiguous()?,
        MaskedSoftmaxTrain {
            scale: scale as f32,
        },
    )?)
}

#[cfg(test)]
mod exp_tests {
    #[test]
    fn fast_exp_is_within_two_ulp_of_expf() {
        let mut worst = 0f32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (super::fast_exp(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 2.5e-7, "relative error {worst:e}");
        assert_eq!(super::fast_exp(-1e30), 0.0);
        assert_eq!(super::fast_exp(0.0), 1.0);
    }
}
