//! A policy as a lerobot `PI0Policy` folder (`pi0 export lerobot`, through
//! `Policy::export_lerobot`): what `PI0Policy.from_pretrained` and
//! `PolicyProcessorPipeline.from_pretrained` of lerobot 0.6.1 read.
//!
//! - `config.json`: lerobot's `PI0Config`, with its `type`, every field lerobot writes, the
//!   cameras as `observation.images.*` features in prefix order, and the delta actions as
//!   lerobot's relative actions;
//! - `model.safetensors`: the weights under lerobot's key names (as the project's own folders);
//! - `policy_preprocessor.json` / `policy_postprocessor.json` and their normalizer state: the
//!   steps lerobot's `make_pi0_pre_post_processors` builds, in its order;
//! - `tokenizer.json` with a `tokenizer_config.json`, so `AutoTokenizer` loads it from the folder;
//! - `hf_configs.json` when the sizes are not the ones lerobot builds. lerobot's π0 has only its
//!   `gemma_2b` / `gemma_300m` / SigLIP So400m variants, so such a folder loads in lerobot only
//!   with those sizes injected (`tools/check_lerobot_export.py` shows how); this project's loader
//!   reads them from the file.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::error::{Error, Result};
use crate::lerobot::checkpoint;
use crate::lerobot::processor::LEROBOT_PREPROCESSOR;
use crate::model::config::{gemma_2b, gemma_300m, so400m, GemmaConfig, Pi0Config, WeightDtype};
use crate::model::weights::keys;
use crate::model::Pi0Model;
use crate::transforms::normalize::{NormMode, NormStats, Stats};
use crate::transforms::tokenize::PALIGEMMA_VOCAB;

/// The file a lerobot `PI0Policy` folder keeps its output processor pipeline in.
pub const LEROBOT_POSTPROCESSOR: &str = "policy_postprocessor.json";
/// The action expert's unused output head in lerobot's model (without the `model.` prefix).
const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";
/// The tokenizer lerobot's π0 names (from the hub), for a policy without a tokenizer file.
pub const PALIGEMMA_TOKENIZER_NAME: &str = "google/paligemma-3b-pt-224";

/// What [`export`] wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    pub dir: PathBuf,
    /// Whether the sizes are lerobot's own π0 (PaliGemma 2B, Gemma 300M, So400m, PaliGemma's
    /// vocabulary), which stock lerobot builds from `config.json` alone.
    pub lerobot_sizes: bool,
    /// The tokenizer the preprocessor's tokenizer step names.
    pub tokenizer_name: String,
    pub files: Vec<String>,
    /// What lerobot will not do with the folder.
    pub warnings: Vec<String>,
}

/// What a policy is made of, as [`export`] writes it.
pub struct Parts<'a> {
    pub model: &'a Pi0Model,
    /// The stats with the state's and the actions' modes.
    pub norm: Option<(&'a NormStats, NormMode, NormMode)>,
    pub tokenizer_json: Option<&'a Path>,
}

/// Writes a policy into `out` as a lerobot `PI0Policy` folder. `action_names` are the robot's
/// action features (lerobot's `action_feature_names`); with a delta-action mask they say which
/// joints stay absolute, so they are required then, one per action dim, and the joints the mask
/// keeps absolute must be the ones whose names contain "gripper" (lerobot's default exclusion).
pub fn export(policy: Parts<'_>, out: &Path, action_names: Option<&[String]>) -> Result<Exported> {
    let cfg = &policy.model.cfg;
    let warnings = lerobot_limits(cfg)?;
    let relative = relative_actions(cfg, action_names)?;
    let (state_mode, action_mode) = match policy.norm {
        Some((_, state, actions)) => (
            lerobot_mode(state, "state")?,
            lerobot_mode(actions, "actions")?,
        ),
        None => ("IDENTITY", "IDENTITY"),
    };
    // Into an empty folder only: files of an earlier export (an `hf_configs.json`, a normalizer
    // state) would otherwise outlive it and be read with this one.
    if let Ok(mut entries) = std::fs::read_dir(out) {
        if entries.next().is_some() {
            return Err(Error::Input(format!(
                "{} is not empty: export into a new or empty folder",
                out.display()
            )));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut files = Vec::new();
    let write_json = |files: &mut Vec<String>, name: &str, value: &Value| -> Result<()> {
        let path = out.join(name);
        let text = serde_json::to_string_pretty(value).map_err(|e| Error::json(&path, e))?;
        std::fs::write(&path, text).map_err(|e| Error::io(&path, e))?;
        files.push(name.to_string());
        Ok(())
    };

    let lerobot_sizes = has_lerobot_sizes(cfg);
    // The tokenizer step loads the folder's own copy of the policy's tokenizer (offline, and
    // right for a vocabulary of the project's own); lerobot's hub name only when there is none.
    // transformers takes a folder by its path, so the step names it absolutely; a folder moved
    // later loads with `preprocessor_overrides={"tokenizer_processor": {"tokenizer_name": DIR}}`.
    let tokenizer_name = match policy.tokenizer_json {
        Some(_) => {
            let abs = std::fs::canonicalize(out).map_err(|e| Error::io(out, e))?;
            abs.to_string_lossy().into_owned()
        }
        None => PALIGEMMA_TOKENIZER_NAME.to_string(),
    };
    write_json(
        &mut files,
        "config.json",
        &config_json(cfg, state_mode, action_mode, &relative),
    )?;
    if !lerobot_sizes {
        write_json(&mut files, "hf_configs.json", &hf_configs(cfg))?;
    }
    let features = features_json(cfg);
    let norm_step = |registry: &str, file: Option<&str>| {
        let mut step = json!({
            "registry_name": registry,
            "config": {
                "eps": 1e-8,
                "features": features,
                "norm_map": {"VISUAL": "IDENTITY", "STATE": state_mode, "ACTION": action_mode},
            },
        });
        if let Some(f) = file {
            step["state_file"] = json!(f);
        }
        step
    };
    let device = json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}});
    // The normalizer is step 6 of the preprocessor and the unnormalizer step 0 of the
    // postprocessor; lerobot names their state files after their positions.
    let pre_state = "policy_preprocessor_step_6_normalizer_processor.safetensors";
    let post_state = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
    let stats = policy.norm.map(|(ns, _, _)| ns);
    if let Some(ns) = stats {
        let tensors = normalizer_state(ns, cfg)?;
        for name in [pre_state, post_state] {
            let path = out.join(name);
            candle_core::safetensors::save(&tensors, &path)?;
            files.push(name.to_string());
        }
    }
    write_json(
        &mut files,
        LEROBOT_PREPROCESSOR,
        &json!({
            "name": "policy_preprocessor",
            "steps": [
                {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
                {"registry_name": "to_batch_processor", "config": {}},
                {"registry_name": "pi0_new_line_processor", "config": {}},
                {"registry_name": "tokenizer_processor", "config": {
                    "max_length": cfg.max_token_len,
                    "task_key": "task",
                    "padding_side": "right",
                    "padding": "max_length",
                    "truncation": true,
                    "tokenizer_name": tokenizer_name,
                }},
                device,
                {"registry_name": "relative_actions_processor", "config": {
                    "enabled": relative.enabled,
                    "exclude_joints": ["gripper"],
                    "action_names": relative.names,
                }},
                norm_step("normalizer_processor", stats.map(|_| pre_state)),
            ],
        }),
    )?;
    write_json(
        &mut files,
        LEROBOT_POSTPROCESSOR,
        &json!({
            "name": "policy_postprocessor",
            "steps": [
                norm_step("unnormalizer_processor", stats.map(|_| post_state)),
                {"registry_name": "absolute_actions_processor", "config": {"enabled": relative.enabled}},
                device,
            ],
        }),
    )?;

    save_weights(&out.join("model.safetensors"), policy.model)?;
    files.push("model.safetensors".into());
    if let Some(tok) = policy.tokenizer_json {
        let dst = out.join("tokenizer.json");
        if tok != dst {
            std::fs::copy(tok, &dst).map_err(|e| Error::io(tok, e))?;
        }
        files.push("tokenizer.json".into());
        write_json(
            &mut files,
            "tokenizer_config.json",
            &tokenizer_config(tok, cfg)?,
        )?;
    }
    Ok(Exported {
        dir: out.to_path_buf(),
        lerobot_sizes,
        tokenizer_name,
        files,
        warnings,
    })
}

/// The weights as [`checkpoint::save_weights`] writes them, and the action expert's
/// `lm_head.weight`: lerobot's model has one (never used, as the expert's outputs are projected
/// to actions) and loads strictly, so a folder without it loads no weights at all. Zeros.
fn save_weights(path: &Path, model: &Pi0Model) -> Result<()> {
    let mut tensors = checkpoint::lerobot_tensors(model)?;
    let cfg = &model.cfg;
    let dtype = cfg.dtype.candle();
    let head = candle_core::Tensor::zeros(
        (cfg.vocab_size, cfg.expert.width),
        dtype,
        &candle_core::Device::Cpu,
    )?;
    tensors.insert(format!("{}{}", keys::MODEL_PREFIX, EXPERT_LM_HEAD), head);
    candle_core::safetensors::save(&tensors, path)?;
    Ok(())
}

/// What lerobot cannot run at all is refused; what it runs only in part is a warning. Its
/// joint prefix+suffix training forward reshapes attention to 8 query heads
/// (`modeling_pi0.py:124`); inference goes through transformers' own attention and the kv cache,
/// which the two experts share, so they must agree on kv heads and head_dim.
fn lerobot_limits(cfg: &Pi0Config) -> Result<Vec<String>> {
    let (b, e) = (&cfg.backbone, &cfg.expert);
    if (b.num_kv_heads, b.head_dim) != (e.num_kv_heads, e.head_dim) {
        return Err(Error::Config(format!(
            "lerobot's π0 needs the backbone and expert to share kv heads and head_dim; this model \
             has {}/{} and {}/{}",
            b.num_kv_heads, b.head_dim, e.num_kv_heads, e.head_dim
        )));
    }
    if !cfg.image_size.is_multiple_of(cfg.vision.patch_size) {
        return Err(Error::Config(format!(
            "image size {} is not a multiple of the patch size {}",
            cfg.image_size, cfg.vision.patch_size
        )));
    }
    let mut warnings = Vec::new();
    if b.num_heads != 8 || e.num_heads != 8 {
        warnings.push(format!(
            "this model has {} (backbone) and {} (expert) query heads; lerobot's training forward \
             assumes 8 (modeling_pi0.py:124), so the folder runs in lerobot but must not be \
             fine-tuned there",
            b.num_heads, e.num_heads
        ));
    }
    Ok(warnings)
}

fn has_lerobot_sizes(cfg: &Pi0Config) -> bool {
    cfg.vision == so400m()
        && cfg.backbone == gemma_2b()
        && cfg.expert == gemma_300m()
        && cfg.vocab_size == PALIGEMMA_VOCAB
}

/// lerobot's relative actions for the model's delta mask.
struct Relative {
    enabled: bool,
    names: Value,
}

fn relative_actions(cfg: &Pi0Config, names: Option<&[String]>) -> Result<Relative> {
    let mask = &cfg.delta_action_mask;
    if mask.is_empty() {
        return Ok(Relative {
            enabled: false,
            names: names.map_or(Value::Null, |n| json!(n)),
        });
    }
    let names = names.ok_or_else(|| {
        Error::Config(
            "this model predicts some actions relative to the state; lerobot says which by the \
             action features' names, so they must be given"
                .into(),
        )
    })?;
    if names.len() != cfg.action_dim {
        return Err(Error::Config(format!(
            "{} action names for {} action dims",
            names.len(),
            cfg.action_dim
        )));
    }
    // lerobot's mask: relative unless the name contains an excluded joint ("gripper").
    for (i, name) in names.iter().enumerate() {
        let lerobot_relative = !name.to_lowercase().contains("gripper");
        let ours = mask.get(i).copied().unwrap_or(false);
        if lerobot_relative != ours {
            return Err(Error::Config(format!(
                "action {i} (`{name}`) is {} here but lerobot's relative actions, which exclude \
                 the joints named like `gripper`, would make it {}",
                if ours { "relative" } else { "absolute" },
                if lerobot_relative {
                    "relative"
                } else {
                    "absolute"
                },
            )));
        }
    }
    Ok(Relative {
        enabled: true,
        names: json!(names),
    })
}

fn lerobot_mode(mode: NormMode, what: &str) -> Result<&'static str> {
    match mode {
        NormMode::MeanStd => Ok("MEAN_STD"),
        NormMode::MinMax => Ok("MIN_MAX"),
        NormMode::LerobotQuantiles => Ok("QUANTILES"),
        NormMode::Identity => Ok("IDENTITY"),
        NormMode::Quantile => Err(Error::Config(format!(
            "the {what} are normalized with openpi's quantile rule (q99 - q01 + 1e-6), which \
             lerobot has no mode for"
        ))),
    }
}

fn features_json(cfg: &Pi0Config) -> Value {
    let s = cfg.image_size;
    let mut f = serde_json::Map::new();
    for cam in &cfg.cameras {
        f.insert(
            format!("observation.images.{cam}"),
            json!({"type": "VISUAL", "shape": [3, s, s]}),
        );
    }
    f.insert(
        "observation.state".into(),
        json!({"type": "STATE", "shape": [cfg.state_dim]}),
    );
    f.insert(
        "action".into(),
        json!({"type": "ACTION", "shape": [cfg.action_dim]}),
    );
    Value::Object(f)
}

/// lerobot 0.6.1's `PI0Config` as `save_pretrained` writes it; the training fields keep
/// lerobot's defaults.
fn config_json(cfg: &Pi0Config, state_mode: &str, action_mode: &str, rel: &Relative) -> Value {
    let features = features_json(cfg);
    let inputs: serde_json::Map<String, Value> = features
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(k, _)| k.as_str() != "action")
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let dtype = match cfg.dtype {
        WeightDtype::F32 => "float32",
        WeightDtype::Bf16 => "bfloat16",
    };
    // Two halves: one json! of all of it passes the macro's recursion limit.
    let mut config = json!({
        "type": "pi0",
        "n_obs_steps": 1,
        "input_features": inputs,
        "output_features": {"action": features["action"]},
        "device": "cpu",
        "use_amp": false,
        "use_peft": false,
        "push_to_hub": false,
        "repo_id": null,
        "private": null,
        "tags": null,
        "license": null,
        "pretrained_path": null,
        "pretrained_revision": null,
        "paligemma_variant": "gemma_2b",
        "action_expert_variant": "gemma_300m",
        "dtype": dtype,
        "chunk_size": cfg.chunk_size,
        "n_action_steps": cfg.chunk_size,
        "max_state_dim": cfg.max_state_dim,
        "max_action_dim": cfg.max_action_dim,
        "num_inference_steps": cfg.num_steps,
        "time_sampling_beta_alpha": cfg.time_beta_alpha,
        "time_sampling_beta_beta": cfg.time_beta_beta,
        "time_sampling_scale": cfg.time_scale,
        "time_sampling_offset": cfg.time_offset,
        "min_period": cfg.min_period,
        "max_period": cfg.max_period,
    });
    let rest = json!({
        "use_relative_actions": rel.enabled,
        "relative_exclude_joints": ["gripper"],
        "action_feature_names": rel.names,
        "rtc_config": null,
        "image_resolution": [cfg.image_size, cfg.image_size],
        "empty_cameras": 0,
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": state_mode, "ACTION": action_mode},
        "gradient_checkpointing": false,
        "compile_model": false,
        "compile_mode": "max-autotune",
        "freeze_vision_encoder": false,
        "train_expert_only": false,
        "optimizer_lr": 2.5e-05,
        "optimizer_betas": [0.9, 0.95],
        "optimizer_eps": 1e-08,
        "optimizer_weight_decay": 0.01,
        "optimizer_grad_clip_norm": 1.0,
        "scheduler_warmup_steps": 1000,
        "scheduler_decay_steps": 30000,
        "scheduler_decay_lr": 2.5e-06,
        "tokenizer_max_length": cfg.max_token_len,
    });
    if let (Some(c), Value::Object(r)) = (config.as_object_mut(), rest) {
        c.extend(r);
    }
    config
}

/// The three transformers configs (the sections `Pi0Config::from_lerobot` reads, named as
/// transformers names them) for sizes lerobot does not build from its variant names.
fn hf_configs(cfg: &Pi0Config) -> Value {
    let gemma = |g: &GemmaConfig| {
        json!({
            "model_type": "gemma",
            "hidden_size": g.width,
            "num_hidden_layers": g.depth,
            "intermediate_size": g.mlp_dim,
            "num_attention_heads": g.num_heads,
            "num_key_value_heads": g.num_kv_heads,
            "head_dim": g.head_dim,
            "rms_norm_eps": g.rms_norm_eps,
            "rope_theta": g.rope_theta,
            "vocab_size": cfg.vocab_size,
            "hidden_activation": "gelu_pytorch_tanh",
        })
    };
    let v = &cfg.vision;
    let patches = (cfg.image_size / v.patch_size).pow(2);
    let mut text = gemma(&cfg.backbone);
    text["num_image_tokens"] = json!(patches);
    json!({
        "paligemma_vision_config": {
            "model_type": "siglip_vision_model",
            "hidden_size": v.hidden_size,
            "num_hidden_layers": v.num_layers,
            "num_attention_heads": v.num_heads,
            "intermediate_size": v.intermediate_size,
            "patch_size": v.patch_size,
            "image_size": cfg.image_size,
            "layer_norm_eps": v.layer_norm_eps,
            "projection_dim": cfg.backbone.width,
            "hidden_act": "gelu_pytorch_tanh",
            "vision_use_head": false,
        },
        "paligemma_text_config": text,
        "gemma_expert_config": gemma(&cfg.expert),
    })
}

/// The normalizer's state as lerobot keeps it: `{feature}.{stat}` tensors of the feature's own
/// length.
fn normalizer_state(
    ns: &NormStats,
    cfg: &Pi0Config,
) -> Result<std::collections::HashMap<String, candle_core::Tensor>> {
    let mut out = std::collections::HashMap::new();
    let mut put = |feature: &str, s: &Stats, n: usize| -> Result<()> {
        let stats: [(&str, Option<&Vec<f32>>); 6] = [
            ("mean", Some(&s.mean)),
            ("std", Some(&s.std)),
            ("min", s.min.as_ref()),
            ("max", s.max.as_ref()),
            ("q01", s.q01.as_ref()),
            ("q99", s.q99.as_ref()),
        ];
        for (stat, v) in stats {
            let Some(v) = v.filter(|v| !v.is_empty()) else {
                continue;
            };
            if v.len() < n {
                return Err(Error::Config(format!(
                    "norm stats `{feature}.{stat}` has {} entries for {n} dims",
                    v.len()
                )));
            }
            let t = candle_core::Tensor::from_slice(&v[..n], n, &candle_core::Device::Cpu)?;
            out.insert(format!("{feature}.{stat}"), t);
        }
        Ok(())
    };
    put("observation.state", &ns.state, cfg.state_dim)?;
    put("action", &ns.actions, cfg.action_dim)?;
    Ok(out)
}

/// What `AutoTokenizer.from_pretrained(folder)` needs beside a bare `tokenizer.json`.
fn tokenizer_config(tokenizer_json: &Path, cfg: &Pi0Config) -> Result<Value> {
    let tok = tokenizers::Tokenizer::from_file(tokenizer_json).map_err(|e| Error::Tokenizer {
        path: tokenizer_json.to_path_buf(),
        message: e.to_string(),
    })?;
    let has = |t: &'static str| tok.token_to_id(t).map(|_| t);
    Ok(json!({
        "tokenizer_class": "PreTrainedTokenizerFast",
        "bos_token": has("<bos>"),
        "eos_token": has("<eos>"),
        "pad_token": has("<pad>"),
        "unk_token": has("<unk>"),
        "padding_side": "right",
        "model_max_length": cfg.max_token_len,
        "clean_up_tokenization_spaces": false,
    }))
}
