//! The layers π0 is built from, each in up to three forms: fused kernels without a graph for
//! inference, fused kernels with their own backward for f32 training on the CPU, and
//! compositions of differentiable ops for every other device and dtype (candle's fused softmax,
//! RMSNorm, LayerNorm and RoPE kernels have no backward, so gradients through them silently
//! vanish).

use std::sync::Arc;

use candle_core::{DType, Tensor, D};

use crate::cpu::amx::TiledWeight;
use crate::cpu::ops;
use crate::cpu::packed::PackedWeight;
use crate::error::Result;

/// Which kernels a forward pass uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Fused kernels, no gradient.
    Infer,
    /// Differentiable compositions.
    Train,
}

/// The additive mask value for disallowed attention: finite so a fully masked query row becomes
/// a uniform average instead of NaN (which would poison padding K/V and then valid outputs).
pub const MASK_VALUE: f32 = -2.381_976_3e38;

/// A layer's weight: the `[out, in]` tensor, or (for inference) its values laid out once in
/// its place, as the tile units' tiles or as the CPU kernel's f32 panels, with the dtype the
/// rows had. `crate::exec::layout` lays them out; the forward pass reads whichever is there.
#[derive(Debug, Clone)]
pub(crate) enum Weight {
    Rows(Tensor),
    Tiled(Arc<TiledWeight>),
    Panels(Arc<PackedWeight>, DType),
}

/// `y = x W^T + b` with W stored [out, in] as in PyTorch. Activations stay f32 when the weights
/// are bf16 (bf16 checkpoints): on CPUs with AMX the tile kernel (`amx`) multiplies them as they
/// are; elsewhere they are widened (once, by `pack`, or per call: candle has no bf16 CPU gemm).
#[derive(Debug, Clone)]
pub struct Linear {
    pub(crate) weight: Weight,
    pub bias: Option<Tensor>,
    /// An f32 weight rounded to bf16 tiles for the AMX kernel (`Linear::pack_tiles`).
    pub(crate) tiles: Option<Arc<TiledWeight>>,
    /// Products in bf16 on AMX where it is there, gradients included (`amx_train`).
    bf16_products: bool,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Linear {
            weight: Weight::Rows(weight),
            bias,
            tiles: None,
            bf16_products: false,
        }
    }

    /// The `[out, in]` weight. A weight laid out in place of its rows (as tiles by
    /// `tile_in_place`, as panels by `pack`) is rebuilt from them, a copy: for saving and
    /// listing parameters, not for a forward pass.
    pub fn weight(&self) -> Result<Tensor> {
        let cpu = candle_core::Device::Cpu;
        match &self.weight {
            Weight::Rows(w) => Ok(w.clone()),
            Weight::Tiled(t) => t.to_tensor(&cpu),
            // bf16 rows widen to f32 exactly, so they come back as they were.
            Weight::Panels(p, dtype) => Ok(p.to_tensor(&cpu)?.to_dtype(*dtype)?),
        }
    }

    /// `(out, in)`.
    pub fn weight_dims(&self) -> (usize, usize) {
        match &self.weight {
            Weight::Rows(w) => w.dims2().unwrap_or((0, 0)),
            Weight::Tiled(t) => t.dims(),
            Weight::Panels(p, _) => p.dims(),
        }
    }

    pub fn weight_dtype(&self) -> DType {
        match &self.weight {
            Weight::Rows(w) => w.dtype(),
            Weight::Tiled(_) => DType::BF16,
            Weight::Panels(_, dtype) => *dtype,
        }
    }

    /// Mixed-precision training: this layer's products round their operands to bf16 on AMX
    /// (`amx_train`), where the CPU has it; elsewhere, and with `false`, they stay f32.
    pub fn set_bf16_products(&mut self, on: bool) {
        self.bf16_products = on;
    }

    /// The bf16 operand `forward` hands the AMX kernel (its tiles, or the bf16 weight itself),
    /// where it has no f32 panels; for the fused kernels (`amx::geglu_linear`, `gelu_linear`).
    pub fn tile_operand(&self) -> Option<crate::cpu::amx::Weight<'_>> {
        if let Some(t) = &self.tiles {
            return Some(crate::cpu::amx::Weight::Tiled(t));
        }
        match &self.weight {
            Weight::Tiled(t) => Some(crate::cpu::amx::Weight::Tiled(t)),
            Weight::Rows(w) => {
                (w.dtype() == DType::BF16).then_some(crate::cpu::amx::Weight::Rows(w))
            }
            Weight::Panels(..) => None,
        }
    }

    /// The f32 panels `pack` laid out, for the fused stack (`fused_stack`).
    pub fn packed(&self) -> Option<&PackedWeight> {
        match &self.weight {
            Weight::Panels(p, _) => Some(p),
            _ => None,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(p) = self.packed() {
            if let Some(y) = p.forward(x)? {
                return Ok(y);
            }
        }
        if let Some(w) = self.tile_operand() {
            if let Some(y) = crate::cpu::amx::linear(x, w, self.bias.as_ref())? {
                return Ok(y);
            }
        }
        // A weight laid out in place reaches here only for inputs its kernel does not take (a
        // graph recorded): its rows are rebuilt per call.
        let w = cast(&self.weight()?, x.dtype())?;
        let dims = x.dims().to_vec();
        let (lead, inner) = dims.split_at(dims.len() - 1);
        let rows: usize = lead.iter().product();
        let x2 = x.reshape((rows, inner[0]))?;
        let product = match self.bf16_products {
            true => crate::cpu::amx_train::linear(&x2, &w)?,
            false => None,
        };
        let mut y = match product {
            Some(y) => y,
            None => x2.matmul(&w.t()?)?,
        };
        if let Some(b) = &self.bias {
            let b = cast(b, x.dtype())?;
            y = if y.dtype() == DType::F32 && crate::device::native(y.device()) {
                ops::add_bias_train(&y, &b)?
            } else {
                y.broadcast_add(&b)?
            };
        }
        let mut out_shape = lead.to_vec();
        out_shape.push(w.dim(0)?);
        Ok(y.reshape(out_shape)?)
    }
}

pub fn cast(t: &Tensor, dtype: DType) -> Result<Tensor> {
    if t.dtype() == dtype {
        Ok(t.clone())
    } else {
        Ok(t.to_dtype(dtype)?)
    }
}

/// Whether a pass may use the fused kernels of `kernels` (f32 inference on CPU only).
pub(crate) fn fused(mode: Mode, x: &Tensor) -> bool {
    mode == Mode::Infer && x.dtype() == DType::F32 && crate::device::native(x.device())
}

/// Whether training may use the fused kernels with their own backward (f32 on CPU; elsewhere
/// the compositions, whose ops candle differentiates on every device).
fn fused_train(mode: Mode, x: &Tensor) -> bool {
    mode == Mode::Train && x.dtype() == DType::F32 && crate::device::native(x.device())
}

/// Gemma RMSNorm: `x * rsqrt(mean(x²) + eps) * (1 + w)`; the stored weight is zero-centred.
pub fn gemma_rms_norm(x: &Tensor, weight: &Tensor, eps: f64, mode: Mode) -> Result<Tensor> {
    if fused(mode, x) {
        return ops::gemma_rms_norm(x, &cast(weight, x.dtype())?, eps);
    }
    if fused_train(mode, x) && weight.dtype() == DType::F32 {
        return ops::gemma_rms_norm_train(x, weight, eps);
    }
    gemma_rms_norm_composed(x, weight, eps)
}

/// The composition of differentiable ops that the fused kernels are tested against.
pub fn gemma_rms_norm_composed(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let alpha = (cast(weight, x.dtype())? + 1.0)?;
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    Ok(x.broadcast_mul(&(ms + eps)?.sqrt()?.recip()?)?
        .broadcast_mul(&alpha)?)
}

/// LayerNorm with the biased variance, as `(x * rstd - mean * rstd) * w + b`.
pub fn layer_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    mode: Mode,
) -> Result<Tensor> {
    let (w, b) = (cast(weight, x.dtype())?, cast(bias, x.dtype())?);
    if fused(mode, x) {
        return ops::layer_norm(x, &w, &b, eps);
    }
    if fused_train(mode, x) && weight.dtype() == DType::F32 && bias.dtype() == DType::F32 {
        return ops::layer_norm_train(x, weight, bias, eps);
    }
    layer_norm_composed(x, &w, &b, eps)
}

pub fn layer_norm_composed(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let var = x.broadcast_sub(&mean)?.sqr()?.mean_keepdim(D::Minus1)?;
    let rstd = (var + eps)?.sqrt()?.recip()?;
    let shift = (mean * &rstd)?.neg()?;
    Ok(x.broadcast_mul(&rstd)?
        .broadcast_add(&shift)?
        .broadcast_mul(w)?
        .broadcast_add(b)?)
}

/// Softmax over the last dim: `exp(x - max) * (1 / sum)`.
pub fn softmax_last(x: &Tensor, mode: Mode) -> Result<Tensor> {
    if fused(mode, x) {
        return ops::softmax_last(x);
    }
    let max = x.max_keepdim(D::Minus1)?;
    let e = x.broadcast_sub(&max)?.exp()?;
    let inv = e.sum_keepdim(D::Minus1)?.recip()?;
    Ok(e.broadcast_mul(&inv)?)
}

/// GELU with the tanh approximation (`gelu_pytorch_tanh`):
/// `0.5 * x * (1 + tanh(sqrt(2/pi) * (x + 0.044715 * x³)))`.
pub fn gelu_tanh(x: &Tensor, mode: Mode) -> Result<Tensor> {
    if fused(mode, x) {
        return ops::gelu_tanh(x);
    }
    if x.dtype() == DType::F32 && crate::device::native(x.device()) {
        return ops::gelu_tanh_train(x);
    }
    let cube = (x.sqr()? * x)?;
    let inner = ((x + (cube * 0.044715)?)? * 0.797_884_560_802_865_4)?;
    Ok(((x * 0.5)? * (inner.tanh()? + 1.0)?)?)
}

/// `(A, B, C, D) -> (A, C, B, D)`, contiguous: projections `(B, L, H, hd)` as heads
/// `(B, H, L, hd)` and back. On the thread pool where no gradient is recorded (f32, CPU).
pub fn swap_heads(x: &Tensor) -> Result<Tensor> {
    if x.dtype() == DType::F32 && crate::device::native(x.device()) && !x.track_op() {
        return ops::swap_middle(x);
    }
    Ok(x.transpose(1, 2)?.contiguous()?)
}

/// Multi-head attention with grouped K/V (`num_kv_heads` may be smaller than `num_heads`).
/// q: (B, H, Lq, hd), k/v: (B, Hkv, Lk, hd), mask: additive (B, 1, Lq, Lk). Returns (B, Lq, H*hd).
/// Query heads sharing a K/V head are folded into rows so each group is one matmul, which also
/// avoids materialising repeated K/V. With `bf16_products` (mixed-precision training) the two
/// products round their operands to bf16 on AMX where the CPU has it (`amx_train`).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: &Tensor,
    mode: Mode,
    bf16_products: bool,
) -> Result<Tensor> {
    let (b, h, lq, hd) = q.dims4()?;
    let (_, hkv, lk, _) = k.dims4()?;
    let groups = h / hkv;
    let bf16 = bf16_products && crate::cpu::amx_train::applies(q, k);
    let scale = (hd as f64).powf(-0.5);
    if fused(mode, q) && !bf16 {
        if let Some(out) = crate::cpu::packed_attention::attention(q, k, v, mask, scale as f32)? {
            return Ok(out);
        }
    }
    let q = q.contiguous()?.reshape((b, hkv, groups * lq, hd))?;
    let raw = if bf16 {
        let q = q.reshape((b * hkv, groups * lq, hd))?;
        let k = k.contiguous()?.reshape((b * hkv, lk, hd))?;
        crate::cpu::amx_train::matmul_nt(&q, &k)?.reshape((b, hkv, groups * lq, lk))?
    } else {
        q.matmul(&k.contiguous()?.t()?)?
    };
    let probs = if fused(mode, &raw) {
        ops::masked_softmax(&raw.reshape((b, h, lq, lk))?, mask, scale)?
    } else if fused_train(mode, &raw) && mask.dtype() == DType::F32 {
        ops::masked_softmax_train(&raw.reshape((b, h, lq, lk))?, mask, scale)?
    } else {
        let scores = (raw * scale)?
            .reshape((b, h, lq, lk))?
            .broadcast_add(mask)?;
        softmax_last(&scores, mode)?
    };
    let out = if bf16 && !probs.track_op() && !v.track_op() {
        // No gradient wanted: the tile kernel reads v as it lies, without a transposed copy.
        let p = probs.reshape((b * hkv, groups * lq, lk))?;
        let v = v.contiguous()?.reshape((b * hkv, lk, hd))?;
        crate::cpu::amx_train::matmul_nn(&p, &v)?
    } else if bf16 {
        let p = probs.reshape((b * hkv, groups * lq, lk))?;
        let vt = v
            .transpose(2, 3)?
            .contiguous()?
            .reshape((b * hkv, hd, lk))?;
        crate::cpu::amx_train::matmul_nt(&p, &vt)?
    } else {
        let probs = probs.reshape((b, hkv, groups * lq, lk))?;
        probs.matmul(&v.contiguous()?)?
    };
    let out = out.reshape((b, h, lq, hd))?;
    Ok(swap_heads(&out)?.reshape((b, lq, h * hd))?)
}

/// Rotary embedding tables for per-sample positions (positions are compacted over padding, so
/// they differ between samples). cos/sin: (B, 1, L, hd) in the split-half layout.
#[derive(Debug, Clone)]
pub struct Rope {
    pub cos: Tensor,
    pub sin: Tensor,
    /// (B, L, hd/2) halves for candle's fused rope, which computes `x1*cos - x2*sin`,
    /// `x1*sin + x2*cos`: the same roundings as the composed form.
    cos_half: Tensor,
    sin_half: Tensor,
}

impl Rope {
    pub fn new(
        positions: &[Vec<i64>],
        head_dim: usize,
        theta: f64,
        dtype: DType,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let half = head_dim / 2;
        // The inverse frequencies and angles in f32, as the reference computes them.
        let inv: Vec<f32> = (0..half)
            .map(|i| 1.0 / (theta as f32).powf((2 * i) as f32 / head_dim as f32))
            .collect();
        let b = positions.len();
        let l = positions.first().map_or(0, |p| p.len());
        let mut cos = Vec::with_capacity(b * l * head_dim);
        let mut sin = Vec::with_capacity(b * l * head_dim);
        for row in positions {
            for &p in row {
                // cat(freqs, freqs): both halves use the same angles.
                for _ in 0..2 {
                    for &f in &inv {
                        let a = p as f32 * f;
                        cos.push(a.cos());
                        sin.push(a.sin());
                    }
                }
            }
        }
        let cos = Tensor::from_vec(cos, (b, 1, l, head_dim), dev)?.to_dtype(dtype)?;
        let sin = Tensor::from_vec(sin, (b, 1, l, head_dim), dev)?.to_dtype(dtype)?;
        let half_of = |t: &Tensor| -> Result<Tensor> {
            Ok(t.narrow(3, 0, half)?.reshape((b, l, half))?.contiguous()?)
        };
        Ok(Rope {
            cos_half: half_of(&cos)?,
            sin_half: half_of(&sin)?,
            cos,
            sin,
        })
    }

    /// The (B, L, hd/2) halves, as `apply`'s fused kernel reads them.
    pub(crate) fn halves(&self) -> (&Tensor, &Tensor) {
        (&self.cos_half, &self.sin_half)
    }

    /// The tables of positions `start .. start + len` alone.
    pub fn narrow(&self, start: usize, len: usize) -> Result<Rope> {
        let part = |t: &Tensor, dim: usize| -> Result<Tensor> {
            Ok(t.narrow(dim, start, len)?.contiguous()?)
        };
        Ok(Rope {
            cos: part(&self.cos, 2)?,
            sin: part(&self.sin, 2)?,
            cos_half: part(&self.cos_half, 1)?,
            sin_half: part(&self.sin_half, 1)?,
        })
    }

    /// `x*cos + rotate_half(x)*sin` with `rotate_half(x) = [-x2, x1]`; x: (B, H, L, hd).
    pub fn apply(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        if (fused(mode, x) || fused_train(mode, x)) && self.cos_half.dtype() == DType::F32 {
            return ops::rope(x, &self.cos_half, &self.sin_half);
        }
        self.apply_composed(x)
    }

    /// The composition of differentiable ops (any device and dtype).
    pub fn apply_composed(&self, x: &Tensor) -> Result<Tensor> {
        let hd = x.dim(D::Minus1)?;
        let x1 = x.narrow(D::Minus1, 0, hd / 2)?;
        let x2 = x.narrow(D::Minus1, hd / 2, hd / 2)?;
        let rot = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
        Ok((x.broadcast_mul(&self.cos)? + rot.broadcast_mul(&self.sin)?)?)
    }
}

#[cfg(test)]
mod fused_op_tests {
    use crate::cpu::ops::*;
    use crate::model::nn::{self, Mode};
    use candle_core::Device;
    use candle_core::Tensor;

    fn close(a: &Tensor, b: &Tensor) -> f32 {
        crate::compare::max_abs_diff("kernel", a, b).unwrap()
    }

    #[test]
    fn the_head_transpose_equals_candles() {
        let dev = Device::Cpu;
        // Below and above the size that takes the pool, and one head.
        for dims in [
            (1, 7, 3, 5),
            (2, 816, 8, 256),
            (1, 51, 1, 256),
            (2, 0, 3, 4),
        ] {
            let x = Tensor::randn(0f32, 1.0, dims, &dev).unwrap();
            let want = x.transpose(1, 2).unwrap().contiguous().unwrap();
            let got = swap_middle(&x).unwrap();
            assert_eq!(got.dims(), want.dims());
            let (g, w): (Vec<f32>, Vec<f32>) = (
                got.flatten_all().unwrap().to_vec1().unwrap(),
                want.flatten_all().unwrap().to_vec1().unwrap(),
            );
            assert_eq!(g, w, "{dims:?}");
        }
    }

    #[test]
    fn fused_kernels_equal_the_composed_forms() {
        let dev = Device::Cpu;
        // Large enough to take the parallel path too.
        for rows in [3usize, 1200] {
            let x = (Tensor::randn(0f32, 2.0, (rows, 64), &dev).unwrap() + 0.5).unwrap();
            let w = Tensor::randn(0f32, 0.1, 64, &dev).unwrap();
            let b = Tensor::randn(0f32, 0.1, 64, &dev).unwrap();
            let pairs = [
                (
                    nn::softmax_last(&x, Mode::Infer).unwrap(),
                    nn::softmax_last(&x, Mode::Train).unwrap(),
                ),
                (
                    nn::gemma_rms_norm(&x, &w, 1e-6, Mode::Infer).unwrap(),
                    nn::gemma_rms_norm_composed(&x, &w, 1e-6).unwrap(),
                ),
                (
                    nn::layer_norm(&x, &w, &b, 1e-6, Mode::Infer).unwrap(),
                    nn::layer_norm_composed(&x, &w, &b, 1e-6).unwrap(),
                ),
                (
                    nn::gelu_tanh(&x, Mode::Infer).unwrap(),
                    nn::gelu_tanh(&x, Mode::Train).unwrap(),
                ),
            ];
            let up = Tensor::randn(0f32, 1.0, (rows, 64), &dev).unwrap();
            let composed = (nn::gelu_tanh(&x, Mode::Train).unwrap() * &up).unwrap();
            assert!(
                close(&geglu(&x, &up).unwrap(), &composed) < 2e-6,
                "geglu rows {rows}"
            );
            for (i, (f, c)) in pairs.iter().enumerate() {
                assert!(
                    close(f, c) < 2e-6,
                    "kernel {i} rows {rows}: {}",
                    close(f, c)
                );
            }
            // Training's fused GELU: the same values and the composition's gradient.
            let v = candle_core::Var::from_tensor(&x).unwrap();
            let up_grad = Tensor::randn(0f32, 1.0, (rows, 64), &dev).unwrap();
            let composed_x = v.as_tensor();
            let cube = (composed_x.sqr().unwrap() * composed_x).unwrap();
            let inner = ((composed_x + (cube * 0.044715).unwrap()).unwrap()
                * 0.797_884_560_802_865_4)
                .unwrap();
            let slow =
                ((composed_x * 0.5).unwrap() * (inner.tanh().unwrap() + 1.0).unwrap()).unwrap();
            let fast = gelu_tanh_train(v.as_tensor()).unwrap();
            assert!(close(&fast, &slow) < 2e-6, "gelu train rows {rows}");
            let g_slow = (slow * &up_grad)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g_fast = (fast * &up_grad)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let (a, b) = (
                g_fast.get(v.as_tensor()).unwrap(),
                g_slow.get(v.as_tensor()).unwrap(),
            );
            assert!(close(a, b) < 1e-5, "gelu grad rows {rows}: {}", close(a, b));
            let pos: Vec<Vec<i64>> = vec![(0..5).collect(), (3..8).collect()];
            let rope = nn::Rope::new(&pos, 16, 10000.0, candle_core::DType::F32, &dev).unwrap();
            let q = Tensor::randn(0f32, 1.0, (2, 4, 5, 16), &dev).unwrap();
            assert!(
                close(
                    &rope.apply(&q, Mode::Infer).unwrap(),
                    &rope.apply_composed(&q).unwrap()
                ) < 1e-6
            );
        }
    }
}

#[cfg(test)]
mod train_kernel_tests {
    use crate::cpu::ops::*;
    use crate::model::nn;
    use candle_core::Tensor;
    use candle_core::{Device, Var};

    fn diff(a: &Tensor, b: &Tensor) -> f32 {
        crate::compare::max_abs_diff("kernel", a, b).unwrap()
    }

    /// The value and the gradient of `sum(f(vars) * probe)` for each var.
    fn value_and_grads(
        vars: &[Var],
        probe: &Tensor,
        f: impl Fn(&[&Tensor]) -> Tensor,
    ) -> (Tensor, Vec<Tensor>) {
        let ts: Vec<&Tensor> = vars.iter().map(|v| v.as_tensor()).collect();
        let y = f(&ts);
        let grads = (&y * probe).unwrap().sum_all().unwrap().backward().unwrap();
        let gs = ts.iter().map(|t| grads.get(t).unwrap().clone()).collect();
        (y, gs)
    }

    fn assert_same(what: &str, fused: (Tensor, Vec<Tensor>), composed: (Tensor, Vec<Tensor>)) {
        let d = diff(&fused.0, &composed.0);
        assert!(d < 2e-6, "{what} value: {d}");
        for (i, (a, b)) in fused.1.iter().zip(&composed.1).enumerate() {
            assert_eq!(a.dims(), b.dims(), "{what} grad {i} shape");
            // Relative to the gradient's size: the weight grads sum over up to 1200 rows.
            let scale = b
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                .max(1.0);
            let d = diff(a, b) / scale;
            assert!(d < 2e-5, "{what} grad {i}: {d}");
        }
    }

    #[test]
    fn training_kernels_have_the_gradients_of_the_compositions() {
        let dev = Device::Cpu;
        // Large enough that the parallel paths run too.
        for rows in [3usize, 1200] {
            let x = Var::from_tensor(
                &(Tensor::randn(0f32, 2.0, (2, rows, 64), &dev).unwrap() + 0.5).unwrap(),
            )
            .unwrap();
            let w = Var::from_tensor(&Tensor::randn(0f32, 0.3, 64, &dev).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 0.3, 64, &dev).unwrap()).unwrap();
            let probe = Tensor::randn(0f32, 1.0, (2, rows, 64), &dev).unwrap();
            let xw = [x.clone(), w.clone()];
            assert_same(
                &format!("rms_norm rows {rows}"),
                value_and_grads(&xw, &probe, |t| {
                    gemma_rms_norm_train(t[0], t[1], 1e-6).unwrap()
                }),
                value_and_grads(&xw, &probe, |t| {
                    nn::gemma_rms_norm_composed(t[0], t[1], 1e-6).unwrap()
                }),
            );
            let xwb = [x.clone(), w.clone(), b.clone()];
            assert_same(
                &format!("layer_norm rows {rows}"),
                value_and_grads(&xwb, &probe, |t| {
                    layer_norm_train(t[0], t[1], t[2], 1e-6).unwrap()
                }),
                value_and_grads(&xwb, &probe, |t| {
                    nn::layer_norm_composed(t[0], t[1], t[2], 1e-6).unwrap()
                }),
            );
            let xb = [x.clone(), b.clone()];
            assert_same(
                &format!("bias add rows {rows}"),
                value_and_grads(&xb, &probe, |t| add_bias_train(t[0], t[1]).unwrap()),
                value_and_grads(&xb, &probe, |t| t[0].broadcast_add(t[1]).unwrap()),
            );
        }
        // RoPE: the fused rotation and its backward against the composition.
        let pos: Vec<Vec<i64>> = vec![(0..7).collect(), (2..9).collect()];
        let rope = nn::Rope::new(&pos, 16, 10000.0, candle_core::DType::F32, &dev).unwrap();
        let q = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 7, 16), &dev).unwrap()).unwrap();
        let probe_q = Tensor::randn(0f32, 1.0, (2, 3, 7, 16), &dev).unwrap();
        assert_same(
            "rope",
            value_and_grads(std::slice::from_ref(&q), &probe_q, |t| {
                rope.apply(t[0], nn::Mode::Train).unwrap()
            }),
            value_and_grads(std::slice::from_ref(&q), &probe_q, |t| {
                rope.apply_composed(t[0]).unwrap()
            }),
        );
        // Attention scores (B, H, Lq, Lk) with a mask that blocks some keys of some rows.
        let (bsz, h, lq, lk) = (2, 3, 40, 56);
        let scores =
            Var::from_tensor(&Tensor::randn(0f32, 3.0, (bsz, h, lq, lk), &dev).unwrap()).unwrap();
        let allowed: Vec<f32> = (0..bsz * lq * lk)
            .map(|i| {
                if (i * 7) % 5 == 0 && i % lk != 0 {
                    nn::MASK_VALUE
                } else {
                    0.0
                }
            })
            .collect();
        let mask = Tensor::from_vec(allowed, (bsz, 1, lq, lk), &dev).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (bsz, h, lq, lk), &dev).unwrap();
        let scale = 0.125;
        assert_same(
            "masked softmax",
            value_and_grads(std::slice::from_ref(&scores), &probe, |t| {
                masked_softmax_train(t[0], &mask, scale).unwrap()
            }),
            value_and_grads(std::slice::from_ref(&scores), &probe, |t| {
                let s = (t[0] * scale).unwrap().broadcast_add(&mask).unwrap();
                nn::softmax_last(&s, nn::Mode::Train).unwrap()
            }),
        );
    }

    #[test]
    fn column_sums_do_not_depend_on_the_thread_count() {
        let x = Tensor::randn(0f32, 1.0, (3000, 64), &Device::Cpu).unwrap();
        let g = Tensor::randn(0f32, 1.0, (3000, 64), &Device::Cpu).unwrap();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| x.apply_op2_no_bwd(&g, &RmsNormGradW(1e-6)).unwrap())
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(run(1), run(3));
    }
}

#[cfg(test)]
mod linear_tests {
    use candle_core::{DType, Device, Tensor};

    use super::Linear;
    use crate::cpu::amx::available;

    /// `Linear` sends large bf16 weights to the tile kernel rather than packing them in f32,
    /// and a bf16 copy of an f32 weight (`pack_tiles`) goes there too.
    #[test]
    fn linear_layers_use_the_tile_kernel_for_large_bf16_weights() {
        if !available() {
            eprintln!("no AMX on this CPU: nothing to test");
            return;
        }
        let dev = Device::Cpu;
        let (m, k, n) = (20, 1024, 1024);
        let x = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
        let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
        let wb = w.to_dtype(DType::BF16).unwrap();
        let rounded = x
            .to_dtype(DType::BF16)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let want = rounded
            .matmul(&wb.to_dtype(DType::F32).unwrap().t().unwrap())
            .unwrap();
        let max_diff = |a: &Tensor| crate::compare::max_abs_diff("linear", a, &want).unwrap();
        let mut bf = Linear::new(wb, None);
        assert_eq!(
            bf.pack().unwrap(),
            0,
            "a large bf16 weight gets no f32 copy"
        );
        assert!(max_diff(&bf.forward(&x).unwrap()) < 1e-3);
        let mut f = Linear::new(w, None);
        assert_eq!(f.pack_tiles().unwrap(), n * k * 2);
        assert!(max_diff(&f.forward(&x).unwrap()) < 1e-3);
    }

    /// `attention` takes the packed kernel for f32 inference: the same values to the bit.
    #[test]
    fn f32_inference_attention_is_the_packed_kernel() {
        if !crate::cpu::packed::available() {
            eprintln!("no AVX-512 on this CPU: the packed attention is not used");
            return;
        }
        let dev = Device::Cpu;
        let (b, h, hkv, lq, lk, hd) = (1, 8, 1, 51, 195, 32);
        let q = Tensor::randn(0f32, 1.0, (b, h, lq, hd), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (b, hkv, lk, hd), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (b, hkv, lk, hd), &dev).unwrap();
        let m: Vec<f32> = (0..b * lq * lk)
            .map(|i| if i % 3 == 0 { super::MASK_VALUE } else { 0.0 })
            .collect();
        let mask = Tensor::from_vec(m, (b, 1, lq, lk), &dev).unwrap();
        let scale = (hd as f64).powf(-0.5) as f32;
        let packed = crate::cpu::packed_attention::attention(&q, &k, &v, &mask, scale)
            .unwrap()
            .unwrap();
        let via_nn = super::attention(&q, &k, &v, &mask, super::Mode::Infer, false).unwrap();
        let same = crate::compare::max_abs_diff("nn", &via_nn, &packed).unwrap();
        assert_eq!(same, 0.0);
    }
}
