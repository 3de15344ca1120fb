//! State/action normalization with statistics in openpi's `norm_stats.json` layout:
//! `{"norm_stats": {"state": {"mean", "std", "q01", "q99"}, "actions": {...}}}`.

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
    Identity,
}

impl NormStats {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let f: File = serde_json::from_str(&text).map_err(|e| Error::json(path, e))?;
        Ok(f.norm_stats)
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
    let missing = |f: &str| {
        Error::Input(format!(
            "quantile normalization needs `{what}.{f}` in norm_stats.json"
        ))
    };
    let q01 = s.q01.as_deref().ok_or_else(|| missing("q01"))?;
    let q99 = s.q99.as_deref().ok_or_else(|| missing("q99"))?;
    Ok((check(what, "q01", q01, n)?, check(what, "q99", q99, n)?))
}

impl Stats {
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
