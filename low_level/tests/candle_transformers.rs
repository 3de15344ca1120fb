//! An independent second reference beside lerobot's golden tensors: candle-transformers'
//! SigLIP vision model and Gemma decoder, run on the same weights as our vision tower and
//! backbone (the golden fixture's tiny π0), give the same hidden states.
//!
//! Ours are written on differentiable ops so that π0 trains (candle_nn's fused LayerNorm,
//! RMSNorm, softmax and RoPE have no backward); candle-transformers' modules use those fused
//! ops, so they serve as the inference-only check here, not as our blocks.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Activation, VarBuilder};
use candle_transformers::models::{gemma, siglip};
use low_level::model::gemma::{forward_shared, Want};
use low_level::model::nn::{Mode, Rope, MASK_VALUE};
use low_level::model::weights::keys;
use low_level::Pi0Model;

fn golden() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/pi0_reference"
    ))
}

fn model() -> Pi0Model {
    let dir = golden();
    low_level::lerobot::checkpoint::load_model_with_sizes(
        &dir.join("policy"),
        Some(&dir.join("hf_configs.json")),
        &Device::Cpu,
    )
    .unwrap()
}

/// The fixture's tensors whose key starts with `prefix`, renamed `rename(rest)`.
fn weights(prefix: &str, rename: impl Fn(&str) -> String) -> HashMap<String, Tensor> {
    let all =
        candle_core::safetensors::load(golden().join("policy/model.safetensors"), &Device::Cpu)
            .unwrap();
    all.into_iter()
        .filter_map(|(k, t)| {
            let rest = k.strip_prefix(keys::MODEL_PREFIX)?.strip_prefix(prefix)?;
            Some((rename(rest), t))
        })
        .collect()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    low_level::compare::max_abs_diff("parity", a, b).unwrap()
}

#[test]
fn our_siglip_tower_matches_candle_transformers() {
    let m = model();
    let v = &m.cfg.vision;
    let cfg = siglip::VisionConfig {
        hidden_size: v.hidden_size,
        intermediate_size: v.intermediate_size,
        num_hidden_layers: v.num_layers,
        num_attention_heads: v.num_heads,
        num_channels: 3,
        image_size: m.cfg.image_size,
        patch_size: v.patch_size,
        hidden_act: Activation::GeluPytorchTanh,
        layer_norm_eps: v.layer_norm_eps,
    };
    let vb = VarBuilder::from_tensors(
        weights(keys::VISION, str::to_string),
        DType::F32,
        &Device::Cpu,
    );
    let theirs = siglip::VisionModel::new(&cfg, false, vb).unwrap();
    let s = m.cfg.image_size;
    let images = Tensor::randn(0f32, 0.5, (2, 3, s, s), &Device::Cpu)
        .unwrap()
        .clamp(-1f32, 1f32)
        .unwrap();
    let want = theirs.forward(&images).unwrap();
    for mode in [Mode::Infer, Mode::Train] {
        let got = m.vision.encode(&images, mode).unwrap();
        let d = max_diff(&got, &want);
        eprintln!("siglip ({mode:?}) max|diff| = {d:.3e}");
        assert!(d < 1e-4, "{mode:?}: {d}");
    }
}

#[test]
fn our_gemma_stack_matches_candle_transformers() {
    let m = model();
    let c = &m.cfg.backbone;
    let cfg = gemma::Config {
        attention_bias: false,
        head_dim: c.head_dim,
        hidden_act: Some(Activation::GeluPytorchTanh),
        hidden_activation: None,
        hidden_size: c.width,
        intermediate_size: c.mlp_dim,
        num_attention_heads: c.num_heads,
        num_hidden_layers: c.depth,
        num_key_value_heads: c.num_kv_heads,
        rms_norm_eps: c.rms_norm_eps,
        rope_theta: c.rope_theta,
        vocab_size: m.cfg.vocab_size,
        max_position_embeddings: 8192,
    };
    // candle-transformers reads `model.{embed_tokens,layers,norm}`; lerobot nests them under
    // the language model's prefix.
    let vb = VarBuilder::from_tensors(
        weights(keys::LM, |rest| format!("model.{rest}")),
        DType::F32,
        &Device::Cpu,
    );
    let mut theirs = gemma::Model::new(false, &cfg, vb).unwrap();
    let (b, l) = (2, 7);
    let x = Tensor::randn(0f32, 1.0, (b, l, c.width), &Device::Cpu).unwrap();
    // A causal mask: theirs takes -inf, ours lerobot's finite MASK_VALUE; both give 0 weight.
    let causal = |masked: f32| -> Tensor {
        let v: Vec<f32> = (0..l * l)
            .map(|i| if i % l > i / l { masked } else { 0.0 })
            .collect();
        Tensor::from_vec(v, (1, 1, l, l), &Device::Cpu)
            .unwrap()
            .broadcast_as((b, 1, l, l))
            .unwrap()
            .contiguous()
            .unwrap()
    };
    let hidden = theirs
        .forward_embeds_without_projection(&x, Some(&causal(f32::NEG_INFINITY)), 0)
        .unwrap();
    // Their final norm is applied by the LM head's path only: Gemma's RMSNorm, (1 + w).
    let norm = &m.lm.norm;
    let ms = hidden.sqr().unwrap().mean_keepdim(2).unwrap();
    let want = hidden
        .broadcast_div(&(ms + c.rms_norm_eps).unwrap().sqrt().unwrap())
        .unwrap()
        .broadcast_mul(&(norm + 1.0).unwrap())
        .unwrap();

    let scaled = (x * (c.width as f64).sqrt()).unwrap();
    let positions: Vec<Vec<i64>> = vec![(0..l as i64).collect(); b];
    let rope = Rope::new(
        &positions,
        c.head_dim,
        c.rope_theta,
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    for mode in [Mode::Infer, Mode::Train] {
        let (out, _) = forward_shared(
            &[&m.lm],
            std::slice::from_ref(&scaled),
            None,
            &causal(MASK_VALUE),
            &rope,
            mode,
            Want::OUTPUTS,
        )
        .unwrap();
        let d = max_diff(&out[0], &want);
        eprintln!("gemma ({mode:?}) max|diff| = {d:.3e}");
        assert!(d < 1e-4, "{mode:?}: {d}");
    }
}
