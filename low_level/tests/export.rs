//! `pi0 export lerobot`'s folder against what lerobot 0.6.1 itself did with it. The fixture
//! `tests/data/lerobot_export/` was made once with lerobot (its README has the commands): a tiny
//! checkpoint of this project's (delta actions, z-score stats, its own tokenizer), an observation
//! kept as files, a noise, and what lerobot's `PI0Policy.from_pretrained` + processors gave for
//! them from the exported folder: the chunk and the prompt's token ids. `exported/` holds the
//! folder's JSON files as lerobot read them, so a change to what the exporter writes fails here
//! until the fixture is made again with lerobot.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use low_level::{NormMode, Observation, Policy};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/lerobot_export")
}

fn joints() -> Vec<String> {
    [
        "shoulder_pan",
        "shoulder_lift",
        "elbow",
        "wrist_1",
        "wrist_2",
        "wrist_3",
        "gripper",
    ]
    .map(String::from)
    .to_vec()
}

fn npy(path: &Path) -> Vec<Vec<f32>> {
    Tensor::read_npy(path)
        .unwrap()
        .to_dtype(candle_core::DType::F32)
        .unwrap()
        .to_vec2()
        .unwrap()
}

/// The largest difference between two chunks of one shape.
fn max_abs_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!((a.len(), a[0].len()), (b.len(), b[0].len()));
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn an_exported_checkpoint_gives_the_chunk_lerobot_gave_for_it() {
    let f = fixture();
    let original = Policy::load(&f.join("checkpoint"), &Device::Cpu).unwrap();
    let out = tempfile::tempdir().unwrap();
    let done = original
        .export_lerobot(out.path(), Some(&joints()))
        .unwrap();
    assert!(!done.lerobot_sizes);
    assert_eq!(done.warnings.len(), 1, "{:?}", done.warnings); // 4 query heads

    // The files lerobot read, byte for byte in meaning (the tokenizer step names the folder it
    // was written to).
    for name in [
        "config.json",
        "hf_configs.json",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "tokenizer_config.json",
    ] {
        let mut got = json(&out.path().join(name));
        let mut want = json(&f.join("exported").join(name));
        for v in [&mut got, &mut want] {
            if let Some(steps) = v["steps"].as_array_mut() {
                for s in steps {
                    if s["registry_name"] == "tokenizer_processor" {
                        s["config"]["tokenizer_name"] = "FOLDER".into();
                    }
                }
            }
        }
        assert_eq!(got, want, "{name} differs from what lerobot read");
    }

    let obs_dir = f.join("observation");
    let exported = Policy::load(out.path(), &Device::Cpu).unwrap();
    let obs = Observation::from_folder(&obs_dir, &exported.model.cfg.cameras).unwrap();
    assert_eq!(obs.images.len(), 2);
    let noise: Vec<f32> = npy(&f.join("noise.npy")).into_iter().flatten().collect();
    let ours = exported.infer(&obs, Some(&noise)).unwrap().actions;
    let lerobot = npy(&f.join("lerobot_actions.npy"));
    assert_eq!(
        (ours.len(), ours[0].len()),
        (lerobot.len(), lerobot[0].len())
    );
    let worst = max_abs_diff(&ours, &lerobot);
    assert!(worst <= 1e-4, "the chunk differs from lerobot's by {worst}");
    // Loading the export is loading the checkpoint: the same chunk to the last bit.
    let direct = original.infer(&obs, Some(&noise)).unwrap().actions;
    assert_eq!(direct, ours);

    // The prompt's tokens, as lerobot's tokenizer step made them from the exported tokenizer.
    let toks = json(&f.join("lerobot_tokens.json"));
    let tokenizer = low_level::transforms::tokenize::PromptTokenizer::from_file(
        &out.path().join("tokenizer.json"),
        exported.model.cfg.max_token_len,
    )
    .unwrap();
    let t = tokenizer.encode(toks["prompt"].as_str().unwrap()).unwrap();
    let want_ids: Vec<u32> = serde_json::from_value(toks["ids"].clone()).unwrap();
    let want_mask: Vec<u8> = serde_json::from_value(toks["mask"].clone()).unwrap();
    assert_eq!(t.ids, want_ids);
    assert_eq!(
        t.mask,
        want_mask.iter().map(|&m| m == 1).collect::<Vec<_>>()
    );
}

#[test]
fn the_exported_config_has_every_field_lerobot_writes_in_its_order() {
    // lerobot's own `save_pretrained` output (the golden fixture's policy folder).
    let lerobot = json(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pi0_reference/policy/config.json"),
    );
    let policy = Policy::load(&fixture().join("checkpoint"), &Device::Cpu).unwrap();
    let out = tempfile::tempdir().unwrap();
    policy.export_lerobot(out.path(), Some(&joints())).unwrap();
    let ours = json(&out.path().join("config.json"));
    let keys = |v: &serde_json::Value| v.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(keys(&ours), keys(&lerobot));
    assert_eq!(ours["type"], "pi0");
    assert_eq!(ours["use_relative_actions"], true);
    assert_eq!(ours["action_feature_names"], serde_json::json!(joints()));
    assert_eq!(
        keys(&ours["input_features"]),
        [
            "observation.images.base_0_rgb",
            "observation.images.wrist_0_rgb",
            "observation.state"
        ]
    );
}

#[test]
fn what_lerobot_cannot_express_is_refused_by_name() {
    let dir = fixture().join("checkpoint");
    let out = tempfile::tempdir().unwrap();
    let policy = Policy::load(&dir, &Device::Cpu).unwrap();
    // Delta actions need the joints' names, one per action dim, agreeing with the mask.
    let e = policy
        .export_lerobot(out.path(), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("names, so they must be given"), "{e}");
    let e = policy
        .export_lerobot(out.path(), Some(&joints()[..6]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("6 action names for 7 action dims"), "{e}");
    let mut names = joints();
    names.swap(0, 6);
    let e = policy
        .export_lerobot(out.path(), Some(&names))
        .unwrap_err()
        .to_string();
    assert!(e.contains("action 0 (`gripper`) is relative here"), "{e}");
    // openpi's quantile rule has no lerobot mode.
    let model = low_level::lerobot::checkpoint::load_model(&dir, &Device::Cpu).unwrap();
    let stats = low_level::NormStats::load(&dir.join("norm_stats.json")).unwrap();
    let mut quantile = stats.clone();
    for s in [&mut quantile.state, &mut quantile.actions] {
        s.q01 = Some(s.mean.iter().map(|m| m - 1.0).collect());
        s.q99 = Some(s.mean.iter().map(|m| m + 1.0).collect());
    }
    let policy = Policy::with_norm(
        model,
        Some((quantile, NormMode::Quantile, NormMode::MeanStd)),
        Some(&dir.join("tokenizer.json")),
    )
    .unwrap();
    let e = policy
        .export_lerobot(out.path(), Some(&joints()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("openpi's quantile rule"), "{e}");
    // Nothing of an earlier export is left to be read with a new one.
    std::fs::write(out.path().join("hf_configs.json"), "{}").unwrap();
    let policy = Policy::load(&dir, &Device::Cpu).unwrap();
    let e = policy
        .export_lerobot(out.path(), Some(&joints()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("is not empty"), "{e}");
}

/// The same check live, where `scripts/lerobot-venv.sh` has made `.venv-lerobot`: lerobot itself
/// loads a fresh export (not the fixture's copy) and its chunk is compared with ours. Without
/// the venv (CI) it says so and checks nothing; the fixture test above stands in for it there.
#[test]
fn lerobot_itself_loads_a_fresh_export_where_its_venv_exists() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv-lerobot/bin/python");
    if !python.is_file() {
        eprintln!(
            "skipped: no {} (scripts/lerobot-venv.sh makes it)",
            python.display()
        );
        return;
    }
    let f = fixture();
    let policy = Policy::load(&f.join("checkpoint"), &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("export");
    policy.export_lerobot(&out, Some(&joints())).unwrap();
    let actions = dir.path().join("lerobot.npy");
    let o = std::process::Command::new(&python)
        .arg(root.join("tools/check_lerobot_export.py"))
        .arg(&out)
        .args(["--observation", f.join("observation").to_str().unwrap()])
        .args(["--noise", f.join("noise.npy").to_str().unwrap()])
        .args(["--out", actions.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("All keys loaded successfully"), "{stdout}");
    let obs = Observation::from_folder(&f.join("observation"), &policy.model.cfg.cameras).unwrap();
    let noise: Vec<f32> = npy(&f.join("noise.npy")).into_iter().flatten().collect();
    let ours = policy.infer(&obs, Some(&noise)).unwrap().actions;
    let worst = max_abs_diff(&ours, &npy(&actions));
    assert!(
        worst <= 1e-4,
        "lerobot's chunk differs from ours by {worst}"
    );
}
