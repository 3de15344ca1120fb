//! Comparing tensors as the golden checks and the kernels' tests do.

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};

/// Max |got - want| over all elements (in f64; a NaN anywhere gives NaN), or an error naming
/// `name` when the shapes differ.
pub fn max_abs_diff(name: &str, got: &Tensor, want: &Tensor) -> Result<f32> {
    if got.dims() != want.dims() {
        return Err(Error::Reference(format!(
            "`{name}`: computed shape {:?}, golden shape {:?}",
            got.dims(),
            want.dims()
        )));
    }
    // Host-side preprocessing is compared with goldens that may live on a GPU.
    let got = got.to_device(want.device())?;
    let d: Vec<f64> = (got.to_dtype(DType::F64)? - want.to_dtype(DType::F64)?)?
        .abs()?
        .flatten_all()?
        .to_vec1()?;
    // A NaN anywhere must show, not be skipped by a max.
    Ok(d.iter().fold(0f64, |m, &x| {
        if x.is_nan() || m.is_nan() {
            f64::NAN
        } else {
            m.max(x)
        }
    }) as f32)
}
