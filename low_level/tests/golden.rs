//! Golden parity with lerobot 0.6.1's PI0 (`tests/data/pi0_reference/`), layer by layer, so a
//! mismatch points at the layer that broke.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use low_level::model::flow::{self, SampleTrace};
use low_level::model::mask;
use low_level::model::nn::Mode;
use low_level::tools::reference::{self, Golden};

const TOL: f32 = 1e-5;

/// A squared error L = (u - v)² inherits 2|u - v| times the error of v, so its per-element
/// tolerance is TOL * max(1, 2 sqrt(L_ref)). Even an f64 evaluation of the reference weights
/// differs from lerobot's f32 per-element loss by 1.2e-5 at L = 27.9 (PyTorch's own f32
/// rounding), so a flat 1e-5 on the squares would test rounding noise, not the model.
fn assert_close_squared(name: &str, got: &Tensor, want: &Tensor) {
    let d = diff(got, want);
    let g: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
    let w: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
    eprintln!("{name:40} max|diff| = {d:.3e} (squared error; per-element tolerance scaled)");
    for (i, (a, b)) in g.iter().zip(&w).enumerate() {
        let tol = TOL * f32::max(1.0, 2.0 * b.sqrt());
        assert!(
            (a - b).abs() <= tol,
            "{name}[{i}]: {a} vs {b} (tolerance {tol:e})"
        );
    }
}

fn dir() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/pi0_reference"
    ))
}

fn golden() -> Golden {
    Golden::load(&dir()).expect("load the golden folder")
}

fn intermediates() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir().join("intermediates.safetensors"), &Device::Cpu).unwrap()
}

fn diff(got: &Tensor, want: &Tensor) -> f32 {
    low_level::compare::max_abs_diff("tensor", got, want).unwrap()
}

fn assert_close(name: &str, got: &Tensor, want: &Tensor) {
    let d = diff(got, want);
    eprintln!("{name:40} max|diff| = {d:.3e}");
    assert!(d <= TOL, "{name}: max abs diff {d:e} > {TOL:e}");
}

fn flags_tensor(rows: &[Vec<bool>]) -> Tensor {
    let (b, l) = (rows.len(), rows[0].len());
    let v: Vec<u8> = rows.iter().flatten().map(|&x| x as u8).collect();
    Tensor::from_vec(v, (b, l), &Device::Cpu).unwrap()
}

fn positions_tensor(rows: &[Vec<i64>]) -> Tensor {
    let (b, l) = (rows.len(), rows[0].len());
    Tensor::from_vec(
        rows.iter().flatten().copied().collect::<Vec<_>>(),
        (b, l),
        &Device::Cpu,
    )
    .unwrap()
}

fn assert_same_u8(name: &str, got: &[bool], want: &Tensor) {
    let w: Vec<u8> = want.flatten_all().unwrap().to_vec1().unwrap();
    let g: Vec<u8> = got.iter().map(|&x| x as u8).collect();
    assert_eq!(g, w, "{name}");
}

#[test]
fn reference_check_covers_every_output() {
    let diffs = reference::check(&dir()).unwrap();
    let names: Vec<&str> = diffs.iter().map(|d| d.name.as_str()).collect();
    for want in [
        "sample_actions",
        "train_loss_per_element",
        "train_loss_mean_all_dims",
        "train_loss_mean_action_dims",
        "policy_predict_action_chunk",
        "policy_forward_loss",
        "policy_forward_loss_per_element",
        "resize_out",
    ] {
        assert!(names.contains(&want), "{want} not checked");
    }
    assert_outputs_within(&diffs);
}

/// Every output at TOL; the per-element squared errors at 1e-4 here (they are checked
/// element-wise with a scaled tolerance where the raw tensors are at hand).
fn assert_outputs_within(diffs: &[reference::TensorDiff]) {
    for d in diffs {
        eprintln!("{:40} max|diff| = {:.3e}", d.name, d.max_abs_diff);
        let tol = if d.name.ends_with("loss_per_element") {
            1e-4
        } else {
            TOL
        };
        assert!(d.max_abs_diff <= tol, "{}: {:e}", d.name, d.max_abs_diff);
    }
}

#[test]
fn inference_intermediates_match_layer_by_layer() {
    let g = golden();
    let x = intermediates();
    let inputs = g.model_inputs().unwrap();
    let mut trace = SampleTrace::default();
    let out = flow::sample_actions_traced(
        &g.model,
        &inputs,
        g.input("sample_noise").unwrap(),
        Some(&mut trace),
    )
    .unwrap();
    let prefix = trace.prefix.as_ref().unwrap();

    // Vision tower and projector, per camera.
    let vh = Tensor::stack(&prefix.vision_hidden, 0).unwrap();
    assert_close("inf.vision_last_hidden", &vh, &x["inf.vision_last_hidden"]);
    let ie = Tensor::stack(&prefix.image_embs, 0).unwrap();
    assert_close("inf.img_emb", &ie, &x["inf.img_emb"]);
    assert_close("inf.lang_emb", &prefix.lang_emb, &x["inf.lang_emb"]);
    assert_close("inf.prefix_embs", &prefix.embs, &x["inf.prefix_embs"]);

    // Masks and positions.
    let pf = &prefix.flags;
    assert_close(
        "inf.prefix_pad_masks",
        &flags_tensor(&pf.pad),
        &x["inf.prefix_pad_masks"],
    );
    assert_close(
        "inf.prefix_att_masks",
        &flags_tensor(&pf.ar),
        &x["inf.prefix_att_masks"],
    );
    assert_same_u8(
        "inf.prefix_att_2d",
        &mask::block_mask(pf),
        &x["inf.prefix_att_2d"],
    );
    assert_close(
        "inf.prefix_position_ids",
        &positions_tensor(&mask::positions(&pf.pad)),
        &x["inf.prefix_position_ids"],
    );

    // Backbone over the prefix and its KV cache (only valid rows matter).
    let valid = flags_tensor(&pf.pad).to_dtype(DType::F32).unwrap();
    let masked = |t: &Tensor| {
        t.broadcast_mul(&valid.unsqueeze(1).unwrap().unsqueeze(3).unwrap())
            .unwrap()
    };
    let vmask3 = valid.unsqueeze(2).unwrap();
    assert_close(
        "inf.prefix_lm_final_norm (valid rows)",
        &trace
            .prefix_final_norm
            .as_ref()
            .unwrap()
            .broadcast_mul(&vmask3)
            .unwrap(),
        &x["inf.prefix_lm_final_norm"]
            .broadcast_mul(&vmask3)
            .unwrap(),
    );
    let cache = trace.cache.as_ref().unwrap();
    for i in 0..cache.k.len() {
        assert_close(
            &format!("inf.kv_cache.layer{i}.k"),
            &masked(&cache.k[i]),
            &masked(&x[&format!("inf.kv_cache.layer{i}.k")]),
        );
        assert_close(
            &format!("inf.kv_cache.layer{i}.v"),
            &masked(&cache.v[i]),
            &masked(&x[&format!("inf.kv_cache.layer{i}.v")]),
        );
    }

    // The first denoising step.
    let s = trace.first_suffix.as_ref().unwrap();
    assert_close(
        "inf.step0.suffix_embs",
        &s.embs,
        &x["inf.step0.suffix_embs"],
    );
    assert_close(
        "inf.step0.suffix_pad_masks",
        &flags_tensor(&s.flags.pad),
        &x["inf.step0.suffix_pad_masks"],
    );
    assert_close(
        "inf.step0.suffix_att_masks",
        &flags_tensor(&s.flags.ar),
        &x["inf.step0.suffix_att_masks"],
    );
    assert_close(
        "inf.step0.state_emb",
        &s.state_emb,
        &x["inf.step0.state_emb"],
    );
    assert_close(
        "inf.step0.action_emb",
        &s.action_emb,
        &x["inf.step0.action_emb"],
    );
    assert_close("inf.step0.time_emb", &s.time_emb, &x["inf.step0.time_emb"]);
    assert_close(
        "inf.step0.action_time_emb",
        &s.action_time_emb,
        &x["inf.step0.action_time_emb"],
    );
    assert_same_u8(
        "inf.step0.full_att_2d",
        &mask::suffix_mask(&pf.pad, &s.flags),
        &x["inf.step0.full_att_2d"],
    );
    assert_close(
        "inf.step0.position_ids",
        &positions_tensor(&mask::suffix_positions(&pf.pad, &s.flags.pad)),
        &x["inf.step0.position_ids"],
    );
    assert_close(
        "inf.step0.expert_final_norm",
        trace.first_expert_out.as_ref().unwrap(),
        &x["inf.step0.expert_final_norm"],
    );

    // Every Euler step.
    let times = Tensor::from_vec(trace.times.clone(), trace.times.len(), &Device::Cpu).unwrap();
    assert_close("inf.time_steps", &times, &x["inf.time_steps"]);
    assert_close(
        "inf.v_t_steps",
        &Tensor::stack(&trace.v, 0).unwrap(),
        &x["inf.v_t_steps"],
    );
    assert_close(
        "inf.x_t_steps",
        &Tensor::stack(&trace.x, 0).unwrap(),
        &x["inf.x_t_steps"],
    );
    assert_close("sample_actions", &out, &g.outputs["sample_actions"]);
}

#[test]
fn training_intermediates_match() {
    let g = golden();
    let x = intermediates();
    let inputs = g.model_inputs().unwrap();
    let t = g.train_time().unwrap();
    for mode in [Mode::Infer, Mode::Train] {
        let out = flow::loss(
            &g.model,
            &inputs,
            g.input("actions").unwrap(),
            g.input("train_noise").unwrap(),
            &t,
            mode,
        )
        .unwrap();
        assert_close("train.x_t", &out.x_t, &x["train.x_t"]);
        assert_close("train.u_t", &out.u_t, &x["train.u_t"]);
        assert_close(
            "train.prefix_embs",
            &out.prefix_embs,
            &x["train.prefix_embs"],
        );
        assert_close(
            "train.suffix_embs",
            &out.suffix.embs,
            &x["train.suffix_embs"],
        );
        assert_close("train.time_emb", &out.suffix.time_emb, &x["train.time_emb"]);
        assert_close(
            "train.expert_final_norm",
            &out.expert_out,
            &x["train.expert_final_norm"],
        );
        assert_close("train.v_t", &out.v_t, &x["train.v_t"]);
        assert_close_squared(
            "train_loss_per_element",
            &out.per_element,
            &g.outputs["train_loss_per_element"],
        );
    }
    // The joint mask and positions over [prefix ; suffix].
    let prefix = g.model.embed_prefix(&inputs, Mode::Infer).unwrap();
    let suffix = g
        .model
        .suffix
        .forward(&inputs.state, g.input("actions").unwrap(), &t)
        .unwrap();
    let flags = prefix.flags.concat(&suffix.flags).unwrap();
    assert_same_u8(
        "train.att_2d",
        &mask::block_mask(&flags),
        &x["train.att_2d"],
    );
    assert_close(
        "train.position_ids",
        &positions_tensor(&mask::positions(&flags.pad)),
        &x["train.position_ids"],
    );
}

/// `Golden::load` packs the weights for the CPU inference matmul where the CPU has AVX-512;
/// candle's matmul (other CPUs, GPUs, training) must match lerobot as well.
#[test]
fn unpacked_weights_match_too() {
    let g = golden();
    let plain = low_level::lerobot::checkpoint::load_model_with_sizes(
        &dir().join("policy"),
        Some(&dir().join("hf_configs.json")),
        &Device::Cpu,
    )
    .unwrap();
    let inputs = g.model_inputs().unwrap();
    let noise = g.input("sample_noise").unwrap();
    let a = flow::sample_actions(&plain, &inputs, noise).unwrap();
    assert_close(
        "sample_actions (unpacked)",
        &a,
        &g.outputs["sample_actions"],
    );
    let packed = flow::sample_actions(&g.model, &inputs, noise).unwrap();
    assert_close("sample_actions (packed vs unpacked)", &packed, &a);
}

#[test]
fn policy_level_outputs_match() {
    let g = golden();
    let ad = g.model.cfg.action_dim;
    let inputs = g.policy_inputs().unwrap();
    let a = flow::sample_actions(&g.model, &inputs, g.input("sample_noise").unwrap()).unwrap();
    assert_close(
        "policy_predict_action_chunk",
        &a.narrow(2, 0, ad).unwrap(),
        &g.outputs["policy_predict_action_chunk"],
    );
    let out = flow::loss(
        &g.model,
        &inputs,
        &g.padded_raw_actions().unwrap(),
        g.input("train_noise").unwrap(),
        &g.train_time().unwrap(),
        Mode::Infer,
    )
    .unwrap();
    let pe = out.per_element.narrow(2, 0, ad).unwrap();
    assert_close_squared(
        "policy_forward_loss_per_element",
        &pe,
        &g.outputs["policy_forward_loss_per_element"],
    );
    let mean = flow::mean_over_dims(&out.per_element, ad)
        .unwrap()
        .reshape(1)
        .unwrap();
    assert_close(
        "policy_forward_loss",
        &mean,
        &g.outputs["policy_forward_loss"],
    );
    let all = flow::mean_over_dims(
        &flow::loss(
            &g.model,
            &g.model_inputs().unwrap(),
            g.input("actions").unwrap(),
            g.input("train_noise").unwrap(),
            &g.train_time().unwrap(),
            Mode::Infer,
        )
        .unwrap()
        .per_element,
        g.model.cfg.max_action_dim,
    )
    .unwrap();
    assert_close(
        "train_loss_mean_all_dims",
        &all.reshape(1).unwrap(),
        &g.outputs["train_loss_mean_all_dims"],
    );
}

#[test]
fn padding_contents_do_not_matter() {
    // Garbage in the missing camera and in padded token slots must not change the actions.
    let g = golden();
    let mut inputs = g.model_inputs().unwrap();
    let missing = inputs
        .image_masks
        .iter()
        .position(|m| m.iter().any(|&v| !v))
        .unwrap();
    let b = inputs.image_masks[missing]
        .iter()
        .position(|&v| !v)
        .unwrap();
    let img = &inputs.images[missing];
    let noise = Tensor::randn(0f32, 3.0, img.dims(), &Device::Cpu).unwrap();
    let keep: Vec<f32> = (0..img.dim(0).unwrap())
        .map(|i| if i == b { 0.0 } else { 1.0 })
        .collect();
    let keep = Tensor::from_vec(keep, (img.dim(0).unwrap(), 1, 1, 1), &Device::Cpu).unwrap();
    inputs.images[missing] = (img.broadcast_mul(&keep).unwrap()
        + noise.broadcast_mul(&(1.0 - &keep).unwrap()).unwrap())
    .unwrap();
    let mut toks: Vec<Vec<u32>> = inputs.tokens.to_vec2().unwrap();
    for (row, m) in toks.iter_mut().zip(&inputs.token_masks) {
        for (t, &valid) in row.iter_mut().zip(m) {
            if !valid {
                *t = 7;
            }
        }
    }
    let (bb, l) = inputs.tokens.dims2().unwrap();
    inputs.tokens = Tensor::from_vec(toks.concat(), (bb, l), &Device::Cpu).unwrap();
    let out = flow::sample_actions(&g.model, &inputs, g.input("sample_noise").unwrap()).unwrap();
    assert_close(
        "sample_actions with garbage padding",
        &out,
        &g.outputs["sample_actions"],
    );
}

#[test]
fn sizes_come_from_hf_configs() {
    let g = golden();
    let c = &g.model.cfg;
    assert_eq!(
        (
            c.vision.hidden_size,
            c.vision.num_layers,
            c.vision.num_heads,
            c.vision.patch_size
        ),
        (32, 2, 2, 8)
    );
    assert_eq!(
        (
            c.backbone.width,
            c.backbone.num_heads,
            c.backbone.head_dim,
            c.expert.width
        ),
        (64, 8, 16, 32)
    );
    assert_eq!(
        (c.chunk_size, c.num_steps, c.action_dim, c.cameras.len()),
        (8, 4, 6, 2)
    );
}

#[test]
fn reference_check_works_for_other_sizes_cameras_chunks_and_steps() {
    // Made by tests/data/make_golden_gqa_3cam.sh: 3 cameras, 2 KV heads, chunk 5, 3 steps.
    let dir = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/golden_gqa_3cam"
    ));
    let diffs = reference::check(&dir).unwrap();
    assert_eq!(diffs.len(), 8);
    assert_outputs_within(&diffs);
    let g = Golden::load(&dir).unwrap();
    let c = &g.model.cfg;
    assert_eq!(
        (
            c.cameras.len(),
            c.backbone.num_kv_heads,
            c.chunk_size,
            c.num_steps
        ),
        (3, 2, 5, 3)
    );
}
