//! Image augmentation as openpi's π0 training (`models/model.py`, `preprocess_observation` with
//! `train=True`): on non-wrist cameras a random crop of 95% of each side resized back and a
//! rotation of up to ±5°; on every camera a colour jitter (brightness ±0.3, contrast ±0.4,
//! saturation ±0.5). One affine resampling does crop, resize and rotation together.

use rand::Rng;

/// Augments an HWC RGB image in place.
pub fn augment<R: Rng>(rgb: &mut [u8], height: usize, width: usize, camera: &str, rng: &mut R) {
    if height == 0 || width == 0 || rgb.len() < height * width * 3 {
        return;
    }
    let mut img: Vec<f32> = rgb.iter().map(|&v| v as f32 / 255.0).collect();
    if !camera.contains("wrist") {
        img = crop_rotate(&img, height, width, rng);
    }
    jitter(&mut img, rng);
    for (o, v) in rgb.iter_mut().zip(img) {
        *o = (v * 255.0).round().clamp(0.0, 255.0) as u8;
    }
}

fn crop_rotate<R: Rng>(img: &[f32], h: usize, w: usize, rng: &mut R) -> Vec<f32> {
    let scale = 0.95f32;
    // The crop's top-left corner, in source pixels.
    let (ox, oy) = (
        rng.gen::<f32>() * (1.0 - scale) * w as f32,
        rng.gen::<f32>() * (1.0 - scale) * h as f32,
    );
    let angle = rng.gen_range(-5.0f32..=5.0).to_radians();
    let (sin, cos) = angle.sin_cos();
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let mut out = vec![0.0; h * w * 3];
    for y in 0..h {
        for x in 0..w {
            // Rotate about the centre of the output, then map into the crop.
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            let (rx, ry) = (cos * dx - sin * dy + cx, sin * dx + cos * dy + cy);
            let (sx, sy) = (ox + rx * scale - 0.5, oy + ry * scale - 0.5);
            if sx < -0.5 || sy < -0.5 || sx > w as f32 - 0.5 || sy > h as f32 - 0.5 {
                continue; // outside the source: black, as augmax's rotate pads
            }
            let (x0, y0) = (sx.floor().max(0.0) as usize, sy.floor().max(0.0) as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (
                (sx - x0 as f32).clamp(0.0, 1.0),
                (sy - y0 as f32).clamp(0.0, 1.0),
            );
            for c in 0..3 {
                let p = |yy: usize, xx: usize| img[(yy * w + xx) * 3 + c];
                let top = p(y0, x0) * (1.0 - fx) + p(y0, x1) * fx;
                let bottom = p(y1, x0) * (1.0 - fx) + p(y1, x1) * fx;
                out[(y * w + x) * 3 + c] = top * (1.0 - fy) + bottom * fy;
            }
        }
    }
    out
}

fn jitter<R: Rng>(img: &mut [f32], rng: &mut R) {
    let brightness = rng.gen_range(0.7f32..=1.3);
    let contrast = rng.gen_range(0.6f32..=1.4);
    let saturation = rng.gen_range(0.5f32..=1.5);
    let n = (img.len() / 3).max(1) as f32;
    for v in img.iter_mut() {
        *v = (*v * brightness).clamp(0.0, 1.0);
    }
    let grey = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    let mean = img.chunks(3).map(grey).sum::<f32>() / n;
    for v in img.iter_mut() {
        *v = ((*v - mean) * contrast + mean).clamp(0.0, 1.0);
    }
    for p in img.chunks_mut(3) {
        let g = grey(p);
        for v in p.iter_mut() {
            *v = ((*v - g) * saturation + g).clamp(0.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn augmentation_changes_images_but_keeps_their_content_and_size() {
        let (h, w) = (24, 32);
        // A bright square on a dark background.
        let mut img = vec![20u8; h * w * 3];
        for y in 8..16 {
            for x in 12..20 {
                img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[230, 200, 40]);
            }
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut base = img.clone();
        augment(&mut base, h, w, "base_0_rgb", &mut rng);
        assert_ne!(base, img);
        assert_eq!(base.len(), img.len());
        // The square is still near the middle: the centre pixel stays brighter than a corner.
        let px = |im: &[u8], y: usize, x: usize| im[(y * w + x) * 3] as i32;
        assert!(
            px(&base, 12, 16) > px(&base, 2, 2) + 80,
            "{} vs {}",
            px(&base, 12, 16),
            px(&base, 2, 2)
        );
        // Wrist cameras keep their geometry: only colours change, so dark stays darker.
        let mut wrist = img.clone();
        augment(&mut wrist, h, w, "wrist_0_rgb", &mut rng);
        assert!(px(&wrist, 8, 12) > px(&wrist, 7, 11));
    }
}
