//! The device-generic path: what a CUDA device runs (candle's ops and their backward, none of
//! the project's CPU kernels), taken on the CPU by `device::set_portable`. The switch is
//! process-wide, so the tests of this file take turns under one lock.

use std::path::PathBuf;
use std::sync::Mutex;

use candle_core::{Device, Tensor};
use low_level::model::nn::Mode;
use low_level::model::weights::RandomSource;
use low_level::{device, model::flow, tools::reference, Pi0Config, Pi0Model, WeightDtype};

static SWITCH: Mutex<()> = Mutex::new(());

fn with_ops<T>(portable: bool, f: impl FnOnce() -> T) -> T {
    let _turn = SWITCH.lock().unwrap_or_else(|e| e.into_inner());
    device::set_portable(portable);
    let out = f();
    device::set_portable(false);
    out
}

fn dir() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/pi0_reference"
    ))
}

#[test]
fn the_portable_path_matches_lerobot() {
    let diffs = with_ops(true, || reference::check(&dir()).unwrap());
    assert!(diffs.iter().any(|d| d.name == "sample_actions"));
    for d in &diffs {
        eprintln!("{:40} max|diff| = {:.3e}", d.name, d.max_abs_diff);
        // The squared errors inherit twice their operands' error (see tests/golden.rs).
        let tol = if d.name.ends_with("loss_per_element") {
            1e-4
        } else {
            1e-5
        };
        assert!(d.max_abs_diff <= tol, "{}: {:e}", d.name, d.max_abs_diff);
    }
}

/// The loss and every gradient of a training step, on the CPU kernels and on the portable ops.
#[test]
fn the_portable_backward_gives_the_kernels_gradients() {
    let cfg = Pi0Config::tiny();
    let dev = Device::Cpu;
    let b = 2;
    let s = cfg.image_size;
    let inputs = low_level::ModelInputs {
        images: (0..cfg.cameras.len())
            .map(|_| Tensor::rand(-1f32, 1.0, (b, 3, s, s), &dev).unwrap())
            .collect(),
        image_masks: vec![vec![true, false]; cfg.cameras.len()],
        tokens: Tensor::from_vec(
            (0..b * cfg.max_token_len)
                .map(|i| (i * 5 % cfg.vocab_size) as u32)
                .collect::<Vec<_>>(),
            (b, cfg.max_token_len),
            &dev,
        )
        .unwrap(),
        token_masks: vec![vec![true; cfg.max_token_len], {
            let mut m = vec![true; cfg.max_token_len];
            m[cfg.max_token_len - 1] = false;
            m
        }],
        state: Tensor::randn(0f32, 1.0, (b, cfg.max_state_dim), &dev).unwrap(),
    };
    let shape = (b, cfg.chunk_size, cfg.max_action_dim);
    let actions = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
    let noise = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
    let step = |portable: bool| {
        with_ops(portable, || {
            let base =
                Pi0Model::new(&cfg, &mut RandomSource::new(3, WeightDtype::F32, &dev)).unwrap();
            let (model, vars) = base.to_trainable().unwrap();
            let out =
                flow::loss(&model, &inputs, &actions, &noise, &[0.25, 0.8], Mode::Train).unwrap();
            let loss = flow::mean_over_dims(&out.per_element, cfg.action_dim).unwrap();
            let grads = loss.backward().unwrap();
            let g: Vec<(String, Option<Tensor>)> = vars
                .iter()
                .map(|(k, v)| (k.clone(), grads.get(v.as_tensor()).cloned()))
                .collect();
            (loss.to_scalar::<f32>().unwrap(), g)
        })
    };
    let (native_loss, native) = step(false);
    let (portable_loss, portable) = step(true);
    assert!(
        (native_loss - portable_loss).abs() <= 1e-5 * native_loss.abs().max(1.0),
        "loss {native_loss} on the kernels, {portable_loss} portable"
    );
    for ((k, a), (_, b)) in native.iter().zip(&portable) {
        match (a, b) {
            (None, None) => {}
            (Some(a), Some(b)) => {
                let d = low_level::compare::max_abs_diff(k, a, b).unwrap();
                let scale = a
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(
                    d <= 1e-4 * scale.max(1e-3),
                    "{k}: gradients differ by {d:e} (max {scale:e})"
                );
            }
            _ => panic!("{k}: a gradient on one path only"),
        }
    }
}
