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
