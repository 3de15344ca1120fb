//! The layers π0 is built from, each in up to three forms: fused kernels without a graph for
//! inference, fused kernels with their own backward for f32 training on the CPU, and
//! compositions of differentiable ops for every other device and dtype (candle's fused softmax,
//! RMSNorm, LayerNorm and RoPE kernels have no backward, so gradients through them silently
//! vanish).

use std::sync::Arc;

use candle_core::{DType, Tensor, D};

use crate::amx::TiledWeight;
use crate::error::Result;
use crate::kernels;
use crate::packed::PackedWeight;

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

/// bf16 weights of fewer values are still packed in f32 where AMX is there: at the small
/// preset's sizes (at most 1024 x 256 weights) the tile kernel's per-call work (rounding the
/// input, transposing the output) made a chunk 20% slower than the f32 panels.
const AMX_MIN_WEIGHT: usize = 1 << 20;

/// Whether `Linear::pack` lays this weight out in f32 panels: on the CPU, unless it is a bf16
/// weight the AMX kernel multiplies in place (no copy, and faster at these sizes). bf16
/// weights left unpacked (by `Pi0Model::pack_for_inference`'s budget) go to AMX too.
fn packs_in_f32(weight: &Tensor) -> bool {
    crate::device::native(weight.device())
        && !(weight.dtype() == DType::BF16
            && weight.elem_count() >= AMX_MIN_WEIGHT
            && crate::amx::available())
}

/// A layer's weight: the `[out, in]` tensor, or (for inference) its values laid out once in
/// its place, as the tile units' tiles (`Linear::tile_in_place`) or as the CPU kernel's f32
/// panels (`Linear::pack`), with the dtype the rows had.
#[derive(Debug, Clone)]
enum Weight {
    Rows(Tensor),
    Tiled(Arc<TiledWeight>),
    Panels(Arc<PackedWeight>, DType),
}

/// `y = x W^T + b` with W stored [out, in] as in PyTorch. Activations stay f32 when the weights
/// are bf16 (bf16 checkpoints): on CPUs with AMX the tile kernel (`amx`) multiplies them as they
/// are; elsewhere they are widened (once, by `pack`, or per call: candle has no bf16 CPU gemm).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Weight,
    pub bias: Option<Tensor>,
    /// An f32 weight rounded to bf16 tiles for the AMX kernel (`Linear::pack_tiles`).
    tiles: Option<Arc<TiledWeight>>,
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

    /// Whether `pack` would lay the weight out in f32 panels (rather than leave a large bf16
    /// weight to the tile kernel).
    pub fn packs_in_f32(&self) -> bool {
        match &self.weight {
            Weight::Rows(w) => packs_in_f32(w),
            Weight::Tiled(_) => false,
            Weight::Panels(..) => true,
        }
    }

    /// Lays the weight out for `packed`'s CPU kernel in f32 panels, in place of its rows (which
    /// are dropped, unless something else holds them; `weight` rebuilds them), where this CPU
    /// runs it; returns the bytes the panels take. Inputs the kernel does not take (a graph
    /// recorded) then multiply rebuilt rows, per call.
    pub fn pack(&mut self) -> Result<usize> {
        if self.pack_bytes() == 0 {
            return Ok(0);
        }
        let Weight::Rows(w) = &self.weight else {
            return Ok(0);
        };
        let Some(p) = PackedWeight::new(w, self.bias.as_ref())? else {
            return Ok(0);
        };
        let bytes = p.size_bytes();
        self.weight = Weight::Panels(Arc::new(p), w.dtype());
        Ok(bytes)
    }

    /// What `pack` would add, in bytes (0 where it would do nothing).
    pub fn pack_bytes(&self) -> usize {
        let Weight::Rows(w) = &self.weight else {
            return 0;
        };
        if self.tiles.is_some() || !packs_in_f32(w) || !crate::packed::available() {
            return 0;
        }
        let (n, k) = self.weight_dims();
        (n.div_ceil(32) * 32 * k + n) * 4
    }

    /// Gives a large f32 weight a bf16 copy, laid out as the AMX kernel's tiles, where this CPU
    /// has them; returns the bytes added. For bf16 models, whose vision tower lerobot keeps in
    /// f32: its matmuls then round their inputs to bf16 as the backbone's do, at tile speed.
    pub fn pack_tiles(&mut self) -> Result<usize> {
        let Weight::Rows(w) = &self.weight else {
            return Ok(0);
        };
        if self.tiles.is_some() || w.dtype() != DType::F32 || w.elem_count() < AMX_MIN_WEIGHT {
            return Ok(0);
        }
        self.tiles = TiledWeight::new(w)?.map(Arc::new);
        Ok(self.tiles.as_ref().map_or(0, |t| t.size_bytes()))
    }

    /// Lays a bf16 weight out as the AMX kernel's tiles in place of its rows, where this CPU
    /// has the tile units: the products over many rows (the prefix) then skip laying each
    /// block of the weight out on every pass. No memory is added (the rows are dropped, unless
    /// something else holds them); `weight` rebuilds them. Returns whether it was done.
    pub fn tile_in_place(&mut self) -> Result<bool> {
        let Weight::Rows(w) = &self.weight else {
            return Ok(false);
        };
        if w.dtype() != DType::BF16 {
            return Ok(false);
        }
        match TiledWeight::new(w)? {
            Some(t) => {
                self.weight = Weight::Tiled(Arc::new(t));
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// The bf16 operand `forward` hands the AMX kernel (its tiles, or the bf16 weight itself),
    /// where it has no f32 panels; for the fused kernels (`amx::geglu_linear`, `gelu_linear`).
    pub fn tile_operand(&self) -> Option<crate::amx::Weight<'_>> {
        if let Some(t) = &self.tiles {
            return Some(crate::amx::Weight::Tiled(t));
        }
        match &self.weight {
            Weight::Tiled(t) => Some(crate::amx::Weight::Tiled(t)),
            Weight::Rows(w) => (w.dtype() == DType::BF16).then_some(crate::amx::Weight::Rows(w)),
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
            if let Some(y) = crate::amx::linear(x, w, self.bias.as_ref())? {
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
            true => crate::amx_train::linear(&x2, &w)?,
            false => None,
        };
        let mut y = match product {
            Some(y) => y,
            None => x2.matmul(&w.t()?)?,
        };
        if let Some(b) = &self.bias {
            let b = cast(b, x.dtype())?;
            y = if y.dtype() == DType::F32 && crate::device::native(y.device()) {
                kernels::add_bias_train(&y, &b)?
            } else {
                y.broadcast_add(&b)?
            };
        }
        let mut out_shape = lead.to_vec();
        out_shape.push(w.dim(0)?);
        Ok(y.reshape(out_shape)?)
    }

    pub fn out_dim(&self) -> usize {
        self.weight_dims().0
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
        return kernels::gemma_rms_norm(x, &cast(weight, x.dtype())?, eps);
    }
    if fused_train(mode, x) && weight.dtype() == DType::F32 {
        return kernels::gemma_rms_norm_train(x, weight, eps);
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
        return kernels::layer_norm(x, &w, &b, eps);
    }
    if fused_train(mode, x) && weight.dtype() == DType::F32 && bias.dtype() == DType::F32 {
        return kernels::layer_norm_train(x, weight, bias, eps);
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
        return kernels::softmax_last(x);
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
        return kernels::gelu_tanh(x);
    }
    if x.dtype() == DType::F32 && crate::device::native(x.device()) {
        return kernels::gelu_tanh_train(x);
    }
    let cube = (x.sqr()? * x)?;
    let inner = ((x + (cube * 0.044715)?)? * 0.797_884_560_802_865_4)?;
    Ok(((x * 0.5)? * (inner.tanh()? + 1.0)?)?)
}

/// `(A, B, C, D) -> (A, C, B, D)`, contiguous: projections `(B, L, H, hd)` as heads
/// `(B, H, L, hd)` and back. On the thread pool where no gradient is recorded (f32, CPU).
pub fn swap_heads(x: &Tensor) -> Result<Tensor> {
    if x.dtype() == DType::F32 && crate::device::native(x.device()) && !x.track_op() {
        return kernels::swap_middle(x);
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
    let bf16 = bf16_products && crate::amx_train::applies(q, k);
    let scale = (hd as f64).powf(-0.5);
    if fused(mode, q) && !bf16 {
        if let Some(out) = crate::packed_attention::attention(q, k, v, mask, scale as f32)? {
            return Ok(out);
        }
    }
    let q = q.contiguous()?.reshape((b, hkv, groups * lq, hd))?;
    let raw = if bf16 {
        let q = q.reshape((b * hkv, groups * lq, hd))?;
        let k = k.contiguous()?.reshape((b * hkv, lk, hd))?;
        crate::amx_train::matmul_nt(&q, &k)?.reshape((b, hkv, groups * lq, lk))?
    } else {
        q.matmul(&k.contiguous()?.t()?)?
    };
    let probs = if fused(mode, &raw) {
        kernels::masked_softmax(&raw.reshape((b, h, lq, lk))?, mask, scale)?
    } else if fused_train(mode, &raw) && mask.dtype() == DType::F32 {
        kernels::masked_softmax_train(&raw.reshape((b, h, lq, lk))?, mask, scale)?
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
        crate::amx_train::matmul_nn(&p, &v)?
    } else if bf16 {
        let p = probs.reshape((b * hkv, groups * lq, lk))?;
        let vt = v
            .transpose(2, 3)?
            .contiguous()?
            .reshape((b * hkv, hd, lk))?;
        crate::amx_train::matmul_nt(&p, &vt)?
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
            return kernels::rope(x, &self.cos_half, &self.sin_half);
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
