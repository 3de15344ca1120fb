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
//! `dW`).

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};

use crate::amx::{self, Input};
use crate::error::Result;

/// Whether [`linear`] runs here: AMX, f32 operands on the CPU.
pub fn applies(x: &Tensor, w: &Tensor) -> bool {
    amx::available()
        && x.dtype() == DType::F32
        && w.dtype() == DType::F32
        && x.device().is_cpu()
        && w.device().is_cpu()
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
    Ok(a.contiguous()?.apply_op2(&b.contiguous()?, Forward)?)
}

/// The contiguous f32 values of an operand.
fn values<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("bf16 product: {what} must be f32")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("bf16 product: {what} must be contiguous")
    };
    Ok(&v[a..b])
}

fn dims3(l: &Layout, what: &str) -> candle_core::Result<(usize, usize, usize)> {
    match l.dims() {
        &[b, r, c] => Ok((b, r, c)),
        d => candle_core::bail!("bf16 product: {what} must be 3-D, got {d:?}"),
    }
}

/// A `[batch, per]` output, entry `i` written in full by `f(i, entry)`. Entries run on the
/// thread pool: attention's are too small to split inside.
fn per_batch(
    batch: usize,
    per: usize,
    f: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    use rayon::prelude::*;
    let mut out = amx::uninit_vec(batch * per);
    if batch == 1 {
        f(0, &mut out);
    } else if per > 0 {
        out.par_chunks_mut(per)
            .enumerate()
            .for_each(|(i, o)| f(i, o));
    }
    // SAFETY: each entry's `f` ran `amx::matmul_nt`, which writes all of its outputs.
    unsafe { amx::init_vec(out) }
}

/// `y[B, m, n] = x[B, m, k] W[B, n, k]ᵀ` (for a linear layer, B = 1).
struct Forward;

impl CustomOp2 for Forward {
    fn name(&self) -> &'static str {
        "pi0-bf16-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, w) = (values(s1, l1, "input")?, values(s2, l2, "weight")?);
        let ((b, m, k), (_, n, _)) = (dims3(l1, "input")?, dims3(l2, "weight")?);
        let y = per_batch(b, m * n, |i, y| {
            let (x, w) = (
                &x[i * m * k..(i + 1) * m * k],
                &w[i * n * k..(i + 1) * n * k],
            );
            amx::matmul_nt(Input::Rows(x), m, k, Input::Rows(w), n, y)
        });
        Ok((CpuStorage::F32(y), Shape::from((b, m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        // An operand that records no graph (the patch embedding's pixels, a constant) needs no
        // gradient.
        let dx = match x.track_op() {
            true => Some(dy.apply_op2_no_bwd(w, &InputGrad)?),
            false => None,
        };
        let dw = match w.track_op() {
            true => Some(dy.apply_op2_no_bwd(x, &WeightGrad)?),
            false => None,
        };
        Ok((dx, dw))
    }
}

/// `dx[m, k] = dy[m, n] W[n, k]` per batch entry: `a bᵀ` with `b = Wᵀ`, read from `W` as it
/// lies.
struct InputGrad;

impl CustomOp2 for InputGrad {
    fn name(&self) -> &'static str {
        "pi0-bf16-linear-dx"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (dy, w) = (values(s1, l1, "gradient")?, values(s2, l2, "weight")?);
        let ((b, m, n), (_, wn, k)) = (dims3(l1, "gradient")?, dims3(l2, "weight")?);
        if wn != n {
            candle_core::bail!("bf16 product: gradient of width {n} for {wn} outputs")
        }
        let dx = per_batch(b, m * k, |i, dx| {
            let (dy, w) = (
                &dy[i * m * n..(i + 1) * m * n],
                &w[i * n * k..(i + 1) * n * k],
            );
            amx::matmul_nt(Input::Rows(dy), m, n, Input::Cols(w), k, dx)
        });
        Ok((CpuStorage::F32(dx), Shape::from((b, m, k))))
    }
}

/// `dW[n, k] = dy[m, n]ᵀ x[m, k]` per batch entry: `a bᵀ` with `a = dyᵀ` and `b = xᵀ`, both read
/// from `dy` and `x` as they lie, the sum running over their m rows.
struct WeightGrad;

impl CustomOp2 for WeightGrad {
    fn name(&self) -> &'static str {
        "pi0-bf16-linear-dw"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (dy, x) = (values(s1, l1, "gradient")?, values(s2, l2, "input")?);
        let ((b, m, n), (_, xm, k)) = (dims3(l1, "gradient")?, dims3(l2, "input")?);
        if xm != m {
            candle_core::bail!("bf16 product: gradient of {m} rows for {xm} inputs")
        }
        let dw = per_batch(b, n * k, |i, dw| {
            let (dy, x) = (
                &dy[i * m * n..(i + 1) * m * n],
                &x[i * m * k..(i + 1) * m * k],
            );
            amx::matmul_nt(Input::Cols(dy), n, m, Input::Cols(x), k, dw)
        });
        Ok((CpuStorage::F32(dw), Shape::from((b, n, k))))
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
