//! The `pi0` binary as a user runs it.

use std::process::Command;

fn pi0(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pi0"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("pi0 runs")
}

/// A 32 px bussing dataset of `episodes` scripted demonstrations (seed 1) in `out`.
/// The command failed, saying `what`.
/// `pi0` with a command's fixed arguments and a call's own.
fn pi0_with(args: &[&str], more: &[&str]) -> std::process::Output {
    pi0(&[args, more].concat())
}

fn refused(o: std::process::Output, what: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains(what), "{err}");
}

fn collect_bussing(episodes: usize, out: &std::path::Path) {
    let n = episodes.to_string();
    let o = pi0(&[
        "collect",
        "--task",
        "bussing",
        "--episodes",
        &n,
        "--seed",
        "1",
        "--image-size",
        "32",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// One scripted bussing episode (seed 1) collected into `out` with `flags` added.
fn collect_one(flags: &[&str], out: &std::path::Path) -> std::process::Output {
    let mut args = vec![
        "collect",
        "--task",
        "bussing",
        "--episodes",
        "1",
        "--seed",
        "1",
    ];
    args.extend_from_slice(flags);
    args.extend_from_slice(&["--out", out.to_str().unwrap()]);
    pi0(&args)
}

/// A tiny π0 trained `steps` steps (batch 2) on `data` into `out`; returns its EMA weights.
fn train_tiny(data: &std::path::Path, out: &std::path::Path, steps: &str) -> std::path::PathBuf {
    let o = pi0(&[
        "train",
        "--preset",
        "tiny",
        "--data",
        data.to_str().unwrap(),
        "--steps",
        steps,
        "--batch",
        "2",
        "--warmup",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out.join("latest/ema")
}

/// `pi0 sim render` of bussing into `out`, with `flags` added.
fn sim_render(flags: &[&str], out: &std::path::Path) -> std::process::Output {
    let mut args = vec!["sim", "render", "--task", "bussing", "--size", "96"];
    args.extend_from_slice(flags);
    args.extend(["--out", out.to_str().unwrap()]);
    pi0(&args)
}

#[test]
fn sim_render_writes_one_png_per_camera() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frames");
    let o = sim_render(&["--seed", "3"], &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for cam in ["base_0_rgb", "wrist_0_rgb"] {
        let bytes = std::fs::read(out.join(format!("{cam}.png"))).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
    // --cameras renders exactly those named, and names an unknown one.
    let table = dir.path().join("table");
    let o = sim_render(&["--cameras", "base_1_rgb"], &table);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let files: Vec<_> = std::fs::read_dir(&table)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(files, ["base_1_rgb.png"]);
    let o = sim_render(&["--cameras", "top_cam"], &table);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("top_cam"));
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
    refused(o, "larger than the offscreen buffer");
    for args in [
        &["run", "--execute", "0"][..],
        &["eval", "--execute", "51", "--episodes", "1"],
    ] {
        let o = pi0(args);
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("--execute must be 1 to 50"), "{args:?}: {err}");
    }
}

#[test]
fn reference_check_matches_lerobot_golden_tensors() {
    let dir = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../low_level/tests/data/pi0_reference"
    );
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

/// What a GPU runs (candle's ops, no CPU kernels) meets the same golden tensors, and a device
/// this binary cannot use is refused by name.
#[test]
fn reference_check_passes_on_the_portable_ops_and_devices_are_checked() {
    let dir = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../low_level/tests/data/pi0_reference"
    );
    let o = pi0(&["--portable-ops", "reference-check", dir]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.contains("within 1e-4"), "{out}");
    let o = pi0(&["--device", "tpu", "reference-check", dir]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("\"tpu\"") && err.contains("cpu, cuda or cuda:N"),
        "{err}"
    );
    let o = pi0(&["--device", "cuda:7", "reference-check", dir]);
    assert!(!o.status.success(), "there is no GPU 7 here");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--features cuda") || err.contains("no usable GPU 7"),
        "{err}"
    );
}

#[test]
fn collect_writes_a_dataset_that_dataset_info_reads() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bus");
    collect_bussing(1, &out);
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
    refused(o, "already holds a dataset");
    let o = pi0(&["dataset", "info", dir.path().to_str().unwrap()]);
    refused(o, "info.json");
}

#[test]
fn dataset_info_verify_names_a_changed_data_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bus");
    collect_bussing(1, &out);
    let o = pi0(&["dataset", "info", out.to_str().unwrap(), "--verify"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("files match"));
    let data = out.join("data/chunk-000/file-000.parquet");
    let mut bytes = std::fs::read(&data).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x01;
    std::fs::write(&data, &bytes).unwrap();
    let o = pi0(&["dataset", "info", out.to_str().unwrap(), "--verify"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("file-000.parquet") && err.contains("changed"),
        "{err}"
    );
}

#[test]
fn console_starts_an_episode_takes_typed_commands_and_reports_outcomes() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let layout = sim::Layout::generate(sim::TaskKind::GroceryBagging, 1);
    let plan = layout.plan_in_order(&[0]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_pi0"))
        .args(["console", "--data-dir"])
        .arg(dir.path())
        .env("RUST_LOG", "warn")
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let script = format!(
        "help\ncondition human\nseed 1\ntask bag the groceries\nsay {}\nwait\nstatus\nsay {}\nwait\nstatus\nsay\nfly away\nstop\nwait\nstatus\nlist\nquit\n",
        plan[0], plan[1]
    );
    child
        .stdin
        .take()
        .unwrap()
        .write_all(script.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("under human, seed 1 (you give the commands"),
        "{stdout}"
    );
    assert!(
        stdout.contains(&format!("now: {} (from human)", plan[0])),
        "{stdout}"
    );
    assert!(
        stdout.contains(&format!("last: {} -> done", plan[0])),
        "{stdout}"
    );
    assert!(
        stdout.contains(&format!("last: {} -> done", plan[1])),
        "{stdout}"
    );
    assert!(
        stdout.contains("error: unknown command \"fly\""),
        "{stdout}"
    );
    assert!(
        stdout.contains("error: 400 invalid_field (text)"),
        "{stdout}"
    );
    let score = 1.0 / layout.objects.len() as f64;
    assert!(
        stdout.contains(&format!(": stopped, score {score:.2}")),
        "{stdout}"
    );
    assert!(stdout.contains("language following 100%"), "{stdout}");
    // The episode is in the console's store.
    assert!(dir.path().join("pi0.sqlite").is_file());
}

#[test]
fn eval_writes_results_a_table_and_a_chart() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    let o = pi0(&[
        "eval",
        "--tasks",
        "grocery_bagging",
        "--conditions",
        "flat,human,hl",
        "--planner",
        "oracle",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--jobs",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let cells = r["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 3);
    for c in cells {
        assert_eq!(c["episodes"], 2);
        assert_eq!(c["failed"], 0);
        // The scripted expert finishes every scene; the oracle never misleads it.
        assert_eq!(c["progress"]["mean"], 1.0, "{c}");
        match c["condition"].as_str().unwrap() {
            "flat" => assert!(c["language_following"].is_null()),
            _ => assert_eq!(c["language_following"]["mean"], 1.0, "{c}"),
        }
    }
    assert_eq!(r["episodes"].as_array().unwrap().len(), 6);
    let seeds: Vec<u64> = r["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [5, 6, 5, 6, 5, 6]);
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(
        md.contains("| grocery_bagging | hl | 100% [100, 100] | 100% [100, 100] | 2/2 | 0 |"),
        "{md}"
    );
    assert!(md.contains("planner stand-in, not a VLM"));
    let png = std::fs::read(out.join("results.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert_eq!(u32::from_be_bytes(png[16..20].try_into().unwrap()), 1200);
    // Every scene completed: no failures to show.
    assert!(!out.join("failures-grocery_bagging-human.png").exists());

    // Cut short, no scene completes: the cell's contact sheet shows each one's last frame.
    let short = dir.path().join("short");
    let o = pi0(&[
        "eval",
        "--tasks",
        "grocery_bagging",
        "--conditions",
        "human",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--max-steps",
        "45",
        "--out",
        short.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sheet = std::fs::read(short.join("failures-grocery_bagging-human.png")).unwrap();
    assert_eq!(&sheet[1..4], b"PNG");
    // Two tiles side by side.
    assert_eq!(
        u32::from_be_bytes(sheet[16..20].try_into().unwrap()),
        2 * (2 * 144 + 8)
    );
}

#[test]
fn train_checkpoints_and_resumes_exactly() {
    train_resumes_exactly_with(&[]);
}

/// Mixed precision (bf16 products on AMX; plain f32 where the CPU has none) keeps the resume
/// exact: the tile kernels sum in a fixed order whatever the thread count.
#[test]
fn train_with_bf16_products_resumes_exactly() {
    train_resumes_exactly_with(&["--bf16-products"]);
}

/// The device-generic ops (a GPU's path) train and resume exactly too: the batch and noise go
/// to the model's device, candle differentiates the compositions, and AdamW reads any device.
#[test]
fn train_on_the_portable_ops_resumes_exactly() {
    train_resumes_exactly_with(&["--portable-ops"]);
}

/// `--no-augment` is recorded in the run's state, so a resume trains on the frames as recorded too.
#[test]
fn train_without_augmentation_resumes_exactly() {
    train_resumes_exactly_with(&["--no-augment"]);
}

fn train_resumes_exactly_with(flags: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("bus");
    collect_bussing(3, &data);
    let train = |out: &std::path::Path, steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--preset",
            "tiny",
            "--data",
            data.to_str().unwrap(),
            "--steps",
            steps,
            "--batch",
            "2",
            "--warmup",
            "2",
            "--save-every",
            "3",
            "--val-every",
            "3",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        args.extend_from_slice(flags);
        let o = pi0(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    // Six steps straight, and three steps then a resume to six.
    let straight = dir.path().join("straight");
    train(&straight, "6", &[]);
    let split = dir.path().join("split");
    train(&split, "6", &["--stop-at", "3"]);
    let state = std::fs::read_to_string(split.join("latest/train_state.json")).unwrap();
    assert!(state.contains("\"step\": 3"), "{state}");
    let bf16 = flags.contains(&"--bf16-products");
    assert!(
        state.contains(&format!("\"bf16_products\": {bf16}")),
        "{state}"
    );
    let augment = !flags.contains(&"--no-augment");
    assert!(
        state.contains(&format!("\"augment\": {augment}")),
        "{state}"
    );
    train(&split, "6", &["--resume"]);

    let lines = |p: &std::path::Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(p.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let (a, b) = (lines(&straight), lines(&split));
    assert_eq!(a.len(), 6);
    assert_eq!(b.len(), 6);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x["step"], y["step"]);
        assert_eq!(x["lr"], y["lr"], "step {}", x["step"]);
        assert_eq!(x["loss"], y["loss"], "step {}: {x} vs {y}", x["step"]);
        assert_eq!(x["val_loss"], y["val_loss"]);
    }
    assert!(a.iter().all(|l| l["loss"].as_f64().unwrap().is_finite()));
    // Validation on the held-out episodes at the period and at the end only.
    let validated: Vec<u64> = a
        .iter()
        .filter(|l| l["val_loss"].is_f64())
        .map(|l| l["step"].as_u64().unwrap())
        .collect();
    assert_eq!(validated, [3, 6], "{a:?}");
    // Same final weights, EMA and optimizer state, byte for byte.
    for f in [
        "model.safetensors",
        "ema/model.safetensors",
        "optimizer.safetensors",
    ] {
        assert_eq!(
            std::fs::read(straight.join("latest").join(f)).unwrap(),
            std::fs::read(split.join("latest").join(f)).unwrap(),
            "{f} differs after the resume"
        );
    }
    for f in [
        "config.json",
        "norm_stats.json",
        "tokenizer.json",
        "train_state.json",
    ] {
        assert!(straight.join("latest").join(f).is_file(), "{f}");
    }
    let png = std::fs::read(straight.join("loss.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // The checkpoint is a policy the episode loop can load.
    let ckpt = format!("pi0:{}", straight.join("latest").display());
    let o = pi0(&[
        "run",
        "--task",
        "bussing",
        "--condition",
        "hl",
        "--planner",
        "oracle",
        "--policy",
        &ckpt,
        "--max-steps",
        "20",
        "--out",
        dir.path().join("report").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A tiny DAgger round end to end: a π0 checkpoint rolls out (β-mixed with the expert), every
/// visited step is relabelled with the expert's chunk and written as a LeRobot dataset with a
/// source column, the checkpoint fine-tunes on demonstrations plus that data, and the result is
/// evaluated; a second start resumes (nothing redone) and one with other settings is refused.
#[test]
fn dagger_rolls_out_relabels_writes_and_fine_tunes() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("bus");
    collect_bussing(2, &demos);
    let start = dir.path().join("start");
    let policy = train_tiny(&demos, &start, "2");
    let out = dir.path().join("dagger");
    let dagger = |extra: &[&str]| {
        let mut args = vec![
            "dagger",
            "--policy",
            policy.to_str().unwrap(),
            "--demos",
            demos.to_str().unwrap(),
            "--tasks",
            "bussing",
            "--rounds",
            "1",
            "--episodes",
            "2",
            "--beta",
            "0.5",
            "--steps",
            "1",
            "--batch",
            "2",
            "--eval-episodes",
            "1",
            "--max-steps",
            "60",
            "--execute",
            "8",
            "--jobs",
            "2",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        pi0(&args)
    };
    let o = dagger(&[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let round = out.join("round-000");
    let ds = low_level::lerobot::dataset::LeRobotDataset::open(&round.join("data")).unwrap();
    let rollout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(round.join("rollout.json")).unwrap())
            .unwrap();
    assert_eq!(ds.episodes.len(), 2);
    assert_eq!(ds.len(), rollout["frames"].as_u64().unwrap() as usize);
    // Every visited step is a frame or counted unlabelled, over 2 x 60 ticks (fewer where a
    // rollout ended with its object out of reach).
    let visited = ds.len() + rollout["unlabelled"].as_u64().unwrap() as usize;
    if rollout["out_of_reach"] == 0 {
        assert_eq!(visited, 120);
    } else {
        assert!(visited < 120);
    }
    let (mut expert, mut policy_frames) = (0, 0);
    for i in 0..ds.len() {
        match ds.source(i) {
            Some("expert") => expert += 1,
            Some("policy") => policy_frames += 1,
            other => panic!("frame {i}: source {other:?}"),
        }
        let chunk = ds.expert_chunk(i).unwrap();
        assert!(
            !chunk.is_empty() && chunk.len() <= 8,
            "the checkpoint's H = 8"
        );
        assert_eq!(chunk[0], ds.action(i), "the action is the label's first");
        assert!(ds.annotation(i).starts_with("pick up") || ds.annotation(i).starts_with("put"));
    }
    assert_eq!(expert, rollout["expert_frames"].as_u64().unwrap());
    assert_eq!(policy_frames, rollout["policy_frames"].as_u64().unwrap());
    assert!(expert > 0 && policy_frames > 0, "β = 0.5 mixes both");
    // One fine-tuning step, from the checkpoint, on the demonstrations and the new data.
    let metrics = std::fs::read_to_string(round.join("train/metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 1);
    let state = std::fs::read_to_string(round.join("train/latest/train_state.json")).unwrap();
    assert!(state.contains("round-000/data"), "{state}");
    assert!(round.join("eval/results.json").is_file());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dagger.json")).unwrap()).unwrap();
    assert_eq!(
        summary.as_array().unwrap().len(),
        2,
        "the start and round 0"
    );
    assert!(out.join("dagger.png").is_file() && out.join("dagger.md").is_file());

    // Started again: every phase is found done.
    let o = dagger(&[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("already written"));
    assert_eq!(
        std::fs::read_to_string(round.join("train/metrics.jsonl")).unwrap(),
        metrics
    );
    // Other settings on the same folder are refused, naming what differs.
    let o = dagger(&["--beta-decay", "0.9"]);
    refused(o, "beta_decay");
}

/// The looking planner's whole pipeline on a tiny scale: a mixture, a VLM pre-trained on it, the
/// planner fine-tuned from it on the `next` and progress questions, scored with and without the
/// cameras, then an `hl` run whose commands come from it and are judged finished by it.
#[test]
fn the_planner_goes_from_the_mixture_to_an_hl_run_judged_from_the_cameras() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let ok = |o: std::process::Output| {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    ok(pi0(&[
        "mixture",
        "--episodes",
        "3",
        "--image-size",
        "32",
        "--every",
        "60",
        "--out",
        &p("mix"),
    ]));
    let facts = std::fs::read_to_string(dir.path().join("mix/meta/vlm_facts.jsonl")).unwrap();
    let decisions = facts
        .lines()
        .filter(|l| l.contains("\"decision\":true"))
        .count();
    assert!(decisions >= 3 * 4, "{decisions} decision frames");
    // Each frame's commands say whether they ended done: the one in force between decisions is
    // not yet; by a decision, the expert has finished what it was given (all but rare misses).
    let (mut ended, mut done) = (0, 0);
    for line in facts.lines() {
        let f: serde_json::Value = serde_json::from_str(line).unwrap();
        let issued = f["issued"].as_array().unwrap();
        let decision = f["decision"].as_bool().unwrap();
        for (k, c) in issued.iter().enumerate() {
            let finished = c["finished"].as_bool().unwrap();
            if !decision && k + 1 == issued.len() {
                assert!(!finished, "{line}");
            } else {
                ended += 1;
                done += finished as usize;
            }
        }
    }
    assert!(
        ended > 0 && done * 10 >= ended * 9,
        "{done} of {ended} ended done"
    );
    ok(pi0(&[
        "pretrain-vlm",
        "--data",
        &p("mix"),
        "--pi0-preset",
        "tiny",
        "--steps",
        "2",
        "--batch",
        "2",
        "--save-every",
        "2",
        "--score-per-skill",
        "0",
        "--out",
        &p("vlm"),
    ]));
    // Scoring only the skills asked.
    let (vlm, mix) = (p("vlm/latest/ema"), p("mix"));
    let eval_vlm = |skills: &str, more: &[&str]| {
        ok(pi0_with(
            &[
                "eval-vlm",
                "--checkpoint",
                &vlm,
                "--data",
                &mix,
                "--skills",
                skills,
                "--per-skill",
                "2",
            ],
            more,
        ))
    };
    let scores_path = p("scores.json");
    eval_vlm("point,holding", &["--out", &scores_path]);
    let scores: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("scores.json")).unwrap()).unwrap();
    let skills: Vec<&String> = scores["accuracy"].as_object().unwrap().keys().collect();
    assert_eq!(skills, ["holding", "point"], "{scores}");
    // Each point question names an object in view: its grounding is scored too.
    assert_eq!(scores["grounding"]["point"][1], 2, "{scores}");
    let depth_path = p("depth.json");
    eval_vlm(
        "point",
        &[
            "--grounding-by-depth",
            "--grounding-prompt",
            "pick up the {object}",
            "--out",
            &depth_path,
        ],
    );
    let depth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&depth_path).unwrap()).unwrap();
    let layers = depth["grounding_by_depth"].as_array().unwrap();
    assert!(
        !layers.is_empty() && layers.iter().all(|l| l[1] == 2),
        "{depth}"
    );
    let rephrased = &depth["grounding_with_prompt"];
    assert_eq!(rephrased[0], "pick up the {object}", "{depth}");
    assert_eq!(rephrased[2], 2, "{depth}");
    let o = pi0(&[
        "eval-vlm",
        "--checkpoint",
        &vlm,
        "--data",
        &mix,
        "--grounding-prompt",
        "pick up the cup",
    ]);
    refused(o, "names no {object}");
    let o = pi0(&[
        "eval-vlm",
        "--checkpoint",
        &vlm,
        "--data",
        &mix,
        "--grounding-by-depth",
        "--mask-cameras",
    ]);
    refused(o, "drop --mask-cameras");
    let blind = eval_vlm("holding", &["--mask-cameras"]);
    assert!(blind.contains("every camera blank"), "{blind}");
    // The tower probed, from random weights and frozen from the VLM.
    let probe_path = p("probe.json");
    let probe = |more: &[&str]| {
        ok(pi0_with(
            &[
                "probe-vision",
                "--data",
                &mix,
                "--val",
                &mix,
                "--camera",
                "base_0_rgb",
                "--steps",
                "2",
                "--batch",
                "2",
                "--eval-every",
                "1",
                "--eval-frames",
                "3",
                "--out",
                &probe_path,
            ],
            more,
        ));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&probe_path).unwrap()).unwrap();
        v
    };
    let tower = p("tower");
    let random = probe(&["--pi0-preset", "tiny", "--save", &tower]);
    let scores = random["scores"].as_array().unwrap();
    assert_eq!(scores.len(), 2, "{random}");
    assert!(scores[1]["empty_patches"].as_u64().unwrap() > 0, "{random}");
    let frozen = probe(&["--checkpoint", &vlm, "--freeze"]);
    assert_eq!(frozen["config"]["freeze"], true, "{frozen}");
    // The probed tower starts a pre-training run; it cannot restart one that exists.
    let vlm_tower = p("vlm-tower");
    let from_tower = |more: &[&str]| {
        pi0_with(
            &[
                "pretrain-vlm",
                "--pi0-preset",
                "tiny",
                "--init-tower",
                &tower,
                "--steps",
                "1",
                "--batch",
                "2",
                "--score-per-skill",
                "0",
                "--out",
                &vlm_tower,
            ],
            more,
        )
    };
    let o = from_tower(&["--data", &mix, "--grounding-weight=-1"]);
    refused(o, "--grounding-weight -1");
    let o = from_tower(&[
        "--data",
        &mix,
        "--grounding-weight",
        "1",
        "--skills",
        "holding",
    ]);
    refused(o, "--skills asks none");
    ok(from_tower(&["--data", &mix, "--grounding-weight", "0.5"]));
    let state =
        std::fs::read_to_string(dir.path().join("vlm-tower/latest/train_state.json")).unwrap();
    assert!(state.contains("init_tower"), "{state}");
    assert!(state.contains("\"grounding_weight\": 0.5"), "{state}");
    let o = from_tower(&["--resume"]);
    refused(o, "--init-tower");
    let planner_dir = p("planner");
    let planner = |more: &[&str]| {
        pi0_with(
            &[
                "train-planner",
                "--mixture",
                &mix,
                "--val",
                &mix,
                "--init",
                &vlm,
                "--steps",
                "2",
                "--batch",
                "2",
                "--save-every",
                "2",
                "--val-every",
                "2",
                "--out",
                &planner_dir,
            ],
            more,
        )
    };
    let o = planner(&["--grounding-weight", "1", "--skills", "holding,where"]);
    refused(o, "--skills asks none");
    // The planner's next questions ground the object they pick.
    ok(planner(&["--grounding-weight", "1"]));
    let state =
        std::fs::read_to_string(dir.path().join("planner/latest/train_state.json")).unwrap();
    assert!(state.contains("\"grounding_weight\": 1.0"), "{state}");
    let out = ok(pi0(&[
        "eval-planner",
        "--checkpoint",
        &p("planner/latest/ema"),
        "--data",
        &p("mix"),
        "--every",
        "50",
        "--mask-cameras",
        "--out",
        &p("report"),
    ]));
    assert!(out.contains("every camera blank"), "{out}");
    let results: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("report/results.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(results["runs"].as_array().unwrap().len(), 3);
    // The decision points split by the oracle's step; every pick of the oracle's leaves
    // something to put away, which the planner's picks are also scored against.
    let tasks = results["runs"][0]["results"].as_array().unwrap();
    assert!(
        tasks
            .iter()
            .any(|t| t["decisions_by_step"]["pick"]["n"].as_u64() > Some(0)),
        "{results}"
    );
    for task in tasks {
        let by_step = task["decisions_by_step"].as_object().unwrap();
        let n = |t: &serde_json::Value| t["n"].as_u64().unwrap();
        let total: u64 = by_step.values().map(n).sum();
        assert_eq!(total, n(&task["decisions"]), "{task}");
        let left = &task["picks_of_an_object_left"];
        assert_eq!(by_step.get("pick").map_or(0, n), n(left), "{task}");
        assert!(left["correct"].as_u64().unwrap() <= n(left), "{task}");
    }
    ok(pi0(&[
        "run",
        "--task",
        "grocery_bagging",
        "--condition",
        "hl",
        "--policy",
        "expert",
        "--planner",
        &format!("vlm:{}", p("planner/latest/ema")),
        "--max-steps",
        "48",
        "--out",
        &p("run"),
    ]));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("run/report.json")).unwrap())
            .unwrap();
    assert!(
        report["progress"]["judge"]
            .as_str()
            .unwrap()
            .starts_with("vlm ("),
        "{}",
        report["progress"]
    );
    assert_eq!(report["source_privileged"], false);
    let bad = pi0(&[
        "run",
        "--condition",
        "hl",
        "--planner",
        "oracle",
        "--progress",
        "psychic",
        "--out",
        &p("x"),
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("use privileged, vlm or vlm:DIR"));
}

/// `pi0 infer` from a fixed noise: the noise it drew, written out and read back, gives the same
/// chunk to the last bit; a noise of the wrong shape is refused with the shape it wants.
#[test]
fn infer_from_a_fixed_noise_repeats_its_chunk_and_names_a_wrong_shape() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("bus");
    collect_bussing(1, &data);
    let ckpt = dir.path().join("ckpt");
    let policy = train_tiny(&data, &ckpt, "1");
    let infer = |extra: &[&str]| {
        let mut args = vec![
            "infer",
            "--checkpoint",
            policy.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--frame",
            "7",
        ];
        args.extend_from_slice(extra);
        pi0(&args)
    };
    let actions = |o: &std::process::Output| -> serde_json::Value {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        r["actions"].clone()
    };
    let noise = dir.path().join("noise.npy");
    let out = dir.path().join("actions.npy");
    let drawn = actions(&infer(&[
        "--seed",
        "5",
        "--write-noise",
        noise.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let replayed = actions(&infer(&["--noise", noise.to_str().unwrap()]));
    assert_eq!(drawn, replayed, "the same noise gave another chunk");
    assert_ne!(drawn, actions(&infer(&["--seed", "6"])));
    let written = candle_core::Tensor::read_npy(&out).unwrap();
    let rows = drawn.as_array().unwrap();
    assert_eq!(
        written.dims(),
        &[rows.len(), rows[0].as_array().unwrap().len()]
    );
    let n = candle_core::Tensor::read_npy(&noise).unwrap();
    let (h, d) = n.dims2().unwrap();
    let bad = dir.path().join("bad.npy");
    candle_core::Tensor::zeros(
        (h, d - 1),
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .unwrap()
    .write_npy(&bad)
    .unwrap();
    let o = infer(&["--noise", bad.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("this checkpoint takes [{h}, {d}]")),
        "{err}"
    );
}

/// `pi0 run` leaves an episode a person can watch: `episode.mp4` (both cameras, a frame every
/// `--video-every` ticks, the end held for a second) and `timeline.png`; `--video-every 0`
/// writes no video.
#[test]
fn run_writes_an_episode_video_and_a_timeline() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = pi0(&[
        "run",
        "--task",
        "bussing",
        "--condition",
        "human",
        "--policy",
        "expert",
        "--seed",
        "3",
        "--max-steps",
        "120",
        "--video-every",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let ticks = report["ticks"].as_u64().unwrap();
    let (frames, (w, h)) = low_level::video::decode(&out.join("episode.mp4")).unwrap();
    // One frame per 4 ticks (5 per second), then the last one held for a second.
    let taken = ticks / 4;
    assert!(
        (taken..=taken + 2).contains(&(frames.len() as u64 - 5)),
        "{} frames for {ticks} ticks",
        frames.len()
    );
    assert!(
        (frames[1].seconds - 0.2).abs() < 1e-6,
        "{}",
        frames[1].seconds
    );
    // Two square cameras side by side over a caption band.
    assert!(w > h && w % 2 == 0 && h % 2 == 0, "{w}x{h}");
    let png = std::fs::read(out.join("timeline.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    let quiet = dir.path().join("quiet");
    let o = pi0(&[
        "run",
        "--task",
        "bussing",
        "--max-steps",
        "20",
        "--video-every",
        "0",
        "--out",
        quiet.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!quiet.join("episode.mp4").exists());
    assert!(quiet.join("report.json").exists());
}

/// `pi0 collect --video av1` writes lerobot's video layout, which `dataset info` reads and
/// `train` trains on, decoding the cameras at their timestamps.
#[test]
fn collect_writes_a_video_dataset_that_trains() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("bus-video");
    let o = collect_one(&["--image-size", "64", "--video", "av1"], &data);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(data
        .join("videos/observation.images.base_0_rgb/chunk-000/file-000.mp4")
        .is_file());
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("meta/info.json")).unwrap())
            .unwrap();
    let cam = &info["features"]["observation.images.wrist_0_rgb"];
    assert_eq!(cam["dtype"], "video");
    assert_eq!(cam["info"]["video.codec"], "av1");
    let o = pi0(&["dataset", "info", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("episodes  1"));
    train_tiny(&data, &dir.path().join("ckpt"), "1");
}

/// `pi0 export lerobot` names the sim's joints as lerobot's action features (which keeps the
/// gripper absolute, as the checkpoint's delta mask does), the exported folder serves
/// `pi0 infer` with the original's chunk, and a folder in use is refused before anything loads.
#[test]
fn export_lerobot_writes_a_folder_that_infers_as_its_checkpoint() {
    let ckpt = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../low_level/tests/data/lerobot_export");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pi0-lerobot");
    let o = pi0(&[
        "export",
        "lerobot",
        ckpt.join("checkpoint").to_str().unwrap(),
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("hf_configs.json"), "{stdout}");
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["type"], "pi0");
    assert_eq!(
        config["action_feature_names"],
        serde_json::json!(orchestrator::recording::action_names())
    );
    let infer = |checkpoint: &std::path::Path, npy: &std::path::Path| {
        let o = pi0(&[
            "infer",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--observation",
            ckpt.join("observation").to_str().unwrap(),
            "--noise",
            ckpt.join("noise.npy").to_str().unwrap(),
            "--out",
            npy.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read(npy).unwrap()
    };
    assert_eq!(
        infer(&ckpt.join("checkpoint"), &dir.path().join("a.npy")),
        infer(&out, &dir.path().join("b.npy"))
    );
    let o = pi0(&[
        "export",
        "lerobot",
        ckpt.join("checkpoint").to_str().unwrap(),
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("is not empty"), "{stderr}");
}

/// `--cameras` records the table camera; a π0 trained on that dataset takes it (its config
/// names it); a camera the scene lacks, or one named twice, is refused by name.
#[test]
fn collect_records_the_cameras_asked_for_and_train_takes_them() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("bus-table");
    let collect = |cameras: &str, out: &std::path::Path| {
        collect_one(&["--image-size", "32", "--cameras", cameras], out)
    };
    let o = collect("base_1_rgb,wrist_0_rgb", &data);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("meta/info.json")).unwrap())
            .unwrap();
    let features = info["features"].as_object().unwrap();
    assert!(features.contains_key("observation.images.base_1_rgb"));
    assert!(features.contains_key("observation.images.wrist_0_rgb"));
    assert!(!features.contains_key("observation.images.base_0_rgb"));
    let ckpt = train_tiny(&data, &dir.path().join("ckpt"), "1");
    let config = std::fs::read_to_string(ckpt.join("config.json")).unwrap();
    assert!(config.contains("base_1_rgb"), "{config}");
    assert!(!config.contains("base_0_rgb"), "{config}");

    for (bad, says) in [
        (
            "top_0_rgb,wrist_0_rgb",
            "\"top_0_rgb\" is not a camera of the scene",
        ),
        ("wrist_0_rgb,wrist_0_rgb", "names \"wrist_0_rgb\" twice"),
    ] {
        let o = collect(bad, &dir.path().join("bad"));
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{err}");
    }
}
