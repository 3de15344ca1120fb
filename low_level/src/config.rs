//! `Pi0Config`: every size of the model, its presets, and how a lerobot `config.json` (plus the
//! weight shapes, or `hf_configs.json`) maps onto it.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// SigLIP vision tower (no pooling head).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub hidden_size: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub intermediate_size: usize,
    pub patch_size: usize,
    pub layer_norm_eps: f64,
}

/// One Gemma stream (the PaliGemma language model, or the action expert).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
}

/// Storage dtype of the weights; activations stay f32 on CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum WeightDtype {
    #[default]
    F32,
    Bf16,
}

/// `f32`/`float32` or `bf16`/`bfloat16`, as command lines and lerobot's configs name them.
impl std::str::FromStr for WeightDtype {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "f32" | "float32" => Ok(WeightDtype::F32),
            "bf16" | "bfloat16" => Ok(WeightDtype::Bf16),
            other => Err(Error::Input(format!(
                "unknown weight dtype {other:?}: expected f32 or bf16"
            ))),
        }
    }
}

impl WeightDtype {
    pub fn candle(self) -> candle_core::DType {
        match self {
            WeightDtype::F32 => candle_core::DType::F32,
            WeightDtype::Bf16 => candle_core::DType::BF16,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pi0Config {
    pub vision: VisionConfig,
    pub backbone: GemmaConfig,
    pub expert: GemmaConfig,
    pub vocab_size: usize,
    /// Square model input size in pixels.
    pub image_size: usize,
    /// Camera names, in prefix order.
    pub cameras: Vec<String>,
    /// H, the number of actions per chunk.
    pub chunk_size: usize,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    /// The robot's real state and action dims (<= the max dims); outputs are cut to `action_dim`.
    pub state_dim: usize,
    pub action_dim: usize,
    pub max_token_len: usize,
    pub num_steps: usize,
    pub min_period: f64,
    pub max_period: f64,
    pub time_beta_alpha: f64,
    pub time_beta_beta: f64,
    pub time_scale: f64,
    pub time_offset: f64,
    #[serde(default)]
    pub dtype: WeightDtype,
    /// openpi's `DeltaActions`: the action dims (from the first) the model predicts relative to
    /// the state at the chunk's first frame, with the state added back on output. Joint positions
    /// are learned as offsets this way; the gripper stays absolute. Empty: absolute actions (as
    /// lerobot's PI0).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub delta_action_mask: Vec<bool>,
}

fn gemma_2b() -> GemmaConfig {
    GemmaConfig {
        width: 2048,
        depth: 18,
        mlp_dim: 16384,
        num_heads: 8,
        num_kv_heads: 1,
        head_dim: 256,
        rms_norm_eps: 1e-6,
        rope_theta: 10000.0,
    }
}

fn gemma_300m() -> GemmaConfig {
    GemmaConfig {
        width: 1024,
        mlp_dim: 4096,
        ..gemma_2b()
    }
}

fn so400m() -> VisionConfig {
    VisionConfig {
        hidden_size: 1152,
        num_layers: 27,
        num_heads: 16,
        intermediate_size: 4304,
        patch_size: 14,
        layer_norm_eps: 1e-6,
    }
}

impl Pi0Config {
    /// The paper's 3.3B model: SigLIP So400m/14 + Gemma 2B + Gemma 300M expert, openpi's three cameras.
    pub fn pi0() -> Self {
        Pi0Config {
            vision: so400m(),
            backbone: gemma_2b(),
            expert: gemma_300m(),
            vocab_size: 257152,
            image_size: 224,
            cameras: ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
                .map(String::from)
                .to_vec(),
            chunk_size: 50,
            max_state_dim: 32,
            max_action_dim: 32,
            state_dim: 32,
            action_dim: 32,
            max_token_len: 48,
            num_steps: 10,
            min_period: 4e-3,
            max_period: 4.0,
            time_beta_alpha: 1.5,
            time_beta_beta: 1.0,
            time_scale: 0.999,
            time_offset: 0.001,
            dtype: WeightDtype::F32,
            delta_action_mask: Vec::new(),
        }
    }

    /// A ~6M-parameter model that trains on CPU (the same sizes as the lerobot comparison run in
    /// DESIGN.md: 2 cameras of 96x96, patch 12, 128 image tokens).
    pub fn small() -> Self {
        Pi0Config {
            vision: VisionConfig {
                hidden_size: 128,
                num_layers: 4,
                num_heads: 4,
                intermediate_size: 512,
                patch_size: 12,
                layer_norm_eps: 1e-6,
            },
            backbone: GemmaConfig {
                width: 256,
                depth: 4,
                mlp_dim: 1024,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 32,
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            expert: GemmaConfig {
                width: 128,
                depth: 4,
                mlp_dim: 512,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 32,
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            vocab_size: 1000,
            image_size: 96,
            cameras: ["base_0_rgb", "left_wrist_0_rgb"]
                .map(String::from)
                .to_vec(),
            max_token_len: 16,
            ..Self::pi0()
        }
    }

    /// A model of a few hundred thousand parameters for unit tests.
    pub fn tiny() -> Self {
        Pi0Config {
            vision: VisionConfig {
                hidden_size: 32,
                num_layers: 2,
                num_heads: 2,
                intermediate_size: 64,
                patch_size: 8,
                layer_norm_eps: 1e-6,
            },
            backbone: GemmaConfig {
                width: 64,
                depth: 2,
                mlp_dim: 128,
                num_heads: 4,
                num_kv_heads: 1,
                head_dim: 16,
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            expert: GemmaConfig {
                width: 32,
                depth: 2,
                mlp_dim: 64,
                num_heads: 4,
                num_kv_heads: 1,
                head_dim: 16,
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            vocab_size: 300,
            image_size: 32,
            cameras: ["base_0_rgb", "left_wrist_0_rgb"]
                .map(String::from)
                .to_vec(),
            chunk_size: 8,
            max_state_dim: 32,
            max_action_dim: 32,
            state_dim: 6,
            action_dim: 6,
            max_token_len: 8,
            num_steps: 4,
            ..Self::pi0()
        }
    }

    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "pi0" => Ok(Self::pi0()),
            "small" => Ok(Self::small()),
            "tiny" => Ok(Self::tiny()),
            other => Err(Error::Config(format!(
                "unknown preset `{other}`; known presets: pi0, small, tiny"
            ))),
        }
    }

    /// openpi's `make_bool_mask(n, -k)`: the first `n` action dims as deltas, the rest absolute.
    pub fn delta_mask_first(&self, n: usize) -> Vec<bool> {
        (0..self.action_dim.min(self.state_dim))
            .map(|d| d < n)
            .collect()
    }

    pub fn image_tokens_per_camera(&self) -> usize {
        let side = self.image_size / self.vision.patch_size;
        side * side
    }

    pub fn prefix_len(&self) -> usize {
        self.cameras.len() * self.image_tokens_per_camera() + self.max_token_len
    }

    pub fn suffix_len(&self) -> usize {
        1 + self.chunk_size
    }

    /// Checks every constraint the forward pass relies on, so a bad config fails at load time
    /// with the field named instead of as a shape error deep in a matmul.
    pub fn validate(&self) -> Result<()> {
        let err = |m: String| Err(Error::Config(m));
        let (b, e, v) = (&self.backbone, &self.expert, &self.vision);
        if b.depth != e.depth {
            return err(format!(
                "backbone.depth ({}) and expert.depth ({}) must match: the streams share attention layer by layer",
                b.depth, e.depth
            ));
        }
        if (b.num_heads, b.num_kv_heads, b.head_dim) != (e.num_heads, e.num_kv_heads, e.head_dim) {
            return err(format!(
                "backbone and expert must share num_heads/num_kv_heads/head_dim (got {}/{}/{} and {}/{}/{}): their q/k/v are concatenated",
                b.num_heads, b.num_kv_heads, b.head_dim, e.num_heads, e.num_kv_heads, e.head_dim
            ));
        }
        if b.num_kv_heads == 0 || b.num_heads % b.num_kv_heads != 0 {
            return err(format!(
                "num_heads ({}) must be a multiple of num_kv_heads ({})",
                b.num_heads, b.num_kv_heads
            ));
        }
        if b.head_dim % 2 != 0 {
            return err(format!("head_dim ({}) must be even for RoPE", b.head_dim));
        }
        if v.num_heads == 0 || v.hidden_size % v.num_heads != 0 {
            return err(format!(
                "vision.hidden_size ({}) must be a multiple of vision.num_heads ({})",
                v.hidden_size, v.num_heads
            ));
        }
        if v.patch_size == 0 || self.image_size < v.patch_size {
            return err(format!(
                "image_size ({}) must be at least vision.patch_size ({})",
                self.image_size, v.patch_size
            ));
        }
        if e.width % 2 != 0 {
            return err(format!(
                "expert.width ({}) must be even (sin/cos time embedding)",
                e.width
            ));
        }
        if self.state_dim > self.max_state_dim || self.action_dim > self.max_action_dim {
            return err(format!(
                "state_dim/action_dim ({}/{}) exceed max_state_dim/max_action_dim ({}/{})",
                self.state_dim, self.action_dim, self.max_state_dim, self.max_action_dim
            ));
        }
        if self.delta_action_mask.len() > self.action_dim.min(self.state_dim) {
            return err(format!(
                "delta_action_mask has {} entries; it covers action dims that have a state dim (at most {})",
                self.delta_action_mask.len(),
                self.action_dim.min(self.state_dim)
            ));
        }
        for (name, n) in [
            ("cameras", self.cameras.len()),
            ("chunk_size", self.chunk_size),
            ("num_steps", self.num_steps),
            ("max_token_len", self.max_token_len),
            ("vocab_size", self.vocab_size),
        ] {
            if n == 0 {
                return err(format!("{name} must be at least 1"));
            }
        }
        Ok(())
    }

    /// Builds the config of a lerobot `PI0Policy` folder: the scalar fields from its
    /// `config.json`, the sizes from `hf_configs.json` when given, else from the variant names
    /// corrected by the weight shapes (`shapes`, keys without the `model.` prefix).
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
        for i in 0..as_usize("empty_cameras")?.unwrap_or(0) {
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
            Some(hf) => cfg.apply_hf_configs(hf)?,
            None => cfg.apply_weight_shapes(shapes)?,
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
    /// real checkpoints); the SigLIP head count keeps So400m's head_dim of 72 when it divides.
    fn apply_weight_shapes(&mut self, shapes: &HashMap<String, Vec<usize>>) -> Result<()> {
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
        let v = crate::checkpoint::keys::VISION;
        let pe = shape(&format!("{v}embeddings.patch_embedding.weight"))?;
        let pos = shape(&format!("{v}embeddings.position_embedding.weight"))?;
        let fc1 = shape(&format!("{v}encoder.layers.0.mlp.fc1.weight"))?;
        if pe.len() != 4 || pos.len() != 2 || fc1.len() != 2 {
            return Err(Error::Config("vision weights have unexpected ranks".into()));
        }
        let width = pe[0];
        let head_dim = if width % 72 == 0 {
            72
        } else if width % 64 == 0 {
            64
        } else {
            width
        };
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
            num_layers: count_layers(&format!("{v}encoder.layers.")),
            num_heads: width / head_dim,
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
        self.backbone = gemma(crate::checkpoint::keys::LM, &self.backbone)?;
        self.expert = gemma(crate::checkpoint::keys::EXPERT, &self.expert)?;
        let emb = shapes
            .get(&format!(
                "{}embed_tokens.weight",
                crate::checkpoint::keys::LM
            ))
            .or_else(|| shapes.get(crate::checkpoint::keys::LM_HEAD))
            .ok_or_else(|| {
                Error::Config(format!(
                    "cannot infer vocab_size: neither `{}embed_tokens.weight` nor `{}` is present",
                    crate::checkpoint::keys::LM,
                    crate::checkpoint::keys::LM_HEAD
                ))
            })?;
        self.vocab_size = emb[0];
        Ok(())
    }
}
