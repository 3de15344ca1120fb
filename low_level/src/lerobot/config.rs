//! A lerobot `PI0Config` (its `config.json`, plus `hf_configs.json` or the weight shapes) as a
//! [`Pi0Config`], and its relative actions as the delta mask.

use std::collections::HashMap;

use crate::error::{Error, Result};
use crate::model::config::{
    gemma_2b, gemma_300m, GemmaConfig, Pi0Config, VisionConfig, WeightDtype,
};

/// Where a lerobot checkpoint's vision head count is given when its weights do not imply it.
pub const VISION_HEADS_FIELD: &str = "paligemma_vision_config.num_attention_heads";

struct VisionTower {
    width: usize,
    mlp: usize,
    heads: usize,
}

/// Towers whose head count their shapes name: lerobot's π0 builds PaliGemma's SigLIP So400m
/// (transformers' `PaliGemmaConfig` defaults), so a tower of its width and MLP has its 16
/// heads whatever its depth.
const KNOWN_VISION_TOWERS: [VisionTower; 1] = [VisionTower {
    width: 1152,
    mlp: 4304,
    heads: 16,
}];

impl Pi0Config {
    /// Builds the config of a lerobot `PI0Policy` folder: the scalar fields from its
    /// `config.json`, the sizes from `hf_configs.json` when given, else from the variant names
    /// corrected by the weight shapes (`shapes`, keys without the `model.` prefix); an
    /// `hf_configs.json` with only [`VISION_HEADS_FIELD`] completes what the shapes cannot show.
    pub fn from_lerobot(
        config: &serde_json::Value,
        hf_configs: Option<&serde_json::Value>,
        shapes: &HashMap<String, Vec<usize>>,
    ) -> Result<Self> {
        let mut cfg = Self::pi0();
        let f = |key: &str| config.get(key);
        let as_usize = |key: &str| -> Result<Option<usize>> {
            match f(key) {
                None | Some(serde_json::Value::Null) => Ok(None),
                Some(v) => v.as_u64().map(|x| Some(x as usize)).ok_or_else(|| {
                    Error::Config(format!("lerobot config field `{key}` must be an integer"))
                }),
            }
        };
        let as_f64 = |key: &str| -> Result<Option<f64>> {
            match f(key) {
                None | Some(serde_json::Value::Null) => Ok(None),
                Some(v) => v.as_f64().map(Some).ok_or_else(|| {
                    Error::Config(format!("lerobot config field `{key}` must be a number"))
                }),
            }
        };
        if let Some(t) = f("type").and_then(|t| t.as_str()) {
            if t != "pi0" {
                return Err(Error::Config(format!(
                    "lerobot policy type is `{t}`, only `pi0` is supported"
                )));
            }
        }
        for (key, slot) in [
            ("chunk_size", &mut cfg.chunk_size),
            ("max_state_dim", &mut cfg.max_state_dim),
            ("max_action_dim", &mut cfg.max_action_dim),
            ("num_inference_steps", &mut cfg.num_steps),
            ("tokenizer_max_length", &mut cfg.max_token_len),
        ] {
            if let Some(v) = as_usize(key)? {
                *slot = v;
            }
        }
        for (key, slot) in [
            ("min_period", &mut cfg.min_period),
            ("max_period", &mut cfg.max_period),
            ("time_sampling_beta_alpha", &mut cfg.time_beta_alpha),
            ("time_sampling_beta_beta", &mut cfg.time_beta_beta),
            ("time_sampling_scale", &mut cfg.time_scale),
            ("time_sampling_offset", &mut cfg.time_offset),
        ] {
            if let Some(v) = as_f64(key)? {
                *slot = v;
            }
        }
        if let Some(res) = f("image_resolution") {
            let dims: Vec<usize> = res
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|x| x.as_u64())
                        .map(|x| x as usize)
                        .collect()
                })
                .unwrap_or_default();
            match dims.as_slice() {
                [h, w] if h == w => cfg.image_size = *h,
                _ => {
                    return Err(Error::Config(format!(
                        "lerobot config `image_resolution` must be a square [H, W], got {res}"
                    )))
                }
            }
        }
        if let Some(d) = f("dtype").and_then(|d| d.as_str()) {
            // lerobot writes `float32` or `bfloat16`; anything else loads as f32, as before.
            cfg.dtype = d.parse().unwrap_or(WeightDtype::F32);
        }

        // Cameras, in the order lerobot stacks them: the VISUAL input features, then the empty ones.
        let mut cameras = Vec::new();
        if let Some(feats) = f("input_features").and_then(|x| x.as_object()) {
            for (name, feat) in feats {
                let ty = feat.get("type").and_then(|t| t.as_str()).unwrap_or("");
                let shape = || -> Option<usize> {
                    feat.get("shape")?
                        .as_array()?
                        .first()?
                        .as_u64()
                        .map(|x| x as usize)
                };
                if ty == "VISUAL" {
                    cameras.push(
                        name.strip_prefix("observation.images.")
                            .unwrap_or(name)
                            .to_string(),
                    );
                } else if ty == "STATE" {
                    if let Some(n) = shape() {
                        cfg.state_dim = n;
                    }
                }
            }
        }
        let empty = as_usize("empty_cameras")?.unwrap_or(0);
        if empty > crate::model::config::MAX_CAMERAS {
            return Err(Error::Config(format!(
                "`empty_cameras` is {empty}: at most {} cameras are supported",
                crate::model::config::MAX_CAMERAS
            )));
        }
        for i in 0..empty {
            cameras.push(format!("empty_camera_{i}"));
        }
        if !cameras.is_empty() {
            cfg.cameras = cameras;
        }
        if let Some(feats) = f("output_features").and_then(|x| x.as_object()) {
            if let Some(n) = feats
                .get("action")
                .and_then(|a| a.get("shape")?.as_array()?.first()?.as_u64())
            {
                cfg.action_dim = n as usize;
            }
        }

        // lerobot's relative actions (openpi's DeltaActions): every action dim an offset from
        // the state but the joints named in `relative_exclude_joints` (matched, lower-cased,
        // as equal to or inside `action_feature_names`, as lerobot's mask does).
        if f("use_relative_actions").and_then(|v| v.as_bool()) == Some(true) {
            let exclude = f("relative_exclude_joints");
            cfg.set_relative_actions(exclude, f("action_feature_names"))?;
        }

        let variant = |key: &str, default: &str| -> Result<GemmaConfig> {
            match f(key).and_then(|v| v.as_str()).unwrap_or(default) {
                "gemma_2b" => Ok(gemma_2b()),
                "gemma_300m" => Ok(gemma_300m()),
                other => Err(Error::Config(format!(
                    "lerobot config `{key}` = `{other}`: only gemma_2b and gemma_300m are known"
                ))),
            }
        };
        cfg.backbone = variant("paligemma_variant", "gemma_2b")?;
        cfg.expert = variant("action_expert_variant", "gemma_300m")?;

        match hf_configs {
            // A file with only the vision section gives what the shapes cannot show (the
            // tower's head count); the rest still comes from the weights.
            Some(hf)
                if hf.get("paligemma_text_config").is_none()
                    && hf.get("gemma_expert_config").is_none() =>
            {
                let heads = hf
                    .get("paligemma_vision_config")
                    .and_then(|v| v.get("num_attention_heads"))
                    .ok_or_else(|| {
                        Error::Config(format!(
                            "hf_configs.json has neither the text and expert sections nor \
                             `{VISION_HEADS_FIELD}`"
                        ))
                    })?;
                let heads = heads.as_u64().filter(|&h| h > 0).ok_or_else(|| {
                    Error::Config(format!(
                        "hf_configs.json `{VISION_HEADS_FIELD}` must be a positive integer, not {heads}"
                    ))
                })?;
                cfg.apply_weight_shapes(shapes, Some(heads as usize))?
            }
            Some(hf) => cfg.apply_hf_configs(hf)?,
            None => cfg.apply_weight_shapes(shapes, None)?,
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// lerobot's relative actions (openpi's DeltaActions) as the delta mask: every action dim
    /// an offset from the state but the joints `exclude` names (matched, lower-cased, as equal
    /// to or inside `names`, lerobot's `action_feature_names`; `gripper` when not given). No
    /// names, or nothing to exclude: every dim, as lerobot's mask has it.
    pub fn set_relative_actions(
        &mut self,
        exclude: Option<&serde_json::Value>,
        names: Option<&serde_json::Value>,
    ) -> Result<()> {
        let strings = |v: Option<&serde_json::Value>| -> Option<Vec<String>> {
            v?.as_array().map(|a| {
                a.iter()
                    .filter_map(|x| x.as_str().map(str::to_lowercase))
                    .filter(|t| !t.is_empty())
                    .collect()
            })
        };
        if self.action_dim > self.state_dim {
            return Err(Error::Config(format!(
                "relative actions with {} action dims but {} state dims: the actions past the \
                 state have nothing to be relative to",
                self.action_dim, self.state_dim
            )));
        }
        let exclude = strings(exclude).unwrap_or_else(|| vec!["gripper".into()]);
        let names = strings(names);
        self.delta_action_mask = (0..self.action_dim)
            .map(|i| match &names {
                Some(names) if !exclude.is_empty() => names.get(i).is_none_or(|name| {
                    !exclude
                        .iter()
                        .any(|t| t == name || name.contains(t.as_str()))
                }),
                _ => true,
            })
            .collect();
        Ok(())
    }

    fn apply_hf_configs(&mut self, hf: &serde_json::Value) -> Result<()> {
        let section = |name: &str| {
            hf.get(name)
                .ok_or_else(|| Error::Config(format!("hf_configs.json has no `{name}` section")))
        };
        let get = |sec: &serde_json::Value, sname: &str, key: &str| -> Result<usize> {
            sec.get(key)
                .and_then(|x| x.as_u64())
                .map(|x| x as usize)
                .ok_or_else(|| {
                    Error::Config(format!(
                        "hf_configs.json `{sname}.{key}` is missing or not an integer"
                    ))
                })
        };
        let getf = |sec: &serde_json::Value, key: &str, default: f64| -> f64 {
            sec.get(key).and_then(|x| x.as_f64()).unwrap_or(default)
        };
        let v = section("paligemma_vision_config")?;
        let vn = "paligemma_vision_config";
        self.vision = VisionConfig {
            hidden_size: get(v, vn, "hidden_size")?,
            num_layers: get(v, vn, "num_hidden_layers")?,
            num_heads: get(v, vn, "num_attention_heads")?,
            intermediate_size: get(v, vn, "intermediate_size")?,
            patch_size: get(v, vn, "patch_size")?,
            layer_norm_eps: getf(v, "layer_norm_eps", 1e-6),
        };
        let gemma = |sname: &str| -> Result<(GemmaConfig, usize)> {
            let s = section(sname)?;
            let theta = s
                .get("rope_parameters")
                .and_then(|r| r.get("rope_theta"))
                .and_then(|x| x.as_f64())
                .unwrap_or_else(|| getf(s, "rope_theta", 10000.0));
            let width = get(s, sname, "hidden_size")?;
            let heads = get(s, sname, "num_attention_heads")?;
            Ok((
                GemmaConfig {
                    width,
                    depth: get(s, sname, "num_hidden_layers")?,
                    mlp_dim: get(s, sname, "intermediate_size")?,
                    num_heads: heads,
                    num_kv_heads: get(s, sname, "num_key_value_heads")?,
                    head_dim: get(s, sname, "head_dim").unwrap_or(width / heads.max(1)),
                    rms_norm_eps: getf(s, "rms_norm_eps", 1e-6),
                    rope_theta: theta,
                },
                get(s, sname, "vocab_size")?,
            ))
        };
        let (backbone, vocab) = gemma("paligemma_text_config")?;
        let (expert, _) = gemma("gemma_expert_config")?;
        self.backbone = backbone;
        self.expert = expert;
        self.vocab_size = vocab;
        Ok(())
    }

    /// Reads every size the weights determine. Head counts are not visible in the shapes:
    /// lerobot's joint forward hard-codes 8 query heads, so head_dim = q_out / 8 (256 for the
    /// real checkpoints); the SigLIP tower's count is `vision_heads`, else that of the one
    /// tower lerobot builds for π0 (So400m) when the shapes are its own, else an error that
    /// asks for it: a tower of another size could have any count that divides its width, and
    /// a wrong one runs without a word but gives other actions.
    fn apply_weight_shapes(
        &mut self,
        shapes: &HashMap<String, Vec<usize>>,
        vision_heads: Option<usize>,
    ) -> Result<()> {
        let shape = |key: &str| -> Result<&Vec<usize>> {
            shapes.get(key).ok_or_else(|| {
                Error::Config(format!(
                    "cannot infer the model sizes: weight `{key}` is missing (and there is no hf_configs.json)"
                ))
            })
        };
        let count_layers = |prefix: &str| -> usize {
            let mut n = 0;
            while shapes
                .keys()
                .any(|k| k.starts_with(&format!("{prefix}{n}.")))
            {
                n += 1;
            }
            n
        };
        let v = crate::model::weights::keys::VISION;
        let pe = shape(&format!("{v}embeddings.patch_embedding.weight"))?;
        let pos = shape(&format!("{v}embeddings.position_embedding.weight"))?;
        let fc1 = shape(&format!("{v}encoder.layers.0.mlp.fc1.weight"))?;
        if pe.len() != 4 || pos.len() != 2 || fc1.len() != 2 {
            return Err(Error::Config("vision weights have unexpected ranks".into()));
        }
        let width = pe[0];
        let layers = count_layers(&format!("{v}encoder.layers."));
        let known = KNOWN_VISION_TOWERS
            .iter()
            .find(|t| (t.width, t.mlp) == (width, fc1[0]))
            .map(|t| t.heads);
        let num_heads = match vision_heads.or(known) {
            Some(h) => h,
            None => {
                return Err(Error::Config(format!(
                    "the vision tower's head count is not implied by its weights ({width} wide, \
                     MLP {}; only SigLIP So400m's 1152 wide, MLP 4304 is known, with 16 heads): \
                     set `{VISION_HEADS_FIELD}` in an hf_configs.json beside config.json, e.g. \
                     {{\"paligemma_vision_config\": {{\"num_attention_heads\": N}}}}",
                    fc1[0]
                )))
            }
        };
        if width % num_heads != 0 {
            return Err(Error::Config(format!(
                "`{VISION_HEADS_FIELD}` = {num_heads} does not divide the vision tower's width {width}"
            )));
        }
        let side = (pos[0] as f64).sqrt().round() as usize;
        if side * side != pos[0] {
            return Err(Error::Config(format!(
                "vision position embedding has {} rows, not a square number of patches",
                pos[0]
            )));
        }
        if side * pe[2] != self.image_size {
            tracing::warn!(
                "image_resolution {} differs from patches {}x{}; using the weights' {}",
                self.image_size,
                side,
                pe[2],
                side * pe[2]
            );
            self.image_size = side * pe[2];
        }
        self.vision = VisionConfig {
            hidden_size: width,
            num_layers: layers,
            num_heads,
            intermediate_size: fc1[0],
            patch_size: pe[2],
            layer_norm_eps: 1e-6,
        };
        let gemma = |prefix: &str, base: &GemmaConfig| -> Result<GemmaConfig> {
            let q = shape(&format!("{prefix}layers.0.self_attn.q_proj.weight"))?;
            let k = shape(&format!("{prefix}layers.0.self_attn.k_proj.weight"))?;
            let g = shape(&format!("{prefix}layers.0.mlp.gate_proj.weight"))?;
            if q.len() != 2 || k.len() != 2 || g.len() != 2 {
                return Err(Error::Config(format!(
                    "{prefix} weights have unexpected ranks"
                )));
            }
            let heads = 8;
            if q[0] < heads || q[0] % heads != 0 || k[0] % (q[0] / heads) != 0 {
                return Err(Error::Config(format!(
                    "{prefix}: q_proj out {} / k_proj out {} do not fit 8 query heads",
                    q[0], k[0]
                )));
            }
            let head_dim = q[0] / heads;
            Ok(GemmaConfig {
                width: q[1],
                depth: count_layers(&format!("{prefix}layers.")),
                mlp_dim: g[0],
                num_heads: heads,
                num_kv_heads: k[0] / head_dim,
                head_dim,
                ..base.clone()
            })
        };
        self.backbone = gemma(crate::model::weights::keys::LM, &self.backbone)?;
        self.expert = gemma(crate::model::weights::keys::EXPERT, &self.expert)?;
        let emb = shapes
            .get(&format!(
                "{}embed_tokens.weight",
                crate::model::weights::keys::LM
            ))
            .or_else(|| shapes.get(crate::model::weights::keys::LM_HEAD))
            .ok_or_else(|| {
                Error::Config(format!(
                    "cannot infer vocab_size: neither `{}embed_tokens.weight` nor `{}` is present",
                    crate::model::weights::keys::LM,
                    crate::model::weights::keys::LM_HEAD
                ))
            })?;
        self.vocab_size = emb[0];
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::weights::keys;

    /// The weight shapes of a lerobot π0 whose vision tower is `width` wide with MLP `mlp`
    /// (the Gemma pair as in the hub checkpoints, one layer each).
    fn shapes(width: usize, mlp: usize) -> HashMap<String, Vec<usize>> {
        let v = keys::VISION;
        let mut s = HashMap::from([
            (
                format!("{v}embeddings.patch_embedding.weight"),
                vec![width, 3, 14, 14],
            ),
            (
                format!("{v}embeddings.position_embedding.weight"),
                vec![256, width],
            ),
            (
                format!("{v}encoder.layers.0.mlp.fc1.weight"),
                vec![mlp, width],
            ),
            (
                format!("{}embed_tokens.weight", keys::LM),
                vec![257152, 2048],
            ),
        ]);
        for (prefix, w, gate) in [(keys::LM, 2048, 16384), (keys::EXPERT, 1024, 4096)] {
            s.insert(
                format!("{prefix}layers.0.self_attn.q_proj.weight"),
                vec![2048, w],
            );
            s.insert(
                format!("{prefix}layers.0.self_attn.k_proj.weight"),
                vec![256, w],
            );
            s.insert(
                format!("{prefix}layers.0.mlp.gate_proj.weight"),
                vec![gate, w],
            );
        }
        s
    }

    fn config() -> serde_json::Value {
        serde_json::json!({"type": "pi0"})
    }

    #[test]
    fn so400m_shapes_imply_16_heads() {
        let cfg = Pi0Config::from_lerobot(&config(), None, &shapes(1152, 4304)).unwrap();
        assert_eq!(cfg.vision.num_heads, 16);
        assert_eq!(cfg.vision.hidden_size, 1152);
    }

    #[test]
    fn another_tower_asks_for_its_head_count() {
        // Issue 30: a 64-wide tower with 2 heads was loaded with 1 and said nothing.
        let e = Pi0Config::from_lerobot(&config(), None, &shapes(64, 128))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("not implied by its weights (64 wide, MLP 128")
                && e.contains(VISION_HEADS_FIELD)
                && e.contains("hf_configs.json"),
            "{e}"
        );
        let hf = serde_json::json!({"paligemma_vision_config": {"num_attention_heads": 2}});
        let cfg = Pi0Config::from_lerobot(&config(), Some(&hf), &shapes(64, 128)).unwrap();
        assert_eq!(cfg.vision.num_heads, 2);
        // The given count wins over the known tower's.
        let hf = serde_json::json!({"paligemma_vision_config": {"num_attention_heads": 8}});
        let cfg = Pi0Config::from_lerobot(&config(), Some(&hf), &shapes(1152, 4304)).unwrap();
        assert_eq!(cfg.vision.num_heads, 8);
        for (heads, why) in [
            (
                serde_json::json!(3),
                "does not divide the vision tower's width 64",
            ),
            (serde_json::json!(0), "must be a positive integer"),
            (serde_json::json!("2"), "must be a positive integer"),
        ] {
            let hf = serde_json::json!({"paligemma_vision_config": {"num_attention_heads": heads}});
            let e = Pi0Config::from_lerobot(&config(), Some(&hf), &shapes(64, 128))
                .unwrap_err()
                .to_string();
            assert!(e.contains(why), "{e}");
        }
        let e = Pi0Config::from_lerobot(&config(), Some(&serde_json::json!({})), &shapes(64, 128))
            .unwrap_err()
            .to_string();
        assert!(e.contains(VISION_HEADS_FIELD), "{e}");
    }
}
