//! Planner checkpoints: the project's own (`model.safetensors` under PaliGemma's key names,
//! `vlm_config.json`, `tokenizer.json`) and a Hugging Face PaliGemma folder (`config.json` with
//! `model_type: paligemma`, one or several safetensors files, its `tokenizer.json`).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use low_level::model::weights::{SafetensorsSource, WeightSource};

use super::config::VlmConfig;
use super::model::{Vlm, LM};
use super::{Result, VlmError};

pub const CONFIG: &str = "vlm_config.json";

/// Writes `dir/{model.safetensors, vlm_config.json, tokenizer.json}`.
pub fn save(dir: &Path, model: &Vlm, tokenizer: &Path) -> Result<()> {
    let io = |p: &Path, e| VlmError::Io(p.to_path_buf(), e);
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let tensors: HashMap<String, Tensor> = model.params()?.into_iter().collect();
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors"))?;
    let cfg = dir.join(CONFIG);
    std::fs::write(
        &cfg,
        serde_json::to_string_pretty(&model.cfg).expect("config serializes"),
    )
    .map_err(|e| io(&cfg, e))?;
    let tok = dir.join("tokenizer.json");
    if tok != tokenizer {
        std::fs::copy(tokenizer, &tok).map_err(|e| io(tokenizer, e))?;
    }
    Ok(())
}

/// Several safetensors files seen as one (the hub's sharded checkpoints).
struct Shards {
    files: Vec<(SafetensorsSource, HashSet<String>)>,
}

impl WeightSource for Shards {
    fn get(&mut self, key: &str, shape: &[usize]) -> low_level::Result<Tensor> {
        let bare = key.strip_prefix("model.").unwrap_or(key);
        let i = self
            .files
            .iter()
            .position(|(_, keys)| keys.contains(bare))
            .unwrap_or(0);
        self.files[i].0.get(key, shape)
    }
}

fn open_weights(dir: &Path, dev: &Device) -> Result<(Shards, HashMap<String, Vec<usize>>)> {
    let single = dir.join("model.safetensors");
    let paths: Vec<PathBuf> = if single.exists() {
        vec![single]
    } else {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| VlmError::Io(dir.to_path_buf(), e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
            .collect();
        v.sort();
        v
    };
    if paths.is_empty() {
        return Err(VlmError::Input(format!(
            "{}: no model.safetensors (or shards) in the planner checkpoint",
            dir.display()
        )));
    }
    let mut files = Vec::new();
    let mut shapes = HashMap::new();
    for p in paths {
        let src = SafetensorsSource::open(&p, dev)?;
        let s = src.shapes();
        files.push((src, s.keys().cloned().collect()));
        shapes.extend(s);
    }
    Ok((Shards { files }, shapes))
}

/// A PaliGemma `config.json`'s sizes over the `paligemma` preset.
fn paligemma_config(json: &serde_json::Value, shapes: &HashMap<String, Vec<usize>>) -> VlmConfig {
    let mut c = VlmConfig::paligemma();
    let get =
        |v: &serde_json::Value, k: &str| v.get(k).and_then(|x| x.as_u64()).map(|x| x as usize);
    if let Some(t) = json.get("text_config") {
        let d = &mut c.decoder;
        d.width = get(t, "hidden_size").unwrap_or(d.width);
        d.mlp_dim = get(t, "intermediate_size").unwrap_or(d.mlp_dim);
        d.depth = get(t, "num_hidden_layers").unwrap_or(d.depth);
        d.num_heads = get(t, "num_attention_heads").unwrap_or(d.num_heads);
        d.num_kv_heads = get(t, "num_key_value_heads").unwrap_or(d.num_kv_heads);
        d.head_dim = get(t, "head_dim").unwrap_or(d.head_dim);
    }
    if let Some(v) = json.get("vision_config") {
        let t = &mut c.vision;
        t.hidden_size = get(v, "hidden_size").unwrap_or(t.hidden_size);
        t.intermediate_size = get(v, "intermediate_size").unwrap_or(t.intermediate_size);
        t.num_layers = get(v, "num_hidden_layers").unwrap_or(t.num_layers);
        t.num_heads = get(v, "num_attention_heads").unwrap_or(t.num_heads);
        t.patch_size = get(v, "patch_size").unwrap_or(t.patch_size);
        c.image_size = get(v, "image_size").unwrap_or(c.image_size);
    }
    // The embedding's rows are the truth about the vocabulary (the config's count may differ).
    let embed = shapes
        .iter()
        .find(|(k, _)| k.ends_with("embed_tokens.weight"))
        .map(|(_, s)| s[0]);
    c.vocab_size = embed
        .or_else(|| get(json, "vocab_size"))
        .unwrap_or(c.vocab_size);
    c
}

/// Loads a planner checkpoint folder (either layout) and the path of its tokenizer.
pub fn load(dir: &Path, dev: &Device) -> Result<(Vlm, PathBuf)> {
    let (mut src, shapes) = open_weights(dir, dev)?;
    let ours = dir.join(CONFIG);
    let cfg = if ours.exists() {
        let text = std::fs::read_to_string(&ours).map_err(|e| VlmError::Io(ours.clone(), e))?;
        serde_json::from_str(&text)
            .map_err(|e| VlmError::Config(format!("{}: {e}", ours.display())))?
    } else {
        let p = dir.join("config.json");
        let text = std::fs::read_to_string(&p).map_err(|e| VlmError::Io(p.clone(), e))?;
        let json: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| VlmError::Config(format!("{}: {e}", p.display())))?;
        if json.get("model_type").and_then(|v| v.as_str()) != Some("paligemma") {
            return Err(VlmError::Config(format!(
                "{}: neither {CONFIG} nor a PaliGemma config.json (model_type paligemma)",
                dir.display()
            )));
        }
        paligemma_config(&json, &shapes)
    };
    // Newer transformers exports nest the decoder as `model.language_model.layers…`.
    let lm = if shapes.contains_key(&format!("{LM}embed_tokens.weight")) {
        LM
    } else {
        "language_model."
    };
    let model = Vlm::new(&cfg, &mut src, lm)?;
    let tok = dir.join("tokenizer.json");
    if !tok.exists() {
        return Err(VlmError::Input(format!(
            "{}: the planner checkpoint has no tokenizer.json",
            dir.display()
        )));
    }
    Ok((model, tok))
}

/// The vision tower of the VLM folder `dir` (`model.safetensors` under PaliGemma's keys: the
/// project's checkpoints, a tower `pi0 probe-vision --save` wrote, a hub PaliGemma) over
/// `rest` for every other weight. `rest` is asked for every weight, the tower's too, so that a
/// seeded random source gives the rest the values it would give a run from scratch.
pub struct WithTower<S> {
    tower: SafetensorsSource,
    dir: PathBuf,
    keys: HashSet<String>,
    rest: S,
    /// The tower's weights taken from the folder, by key.
    pub taken: Vec<String>,
}

impl<S: WeightSource> WithTower<S> {
    pub fn open(dir: &Path, rest: S, dev: &Device) -> Result<WithTower<S>> {
        let path = dir.join("model.safetensors");
        if !path.exists() {
            return Err(VlmError::Input(format!(
                "{}: no model.safetensors to take the vision tower from",
                dir.display()
            )));
        }
        let tower = SafetensorsSource::open(&path, dev)?;
        let keys: HashSet<String> = tower
            .shapes()
            .into_keys()
            .filter(|k| k.starts_with(super::model::VISION))
            .collect();
        if keys.is_empty() {
            return Err(VlmError::Input(format!(
                "{}: no `{}…` weights",
                path.display(),
                super::model::VISION
            )));
        }
        Ok(WithTower {
            tower,
            dir: dir.to_path_buf(),
            keys,
            rest,
            taken: Vec::new(),
        })
    }

    /// Fails naming the tower weights of the folder that the model did not take (another
    /// preset's tower would leave some).
    pub fn check_all_taken(&self) -> Result<()> {
        let mut left: Vec<&String> = self
            .keys
            .iter()
            .filter(|k| !self.taken.contains(k))
            .collect();
        left.sort();
        match left.first() {
            None => Ok(()),
            Some(k) => Err(VlmError::Input(format!(
                "{}: {} tower weights the model has no place for, {k} first",
                self.dir.display(),
                left.len()
            ))),
        }
    }
}

impl<S: WeightSource> WeightSource for WithTower<S> {
    fn get(&mut self, key: &str, shape: &[usize]) -> low_level::Result<Tensor> {
        let fresh = self.rest.get(key, shape)?;
        if !self.keys.contains(key) {
            return Ok(fresh);
        }
        let t = self.tower.get(key, shape)?;
        self.taken.push(key.to_string());
        Ok(t.to_dtype(fresh.dtype())?)
    }
}
