//! `VlmConfig`: the sizes of the planner VLM and what it reads. PaliGemma's shape (SigLIP tower,
//! linear projector, Gemma decoder whose language-model head is its token embedding), at the
//! paper's size or small enough to train on a CPU.

use low_level::{GemmaConfig, Pi0Config, VisionConfig};
use serde::{Deserialize, Serialize};

use super::{Result, VlmError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlmConfig {
    pub vision: VisionConfig,
    pub decoder: GemmaConfig,
    pub vocab_size: usize,
    pub image_size: usize,
    /// Cameras the planner looks at, in prefix order.
    pub cameras: Vec<String>,
    /// Token slots of the prompt (the task and the recent commands with their durations), BOS
    /// included.
    pub max_prompt_len: usize,
    /// Most tokens a generated command may have, the stop token included.
    pub max_target_len: usize,
}

impl VlmConfig {
    /// `google/paligemma-3b-pt-224`: SigLIP So400m/14 at 224 and Gemma 2B, the base VLM of π0.
    pub fn paligemma() -> VlmConfig {
        let p = Pi0Config::pi0();
        VlmConfig {
            vision: p.vision,
            decoder: p.backbone,
            vocab_size: 257216,
            image_size: 224,
            cameras: vec!["base_0_rgb".into()],
            max_prompt_len: 64,
            max_target_len: 24,
        }
    }

    /// The VLM inside a π0 of config `p`: its vision tower, projector and backbone, its image
    /// size and cameras, so that `pi0 train --init-vlm` takes the weights as they are. Prompts
    /// get room for the planner's (four commands with their durations), answers for the
    /// mixture's longest (a list of five objects).
    pub fn for_pi0(p: &Pi0Config) -> VlmConfig {
        VlmConfig {
            vision: p.vision.clone(),
            decoder: p.backbone.clone(),
            vocab_size: 0,
            image_size: p.image_size,
            cameras: p.cameras.clone(),
            max_prompt_len: 64,
            max_target_len: 20,
        }
    }

    /// About 1.5M parameters: trains on a CPU in minutes. Patches of 16 at 96 px give 36 tokens
    /// per camera, enough to tell which objects are still on the table.
    pub fn small() -> VlmConfig {
        VlmConfig {
            vision: VisionConfig {
                hidden_size: 128,
                num_layers: 3,
                num_heads: 4,
                intermediate_size: 384,
                patch_size: 16,
                layer_norm_eps: 1e-6,
            },
            decoder: GemmaConfig {
                width: 128,
                depth: 3,
                mlp_dim: 512,
                num_heads: 4,
                num_kv_heads: 1,
                head_dim: 32,
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            vocab_size: 0,
            image_size: 96,
            cameras: vec!["base_0_rgb".into(), "wrist_0_rgb".into()],
            max_prompt_len: 64,
            max_target_len: 14,
        }
    }

    /// For unit tests.
    pub fn tiny() -> VlmConfig {
        VlmConfig {
            vision: VisionConfig {
                hidden_size: 32,
                num_layers: 1,
                num_heads: 2,
                intermediate_size: 64,
                patch_size: 16,
                layer_norm_eps: 1e-6,
            },
            decoder: GemmaConfig {
                width: 48,
                depth: 2,
                mlp_dim: 96,
                num_heads: 2,
                num_kv_heads: 1,
                head_dim: 24,
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            vocab_size: 0,
            image_size: 32,
            cameras: vec!["base_0_rgb".into()],
            max_prompt_len: 64,
            max_target_len: 14,
        }
    }

    pub fn preset(name: &str) -> Result<VlmConfig> {
        match name {
            "paligemma" => Ok(Self::paligemma()),
            "small" => Ok(Self::small()),
            "tiny" => Ok(Self::tiny()),
            other => Err(VlmError::Config(format!(
                "unknown planner preset `{other}`; known presets: paligemma, small, tiny"
            ))),
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(VlmError::Config(m));
        if self.vocab_size == 0 {
            return bad("vocab_size is 0".into());
        }
        if self.cameras.is_empty() {
            return bad("the planner looks at no camera".into());
        }
        if self.vision.patch_size == 0 || self.image_size < self.vision.patch_size {
            return bad(format!(
                "image_size {} is smaller than a patch of {}",
                self.image_size, self.vision.patch_size
            ));
        }
        if self.vision.num_heads == 0
            || !self
                .vision
                .hidden_size
                .is_multiple_of(self.vision.num_heads)
        {
            return bad(format!(
                "vision width {} is not a multiple of its {} heads",
                self.vision.hidden_size, self.vision.num_heads
            ));
        }
        let d = &self.decoder;
        if d.num_kv_heads == 0
            || !d.num_heads.is_multiple_of(d.num_kv_heads)
            || !d.head_dim.is_multiple_of(2)
        {
            return bad(format!(
                "decoder heads {} / kv heads {} / head_dim {} do not fit",
                d.num_heads, d.num_kv_heads, d.head_dim
            ));
        }
        if self.max_prompt_len < 2 || self.max_target_len < 1 {
            return bad("max_prompt_len must be >= 2 and max_target_len >= 1".into());
        }
        Ok(())
    }
}
