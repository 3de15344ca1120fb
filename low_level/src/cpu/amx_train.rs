//! Training products with bf16 operands on the AMX tile units: mixed precision, as
//! `torch.autocast("cpu", dtype=torch.bfloat16)` runs a matmul on these CPUs.
//!
//! The weights, their gradients, the optimizer and every other op stay f32; only the products
//! round their operands to bf16 and sum in f32: a linear layer's forward `y = x Wᵀ` and, in the
//! backward, `dx = dy W` and `dW = dyᵀ x`; attention's `q kᵀ` and `p v` the same way, as batched
//! `a bᵀ`. On the small preset's training shapes the tile kernel runs these 2.5-5x faster than
//! candle's f32 gemm (`cargo run --release -p low_level --example packed_matmul -- train`).
//! Opt-in (`TrainConfig::bf16_products`): it changes the numbers, and the f32 path is the one
//! checked against lerobot's golden tensors.
//!
//! All of them go through `amx::matmul_nt`, `y = a bᵀ` with either operand read as `[rows, k]`
//! or as its stored transpose: `dx = dy (Wᵀ)ᵀ` reads `W` as the transpose of its `[k, n]`
//! operand, and `dW = (dyᵀ)(xᵀ)ᵀ` reads both `dy` and `x` as stored, the sum running over
//! their rows. No operand is copied but for its rounding to bf16 (and `dy`'s transpose for
//! `dW`). The same op without a backward, `matmul_nn`, serves a bf16 model's inference: its
//! attention's `p v` with `v` read as it lies.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::amx::{self, Input};
use crate::cpu::ops::contiguous;
use crate::error::Result;

/// Whether [`linear`] runs here: AMX, f32 operands on the CPU.
pub fn applies(x: &Tensor, w: &Tensor) -> bool {
    amx::available()
        && x.dtype() == DType::F32
        && w.dtype() == DType::F32
        && crate::device::native(x.device())
        && crate::device::native(w.device())
}

/// `x Wᵀ` for f32 `x` `[m, k]` and an f32 weight `[n, k]`, with products in bf16 and a
/// backward pass of the same kind; `None` where it does not apply (see [`applies`]).
pub fn linear(x: &Tensor, w: &Tensor) -> Result<Option<Tensor>> {
    if !applies(x, w) {
        return Ok(None);
    }
    let (m, k) = x.dims2()?;
    let (n, wk) = w.dims2()?;
    if wk != k {
        return Err(crate::Error::Input(format!(
            "linear layer expects inputs of width {wk}, got {k}"
        )));
    }
    if m == 0 || n == 0 || k == 0 {
        return Ok(None);
    }
    let y = matmul_nt(&x.unsqueeze(0)?, &w.unsqueeze(0)?)?;
    Ok(Some(y.squeeze(0)?))
}

/// The batched `a bᵀ`, `[B, m, k] x [B, n, k] -> [B, m, n]`, with products in bf16: attention's
/// scores (`q kᵀ`) and, with `b = vᵀ`, its values (`p v`). The caller checks [`applies`].
pub fn matmul_nt(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (ba, _, k) = a.dims3()?;
    let (bb, _, kb) = b.dims3()?;
    if ba != bb || k != kb {
        return Err(crate::Error::Input(format!(
            "bf16 product of {:?} and the transpose of {:?}",
            a.dims(),
            b.dims()
        )));
    }
    Ok(a.contiguous()?.apply_op2(&b.contiguous()?, Nt::FORWARD)?)
}

/// The batched `a b` for `a` `[B, m, k]` and `b` `[B, k, n]` as they lie (attention's `p v`),
/// with products in bf16, for inference: it records no backward.
pub fn matmul_nn(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (ba, _, k) = a.dims3()?;
    let (bb, kb, _) = b.dims3()?;
    if ba != bb || k != kb {
        return Err(crate::Error::Input(format!(
            "bf16 product of {:?} and {:?}",
            a.dims(),
            b.dims()
        )));
    }
    Ok(a.contiguous()?
        .apply_op2_no_bwd(&b.contiguous()?, &Nt::INPUT_GRAD)?)
}

/// The batched `a bᵀ` with each operand stored as `[B, rows, k]` or, where its flag is set, as
/// its transpose `[B, k, rows]`; output `[B, m, n]`. The forward is `Nt::FORWARD`; the
/// gradients are the same op with other layouts.
#[derive(Clone, Copy)]
struct Nt {
    a_cols: bool,
    b_cols: bool,
}

impl Nt {
    /// `y = x Wᵀ` (or attention's `q kᵀ`, `p (vᵀ)ᵀ`), with a backward pass.
    const FORWARD: Nt = Nt {
        a_cols: false,
        b_cols: false,
    };
    /// `dx = dy W`: `b = Wᵀ`, read from `W` as it lies.
    const INPUT_GRAD: Nt = Nt {
        a_cols: false,
        b_cols: true,
    };
    /// `dW = dyᵀ x`: `a = dyᵀ`, `b = xᵀ`, both read as they lie, the sum over their rows.
    const WEIGHT_GRAD: Nt = Nt {
        a_cols: true,
        b_cols: true,
    };
}

/// `(batch, rows, k)` of an operand stored `[B, d1, d2]`, transposed or not.
fn operand(l: &Layout, cols: bool, what: &str) -> candle_core::Result<(usize, usize, usize)> {
    match (l.dims(), cols) {
        (&[b, r, k], false) | (&[b, k, r], true) => Ok((b, r, k)),
        (d, _) => candle_core::bail!("bf16 product: {what} must be 3-D, got {d:?}"),
    }
}

impl CustomOp2 for Nt {
    fn name(&self) -> &'static str {
        "pi0-bf16-product"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (a, b) = (
            contiguous(s1, l1, "bf16 product a")?,
            contiguous(s2, l2, "bf16 product b")?,
        );
        let (batch, m, k) = operand(l1, self.a_cols, "a")?;
        let (bb, n, kb) = operand(l2, self.b_cols, "b")?;
        if (bb, kb) != (batch, k) {
            candle_core::bail!(
                "bf16 product: a {:?} and b {:?} do not share batch and k",
                l1.dims(),
                l2.dims()
            )
        }
        let layout = |cols: bool, x| if cols { Input::Cols(x) } else { Input::Rows(x) };
        let mut y = crate::cpu::buffer::uninit_vec(batch * m * n);
        let run = |(i, y): (usize, &mut [MaybeUninit<f32>])| {
            let a = layout(self.a_cols, &a[i * m * k..(i + 1) * m * k]);
            let b = layout(self.b_cols, &b[i * n * k..(i + 1) * n * k]);
            amx::matmul_nt(a, m, k, b, n, y)
        };
        // Batch entries run on the thread pool: attention's are too small to split inside.
        if batch == 1 {
            run((0, &mut y));
        } else if m * n > 0 {
            y.par_chunks_mut(m * n).enumerate().for_each(run);
        }
        // SAFETY: `amx::matmul_nt` wrote every output of every entry.
        let y = unsafe { crate::cpu::buffer::init_vec(y) };
        Ok((CpuStorage::F32(y), Shape::from((batch, m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        if self.a_cols || self.b_cols {
            return Err(candle_core::Error::BackwardNotSupported {
                op: "pi0-bf16-product-grad",
            });
        }
        let dy = dy.contiguous()?;
        // An operand that records no graph (the patch embedding's pixels, a constant) needs no
        // gradient.
        let dx = match x.track_op() {
            true => Some(dy.apply_op2_no_bwd(w, &Nt::INPUT_GRAD)?),
            false => None,
        };
        let dw = match w.track_op() {
            true => Some(dy.apply_op2_no_bwd(x, &Nt::WEIGHT_GRAD)?),
            false => None,
        };
        Ok((dx, dw))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;

    /// candle's f32 product of the operands rounded to bf16: what each of the three products
    /// must equal up to summation order.
    fn rounded(t: &Tensor) -> Tensor {
        t.to_dtype(DType::BF16)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        let s = b.abs().unwrap().max_all().unwrap();
        d.to_scalar::<f32>().unwrap() / s.to_scalar::<f32>().unwrap().max(1e-30)
    }

    /// The forward and both gradients against candle's f32 products of the rounded operands,
    /// on ragged shapes (rows, inputs and outputs off the tiles' 16 and 32) and on tile-sized
    /// ones.
    #[test]
    fn products_and_gradients_match_the_f32_products_of_the_rounded_operands() {
        if !amx::available() {
            eprintln!("no AMX on this CPU: the bf16 products are not used here");
            return;
        }
        let dev = Device::Cpu;
        for (m, k, n) in [(37, 45, 19), (64, 32, 48), (300, 70, 130), (1, 5, 3)] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1., (m, k), &dev).unwrap()).unwrap();
            let w = Var::from_tensor(&Tensor::randn(0f32, 1., (n, k), &dev).unwrap()).unwrap();
            let dy = Tensor::randn(0f32, 1., (m, n), &dev).unwrap();
            let y = linear(x.as_tensor(), w.as_tensor()).unwrap().unwrap();
            let want = rounded(&x).matmul(&rounded(&w).t().unwrap()).unwrap();
            assert!(max_rel(&y, &want) < 1e-5, "forward {m}x{k}x{n}");
            // The loss sum(y * dy) has dy as the gradient of y.
            let grads = (&y * &dy).unwrap().sum_all().unwrap().backward().unwrap();
            let dx = grads.get(x.as_tensor()).unwrap();
            let dw = grads.get(w.as_tensor()).unwrap();
            let want_dx = rounded(&dy).matmul(&rounded(&w)).unwrap();
            let want_dw = rounded(&dy).t().unwrap().matmul(&rounded(&x)).unwrap();
            assert!(max_rel(dx, &want_dx) < 1e-5, "dx {m}x{k}x{n}");
            assert!(max_rel(dw, &want_dw) < 1e-5, "dW {m}x{k}x{n}");
        }
    }

    /// The batched form (attention's products) against candle's batched matmul.
    #[test]
    fn batched_products_and_gradients_match() {
        if !amx::available() {
            return;
        }
        let dev = Device::Cpu;
        let (bsz, m, k, n) = (3, 40, 32, 27);
        let a = Var::from_tensor(&Tensor::randn(0f32, 1., (bsz, m, k), &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 1., (bsz, n, k), &dev).unwrap()).unwrap();
        let dy = Tensor::randn(0f32, 1., (bsz, m, n), &dev).unwrap();
        let y = matmul_nt(a.as_tensor(), b.as_tensor()).unwrap();
        let bt = rounded(&b).transpose(1, 2).unwrap();
        assert!(max_rel(&y, &rounded(&a).matmul(&bt).unwrap()) < 1e-5);
        let grads = (&y * &dy).unwrap().sum_all().unwrap().backward().unwrap();
        let want_da = rounded(&dy).matmul(&rounded(&b)).unwrap();
        let want_db = rounded(&dy)
            .transpose(1, 2)
            .unwrap()
            .matmul(&rounded(&a))
            .unwrap();
        assert!(max_rel(grads.get(a.as_tensor()).unwrap(), &want_da) < 1e-5);
        assert!(max_rel(grads.get(b.as_tensor()).unwrap(), &want_db) < 1e-5);
    }

    /// `a b` with `b` read as it lies (inference's `p v`), on ragged shapes and the suffix's
    /// 8 x 51 queries over 816 + 51 keys.
    #[test]
    fn the_product_with_b_as_it_lies_matches() {
        if !amx::available() {
            return;
        }
        let dev = Device::Cpu;
        for (bsz, m, k, n) in [(2, 40, 37, 27), (1, 408, 867, 256), (3, 1, 5, 3)] {
            let a = Tensor::randn(0f32, 1., (bsz, m, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1., (bsz, k, n), &dev).unwrap();
            let y = matmul_nn(&a, &b).unwrap();
            assert_eq!(y.dims(), &[bsz, m, n]);
            let want = rounded(&a).matmul(&rounded(&b)).unwrap();
            assert!(max_rel(&y, &want) < 1e-5, "{bsz}x{m}x{k}x{n}");
        }
        let bad = Tensor::zeros((1, 4, 6), DType::F32, &dev).unwrap();
        let err = matmul_nn(&bad, &bad).unwrap_err().to_string();
        assert!(err.contains("[1, 4, 6]"), "{err}");
    }

    /// A frozen weight gets no gradient and costs no weight product.
    #[test]
    fn a_frozen_weight_gets_no_gradient() {
        if !amx::available() {
            return;
        }
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (20, 8), &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1., (4, 8), &dev).unwrap();
        let y = linear(x.as_tensor(), &w).unwrap().unwrap();
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&w).is_none());
        assert!(grads.get(x.as_tensor()).is_some());
    }
}
