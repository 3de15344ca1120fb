//! Per-feature statistics for `meta/stats.json`: mean, std (population), min, max, count and the
//! 1st/99th percentiles (numpy's linear interpolation), exact rather than sketched.

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Statistics of one feature, as JSON arrays shaped like the feature (images: `[3, 1, 1]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub mean: Value,
    pub std: Value,
    pub min: Value,
    pub max: Value,
    pub count: Value,
    pub q01: Value,
    pub q99: Value,
}

/// Accumulates a feature's values: every value of a vector feature (for exact quantiles), or a
/// per-channel histogram of an 8-bit image feature (exact too, at a fixed size).
#[derive(Debug, Clone)]
pub enum RunningStats {
    Vector {
        dims: usize,
        values: Vec<Vec<f32>>,
    },
    Image {
        hist: [Box<[u64; 256]>; 3],
        frames: u64,
    },
}

impl RunningStats {
    pub fn vector(dims: usize) -> Self {
        RunningStats::Vector {
            dims,
            values: vec![Vec::new(); dims],
        }
    }

    pub fn image() -> Self {
        RunningStats::Image {
            hist: [Box::new([0; 256]), Box::new([0; 256]), Box::new([0; 256])],
            frames: 0,
        }
    }

    pub fn push_vector(&mut self, v: &[f32]) {
        if let RunningStats::Vector { values, .. } = self {
            for (d, x) in v.iter().enumerate().take(values.len()) {
                values[d].push(*x);
            }
        }
    }

    /// An HWC RGB image.
    pub fn push_image(&mut self, rgb: &[u8]) {
        if let RunningStats::Image { hist, frames } = self {
            for px in rgb.chunks_exact(3) {
                for c in 0..3 {
                    hist[c][px[c] as usize] += 1;
                }
            }
            *frames += 1;
        }
    }

    pub fn merge(&mut self, other: &RunningStats) {
        match (self, other) {
            (RunningStats::Vector { values, .. }, RunningStats::Vector { values: o, .. }) => {
                for (a, b) in values.iter_mut().zip(o) {
                    a.extend_from_slice(b);
                }
            }
            (
                RunningStats::Image { hist, frames },
                RunningStats::Image {
                    hist: oh,
                    frames: of,
                },
            ) => {
                for c in 0..3 {
                    for v in 0..256 {
                        hist[c][v] += oh[c][v];
                    }
                }
                *frames += of;
            }
            _ => {}
        }
    }

    pub fn finish(&self) -> FeatureStats {
        match self {
            RunningStats::Vector { values, .. } => {
                let per_dim: Vec<[f64; 6]> = values.iter().map(|v| summarize(v)).collect();
                let col = |k: usize| Value::from(per_dim.iter().map(|s| s[k]).collect::<Vec<_>>());
                let n = values.first().map_or(0, |v| v.len());
                FeatureStats {
                    mean: col(0),
                    std: col(1),
                    min: col(2),
                    max: col(3),
                    count: Value::from(vec![n as u64]),
                    q01: col(4),
                    q99: col(5),
                }
            }
            RunningStats::Image { hist, frames } => {
                let per_c: Vec<[f64; 6]> = hist.iter().map(|h| summarize_hist(h)).collect();
                // Channel-first [3, 1, 1], values scaled to [0, 1] as lerobot does.
                let col = |k: usize| {
                    Value::from(
                        per_c
                            .iter()
                            .map(|s| Value::from(vec![Value::from(vec![s[k]])]))
                            .collect::<Vec<_>>(),
                    )
                };
                FeatureStats {
                    mean: col(0),
                    std: col(1),
                    min: col(2),
                    max: col(3),
                    count: Value::from(vec![*frames]),
                    q01: col(4),
                    q99: col(5),
                }
            }
        }
    }
}

/// [mean, std, min, max, q01, q99] of a sample.
fn summarize(v: &[f32]) -> [f64; 6] {
    if v.is_empty() {
        return [0.0; 6];
    }
    let n = v.len() as f64;
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    let mut sorted: Vec<f64> = v.iter().map(|&x| x as f64).collect();
    sorted.sort_by(f64::total_cmp);
    [
        mean,
        var.sqrt(),
        sorted[0],
        sorted[sorted.len() - 1],
        quantile_sorted(&sorted, 0.01),
        quantile_sorted(&sorted, 0.99),
    ]
}

/// numpy.quantile's default (linear) on sorted data.
pub(crate) fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// The same summary from a histogram of 8-bit values, in units of value / 255.
fn summarize_hist(h: &[u64; 256]) -> [f64; 6] {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return [0.0; 6];
    }
    let nf = n as f64;
    let mean = h
        .iter()
        .enumerate()
        .map(|(v, &c)| v as f64 * c as f64)
        .sum::<f64>()
        / nf;
    let var = h
        .iter()
        .enumerate()
        .map(|(v, &c)| (v as f64 - mean).powi(2) * c as f64)
        .sum::<f64>()
        / nf;
    let min = h.iter().position(|&c| c > 0).unwrap_or(0) as f64;
    let max = h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64;
    // The k-th smallest value (0-based) read off the cumulative counts.
    let kth = |k: u64| -> f64 {
        let mut acc = 0;
        for (v, &c) in h.iter().enumerate() {
            acc += c;
            if acc > k {
                return v as f64;
            }
        }
        255.0
    };
    let q = |q: f64| {
        let pos = q * (n - 1) as f64;
        let (lo, hi) = (pos.floor() as u64, pos.ceil() as u64);
        let (a, b) = (kth(lo), kth(hi));
        a + (b - a) * (pos - lo as f64)
    };
    let s = 255.0;
    [
        mean / s,
        var.sqrt() / s,
        min / s,
        max / s,
        q(0.01) / s,
        q(0.99) / s,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_summary_equals_direct_computation() {
        let pixels: Vec<u8> = (0..3000u32).map(|i| ((i * 7919) % 256) as u8).collect();
        let mut s = RunningStats::image();
        s.push_image(&pixels);
        let st = s.finish();
        let red: Vec<f32> = pixels.chunks(3).map(|p| p[0] as f32 / 255.0).collect();
        let direct = summarize(&red);
        let got = |v: &Value| v[0][0][0].as_f64().unwrap();
        // The direct side rounds each value to f32 first.
        assert!((got(&st.mean) - direct[0]).abs() < 1e-6);
        assert!((got(&st.std) - direct[1]).abs() < 1e-6);
        assert!((got(&st.q01) - direct[4]).abs() < 1e-6);
        assert!((got(&st.q99) - direct[5]).abs() < 1e-6);
        assert_eq!(st.count[0], 1);
    }
}
