//! `Pi0Config`: every size of the model and its presets (π0's own, and the small and tiny ones
//! these CPUs train). How a lerobot `config.json` maps onto it is `crate::lerobot::config`.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Layers a config may name for any stack (see [`Pi0Config::validate`]).
pub const MAX_LAYERS: usize = 1024;
/// Cameras a config may name, empty ones included.
pub const MAX_CAMERAS: usize = 64;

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

pub(crate) fn gemma_2b() -> GemmaConfig {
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

pub(crate) fn gemma_300m() -> GemmaConfig {
    GemmaConfig {
        width: 1024,
        mlp_dim: 4096,
        ..gemma_2b()
    }
}

pub(crate) fn so400m() -> VisionConfig {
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
    /// docs/architecture.md: 2 cameras of 96x96, patch 12, 128 image tokens).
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
        // Far above any π0 (PaliGemma 3B has 27 + 18 layers), so a corrupt or hostile config
        // fails here rather than as an allocation of what it claims.
        for (name, n, max) in [
            ("backbone.depth", b.depth, MAX_LAYERS),
            ("expert.depth", e.depth, MAX_LAYERS),
            ("vision.num_layers", v.num_layers, MAX_LAYERS),
            ("cameras", self.cameras.len(), MAX_CAMERAS),
        ] {
            if n > max {
                return err(format!("{name} is {n}: at most {max} are supported"));
            }
        }
        Ok(())
    }
}
