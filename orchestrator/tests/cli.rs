//! The `pi0` binary as a user runs it.

use std::process::Command;

fn pi0(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pi0"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("pi0 runs")
}

#[test]
fn sim_render_writes_one_png_per_camera() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frames");
    let o = pi0(&[
        "sim",
        "render",
        "--task",
        "bussing",
        "--seed",
        "3",
        "--size",
        "96",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for cam in ["base_0_rgb", "wrist_0_rgb"] {
        let bytes = std::fs::read(out.join(format!("{cam}.png"))).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
}

#[test]
fn sim_info_prints_layout_prompt_and_plan() {
    let o = pi0(&[
        "sim",
        "info",
        "--task",
        "grocery_bagging",
        "--seed",
        "2",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["prompt"], "bag the groceries");
    let n = v["layout"]["objects"].as_array().unwrap().len();
    assert_eq!(v["oracle_plan"].as_array().unwrap().len(), 2 * n);
    assert!(v["oracle_plan"][0]
        .as_str()
        .unwrap()
        .starts_with("pick up the "));
}

#[test]
fn demo_rolls_the_arm_and_writes_frames() {
    let dir = tempfile::tempdir().unwrap();
    let o = pi0(&[
        "demo",
        "--ticks",
        "12",
        "--every",
        "6",
        "--size",
        "64",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let frames = std::fs::read_dir(dir.path()).unwrap().count();
    assert_eq!(frames, 3 * 2, "ticks 0, 6, 12 for two cameras");
}

#[test]
fn bad_input_exits_nonzero_with_a_clear_message() {
    let o = pi0(&["sim", "render", "--task", "juggling", "--out", "/tmp/never"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("unknown task \"juggling\""), "{err}");
    let o = pi0(&[
        "sim",
        "render",
        "--task",
        "bussing",
        "--size",
        "4096",
        "--out",
        "/tmp/never",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("larger than the offscreen buffer"));
}

#[test]
fn reference_check_matches_lerobot_golden_tensors() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/pi0-reference");
    let o = pi0(&["reference-check", dir]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        out.contains("sample_actions") && out.contains("within 1e-4"),
        "{out}"
    );
    let o = pi0(&["reference-check", "/nonexistent/golden"]);
    assert!(!o.status.success());
}

#[test]
fn collect_writes_a_dataset_that_dataset_info_reads() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bus");
    let o = pi0(&[
        "collect",
        "--task",
        "bussing",
        "--episodes",
        "1",
        "--seed",
        "1",
        "--image-size",
        "32",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = pi0(&["dataset", "info", out.to_str().unwrap(), "--annotations"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(text.contains("episodes  1"), "{text}");
    assert!(text.contains("\"bus the table\""), "{text}");
    assert!(text.contains("pick up the "), "{text}");
    // The same folder again is refused rather than overwritten.
    let o = pi0(&[
        "collect",
        "--task",
        "bussing",
        "--episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("already holds a dataset"));
    let o = pi0(&["dataset", "info", dir.path().to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("info.json"));
}
