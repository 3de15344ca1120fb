//! Per-feature statistics for `meta/stats.json` and each episode's `stats/*` columns, as lerobot
//! writes them: min, max, mean, std (population), count and the 1st/10th/50th/90th/99th
//! percentiles. The percentiles are exact (numpy's linear interpolation) where lerobot estimates
//! them from a 5000-bin histogram.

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
    pub q10: Value,
    pub q50: Value,
    pub q90: Value,
    pub q99: Value,
}

/// lerobot's quantiles (`DEFAULT_QUANTILES` in its `compute_stats.py`) and their keys.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// The statistics in the order lerobot's episode columns list them.
pub const STAT_KEYS: [&str; 10] = [
    "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
];

/// One dimension's (or channel's) summary.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Summary {
    mean: f64,
    std: f64,
    min: f64,
    max: f64,
    /// At [`QUANTILES`].
    q: [f64; 5],
}

impl FeatureStats {
    /// One statistic by its key (`mean`, `q50`, ...).
    pub fn get(&self, key: &str) -> Option<&Value> {
        Some(match key {
            "mean" => &self.mean,
            "std" => &self.std,
            "min" => &self.min,
            "max" => &self.max,
            "count" => &self.count,
            "q01" => &self.q01,
            "q10" => &self.q10,
            "q50" => &self.q50,
            "q90" => &self.q90,
            "q99" => &self.q99,
            _ => return None,
        })
    }

    fn from_summaries(per: &[Summary], count: u64, wrap: impl Fn(f64) -> Value) -> FeatureStats {
        let col = |f: &dyn Fn(&Summary) -> f64| {
            Value::from(per.iter().map(|s| wrap(f(s))).collect::<Vec<_>>())
        };
        FeatureStats {
            mean: col(&|s| s.mean),
            std: col(&|s| s.std),
            min: col(&|s| s.min),
            max: col(&|s| s.max),
            count: Value::from(vec![count]),
            q01: col(&|s| s.q[0]),
            q10: col(&|s| s.q[1]),
            q50: col(&|s| s.q[2]),
            q90: col(&|s| s.q[3]),
            q99: col(&|s| s.q[4]),
        }
    }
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
                let per_dim: Vec<Summary> = values.iter().map(|v| summarize(v)).collect();
                let n = values.first().map_or(0, |v| v.len());
                FeatureStats::from_summaries(&per_dim, n as u64, Value::from)
            }
            RunningStats::Image { hist, frames } => {
                let per_c: Vec<Summary> = hist.iter().map(|h| summarize_hist(h)).collect();
                // Channel-first [3, 1, 1], values scaled to [0, 1] as lerobot does.
                FeatureStats::from_summaries(&per_c, *frames, |x| {
                    Value::from(vec![Value::from(vec![x])])
                })
            }
        }
    }
}

fn summarize(v: &[f32]) -> Summary {
    if v.is_empty() {
        return Summary::default();
    }
    let n = v.len() as f64;
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    let mut sorted: Vec<f64> = v.iter().map(|&x| x as f64).collect();
    sorted.sort_by(f64::total_cmp);
    Summary {
        mean,
        std: var.sqrt(),
        min: sorted[0],
        max: sorted[sorted.len() - 1],
        q: QUANTILES.map(|(_, q)| quantile_sorted(&sorted, q)),
    }
}

/// numpy.quantile's default (linear) on sorted data.
pub(crate) fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// The same summary from a histogram of 8-bit values, in units of value / 255.
fn summarize_hist(h: &[u64; 256]) -> Summary {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return Summary::default();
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
    Summary {
        mean: mean / s,
        std: var.sqrt() / s,
        min: min / s,
        max: max / s,
        q: QUANTILES.map(|(_, x)| q(x) / s),
    }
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
        assert!((got(&st.mean) - direct.mean).abs() < 1e-6);
        assert!((got(&st.std) - direct.std).abs() < 1e-6);
        for (k, (key, _)) in QUANTILES.iter().enumerate() {
            let q = got(st.get(key).unwrap());
            assert!(
                (q - direct.q[k]).abs() < 1e-6,
                "{key}: {q} vs {}",
                direct.q[k]
            );
        }
        assert_eq!(st.count[0], 1);
    }
}
