//! lerobot's processor pipelines as a `PI0Policy` folder saves them
//! (`policy_preprocessor.json`, its steps, and the normalizer's safetensors state): what lerobot
//! applies at inference is what these say, even where `config.json` differs.

use std::path::Path;

use crate::error::{Error, Result};
use crate::transforms::normalize::{NormMode, NormStats, Stats};

/// The file a lerobot `PI0Policy` folder keeps its input processor pipeline in.
pub const LEROBOT_PREPROCESSOR: &str = "policy_preprocessor.json";

/// The steps (`registry_name`, `config`, `state_file`) of a lerobot folder's
/// [`LEROBOT_PREPROCESSOR`], none if it has no such file: what lerobot applies at inference is
/// what these say, even where `config.json` differs. Pick one with [`lerobot_step`].
pub fn lerobot_processor_steps(dir: &Path) -> Result<Vec<serde_json::Value>> {
    let path = dir.join(LEROBOT_PREPROCESSOR);
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let pipeline: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::json(&path, e))?;
    pipeline["steps"]
        .as_array()
        .cloned()
        .ok_or_else(|| Error::Config(format!("{}: no `steps` list", path.display())))
}

/// The step `registry_name` among `steps`.
pub fn lerobot_step<'a>(
    steps: &'a [serde_json::Value],
    registry_name: &str,
) -> Option<&'a serde_json::Value> {
    steps.iter().find(|s| s["registry_name"] == registry_name)
}

impl NormStats {
    /// The stats and modes of a lerobot policy folder's processors, if it has them: the
    /// `normalizer_processor` step of `policy_preprocessor.json`, its `norm_map`, and the
    /// `<feature>.<stat>` tensors of its `state_file`.
    pub fn from_lerobot_processor(dir: &Path) -> Result<Option<(NormStats, NormMode, NormMode)>> {
        let steps = crate::lerobot::processor::lerobot_processor_steps(dir)?;
        match crate::lerobot::processor::lerobot_step(&steps, "normalizer_processor") {
            Some(step) => Self::from_lerobot_normalizer(dir, step),
            None => Ok(None),
        }
    }

    /// [`NormStats::from_lerobot_processor`] for its `normalizer_processor` step, already read:
    /// none when the step normalizes neither the state nor the actions and so keeps no state.
    pub fn from_lerobot_normalizer(
        dir: &Path,
        step: &serde_json::Value,
    ) -> Result<Option<(NormStats, NormMode, NormMode)>> {
        let path = dir.join(crate::lerobot::processor::LEROBOT_PREPROCESSOR);
        let bad = |what: String| Error::Config(format!("{}: {what}", path.display()));
        let config = &step["config"];
        let mode = |ty: &str| -> Result<NormMode> {
            match config["norm_map"][ty].as_str().unwrap_or("IDENTITY") {
                "MEAN_STD" => Ok(NormMode::MeanStd),
                "MIN_MAX" => Ok(NormMode::MinMax),
                "QUANTILES" => Ok(NormMode::LerobotQuantiles),
                "IDENTITY" => Ok(NormMode::Identity),
                other => Err(bad(format!(
                    "normalization mode {other} for {ty} is not supported (MEAN_STD, MIN_MAX, \
                     QUANTILES, IDENTITY are)"
                ))),
            }
        };
        let (state_mode, action_mode) = (mode("STATE")?, mode("ACTION")?);
        // The formulas above are lerobot's with its default epsilon.
        if let Some(eps) = config["eps"].as_f64() {
            if (eps - 1e-8).abs() > 1e-12 {
                return Err(bad(format!(
                    "the normalizer's eps is {eps}; only lerobot's default 1e-8 is supported"
                )));
            }
        }
        let feature = |ty: &str, default: &str| -> String {
            config["features"]
                .as_object()
                .and_then(|m| m.iter().find(|(_, f)| f["type"] == ty))
                .map_or(default.to_string(), |(name, _)| name.clone())
        };
        let (state_key, action_key) = (
            feature("STATE", "observation.state"),
            feature("ACTION", "action"),
        );
        let identity = NormMode::Identity;
        let file = match step["state_file"].as_str() {
            Some(f) => f,
            None if (state_mode, action_mode) == (identity, identity) => return Ok(None),
            None => {
                return Err(bad(format!(
                    "the normalizer step names no `state_file`, but normalizes the state as \
                     {state_mode:?} and the actions as {action_mode:?}"
                )))
            }
        };
        let st_path = dir.join(file);
        if !st_path.is_file() {
            return Err(bad(format!(
                "its normalizer state {file} is not in the folder"
            )));
        }
        let tensors = candle_core::safetensors::load(&st_path, &candle_core::Device::Cpu)
            .map_err(|e| bad(format!("reading its normalizer state {file}: {e}")))?;
        let read = |key: &str, stat: &str| -> Result<Option<Vec<f32>>> {
            tensors
                .get(&format!("{key}.{stat}"))
                .map(|t| {
                    t.to_dtype(candle_core::DType::F32)?
                        .flatten_all()?
                        .to_vec1::<f32>()
                })
                .transpose()
                .map_err(|e| bad(format!("{file}: `{key}.{stat}`: {e}")))
        };
        let stats = |key: &str, mode: NormMode| -> Result<Stats> {
            let need = |stat: &str| -> Result<Vec<f32>> {
                read(key, stat)?.ok_or_else(|| {
                    bad(format!(
                        "{file} has no `{key}.{stat}`, which {mode:?} needs"
                    ))
                })
            };
            let (mean, std) = match mode {
                NormMode::MeanStd => (need("mean")?, need("std")?),
                _ => (
                    read(key, "mean")?.unwrap_or_default(),
                    read(key, "std")?.unwrap_or_default(),
                ),
            };
            Ok(Stats {
                mean,
                std,
                q01: read(key, "q01")?,
                q99: read(key, "q99")?,
                min: read(key, "min")?,
                max: read(key, "max")?,
            })
        };
        let ns = NormStats {
            state: stats(&state_key, state_mode)?,
            actions: stats(&action_key, action_mode)?,
        };
        Ok(Some((ns, state_mode, action_mode)))
    }
}
