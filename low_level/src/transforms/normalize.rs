//! State/action normalization with statistics in openpi's `norm_stats.json` layout:
//! `{"norm_stats": {"state": {"mean", "std", "q01", "q99"}, "actions": {...}}}`, or in the
//! processor files a lerobot `PI0Policy` folder carries (`policy_preprocessor.json` and its
//! normalizer's safetensors), with the modes its `norm_map` names.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q01: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q99: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min: Option<Vec<f32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<Vec<f32>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    pub state: Stats,
    pub actions: Stats,
}

#[derive(Serialize, Deserialize)]
struct File {
    norm_stats: NormStats,
}

/// How a vector is normalized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    /// `(x - mean) / (std + 1e-8)`, inverted as `x * std + mean` (lerobot's MEAN_STD, π0).
    #[default]
    MeanStd,
    /// `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1` (openpi's quantile mode, later models).
    Quantile,
    /// `2 (x - min) / (max - min) - 1`, 1e-8 for a zero range (lerobot's MIN_MAX).
    MinMax,
    /// `2 (x - q01) / (q99 - q01) - 1`, 1e-8 for a zero range (lerobot's QUANTILES, which
    /// differs from openpi's in the range's epsilon).
    LerobotQuantiles,
    Identity,
}

impl NormStats {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let f: File = serde_json::from_str(&text).map_err(|e| Error::json(path, e))?;
        Ok(f.norm_stats)
    }

    /// Checks, once at load, that the stats a mode reads are there, finite, cover the robot's
    /// `state_dim` / `action_dim` (exactly, or padded to the model's max dims as openpi writes
    /// them), and that no spread is negative: a request should not be the first to find out.
    pub fn validate(
        &self,
        (state_dim, max_state_dim, state_mode): (usize, usize, NormMode),
        (action_dim, max_action_dim, action_mode): (usize, usize, NormMode),
    ) -> Result<()> {
        self.state
            .validate("state", state_dim, max_state_dim, state_mode)?;
        self.actions
            .validate("actions", action_dim, max_action_dim, action_mode)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(&File {
            norm_stats: self.clone(),
        })
        .map_err(|e| Error::json(path, e))?;
        std::fs::write(path, text).map_err(|e| Error::io(path, e))
    }
}

fn check<'a>(what: &str, field: &str, v: &'a [f32], n: usize) -> Result<&'a [f32]> {
    if v.len() < n {
        return Err(Error::Input(format!(
            "norm stats `{what}.{field}` has {} entries, the vector has {n}",
            v.len()
        )));
    }
    Ok(&v[..n])
}

fn quantiles<'a>(what: &str, s: &'a Stats, n: usize) -> Result<(&'a [f32], &'a [f32])> {
    range(what, n, ("q01", &s.q01), ("q99", &s.q99), "quantile")
}

fn range<'a>(
    what: &str,
    n: usize,
    (lo_name, lo): (&str, &'a Option<Vec<f32>>),
    (hi_name, hi): (&str, &'a Option<Vec<f32>>),
    mode: &str,
) -> Result<(&'a [f32], &'a [f32])> {
    let missing = |f: &str| {
        Error::Input(format!(
            "{mode} normalization needs `{what}.{f}` in the norm stats"
        ))
    };
    let lo = lo.as_deref().ok_or_else(|| missing(lo_name))?;
    let hi = hi.as_deref().ok_or_else(|| missing(hi_name))?;
    Ok((check(what, lo_name, lo, n)?, check(what, hi_name, hi, n)?))
}

/// lerobot's MIN_MAX and QUANTILES range: a zero range becomes its eps, 1e-8.
fn lerobot_range(lo: f32, hi: f32) -> f32 {
    if hi == lo {
        1e-8
    } else {
        hi - lo
    }
}

impl Stats {
    fn validate(&self, what: &str, dim: usize, max_dim: usize, mode: NormMode) -> Result<()> {
        let fields: &[(&str, Option<&[f32]>)] = match mode {
            NormMode::Identity => &[],
            NormMode::MeanStd => &[("mean", Some(&self.mean)), ("std", Some(&self.std))],
            NormMode::Quantile => &[("q01", self.q01.as_deref()), ("q99", self.q99.as_deref())],
            NormMode::MinMax => &[("min", self.min.as_deref()), ("max", self.max.as_deref())],
            NormMode::LerobotQuantiles => {
                &[("q01", self.q01.as_deref()), ("q99", self.q99.as_deref())]
            }
        };
        for (field, v) in fields {
            let v = v.ok_or_else(|| {
                Error::Config(format!(
                    "{mode:?} normalization needs `{what}.{field}` in the norm stats"
                ))
            })?;
            if v.len() != dim && v.len() != max_dim {
                return Err(Error::Config(format!(
                    "norm stats `{what}.{field}` has {} entries; the robot has {dim} dims (or {max_dim} padded)",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::Config(format!(
                    "norm stats `{what}.{field}[{i}]` is {}",
                    v[i]
                )));
            }
            if *field == "std" {
                if let Some(i) = v.iter().position(|x| *x < 0.0) {
                    return Err(Error::Config(format!(
                        "norm stats `{what}.std[{i}]` is negative ({})",
                        v[i]
                    )));
                }
            }
        }
        Ok(())
    }

    /// `what` names the stats in errors ("state" or "actions").
    pub fn normalize(&self, what: &str, x: &mut [f32], mode: NormMode) -> Result<()> {
        let n = x.len();
        match mode {
            NormMode::Identity => {}
            NormMode::MeanStd => {
                let (m, s) = (
                    check(what, "mean", &self.mean, n)?,
                    check(what, "std", &self.std, n)?,
                );
                for i in 0..n {
                    x[i] = (x[i] - m[i]) / (s[i] + 1e-8);
                }
            }
            NormMode::Quantile => {
                let (lo, hi) = quantiles(what, self, n)?;
                for i in 0..n {
                    x[i] = (x[i] - lo[i]) / (hi[i] - lo[i] + 1e-6) * 2.0 - 1.0;
                }
            }
            NormMode::MinMax => {
                let (lo, hi) = range(what, n, ("min", &self.min), ("max", &self.max), "min-max")?;
                for i in 0..n {
                    x[i] = 2.0 * (x[i] - lo[i]) / lerobot_range(lo[i], hi[i]) - 1.0;
                }
            }
            NormMode::LerobotQuantiles => {
                let (lo, hi) = quantiles(what, self, n)?;
                for i in 0..n {
                    x[i] = 2.0 * (x[i] - lo[i]) / lerobot_range(lo[i], hi[i]) - 1.0;
                }
            }
        }
        Ok(())
    }

    pub fn unnormalize(&self, what: &str, x: &mut [f32], mode: NormMode) -> Result<()> {
        let n = x.len();
        match mode {
            NormMode::Identity => {}
            NormMode::MeanStd => {
                let (m, s) = (
                    check(what, "mean", &self.mean, n)?,
                    check(what, "std", &self.std, n)?,
                );
                for i in 0..n {
                    x[i] = x[i] * s[i] + m[i];
                }
            }
            NormMode::Quantile => {
                let (lo, hi) = quantiles(what, self, n)?;
                for i in 0..n {
                    x[i] = (x[i] + 1.0) / 2.0 * (hi[i] - lo[i] + 1e-6) + lo[i];
                }
            }
            NormMode::MinMax => {
                let (lo, hi) = range(what, n, ("min", &self.min), ("max", &self.max), "min-max")?;
                for i in 0..n {
                    x[i] = (x[i] + 1.0) / 2.0 * lerobot_range(lo[i], hi[i]) + lo[i];
                }
            }
            NormMode::LerobotQuantiles => {
                let (lo, hi) = quantiles(what, self, n)?;
                for i in 0..n {
                    x[i] = (x[i] + 1.0) * lerobot_range(lo[i], hi[i]) / 2.0 + lo[i];
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats() -> Stats {
        Stats {
            mean: vec![1.0, -2.0],
            std: vec![2.0, 0.5],
            q01: Some(vec![-1.0, 0.0]),
            q99: Some(vec![3.0, 10.0]),
            min: Some(vec![-3.0, 1.0]),
            max: Some(vec![5.0, 1.0]),
        }
    }

    #[test]
    fn round_trips_and_formulas() {
        let s = stats();
        let mut x = vec![3.0, -1.0];
        s.normalize("state", &mut x, NormMode::MeanStd).unwrap();
        assert!((x[0] - 1.0).abs() < 1e-6 && (x[1] - 2.0).abs() < 1e-6);
        s.unnormalize("state", &mut x, NormMode::MeanStd).unwrap();
        assert!((x[0] - 3.0).abs() < 1e-6 && (x[1] + 1.0).abs() < 1e-6);
        let mut q = vec![3.0, 0.0];
        s.normalize("state", &mut q, NormMode::Quantile).unwrap();
        assert!((q[0] - 1.0).abs() < 1e-5 && (q[1] + 1.0).abs() < 1e-5);
        s.unnormalize("state", &mut q, NormMode::Quantile).unwrap();
        assert!((q[0] - 3.0).abs() < 1e-5 && q[1].abs() < 1e-5);
    }

    #[test]
    fn openpi_layout_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("norm_stats.json");
        std::fs::write(&p, r#"{"norm_stats": {"state": {"mean": [0.0], "std": [1.0]}, "actions": {"mean": [0.0], "std": [2.0], "q01": [-1.0], "q99": [1.0]}}}"#).unwrap();
        let ns = NormStats::load(&p).unwrap();
        assert_eq!(ns.actions.std, vec![2.0]);
        let err = ns
            .state
            .normalize("state", &mut [0.0, 1.0], NormMode::MeanStd)
            .unwrap_err();
        assert!(err.to_string().contains("state.mean"), "{err}");
        let err = ns
            .state
            .normalize("state", &mut [0.0], NormMode::Quantile)
            .unwrap_err();
        assert!(err.to_string().contains("state.q01"), "{err}");
        ns.save(&p).unwrap();
        assert_eq!(NormStats::load(&p).unwrap(), ns);
    }
}
