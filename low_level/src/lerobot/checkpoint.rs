//! Checkpoint folders in lerobot's layout, which the project's own checkpoints share:
//! `model.safetensors` in lerobot's key names, `config.json` (lerobot's `PI0Config` or ours),
//! and the optional `norm_stats.json` and `tokenizer.json`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::model::config::Pi0Config;
use crate::model::weights::{keys, SafetensorsSource};
use crate::model::Pi0Model;
use crate::transforms::normalize::NormStats;

/// A checkpoint folder's config, in either layout. A lerobot config takes its sizes from
/// `hf_configs` when given, else from `dir/hf_configs.json` when there is one, else from its
/// variant names and the weights' shapes.
pub fn read_config(
    dir: &Path,
    weights: &SafetensorsSource,
    hf_configs: Option<&Path>,
) -> Result<Pi0Config> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::json(&path, e))?;
    if json.get("paligemma_variant").is_some() || json.get("type").is_some() {
        let beside = dir.join("hf_configs.json");
        let hf = hf_configs
            .map(Path::to_path_buf)
            .or_else(|| beside.is_file().then_some(beside))
            .map(|p| -> Result<serde_json::Value> {
                let t = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
                serde_json::from_str(&t).map_err(|e| Error::json(&p, e))
            })
            .transpose()?;
        Pi0Config::from_lerobot(&json, hf.as_ref(), &weights.shapes())
    } else {
        let cfg: Pi0Config = serde_json::from_value(json).map_err(|e| Error::json(&path, e))?;
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Loads `dir/model.safetensors` with `dir/config.json` (lerobot's or ours).
pub fn load_model(dir: &Path, device: &Device) -> Result<Pi0Model> {
    load_model_with_sizes(dir, None, device)
}

/// [`load_model`] with a lerobot config's sizes from `hf_configs` (a `make_golden.py` folder
/// keeps them beside `policy/`, not in it).
pub fn load_model_with_sizes(
    dir: &Path,
    hf_configs: Option<&Path>,
    device: &Device,
) -> Result<Pi0Model> {
    let st_path = dir.join("model.safetensors");
    let mut src = SafetensorsSource::open(&st_path, device)?;
    let cfg = read_config(dir, &src, hf_configs)?;
    let model = Pi0Model::new(&cfg, &mut src)?;
    let unused = src.unused();
    if !unused.is_empty() {
        tracing::debug!(
            "{} unused weights in {}: {:?}",
            unused.len(),
            st_path.display(),
            unused
        );
    }
    Ok(model)
}

/// Writes a checkpoint folder: `model.safetensors` ([`save_weights`]), `config.json`, and the
/// optional norm stats and tokenizer.
pub fn save(
    dir: &Path,
    model: &Pi0Model,
    norm_stats: Option<&NormStats>,
    tokenizer_json: Option<&Path>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    save_weights(&dir.join("model.safetensors"), model)?;
    let cfg_path = dir.join("config.json");
    let text = serde_json::to_string_pretty(&model.cfg).map_err(|e| Error::json(&cfg_path, e))?;
    std::fs::write(&cfg_path, text).map_err(|e| Error::io(&cfg_path, e))?;
    if let Some(ns) = norm_stats {
        ns.save(&dir.join("norm_stats.json"))?;
    }
    if let Some(tok) = tokenizer_json {
        let dst = dir.join("tokenizer.json");
        if tok != dst {
            std::fs::copy(tok, &dst).map_err(|e| Error::io(tok, e))?;
        }
    }
    Ok(())
}

/// Writes the weights in lerobot's key names, with the `model.` prefix, and
/// `paligemma.lm_head.weight` as a copy of the token embedding so lerobot's loader finds what it
/// copies from.
pub fn save_weights(path: &Path, model: &Pi0Model) -> Result<()> {
    candle_core::safetensors::save(&lerobot_tensors(model)?, path)?;
    Ok(())
}

/// The tensors [`save_weights`] writes, by their lerobot key names.
pub fn lerobot_tensors(model: &Pi0Model) -> Result<HashMap<String, Tensor>> {
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    for (k, t) in model.params()? {
        if k == format!("{}embed_tokens.weight", keys::LM) {
            tensors.insert(
                format!("{}{}", keys::MODEL_PREFIX, keys::LM_HEAD),
                t.contiguous()?,
            );
        }
        tensors.insert(format!("{}{k}", keys::MODEL_PREFIX), t.contiguous()?);
    }
    Ok(tensors)
}
