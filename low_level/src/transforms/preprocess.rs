//! Observation pre-processing as lerobot/openpi do it: resize-with-pad to the model size
//! (bilinear, align_corners=False, clamp, centred black padding), [0,1] -> [-1,1], missing
//! cameras as all -1, zero-padding of state/action vectors.

use crate::error::{Error, Result};

/// An H x W x 3 camera image.
#[derive(Debug, Clone, PartialEq)]
pub enum Image {
    /// 0..=255, row-major HWC.
    U8 {
        height: usize,
        width: usize,
        data: Vec<u8>,
    },
    /// In [0, 1], row-major HWC.
    F32 {
        height: usize,
        width: usize,
        data: Vec<f32>,
    },
}

impl Image {
    pub fn dims(&self) -> (usize, usize) {
        match self {
            Image::U8 { height, width, .. } | Image::F32 { height, width, .. } => (*height, *width),
        }
    }

    /// HWC bytes: as they are, or a float image's values rounded from [0, 1] (clamped).
    pub fn to_u8(&self) -> std::borrow::Cow<'_, [u8]> {
        match self {
            Image::U8 { data, .. } => std::borrow::Cow::Borrowed(data),
            Image::F32 { data, .. } => std::borrow::Cow::Owned(
                data.iter()
                    .map(|&x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
                    .collect(),
            ),
        }
    }

    /// HWC f32 in [0, 1], with the buffer length checked.
    pub fn to_unit_f32(&self, name: &str) -> Result<Vec<f32>> {
        let (h, w) = self.dims();
        let (len, data) = match self {
            Image::U8 { data, .. } => {
                (data.len(), data.iter().map(|&x| x as f32 / 255.0).collect())
            }
            Image::F32 { data, .. } => (data.len(), data.clone()),
        };
        if len != h * w * 3 || h == 0 || w == 0 {
            return Err(Error::Input(format!(
                "image `{name}`: {len} values for {h}x{w}x3 (expected {})",
                h * w * 3
            )));
        }
        Ok(data)
    }
}

/// Source index and weights of torch's bilinear interpolation with align_corners=False.
fn taps(out: usize, inp: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = inp as f32 / out as f32;
    (0..out)
        .map(|i| {
            let src = (scale * (i as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(inp - 1);
            let i1 = if i0 < inp - 1 { i0 + 1 } else { i0 };
            let l1 = src - i0 as f32;
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// Bilinear resize of an HWC image with `c` channels (non-empty, `img.len() == h * w * c`).
fn resize_bilinear(img: &[f32], h: usize, w: usize, c: usize, oh: usize, ow: usize) -> Vec<f32> {
    let (ty, tx) = (taps(oh, h), taps(ow, w));
    let mut out = vec![0.0; oh * ow * c];
    for (y, &(y0, y1, wy0, wy1)) in ty.iter().enumerate() {
        for (x, &(x0, x1, wx0, wx1)) in tx.iter().enumerate() {
            for ch in 0..c {
                let p = |yy: usize, xx: usize| img[(yy * w + xx) * c + ch];
                out[(y * ow + x) * c + ch] = wy0 * (wx0 * p(y0, x0) + wx1 * p(y0, x1))
                    + wy1 * (wx0 * p(y1, x0) + wx1 * p(y1, x1));
            }
        }
    }
    out
}

/// Resizes an HWC [0,1] image to fit `oh` x `ow` keeping its aspect ratio, clamps to [0, 1]
/// and pads with 0 centred (the extra row or column goes to the bottom/right).
pub fn resize_with_pad(
    img: &[f32],
    h: usize,
    w: usize,
    c: usize,
    oh: usize,
    ow: usize,
) -> Vec<f32> {
    if h == oh && w == ow {
        return img.to_vec();
    }
    if h == 0 || w == 0 || oh == 0 || ow == 0 || img.len() < h * w * c {
        // Nothing to interpolate from: an all-black (padding) image.
        return vec![0.0; oh * ow * c];
    }
    let ratio = f64::max(w as f64 / ow as f64, h as f64 / oh as f64);
    let rh = ((h as f64 / ratio) as usize).clamp(1, oh);
    let rw = ((w as f64 / ratio) as usize).clamp(1, ow);
    let resized = resize_bilinear(img, h, w, c, rh, rw);
    let (top, left) = ((oh - rh) / 2, (ow - rw) / 2);
    let mut out = vec![0.0; oh * ow * c];
    for y in 0..rh {
        for x in 0..rw {
            for ch in 0..c {
                out[((y + top) * ow + x + left) * c + ch] =
                    resized[(y * rw + x) * c + ch].clamp(0.0, 1.0);
            }
        }
    }
    out
}

/// A camera image as the vision tower takes it: CHW, `size` x `size`, in [-1, 1].
pub fn image_to_model(img: &Image, name: &str, size: usize) -> Result<Vec<f32>> {
    let (h, w) = img.dims();
    let hwc = resize_with_pad(&img.to_unit_f32(name)?, h, w, 3, size, size);
    let mut chw = vec![0.0; 3 * size * size];
    for y in 0..size {
        for x in 0..size {
            for c in 0..3 {
                chw[(c * size + y) * size + x] = hwc[(y * size + x) * 3 + c] * 2.0 - 1.0;
            }
        }
    }
    Ok(chw)
}

/// The stand-in for a missing camera: all -1 (its mask is 0, so its values never matter).
pub fn missing_image(size: usize) -> Vec<f32> {
    vec![-1.0; 3 * size * size]
}

/// Zero-pads `v` to `n` entries; longer vectors are an error naming `what`.
pub fn pad_vector(v: &[f32], n: usize, what: &str) -> Result<Vec<f32>> {
    if v.len() > n {
        return Err(Error::Input(format!(
            "{what} has {} dims, more than the model's maximum of {n}",
            v.len()
        )));
    }
    let mut out = v.to_vec();
    out.resize(n, 0.0);
    Ok(out)
}

/// openpi's `DeltaActions` on one action: `action[d] -= state[d]` where `mask[d]`.
pub fn delta_actions(mask: &[bool], state: &[f32], action: &mut [f32]) {
    for ((a, s), _) in action.iter_mut().zip(state).zip(mask).filter(|(_, &m)| m) {
        *a -= s;
    }
}

/// openpi's `AbsoluteActions`, the inverse of [`delta_actions`].
pub fn absolute_actions(mask: &[bool], state: &[f32], action: &mut [f32]) {
    for ((a, s), _) in action.iter_mut().zip(state).zip(mask).filter(|(_, &m)| m) {
        *a += s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delta_actions_touch_only_masked_dims_and_invert() {
        let (mask, state) = ([true, true, false], [1.0, -2.0, 5.0]);
        let mut a = [1.5, 0.0, 0.25];
        delta_actions(&mask, &state, &mut a);
        assert_eq!(a, [0.5, 2.0, 0.25]);
        absolute_actions(&mask, &state, &mut a);
        assert_eq!(a, [1.5, 0.0, 0.25]);
        absolute_actions(&[], &state, &mut a);
        assert_eq!(a, [1.5, 0.0, 0.25], "an empty mask is absolute actions");
    }

    #[test]
    fn resize_keeps_aspect_and_pads_centred() {
        // 2x4 image -> 4x4: resized to 2x4, one black row above and below.
        let img: Vec<f32> = (0..8).flat_map(|i| [i as f32 / 8.0; 3]).collect();
        let out = resize_with_pad(&img, 2, 4, 3, 4, 4);
        assert_eq!(out.len(), 48);
        assert!(out[..12].iter().all(|&x| x == 0.0));
        assert!(out[36..].iter().all(|&x| x == 0.0));
        assert_eq!(out[12], 0.0);
        assert_eq!(out[15], 1.0 / 8.0);
    }

    #[test]
    fn bad_buffers_and_vectors_are_errors() {
        let img = Image::U8 {
            height: 2,
            width: 2,
            data: vec![0; 5],
        };
        assert!(image_to_model(&img, "cam", 4)
            .unwrap_err()
            .to_string()
            .contains("cam"));
        assert!(pad_vector(&[1.0; 3], 2, "state").is_err());
        assert_eq!(pad_vector(&[1.0], 3, "state").unwrap(), vec![1.0, 0.0, 0.0]);
    }
}
