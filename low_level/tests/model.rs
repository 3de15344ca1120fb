//! Model-level properties: the KV-cached sampler equals recomputing the whole sequence,
//! gradients reach every weight, checkpoints round-trip, loading errors name the key, and the
//! `Policy` API runs end to end.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::Optimizer;
use low_level::lerobot::checkpoint;
use low_level::model::flow;
use low_level::model::nn::Mode;
use low_level::model::weights::{RandomSource, SafetensorsSource};
use low_level::tools::reference::Golden;
use low_level::{Error, Image, NormStats, Observation, Pi0Config, Pi0Model, Policy, WeightDtype};

fn golden_dir() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/pi0_reference"
    ))
}

/// A fresh folder removed when the returned guard drops.
fn tmp(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("pi0-test-{name}-"))
        .tempdir()
        .unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    low_level::compare::max_abs_diff("tensor", a, b).unwrap()
}

#[test]
fn cached_sampler_equals_uncached_recomputation() {
    let g = Golden::load(&golden_dir()).unwrap();
    let inputs = g.model_inputs().unwrap();
    let noise = g.input("sample_noise").unwrap();
    let cached = flow::sample_actions(&g.model, &inputs, noise).unwrap();

    // Every step recomputes [prefix ; suffix] jointly, with no cache.
    let cfg = &g.model.cfg;
    let b = inputs.batch();
    let prefix = g.model.embed_prefix(&inputs, Mode::Infer).unwrap();
    let dt = -1.0 / cfg.num_steps as f64;
    let mut x = noise.clone();
    for step in 0..cfg.num_steps {
        let t = (1.0 + step as f64 * dt) as f32;
        let suffix = g
            .model
            .embed_suffix(&inputs.state, &x, &vec![t; b])
            .unwrap();
        let (v, _) = g
            .model
            .joint_velocity(&prefix, &suffix, Mode::Infer)
            .unwrap();
        x = (x + (v * dt).unwrap()).unwrap();
    }
    let d = max_diff(&cached, &x);
    assert!(d < 1e-5, "cached vs uncached: {d:e}");
}

#[test]
fn sampling_without_the_unattended_slots_gives_the_same_actions() {
    // A camera missing from every sample and the prompt slots padded in every sample are left
    // out of the sampler's prefix; a traced run keeps every slot, as lerobot does.
    let g = Golden::load(&golden_dir()).unwrap();
    let mut inputs = g.model_inputs().unwrap();
    let b = inputs.batch();
    let cfg = &g.model.cfg;
    assert!(
        cfg.cameras.len() >= 2,
        "the golden model has {} cameras",
        cfg.cameras.len()
    );
    inputs.image_masks[1] = vec![false; b];
    let l = cfg.max_token_len;
    for (i, m) in inputs.token_masks.iter_mut().enumerate() {
        // Different prompt lengths per sample: slots 0..3+i valid.
        *m = (0..l).map(|j| j < (3 + i).min(l)).collect();
    }
    let noise = g.input("sample_noise").unwrap();
    let attended = g.model.embed_prefix_attended(&inputs).unwrap();
    let full = g.model.embed_prefix(&inputs, Mode::Infer).unwrap();
    let n = cfg.image_tokens_per_camera();
    let want_len = n * (cfg.cameras.len() - 1) + (3 + b - 1).min(l);
    assert_eq!(attended.flags.len(), want_len);
    assert_eq!(full.flags.len(), cfg.prefix_len());

    let short = flow::sample_actions(&g.model, &inputs, noise).unwrap();
    let mut trace = flow::SampleTrace::default();
    let whole = flow::sample_actions_traced(&g.model, &inputs, noise, Some(&mut trace)).unwrap();
    assert_eq!(trace.prefix.unwrap().flags.len(), cfg.prefix_len());
    let d = max_diff(&short, &whole);
    assert!(d < 1e-5, "attended slots vs every slot: {d:e}");

    // A prompt padded in every slot keeps one masked slot and still samples the same.
    for m in inputs.token_masks.iter_mut() {
        *m = vec![false; l];
    }
    let short = flow::sample_actions(&g.model, &inputs, noise).unwrap();
    let whole =
        flow::sample_actions_traced(&g.model, &inputs, noise, Some(&mut Default::default()))
            .unwrap();
    let d = max_diff(&short, &whole);
    assert!(short
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .all(|v| v.is_finite()));
    assert!(
        d < 1e-5,
        "empty prompt, attended slots vs every slot: {d:e}"
    );
}

#[test]
fn the_cache_alone_equals_the_prefill_run_to_the_end() {
    // `prefill` stops the backbone's last layer at its keys and values; what it skips must not
    // touch the cache.
    let g = Golden::load(&golden_dir()).unwrap();
    let inputs = g.model_inputs().unwrap();
    let prefix = g.model.embed_prefix(&inputs, Mode::Infer).unwrap();
    let kv = g.model.prefill(&prefix, Mode::Infer).unwrap();
    let (out, full) = g.model.prefill_with_output(&prefix, Mode::Infer).unwrap();
    assert_eq!(out.dims(), prefix.embs.dims());
    assert_eq!(kv.k.len(), g.model.cfg.backbone.depth);
    for (i, (a, b)) in
        kv.k.iter()
            .chain(&kv.v)
            .zip(full.k.iter().chain(&full.v))
            .enumerate()
    {
        assert_eq!(max_diff(a, b), 0.0, "cache tensor {i}");
    }
}

fn tiny_batch(cfg: &Pi0Config, b: usize) -> low_level::ModelInputs {
    let dev = Device::Cpu;
    let s = cfg.image_size;
    let images = (0..cfg.cameras.len())
        .map(|_| Tensor::rand(-1f32, 1.0, (b, 3, s, s), &dev).unwrap())
        .collect();
    let ids: Vec<u32> = (0..b * cfg.max_token_len)
        .map(|i| (i * 7 % cfg.vocab_size) as u32)
        .collect();
    low_level::ModelInputs {
        images,
        image_masks: vec![(0..b).map(|i| i != 1).collect(); cfg.cameras.len()],
        tokens: Tensor::from_vec(ids, (b, cfg.max_token_len), &dev).unwrap(),
        token_masks: (0..b)
            .map(|i| {
                (0..cfg.max_token_len)
                    .map(|j| j < cfg.max_token_len - i)
                    .collect()
            })
            .collect(),
        state: Tensor::randn(0f32, 1.0, (b, cfg.max_state_dim), &dev).unwrap(),
    }
}

/// Standard-normal flow noise for `b` action chunks.
fn chunk_noise(cfg: &Pi0Config, b: usize) -> Tensor {
    Tensor::randn(
        0f32,
        1.0,
        (b, cfg.chunk_size, cfg.max_action_dim),
        &Device::Cpu,
    )
    .unwrap()
}

/// The trained weights that got no (or an all-zero) gradient, sorted.
fn without_gradient(
    vars: &[(String, candle_core::Var)],
    grads: &candle_core::backprop::GradStore,
) -> Vec<String> {
    let mut missing: Vec<String> = vars
        .iter()
        .filter(|(_, v)| {
            grads.get(v.as_tensor()).is_none_or(|g| {
                g.sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    == 0.0
            })
        })
        .map(|(k, _)| k.clone())
        .collect();
    missing.sort();
    missing
}

/// The backbone's last-layer queries, attention output, MLP and final norm only shape prefix
/// outputs that nothing reads (the expert reads the backbone's K/V, not its hidden states), so
/// they get no gradient in π0 (in lerobot too); everything else must.
fn dead_ends(cfg: &Pi0Config) -> Vec<String> {
    let last = cfg.backbone.depth - 1;
    let lm = low_level::model::weights::keys::LM;
    let mut dead: Vec<String> = [
        "self_attn.q_proj",
        "self_attn.o_proj",
        "post_attention_layernorm",
        "mlp.gate_proj",
        "mlp.up_proj",
        "mlp.down_proj",
    ]
    .iter()
    .map(|n| format!("{lm}layers.{last}.{n}.weight"))
    .collect();
    dead.push(format!("{lm}norm.weight"));
    dead.sort();
    dead
}

/// Several (noise, time) draws on one prefix pass give each draw the loss the joint forward
/// gives it, so the multi-draw loss is the mean of the single-draw losses on the same draws;
/// and its gradient reaches every weight, the prefix's through the shared keys and values.
#[test]
fn the_multi_draw_loss_is_the_mean_of_single_draw_losses() {
    let cfg = Pi0Config::tiny();
    let base = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(4, WeightDtype::F32, &Device::Cpu),
    )
    .unwrap();
    let (model, vars) = base.to_trainable().unwrap();
    let b = 2;
    let inputs = tiny_batch(&cfg, b);
    let actions = chunk_noise(&cfg, b);
    let draws: Vec<flow::Draw> = (0..3)
        .map(|d| flow::Draw {
            noise: chunk_noise(&cfg, b),
            t: vec![0.2 + 0.3 * d as f32, 0.9 - 0.25 * d as f32],
        })
        .collect();
    let multi = flow::loss_draws(&model, &inputs, &actions, &draws, Mode::Train).unwrap();
    assert_eq!(multi.len(), draws.len());
    let mut singles = Vec::new();
    for (d, per_element) in draws.iter().zip(&multi) {
        let single = flow::loss(&model, &inputs, &actions, &d.noise, &d.t, Mode::Train).unwrap();
        let diff = max_diff(&single.per_element, per_element);
        assert!(diff < 1e-5, "draw at t {:?}: {diff}", d.t);
        singles.push(flow::mean_over_dims(&single.per_element, cfg.action_dim).unwrap());
    }
    let per_draw: Vec<Tensor> = multi
        .iter()
        .map(|p| flow::mean_over_dims(p, cfg.action_dim).unwrap())
        .collect();
    let mean = |v: &[Tensor]| -> f32 {
        Tensor::stack(v, 0)
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    };
    let (got, want) = (mean(&per_draw), mean(&singles));
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    let grads = Tensor::stack(&per_draw, 0)
        .unwrap()
        .mean_all()
        .unwrap()
        .backward()
        .unwrap();
    assert_eq!(without_gradient(&vars, &grads), dead_ends(&cfg));
}

#[test]
fn gradients_reach_every_weight_and_adamw_reduces_the_loss() {
    let cfg = Pi0Config::tiny();
    let base = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(1, WeightDtype::F32, &Device::Cpu),
    )
    .unwrap();
    let (model, vars) = base.to_trainable().unwrap();
    let b = 3;
    let inputs = tiny_batch(&cfg, b);
    let actions = Tensor::randn(
        0f32,
        1.0,
        (b, cfg.chunk_size, cfg.max_action_dim),
        &Device::Cpu,
    )
    .unwrap();
    let noise = Tensor::randn(0f32, 1.0, actions.dims(), &Device::Cpu).unwrap();
    let t = [0.3f32, 0.6, 0.9];
    let loss = |m: &Pi0Model| {
        let out = flow::loss(m, &inputs, &actions, &noise, &t, Mode::Train).unwrap();
        flow::mean_over_dims(&out.per_element, cfg.action_dim).unwrap()
    };

    let l0 = loss(&model);
    let grads = l0.backward().unwrap();
    assert_eq!(
        without_gradient(&vars, &grads),
        dead_ends(&cfg),
        "weights without gradient"
    );
    assert_eq!(
        vars.len(),
        90 - 2,
        "every weight of the lerobot layout except the two lm heads"
    );

    let mut opt = candle_nn::AdamW::new(
        vars.iter().map(|(_, v)| v.clone()).collect(),
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let first = l0.to_scalar::<f32>().unwrap();
    let mut last = first;
    for _ in 0..8 {
        let l = loss(&model);
        last = l.to_scalar::<f32>().unwrap();
        opt.backward_step(&l).unwrap();
    }
    let after = loss(&model).to_scalar::<f32>().unwrap();
    assert!(
        after < first * 0.9,
        "loss {first} -> {last} -> {after} did not drop"
    );
}

#[test]
fn fused_inference_kernels_would_drop_gradients() {
    // Why the training path exists: candle's fused RMSNorm has no backward.
    let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 8), &Device::Cpu).unwrap())
        .unwrap();
    let w = Tensor::ones(8, DType::F32, &Device::Cpu).unwrap();
    let fused = candle_nn::ops::rms_norm(x.as_tensor(), &w, 1e-6)
        .unwrap()
        .sum_all()
        .unwrap();
    assert!(fused.backward().unwrap().get(x.as_tensor()).is_none());
    let ours = low_level::model::nn::gemma_rms_norm(x.as_tensor(), &w, 1e-6, Mode::Train)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap();
    assert!(ours.backward().unwrap().get(x.as_tensor()).is_some());
}

#[test]
fn backward_sums_the_gradients_an_input_gets_from_several_ops() {
    // The patched candle-core (vendor/README.md) stores an input's first gradient as it
    // comes instead of adding it to zeros; later ones must still add, whatever their layout
    // (a transposed matmul operand, a broadcast sum, a subtraction's negation).
    let dev = Device::Cpu;
    let xv: Vec<f32> = (0..6).map(|i| i as f32 * 0.5 - 1.0).collect();
    let x = candle_core::Var::from_vec(xv.clone(), (2, 3), &dev).unwrap();
    let w = Tensor::new(&[[1f32, -2.0], [0.5, 3.0], [-1.0, 0.25]], &dev).unwrap();
    let xt = x.as_tensor();
    // f = sum(x W) + sum(x * x) - sum(x) + sum(xᵀ) * 2 + sum(x broadcast to (4, 2, 3))
    let f = (xt.matmul(&w).unwrap().sum_all().unwrap() + xt.sqr().unwrap().sum_all().unwrap()
        - xt.sum_all().unwrap()
        + (xt.t().unwrap().sum_all().unwrap() * 2.0).unwrap()
        + xt.broadcast_as((4, 2, 3)).unwrap().sum_all().unwrap())
    .unwrap();
    let g = f.backward().unwrap();
    let got = g.get(xt).unwrap().to_vec2::<f32>().unwrap();
    let row_sums: Vec<f32> = (0..3)
        .map(|k| w.get(k).unwrap().sum_all().unwrap().to_scalar().unwrap())
        .collect();
    for i in 0..2 {
        for k in 0..3 {
            // d/dx: W's row sum + 2x - 1 + 2 + 4
            let want = row_sums[k] + 2.0 * xv[i * 3 + k] - 1.0 + 2.0 + 4.0;
            assert!(
                (got[i][k] - want).abs() < 1e-5,
                "x[{i},{k}]: {} against {want}",
                got[i][k]
            );
        }
    }
}

#[test]
fn checkpoint_round_trips_and_hub_layout_loads() {
    let g = Golden::load(&golden_dir()).unwrap();
    let inputs = g.model_inputs().unwrap();
    let noise = g.input("sample_noise").unwrap();
    let want = flow::sample_actions(&g.model, &inputs, noise).unwrap();

    // Our own layout.
    let dir_guard = tmp("ckpt");
    let dir = dir_guard.path().to_path_buf();
    checkpoint::save(&dir, &g.model, None, None).unwrap();
    for f in ["model.safetensors", "config.json"] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    let mut back = checkpoint::load_model(&dir, &Device::Cpu).unwrap();
    // The same matmul kernels as the golden model (packed where the CPU has AVX-512).
    low_level::exec::prepare(&mut back).unwrap();
    assert_eq!(back.cfg, g.model.cfg);
    assert_eq!(
        max_diff(&flow::sample_actions(&back, &inputs, noise).unwrap(), &want),
        0.0
    );

    // The hub layout: no `model.` prefix, no embed_tokens (the LM head stands in).
    let hub_guard = tmp("hub");
    let hub = hub_guard.path().to_path_buf();
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    for (k, t) in g.model.params().unwrap() {
        if k.ends_with("language_model.embed_tokens.weight") {
            tensors.insert(low_level::model::weights::keys::LM_HEAD.to_string(), t);
        } else {
            tensors.insert(k, t);
        }
    }
    candle_core::safetensors::save(&tensors, hub.join("model.safetensors")).unwrap();
    let mut src = SafetensorsSource::open(&hub.join("model.safetensors"), &Device::Cpu).unwrap();
    let mut m = Pi0Model::new(&g.model.cfg, &mut src).unwrap();
    low_level::exec::prepare(&mut m).unwrap();
    assert_eq!(
        max_diff(&flow::sample_actions(&m, &inputs, noise).unwrap(), &want),
        0.0
    );

    // A missing key and a wrong shape are named.
    let key = "paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight";
    let t = tensors.remove(key).unwrap();
    candle_core::safetensors::save(&tensors, hub.join("model.safetensors")).unwrap();
    let mut src = SafetensorsSource::open(&hub.join("model.safetensors"), &Device::Cpu).unwrap();
    let err = Pi0Model::new(&g.model.cfg, &mut src).unwrap_err();
    assert!(
        matches!(&err, Error::MissingKey { key: k, .. } if k == key),
        "{err}"
    );
    assert!(err.to_string().contains(key));
    tensors.insert(
        key.to_string(),
        t.narrow(0, 0, 3).unwrap().contiguous().unwrap(),
    );
    candle_core::safetensors::save(&tensors, hub.join("model.safetensors")).unwrap();
    let mut src = SafetensorsSource::open(&hub.join("model.safetensors"), &Device::Cpu).unwrap();
    let err = Pi0Model::new(&g.model.cfg, &mut src).unwrap_err();
    assert!(
        matches!(&err, Error::ShapeMismatch { key: k, .. } if k == key),
        "{err}"
    );
}

#[test]
fn lerobot_config_without_hf_configs_takes_sizes_from_weights() {
    let dir_guard = tmp("nohf");
    let dir = dir_guard.path().to_path_buf();
    let policy = golden_dir().join("policy");
    std::fs::copy(policy.join("config.json"), dir.join("config.json")).unwrap();
    std::fs::copy(
        policy.join("model.safetensors"),
        dir.join("model.safetensors"),
    )
    .unwrap();
    // The vision head count is the one size the weights cannot show: for a tower that is not
    // So400m the load asks for it rather than guess (the golden tower, 32 wide, has 2 heads;
    // the old guess took 1).
    let Err(e) = checkpoint::load_model(&dir, &Device::Cpu) else {
        panic!("loaded without a vision head count")
    };
    let e = e.to_string();
    assert!(
        e.contains("paligemma_vision_config.num_attention_heads") && e.contains("32 wide"),
        "{e}"
    );
    std::fs::write(
        dir.join("hf_configs.json"),
        r#"{"paligemma_vision_config": {"num_attention_heads": 2}}"#,
    )
    .unwrap();
    let m = checkpoint::load_model(&dir, &Device::Cpu).unwrap();
    let g = Golden::load(&golden_dir()).unwrap();
    assert_eq!(m.cfg, g.model.cfg);
}

#[test]
fn policy_infers_a_chunk_with_norm_stats_tokenizer_and_a_missing_camera() {
    let cfg = Pi0Config::tiny();
    let model = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(7, WeightDtype::F32, &Device::Cpu),
    )
    .unwrap();
    let dir_guard = tmp("policy");
    let dir = dir_guard.path().to_path_buf();
    let tok = dir.join("tok.json");
    std::fs::write(&tok, r#"{"version":"1.0","truncation":null,"padding":null,"added_tokens":[],"normalizer":null,
      "pre_tokenizer":{"type":"Whitespace"},"post_processor":null,"decoder":null,
      "model":{"type":"WordLevel","vocab":{"<pad>":0,"<unk>":1,"pick":2,"cup":3},"unk_token":"<unk>"}}"#).unwrap();
    let stats = low_level::transforms::normalize::Stats {
        mean: vec![0.5; cfg.action_dim],
        std: vec![2.0; cfg.action_dim],
        q01: None,
        q99: None,
        min: None,
        max: None,
    };
    let ns = NormStats {
        state: stats.clone(),
        actions: stats,
    };
    let policy = Policy::new(model, Some(ns), Some(&tok)).unwrap();
    let img = Image::U8 {
        height: 24,
        width: 40,
        data: (0..24 * 40 * 3).map(|i| (i % 251) as u8).collect(),
    };
    let obs = Observation {
        images: BTreeMap::from([("base_0_rgb".to_string(), img)]),
        state: vec![0.1; cfg.state_dim],
        prompt: "pick cup".into(),
    };
    let noise: Vec<f32> = (0..cfg.chunk_size * cfg.max_action_dim)
        .map(|i| ((i as f32) * 0.37).sin())
        .collect();
    let a = policy.infer(&obs, Some(&noise)).unwrap();
    assert_eq!(a.actions.len(), cfg.chunk_size);
    assert!(a
        .actions
        .iter()
        .all(|r| r.len() == cfg.action_dim && r.iter().all(|x| x.is_finite())));
    assert_eq!(
        policy.infer(&obs, Some(&noise)).unwrap(),
        a,
        "fixed noise is reproducible"
    );

    // Saved and reloaded, the policy gives the same chunk.
    let ck = dir.join("ckpt");
    policy.save(&ck).unwrap();
    for f in [
        "model.safetensors",
        "config.json",
        "norm_stats.json",
        "tokenizer.json",
    ] {
        assert!(ck.join(f).is_file(), "{f}");
    }
    assert_eq!(
        Policy::load(&ck, &Device::Cpu)
            .unwrap()
            .infer(&obs, Some(&noise))
            .unwrap(),
        a
    );

    // With delta actions the same network's output is an offset from the state on the masked
    // dims, and the mask survives a save.
    let mut delta = Policy::load(&ck, &Device::Cpu).unwrap();
    delta.model.cfg.delta_action_mask = delta.model.cfg.delta_mask_first(3);
    let d = delta.infer(&obs, Some(&noise)).unwrap();
    for (rd, ra) in d.actions.iter().zip(&a.actions) {
        for j in 0..cfg.action_dim {
            let expected = ra[j] + if j < 3 { obs.state[j] } else { 0.0 };
            assert!(
                (rd[j] - expected).abs() < 1e-6,
                "dim {j}: {} vs {expected}",
                rd[j]
            );
        }
    }
    let ck_delta = dir.join("delta");
    delta.save(&ck_delta).unwrap();
    let reloaded = Policy::load(&ck_delta, &Device::Cpu).unwrap();
    assert_eq!(
        reloaded.model.cfg.delta_action_mask,
        vec![true, true, true, false, false, false, false][..cfg.action_dim.min(cfg.state_dim)]
    );

    // Bad input is an error naming what was wrong.
    let mut bad = obs.clone();
    bad.state.push(0.0);
    assert!(policy
        .infer(&bad, None)
        .unwrap_err()
        .to_string()
        .contains("state"));
    let mut bad = obs.clone();
    bad.images.insert(
        "top".into(),
        Image::F32 {
            height: 1,
            width: 1,
            data: vec![0.0; 3],
        },
    );
    assert!(policy
        .infer(&bad, None)
        .unwrap_err()
        .to_string()
        .contains("top"));
    assert!(policy
        .infer(&obs, Some(&[0.0; 3]))
        .unwrap_err()
        .to_string()
        .contains("noise"));
}

/// The same random bf16 model twice: as built (its matmuls widen the weights to f32) and
/// packed for inference (large bf16 weights on the AMX tile kernel).
fn widened_and_tiles(cfg: &Pi0Config, seed: u64) -> (Pi0Model, Pi0Model) {
    let build = || {
        Pi0Model::new(
            cfg,
            &mut RandomSource::new(seed, WeightDtype::Bf16, &Device::Cpu),
        )
        .unwrap()
    };
    let widened = build();
    let mut tiles = build();
    low_level::exec::prepare(&mut tiles).unwrap();
    (widened, tiles)
}

/// Both sample the same chunk up to the rounding of the activations to bf16.
fn assert_tiles_sample_like_widened(cfg: &Pi0Config, widened: &Pi0Model, tiles: &Pi0Model) {
    let inputs = tiny_batch(cfg, 2);
    let noise = chunk_noise(cfg, 2);
    let a = flow::sample_actions(widened, &inputs, &noise).unwrap();
    let b = flow::sample_actions(tiles, &inputs, &noise).unwrap();
    let d = max_diff(&a, &b);
    assert!(
        d.is_finite() && d < 0.05,
        "tile kernel vs widened bf16: {d}"
    );
}

/// A bf16 model whose MLP weights are large enough for the AMX tile kernel (where this CPU has
/// one) samples what the widening path does, up to the rounding of the activations to bf16.
#[test]
fn bf16_weights_on_the_tile_kernel_match_the_widened_path() {
    if !low_level::cpu::amx::available() {
        eprintln!("no AMX on this CPU: the tile kernel is not used, nothing to compare");
        return;
    }
    let mut cfg = Pi0Config::tiny();
    cfg.backbone.mlp_dim = 1 << 14;
    cfg.expert.mlp_dim = 1 << 15;
    let (widened, mut tiles) = widened_and_tiles(&cfg, 5);
    let large = tiles
        .lm
        .linears_mut()
        .into_iter()
        .chain(tiles.expert.linears_mut())
        .filter(|l| l.weight_dtype() == DType::BF16 && !l.packs_in_f32())
        .count();
    assert!(large >= 6, "the MLP weights go to the tile kernel");
    let tiled = |l: &low_level::model::nn::Linear| {
        matches!(
            l.tile_operand(),
            Some(low_level::cpu::amx::Weight::Tiled(_))
        )
    };
    let backbone = &tiles.lm.layers[0];
    assert!(
        tiled(&backbone.gate_proj) && tiled(&backbone.up_proj) && tiled(&backbone.down_proj),
        "the backbone's large weights are laid out as tiles at load"
    );
    assert!(
        !tiled(&tiles.expert.layers[0].q_proj),
        "the expert's are read where they lie"
    );
    assert_tiles_sample_like_widened(&cfg, &widened, &tiles);
    // The parameters (what a checkpoint saves) are unchanged by the layout.
    let before: std::collections::HashMap<_, _> = widened.params().unwrap().into_iter().collect();
    for (k, t) in tiles.params().unwrap() {
        let b = &before[&k];
        assert_eq!(t.dims(), b.dims(), "{k}");
        let (t, b) = (
            t.to_dtype(DType::F32).unwrap(),
            b.to_dtype(DType::F32).unwrap(),
        );
        assert_eq!(max_diff(&t, &b), 0.0, "{k}");
    }
}

#[test]
fn a_stack_on_the_tiles_keeps_its_small_bf16_weights_there() {
    if !low_level::cpu::amx::available() {
        eprintln!("no AMX on this CPU: the tile kernel is not used, nothing to compare");
        return;
    }
    // An expert whose query projection (1024 x 1024) goes to the tiles, with single-head K/V
    // projections (256 x 1024) below the tiles' size; the backbone's are all small.
    let mut cfg = Pi0Config::tiny();
    cfg.backbone.head_dim = 256;
    cfg.expert.head_dim = 256;
    cfg.expert.width = 1024;
    cfg.expert.mlp_dim = 1024;
    let (widened, tiles) = widened_and_tiles(&cfg, 6);
    let (expert, lm) = (&tiles.expert.layers[0], &tiles.lm.layers[0]);
    assert!(!expert.q_proj.packs_in_f32());
    assert!(
        expert.k_proj.pack_bytes() > 0 && expert.v_proj.pack_bytes() > 0,
        "the expert's K/V projections were given f32 panels"
    );
    assert_eq!(
        lm.k_proj.pack_bytes(),
        0,
        "the backbone's K projection was not packed"
    );
    assert_tiles_sample_like_widened(&cfg, &widened, &tiles);
}

#[test]
fn bf16_weights_run_and_stay_close_to_f32() {
    let cfg = Pi0Config::tiny();
    let f32m = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(3, WeightDtype::F32, &Device::Cpu),
    )
    .unwrap();
    let bf = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(3, WeightDtype::Bf16, &Device::Cpu),
    )
    .unwrap();
    let n_bf16 = bf
        .params()
        .unwrap()
        .iter()
        .filter(|(_, t)| t.dtype() == DType::BF16)
        .count();
    assert!(n_bf16 > 0);
    let inputs = tiny_batch(&cfg, 2);
    let noise = chunk_noise(&cfg, 2);
    let a = flow::sample_actions(&f32m, &inputs, &noise).unwrap();
    let b = flow::sample_actions(&bf, &inputs, &noise).unwrap();
    let d = max_diff(&a, &b);
    assert!(d.is_finite() && d < 0.2, "bf16 vs f32: {d}");
    // And a bf16 checkpoint keeps its dtype through save/load.
    let dir_guard = tmp("bf16");
    let dir = dir_guard.path().to_path_buf();
    checkpoint::save(&dir, &bf, None, None).unwrap();
    let back = checkpoint::load_model(&dir, &Device::Cpu).unwrap();
    assert_eq!(
        max_diff(&flow::sample_actions(&back, &inputs, &noise).unwrap(), &b),
        0.0
    );
}

/// The layouts `exec::prepare` puts in place of the weights' rows (f32 panels, tiles)
/// give every parameter back as it was, dtype included: what a checkpoint saves after it.
#[test]
fn packing_for_inference_keeps_every_parameter() {
    let cfg = Pi0Config::tiny();
    for dtype in [WeightDtype::F32, WeightDtype::Bf16] {
        let build = || Pi0Model::new(&cfg, &mut RandomSource::new(9, dtype, &Device::Cpu)).unwrap();
        let (plain, mut packed) = (build(), build());
        let added = low_level::exec::prepare(&mut packed).unwrap();
        if low_level::cpu::packed::available() {
            assert!(added > 0, "{dtype:?}: nothing was packed");
            assert!(
                packed
                    .suffix
                    .linears_mut()
                    .iter()
                    .all(|l| l.packed().is_some()),
                "{dtype:?}: the suffix projections are packed"
            );
        }
        let before: std::collections::HashMap<_, _> = plain.params().unwrap().into_iter().collect();
        let after = packed.params().unwrap();
        assert_eq!(after.len(), before.len());
        for (k, t) in after {
            let b = &before[&k];
            assert_eq!((t.dims(), t.dtype()), (b.dims(), b.dtype()), "{k}");
            let (t, b) = (
                t.to_dtype(DType::F32).unwrap(),
                b.to_dtype(DType::F32).unwrap(),
            );
            assert_eq!(max_diff(&t, &b), 0.0, "{dtype:?} {k}");
        }
        let inputs = tiny_batch(&cfg, 2);
        let noise = chunk_noise(&cfg, 2);
        let a = flow::sample_actions(&plain, &inputs, &noise).unwrap();
        let b = flow::sample_actions(&packed, &inputs, &noise).unwrap();
        // Unpacked, a bf16 model's weights go to the tile kernel where the CPU has one, which
        // rounds the activations to bf16; packed, this tiny model's small weights become f32
        // panels and multiply f32 activations, as an f32 model of the same values does. So the
        // two sample ~1e-2 apart there, within `assert_tiles_sample_like_widened`'s bound; f32
        // is held to rounding error.
        let tol = if dtype == WeightDtype::F32 {
            1e-3
        } else {
            0.05
        };
        assert!(max_diff(&a, &b) < tol, "{dtype:?}: {}", max_diff(&a, &b));
        if dtype == WeightDtype::Bf16 {
            let f32_model = plain.with_compute_dtype(DType::F32).unwrap();
            let c = flow::sample_actions(&f32_model, &inputs, &noise).unwrap();
            assert!(
                max_diff(&b, &c) < 1e-4,
                "packed bf16 against f32 of the same values: {}",
                max_diff(&b, &c)
            );
        }
    }
}

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data")).join(name)
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// Fixtures written by lerobot 0.6.1's own processor steps (`tools/make_lerobot_processor.py`),
/// with a state and a model output run through them.
#[test]
fn lerobot_processor_stats_normalize_as_lerobot_does() {
    use low_level::transforms::normalize::NormMode;
    for (name, modes) in [
        ("lerobot_processor", (NormMode::MeanStd, NormMode::MeanStd)),
        (
            "lerobot_processor_ranges",
            (NormMode::MinMax, NormMode::LerobotQuantiles),
        ),
    ] {
        let dir = fixture(name);
        let (ns, sm, am) = NormStats::from_lerobot_processor(&dir).unwrap().unwrap();
        assert_eq!((sm, am), modes, "{name}");
        let want: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap())
                .unwrap();
        let mut x = floats(&want["state"]);
        ns.state.normalize("state", &mut x, sm).unwrap();
        let mut a = floats(&want["model_action"]);
        ns.actions.unnormalize("actions", &mut a, am).unwrap();
        for (got, key) in [(x, "state_normalized"), (a, "action")] {
            // Relative past 1: a zero range (dim 2 of the second fixture) divides by 1e-8.
            let diff = got
                .iter()
                .zip(floats(&want[key]))
                .map(|(g, w)| (g - w).abs() / w.abs().max(1.0))
                .fold(0f32, f32::max);
            assert!(diff < 1e-5, "{name} {key}: {diff}");
        }
    }
    assert!(
        NormStats::from_lerobot_processor(&golden_dir().join("policy"))
            .unwrap()
            .is_none()
    );
}

/// A lerobot folder as `save_pretrained` leaves it: its cameras in the config's order (not
/// sorted), its stats from the processor files, relative actions as the delta mask.
#[test]
fn a_lerobot_folder_loads_its_camera_order_stats_and_relative_actions() {
    let dir_guard = tmp("lerobot-folder");
    let dir = dir_guard.path().to_path_buf();
    let policy = golden_dir().join("policy");
    std::fs::copy(
        policy.join("model.safetensors"),
        dir.join("model.safetensors"),
    )
    .unwrap();
    for e in std::fs::read_dir(fixture("lerobot_processor")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.join(e.file_name())).unwrap();
    }
    let text = std::fs::read_to_string(policy.join("config.json")).unwrap();
    let mut cfg: serde_json::Value = serde_json::from_str(&text).unwrap();
    // The wrist camera first: lerobot stacks the images in this order.
    let feats = cfg["input_features"].as_object().unwrap().clone();
    let mut reordered = serde_json::Map::new();
    for key in [
        "observation.images.left_wrist_0_rgb",
        "observation.images.base_0_rgb",
        "observation.state",
    ] {
        reordered.insert(key.to_string(), feats[key].clone());
    }
    cfg["input_features"] = reordered.into();
    cfg["use_relative_actions"] = true.into();
    cfg["relative_exclude_joints"] = serde_json::json!(["gripper"]);
    let names = serde_json::json!([
        "shoulder",
        "elbow",
        "wrist_1",
        "wrist_2",
        "wrist_3",
        "left_gripper"
    ]);
    cfg["action_feature_names"] = names.clone();
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    // The golden tower is not So400m: its head count is not in the weights.
    std::fs::write(
        dir.join("hf_configs.json"),
        r#"{"paligemma_vision_config": {"num_attention_heads": 2}}"#,
    )
    .unwrap();
    let from_config = checkpoint::load_model(&dir, &Device::Cpu).unwrap().cfg;
    assert_eq!(from_config.cameras, ["left_wrist_0_rgb", "base_0_rgb"]);
    assert_eq!(
        from_config.delta_action_mask,
        [true, true, true, true, true, false]
    );

    // What lerobot applies is its processor's relative step, which here is off.
    let p = Policy::load(&dir, &Device::Cpu).unwrap();
    assert!(p.model.cfg.delta_action_mask.is_empty());
    assert!(p.norm_stats.is_some());

    // Rewrites the processor's relative step and loads the folder again.
    let pre = dir.join("policy_preprocessor.json");
    let mut pipeline: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&pre).unwrap()).unwrap();
    let mut load_with = |enabled: bool, action_names: serde_json::Value| {
        let step = pipeline["steps"]
            .as_array_mut()
            .unwrap()
            .iter_mut()
            .find(|s| s["registry_name"] == "relative_actions_processor")
            .unwrap();
        step["config"]["enabled"] = enabled.into();
        step["config"]["action_names"] = action_names;
        std::fs::write(&pre, pipeline.to_string()).unwrap();
        Policy::load(&dir, &Device::Cpu).unwrap()
    };
    let p = load_with(true, names);
    assert_eq!(
        p.model.cfg.delta_action_mask,
        [true, true, true, true, true, false]
    );
    // Without names every dim is relative, as lerobot's mask has it.
    let p = load_with(true, serde_json::Value::Null);
    assert_eq!(p.model.cfg.delta_action_mask, [true; 6]);
    p.save(&dir.join("saved")).unwrap();

    // Other modes load, but cannot be saved as openpi's z-score norm_stats.json.
    for e in std::fs::read_dir(fixture("lerobot_processor_ranges")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.join(e.file_name())).unwrap();
    }
    let p = Policy::load(&dir, &Device::Cpu).unwrap();
    assert_eq!(
        p.state_norm,
        low_level::transforms::normalize::NormMode::MinMax
    );
    let Err(err) = p.save(&dir.join("saved2")) else {
        panic!("a MIN_MAX policy is not saved as z-scores")
    };
    assert!(err.to_string().contains("z-score"), "{err}");
}

#[test]
fn bad_norm_stats_fail_at_load_and_a_non_finite_state_fails_the_request() {
    let cfg = Pi0Config::tiny();
    let model = || {
        Pi0Model::new(
            &cfg,
            &mut RandomSource::new(7, WeightDtype::F32, &Device::Cpu),
        )
        .unwrap()
    };
    let stats = |n: usize, std: f32| low_level::transforms::normalize::Stats {
        mean: vec![0.0; n],
        std: vec![std; n],
        q01: None,
        q99: None,
        min: None,
        max: None,
    };
    let ns = |s: low_level::transforms::normalize::Stats| NormStats {
        state: s,
        actions: stats(cfg.action_dim, 1.0),
    };
    for (bad, says) in [
        (ns(stats(3, 1.0)), "`state.mean` has 3 entries"),
        (ns(stats(cfg.state_dim, -1.0)), "`state.std[0]` is negative"),
        (ns(stats(cfg.state_dim, f32::NAN)), "`state.std[0]` is NaN"),
    ] {
        let err = Policy::new(model(), Some(bad), None).err().expect(says);
        assert!(err.to_string().contains(says), "{err}");
    }
    // Padded to the model's max dims, as openpi writes them, is fine.
    Policy::new(model(), Some(ns(stats(cfg.max_state_dim, 1.0))), None).unwrap();

    let p = Policy::new(model(), Some(ns(stats(cfg.state_dim, 1.0))), None).unwrap();
    let mut state = vec![0.0; cfg.state_dim];
    state[1] = f32::INFINITY;
    let obs = Observation {
        images: BTreeMap::new(),
        state,
        prompt: "pick cup".into(),
    };
    let Err(err) = p.prepare(&obs) else {
        panic!("an infinite state is refused")
    };
    assert!(err.to_string().contains("state[1] is inf"), "{err}");
}
