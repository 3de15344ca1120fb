//! LeRobot v3.0 datasets: a written dataset reads back bit-identically, chunks are padded at
//! episode ends, stats match a direct computation, and bad files give errors naming file and field.

use low_level::lerobot::dataset::{
    DatasetSpec, DatasetWriter, Frame, LeRobotDataset, PromptSource, Relabel, Source,
};
use rand::SeedableRng;

fn spec() -> DatasetSpec {
    DatasetSpec {
        robot_type: "ur5e_sim".into(),
        fps: 20,
        cameras: vec!["base_0_rgb".into(), "wrist_0_rgb".into()],
        image_size: (8, 6),
        state_names: (0..7).map(|i| format!("s{i}")).collect(),
        action_names: (0..7).map(|i| format!("a{i}")).collect(),
        expert_horizon: 0,
        video: None,
    }
}

fn frame(ep: usize, k: usize) -> Frame {
    let v = |off: f32| {
        (0..7)
            .map(|d| ep as f32 * 10.0 + k as f32 + d as f32 * 0.1 + off)
            .collect()
    };
    Frame {
        images: (0..2)
            .map(|c| {
                (0..8 * 6 * 3)
                    .map(|p| ((p * 7 + k * 13 + ep * 31 + c * 101) % 256) as u8)
                    .collect()
            })
            .collect(),
        state: v(0.0),
        action: v(0.5),
        annotation: format!("segment {}", k / 3),
        relabel: None,
    }
}

/// Two episodes of lengths 5 and 4 with two tasks.
fn write(dir: &std::path::Path) -> Vec<Vec<Frame>> {
    let mut w = DatasetWriter::create(dir, spec()).unwrap();
    let mut all = Vec::new();
    for (ep, (len, task)) in [(5, "bus the table"), (4, "set the table")]
        .into_iter()
        .enumerate()
    {
        let frames: Vec<Frame> = (0..len).map(|k| frame(ep, k)).collect();
        for f in &frames {
            w.add_frame(f.clone()).unwrap();
        }
        w.save_episode(task).unwrap();
        all.push(frames);
    }
    let info = w.finish().unwrap();
    assert_eq!(info.total_episodes, 2);
    assert_eq!(info.total_frames, 9);
    all
}

#[test]
fn written_dataset_reads_back_bit_identically() {
    let dir = tempfile::tempdir().unwrap();
    let frames = write(dir.path());
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    assert_eq!(ds.len(), 9);
    assert_eq!(ds.tasks, vec!["bus the table", "set the table"]);
    assert_eq!(ds.episodes.len(), 2);
    assert_eq!((ds.episodes[1].from, ds.episodes[1].to), (5, 9));
    assert_eq!(
        ds.image_keys(),
        [
            "observation.images.base_0_rgb",
            "observation.images.wrist_0_rgb"
        ]
    );
    let mut i = 0;
    for (ep, fs) in frames.iter().enumerate() {
        for (k, f) in fs.iter().enumerate() {
            assert_eq!(ds.state(i), f.state.as_slice());
            assert_eq!(ds.action(i), f.action.as_slice());
            assert_eq!(ds.annotation(i), f.annotation);
            assert_eq!(ds.task(i), ["bus the table", "set the table"][ep]);
            assert_eq!(ds.timestamp(i), k as f32 / 20.0);
            for c in 0..2 {
                let (rgb, size) = ds.image(c, i).unwrap();
                assert_eq!(size, (8, 6));
                assert_eq!(rgb, f.images[c], "episode {ep} frame {k} camera {c}");
            }
            i += 1;
        }
    }
    for f in [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(
        info["features"]["observation.images.base_0_rgb"]["dtype"],
        "image"
    );
    assert_eq!(
        info["features"]["observation.state"]["shape"],
        serde_json::json!([7])
    );
    assert_eq!(info["splits"]["train"], "0:2");
}

#[test]
fn action_chunks_are_padded_at_episode_ends() {
    let dir = tempfile::tempdir().unwrap();
    let frames = write(dir.path());
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    // Frame 3 of episode 0 (length 5): 2 real actions, then the last one repeated.
    let s = ds.sample(3, 4, PromptSource::default(), &mut rng).unwrap();
    assert_eq!(s.action_mask, vec![true, true, false, false]);
    assert_eq!(s.actions[0], frames[0][3].action);
    assert_eq!(s.actions[1], frames[0][4].action);
    assert_eq!(s.actions[2], frames[0][4].action);
    assert_eq!(s.actions[3], frames[0][4].action);
    // The chunk never crosses into the next episode.
    let s = ds.sample(4, 3, PromptSource::default(), &mut rng).unwrap();
    assert_eq!(s.actions[2], frames[0][4].action);
    // First frame of episode 1 sees only its own actions.
    let s = ds.sample(5, 2, PromptSource::default(), &mut rng).unwrap();
    assert_eq!(
        s.actions,
        vec![frames[1][0].action.clone(), frames[1][1].action.clone()]
    );
    assert_eq!(s.action_mask, vec![true, true]);
    assert!(ds.sample(9, 2, PromptSource::default(), &mut rng).is_err());
}

#[test]
fn prompts_mix_task_and_annotation_by_the_configured_probability() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path());
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let count = |p: f64, rng: &mut rand_chacha::ChaCha8Rng| {
        (0..2000)
            .filter(|_| {
                let s = ds
                    .sample(0, 1, PromptSource { annotation_prob: p }, rng)
                    .unwrap();
                s.prompt == "segment 0"
            })
            .count()
    };
    assert_eq!(count(0.0, &mut rng), 0);
    assert_eq!(count(1.0, &mut rng), 2000);
    let half = count(0.5, &mut rng);
    assert!((850..1150).contains(&half), "{half} of 2000");
}

#[test]
fn stats_match_a_direct_computation() {
    let dir = tempfile::tempdir().unwrap();
    let frames = write(dir.path());
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    let all: Vec<&Frame> = frames.iter().flatten().collect();
    for d in 0..7 {
        let mut v: Vec<f64> = all.iter().map(|f| f.state[d] as f64).collect();
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let std = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        v.sort_by(f64::total_cmp);
        let q = |q: f64| {
            let pos = q * (v.len() - 1) as f64;
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
        };
        let st = &ds.stats["observation.state"];
        let close = |a: &serde_json::Value, b: f64| (a.as_f64().unwrap() - b).abs() < 1e-5;
        assert!(close(&st["mean"][d], mean));
        assert!(close(&st["std"][d], std));
        assert!(close(&st["min"][d], v[0]));
        assert!(close(&st["max"][d], v[v.len() - 1]));
        for (key, at) in [
            ("q01", 0.01),
            ("q10", 0.1),
            ("q50", 0.5),
            ("q90", 0.9),
            ("q99", 0.99),
        ] {
            assert!(close(&st[key][d], q(at)), "{key}");
        }
        assert_eq!(st["count"][0], 9);
    }
    let img = &ds.stats["observation.images.wrist_0_rgb"];
    let px: Vec<f64> = all
        .iter()
        .flat_map(|f| f.images[1].chunks(3).map(|p| p[2] as f64 / 255.0))
        .collect();
    let mean = px.iter().sum::<f64>() / px.len() as f64;
    assert!((img["mean"][2][0][0].as_f64().unwrap() - mean).abs() < 1e-9);
}

/// `meta/episodes/*.parquet` has lerobot's columns: the episode's place and, for every numeric
/// feature, `stats/{feature}/{min,max,mean,std,count,q01,q10,q50,q90,q99}` of that episode alone,
/// nested as lerobot nests them (images `[3, 1, 1]`).
#[test]
fn episode_rows_carry_lerobots_per_episode_stats() {
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, Int64Type};
    use arrow_array::Array;
    let dir = tempfile::tempdir().unwrap();
    let frames = write(dir.path());
    let file =
        std::fs::File::open(dir.path().join("meta/episodes/chunk-000/file-000.parquet")).unwrap();
    let batch = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    let features = [
        "observation.images.base_0_rgb",
        "observation.images.wrist_0_rgb",
        "observation.state",
        "action",
        "episode_index",
        "frame_index",
        "index",
        "task_index",
        "timestamp",
    ];
    let stats = [
        "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
    ];
    let mut want: Vec<String> = [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        "meta/episodes/chunk_index",
        "meta/episodes/file_index",
    ]
    .map(String::from)
    .to_vec();
    for f in features {
        for st in stats {
            want.push(format!("stats/{f}/{st}"));
        }
    }
    let schema = batch.schema();
    let mut got: Vec<String> = schema.fields().iter().map(|f| f.name().clone()).collect();
    assert_eq!(got.len(), 99, "{got:?}");
    got.sort();
    want.sort();
    assert_eq!(got, want);

    // Episode 1 alone (4 frames), state dim 3: the median and the 10th percentile as numpy's.
    let col = |name: &str| {
        batch
            .column_by_name(name)
            .unwrap()
            .as_list::<i32>()
            .value(1)
    };
    let mut v: Vec<f64> = frames[1].iter().map(|f| f.state[3] as f64).collect();
    v.sort_by(f64::total_cmp);
    let q = |q: f64| {
        let pos = q * (v.len() - 1) as f64;
        let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
        v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
    };
    for (name, want) in [
        ("stats/observation.state/q50", q(0.5)),
        ("stats/observation.state/q10", q(0.1)),
        ("stats/observation.state/min", v[0]),
        ("stats/observation.state/max", v[3]),
    ] {
        let got = col(name).as_primitive::<Float64Type>().value(3);
        assert!((got - want).abs() < 1e-5, "{name}: {got} vs {want}");
    }
    assert_eq!(
        col("stats/action/count")
            .as_primitive::<Int64Type>()
            .values(),
        &[4]
    );
    assert_eq!(
        col("stats/frame_index/max")
            .as_primitive::<Float64Type>()
            .values(),
        &[3.0]
    );
    // Images: channel-first [3, 1, 1] in [0, 1], this episode's pixels only.
    let img = col("stats/observation.images.wrist_0_rgb/mean");
    let img = img.as_list::<i32>();
    assert_eq!(img.len(), 3);
    let blue = img.value(2);
    let blue = blue.as_list::<i32>().value(0);
    let px: Vec<f64> = frames[1]
        .iter()
        .flat_map(|f| f.images[1].chunks(3).map(|p| p[2] as f64 / 255.0))
        .collect();
    let mean = px.iter().sum::<f64>() / px.len() as f64;
    let got = blue.as_primitive::<Float64Type>().value(0);
    assert!((got - mean).abs() < 1e-9, "{got} vs {mean}");
    assert_eq!(
        col("stats/observation.images.wrist_0_rgb/count")
            .as_primitive::<Int64Type>()
            .values(),
        &[4]
    );
    assert!(
        batch
            .column_by_name("stats/observation.state/q90")
            .unwrap()
            .null_count()
            == 0
    );
}

#[test]
fn bad_files_give_errors_naming_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path());
    let data = dir.path().join("data/chunk-000/file-000.parquet");

    // Truncated parquet.
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let e = LeRobotDataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("file-000.parquet") && e.contains("parquet"),
        "{e}"
    );

    // A foreign parquet (the tasks table) in place of the data file.
    std::fs::copy(dir.path().join("meta/tasks.parquet"), &data).unwrap();
    let e = LeRobotDataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("file-000.parquet") && e.contains("observation.images.base_0_rgb"),
        "{e}"
    );

    // Missing meta file.
    let dir = tempfile::tempdir().unwrap();
    write(dir.path());
    std::fs::remove_file(dir.path().join("meta/tasks.parquet")).unwrap();
    let e = LeRobotDataset::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("tasks.parquet") && e.contains("missing"), "{e}");

    // Mismatched shapes: info.json says the state has 6 values.
    let dir = tempfile::tempdir().unwrap();
    write(dir.path());
    let p = dir.path().join("meta/info.json");
    let text = std::fs::read_to_string(&p).unwrap().replacen(
        "\"shape\": [\n        7\n      ]",
        "\"shape\": [\n        6\n      ]",
        1,
    );
    std::fs::write(&p, text).unwrap();
    let e = LeRobotDataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("file-000.parquet")
            && (e.contains("action") || e.contains("observation.state"))
            && e.contains("info.json says 6"),
        "{e}"
    );

    // Writing over an existing dataset is refused; bad frames are refused.
    assert!(DatasetWriter::create(dir.path(), spec()).is_err());
    let fresh = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create(fresh.path(), spec()).unwrap();
    let mut f = frame(0, 0);
    f.state.pop();
    assert!(w
        .add_frame(f)
        .unwrap_err()
        .to_string()
        .contains("observation.state has 6 values"));
    let mut f = frame(0, 0);
    f.images[1].truncate(10);
    assert!(w
        .add_frame(f)
        .unwrap_err()
        .to_string()
        .contains("wrist_0_rgb"));
    let mut f = frame(0, 0);
    f.action[2] = f32::NAN;
    assert!(w.add_frame(f).is_err());
    assert!(w.save_episode("x").is_err(), "no frames");
}

/// `episodes` episodes of 9 frames each, all "bus the table".
fn write_episodes(root: &std::path::Path, episodes: usize) {
    let mut w = DatasetWriter::create(root, spec()).unwrap();
    for ep in 0..episodes {
        for k in 0..9 {
            w.add_frame(frame(ep, k)).unwrap();
        }
        w.save_episode("bus the table").unwrap();
    }
    w.finish().unwrap();
}

/// The tiny model with the fixture's cameras and 7-dim state and action.
fn fixture_model() -> low_level::Pi0Config {
    let mut model = low_level::Pi0Config::tiny();
    model.cameras = vec!["base_0_rgb".into(), "wrist_0_rgb".into()];
    model.state_dim = 7;
    model.action_dim = 7;
    model
}

/// Datasets are mixed with weights proportional to (training frames)^0.43, and draws follow them.
#[test]
fn datasets_mix_by_frames_to_the_power_0_43() {
    let dir = tempfile::tempdir().unwrap();
    let (big, small) = (dir.path().join("big"), dir.path().join("small"));
    write_episodes(&big, 8);
    write_episodes(&small, 1);
    let cfg = low_level::train::TrainConfig {
        val_fraction: 0.0,
        ..Default::default()
    };
    let model = fixture_model();
    let mix = low_level::train::data::Mixture::open(&[big, small], &cfg, &model).unwrap();
    let (a, b) = (72f64.powf(0.43), 9f64.powf(0.43));
    assert!(
        (mix.weights[0] - a / (a + b)).abs() < 1e-12,
        "{:?}",
        mix.weights
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let draws = mix.draw_train(20_000, &mut rng);
    let share = draws.iter().filter(|(d, _)| *d == 0).count() as f64 / 20_000.0;
    assert!(
        (share - mix.weights[0]).abs() < 0.015,
        "{share} vs {}",
        mix.weights[0]
    );
}

/// The held-out episodes follow `val_seed` when it is set, whatever the training seed, so a
/// fine-tune can keep its parent run's validation episodes unseen.
#[test]
fn the_validation_split_follows_val_seed() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write_episodes(&root, 8);
    let model = fixture_model();
    let split = |seed: u64, val_seed: Option<u64>| {
        let cfg = low_level::train::TrainConfig {
            val_fraction: 0.25,
            seed,
            val_seed,
            ..Default::default()
        };
        let mix = low_level::train::data::Mixture::open(std::slice::from_ref(&root), &cfg, &model)
            .unwrap();
        mix.val_frames().to_vec()
    };
    let parent = split(1, None);
    assert!(!parent[0].is_empty());
    assert_eq!(split(2, Some(1)), parent);
    assert_ne!(
        split(2, None),
        parent,
        "another seed should hold out other episodes"
    );
}

/// With delta actions the norm stats and the batch targets are of (action - state at the chunk's
/// first frame) on the masked dims, over whole chunks; the other dims stay absolute.
#[test]
fn delta_actions_enter_norm_stats_and_targets() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write_episodes(&root, 1);
    let cfg = low_level::train::TrainConfig {
        val_fraction: 0.0,
        ..Default::default()
    };
    let mut model = fixture_model();
    model.chunk_size = 9;
    model.delta_action_mask = model.delta_mask_first(6);
    model.validate().unwrap();
    let mix = low_level::train::data::Mixture::open(&[root], &cfg, &model).unwrap();
    let ns = mix.norm_stats(&model.delta_action_mask);
    // frame(0, k): state[d] = k + 0.1 d, action[d] = state[d] + 0.5, 9 frames. The stats take
    // chunk offsets 0 and 7 (stride 7), clamped at the episode's end: delta on dims 0..6 is
    // min(i + k, 8) - i + 0.5; dim 6 stays absolute, min(i + k, 8) + 0.6 + 0.5.
    let rows: Vec<(f32, f32)> = (0..9)
        .flat_map(|i: usize| {
            [0, 7].map(|k| {
                let j = (i + k).min(8);
                ((j - i) as f32 + 0.5, j as f32 + 1.1)
            })
        })
        .collect();
    let n = rows.len() as f32;
    let mean: f32 = rows.iter().map(|r| r.0).sum::<f32>() / n;
    let std = (rows.iter().map(|r| (r.0 - mean).powi(2)).sum::<f32>() / n).sqrt();
    let mean6: f32 = rows.iter().map(|r| r.1).sum::<f32>() / n;
    for d in 0..6 {
        assert!(
            (ns.actions.mean[d] - mean).abs() < 1e-4,
            "{:?} vs {mean}",
            ns.actions.mean
        );
        assert!(
            (ns.actions.std[d] - std).abs() < 1e-4,
            "{:?} vs {std}",
            ns.actions.std
        );
    }
    assert!(
        (ns.actions.mean[6] - mean6).abs() < 1e-4,
        "{:?}",
        ns.actions.mean
    );
    assert!((ns.state.mean[0] - 4.0).abs() < 1e-5);

    let tok_dir = tempfile::tempdir().unwrap();
    let tok_path = tok_dir.path().join("tokenizer.json");
    low_level::transforms::tokenize::train_word_level(&mix.prompts(), &tok_path).unwrap();
    let tok =
        low_level::transforms::tokenize::PromptTokenizer::from_file(&tok_path, model.max_token_len)
            .unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let batch = mix
        .batch(&[(0, 2)], &model, &tok, &ns, false, &mut rng)
        .unwrap();
    let targets: Vec<Vec<Vec<f32>>> = batch.actions.to_vec3().unwrap();
    // Frame 2 + k's action minus frame 2's state is k + 0.5 (inside the episode: k <= 6).
    for (k, row) in targets[0].iter().enumerate().take(7) {
        let want = (k as f32 + 0.5 - mean) / std;
        assert!(
            (row[0] - want).abs() < 1e-3,
            "step {k}: {} vs {want}",
            row[0]
        );
        let want6 = (2.0 + k as f32 + 1.1 - ns.actions.mean[6]) / ns.actions.std[6];
        assert!(
            (row[6] - want6).abs() < 1e-3,
            "step {k} gripper: {} vs {want6}",
            row[6]
        );
    }
}

/// The open-loop score: the frames that have a full window of recorded actions, the hold-still
/// baseline exactly (frame i + k's action is frame i's state + k + 0.5: 1.5 on average over
/// k = 0, 1, 2), finite model errors, and bad arguments
/// refused by name.
#[test]
fn open_loop_scores_windows_and_the_hold_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root);
    let ds = LeRobotDataset::open(&root).unwrap();
    let cfg = fixture_model();
    let model = low_level::Pi0Model::new(
        &cfg,
        &mut low_level::model::weights::RandomSource::new(
            5,
            low_level::WeightDtype::F32,
            &candle_core::Device::Cpu,
        ),
    )
    .unwrap();
    let tok = dir.path().join("tokenizer.json");
    let prompts: Vec<String> = ["bus the table", "set the table", "segment 0", "segment 1"]
        .map(String::from)
        .into();
    low_level::transforms::tokenize::train_word_level(&prompts, &tok).unwrap();
    let policy = low_level::Policy::new(model, None, Some(&tok)).unwrap();
    // Episodes of 5 and 4 frames; a window of 3 fits frames 0-2 and 5-6; every 2nd: 0, 2, 6.
    let r = low_level::tools::open_loop::open_loop(&policy, &ds, 2, 3, 0).unwrap();
    assert_eq!((r.frames, r.executes), (3, 3));
    assert!(
        r.hold_err.iter().all(|e| (e - 1.5).abs() < 1e-5),
        "{:?}",
        r.hold_err
    );
    for v in [
        &r.annotation_err,
        &r.task_err,
        &r.prompt_effect,
        &r.no_images_err,
        &r.image_effect,
    ] {
        assert_eq!(v.len(), 7);
        assert!(v.iter().all(|e| e.is_finite() && *e >= 0.0), "{v:?}");
    }
    assert!(
        r.prompt_effect.iter().any(|e| *e > 0.0),
        "different prompts give different chunks"
    );
    assert!(
        r.image_effect.iter().any(|e| *e > 0.0),
        "masking the cameras changes the chunk"
    );
    let err = low_level::tools::open_loop::open_loop(&policy, &ds, 0, 3, 0).unwrap_err();
    assert!(err.to_string().contains("every"), "{err}");
    let err = low_level::tools::open_loop::open_loop(&policy, &ds, 1, 6, 0).unwrap_err();
    assert!(err.to_string().contains("no frame"), "{err}");
}

/// A relabelled (DAgger) dataset: each frame's training chunk is the expert chunk stored with it,
/// masked where the expert's plan ends, not the actions that follow; the source column reads
/// back; a frame without its label is refused.
#[test]
fn relabelled_frames_train_on_their_expert_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("dagger");
    let mut spec = spec();
    spec.expert_horizon = 4;
    let mut w = DatasetWriter::create(&root, spec).unwrap();
    let mut unlabelled = frame(0, 0);
    assert!(w.add_frame(unlabelled.clone()).is_err());
    for k in 0..3 {
        let mut f = frame(0, k);
        // Frame k's expert plans k + 2 actions (the last frame's 4, the horizon).
        let chunk: Vec<Vec<f32>> = (0..k + 2)
            .map(|j| {
                (0..7)
                    .map(|d| 100.0 * k as f32 + j as f32 + d as f32 * 0.01)
                    .collect()
            })
            .collect();
        f.action = chunk[0].clone();
        f.relabel = Some(Relabel {
            source: if k == 1 {
                Source::Policy
            } else {
                Source::Expert
            },
            expert_chunk: chunk,
        });
        w.add_frame(f).unwrap();
    }
    unlabelled.relabel = Some(Relabel {
        source: Source::Expert,
        expert_chunk: vec![vec![0.0; 7]; 5],
    });
    assert!(w.add_frame(unlabelled).is_err(), "a chunk past the horizon");
    w.save_episode("bus the table").unwrap();
    w.finish().unwrap();

    let ds = LeRobotDataset::open(&root).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    assert_eq!(ds.source(1), Some("policy"));
    assert_eq!(ds.source(2), Some("expert"));
    let s = ds.sample(1, 6, PromptSource::default(), &mut rng).unwrap();
    assert_eq!(s.action_mask, vec![true, true, true, false, false, false]);
    assert_eq!(s.actions[0][0], 100.0);
    assert_eq!(s.actions[2][1], 102.01);
    assert_eq!(
        s.actions[5], s.actions[2],
        "padded with the plan's last action"
    );
    // The last frame of the episode still has its whole plan: no episode-end padding.
    let s = ds.sample(2, 4, PromptSource::default(), &mut rng).unwrap();
    assert_eq!(s.action_mask, vec![true; 4]);
    assert_eq!(s.actions[3][0], 203.0);
}

/// A 1 KB bit flip inside a data file is named by the checksum check and refused by training;
/// a file added later is named too.
#[test]
fn the_checksum_manifest_names_a_changed_file_and_training_refuses_it() {
    use low_level::lerobot::dataset::checksums::{self, Verified};
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write_episodes(&root, 2);
    let listed = match checksums::verify(&root).unwrap() {
        Verified::Intact(n) => n,
        other => panic!("{other:?}"),
    };
    assert!(listed >= 5, "{listed} files listed");
    let data = root.join("data/chunk-000/file-000.parquet");
    let mut bytes = std::fs::read(&data).unwrap();
    let (mid, end) = (bytes.len() / 2, (bytes.len() / 2 + 1024).min(bytes.len()));
    for b in &mut bytes[mid..end] {
        *b ^= 0x10;
    }
    std::fs::write(&data, &bytes).unwrap();
    let err = checksums::verify(&root).unwrap_err().to_string();
    assert!(
        err.contains("data/chunk-000/file-000.parquet") && err.contains("changed"),
        "{err}"
    );
    let cfg = low_level::train::TrainConfig::default();
    let err =
        low_level::train::data::Mixture::open(std::slice::from_ref(&root), &cfg, &fixture_model())
            .err()
            .expect("training opened a changed dataset")
            .to_string();
    assert!(err.contains("file-000.parquet"), "{err}");

    // Rewritten, it verifies again; an extra file is named.
    checksums::write(&root).unwrap();
    assert!(matches!(checksums::verify(&root), Ok(Verified::Intact(_))));
    std::fs::write(root.join("data/chunk-000/extra.parquet"), b"x").unwrap();
    let err = checksums::verify(&root).unwrap_err().to_string();
    assert!(
        err.contains("extra.parquet") && err.contains("not in"),
        "{err}"
    );
    // No manifest at all: nothing to check, and training goes on (lerobot writes none).
    std::fs::remove_file(root.join(checksums::MANIFEST)).unwrap();
    std::fs::remove_file(root.join("data/chunk-000/extra.parquet")).unwrap();
    assert_eq!(checksums::verify(&root).unwrap(), Verified::NoManifest);
}

/// A dataset as lerobot writes it, with no annotation column: it reads, says it has none, and
/// counts no annotations (not one empty "annotation" covering every frame).
#[test]
fn a_dataset_without_the_annotation_column_says_so() {
    use arrow_array::RecordBatch;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write_episodes(&root, 2);
    let data = root.join("data/chunk-000/file-000.parquet");
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(&data).unwrap(),
    )
    .unwrap()
    .build()
    .unwrap();
    let batches: Vec<RecordBatch> = reader
        .map(|b| {
            let b = b.unwrap();
            let keep: Vec<usize> = (0..b.num_columns())
                .filter(|&i| b.schema().field(i).name() != "annotation")
                .collect();
            b.project(&keep).unwrap()
        })
        .collect();
    let mut w = parquet::arrow::ArrowWriter::try_new(
        std::fs::File::create(&data).unwrap(),
        batches[0].schema(),
        None,
    )
    .unwrap();
    for b in &batches {
        w.write(b).unwrap();
    }
    w.close().unwrap();
    let info_path = root.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"]
        .as_object_mut()
        .unwrap()
        .remove("annotation");
    std::fs::write(&info_path, info.to_string()).unwrap();

    let ds = LeRobotDataset::open(&root).unwrap();
    assert!(!ds.has_annotations());
    assert!(ds.annotation_counts().is_empty());
    assert_eq!(ds.len(), 18);
}

/// A camera stored as video (lerobot's `dtype: video`): one MP4 per episode and camera under
/// `videos/`, the episode's span in it in `meta/episodes`, and frames read back at
/// `from_timestamp + timestamp` within the codec's loss.
#[test]
fn video_datasets_write_and_read_back_at_their_timestamps() {
    use low_level::video::Codec;
    let smooth = |ep: usize, k: usize, c: usize| -> Vec<u8> {
        (0..64 * 64)
            .flat_map(|i| {
                let (x, y) = (i % 64, i / 64);
                [
                    (x * 3 + k * 5) as u8,
                    (y * 3 + ep * 20) as u8,
                    (60 + c * 90) as u8,
                ]
            })
            .collect()
    };
    for codec in [Codec::H264, Codec::Av1] {
        let dir = tempfile::tempdir().unwrap();
        let mut s = spec();
        s.image_size = (64, 64);
        s.video = Some(codec);
        let mut w = DatasetWriter::create(dir.path(), s).unwrap();
        let mut written = Vec::new();
        for (ep, len) in [(0usize, 6usize), (1, 5)] {
            for k in 0..len {
                let mut f = frame(ep, k);
                f.images = (0..2).map(|c| smooth(ep, k, c)).collect();
                written.push(f.clone());
                w.add_frame(f).unwrap();
            }
            w.save_episode("bus the table").unwrap();
        }
        let info = w.finish().unwrap();
        let feature = &info.features["observation.images.wrist_0_rgb"];
        assert_eq!(feature.dtype, "video");
        assert_eq!(feature.info.as_ref().unwrap()["video.codec"], codec.name());
        for file in ["file-000.mp4", "file-001.mp4"] {
            let p = dir
                .path()
                .join("videos/observation.images.base_0_rgb/chunk-000")
                .join(file);
            assert!(p.is_file(), "{}", p.display());
        }
        let ds = LeRobotDataset::open(dir.path()).unwrap();
        assert_eq!(ds.len(), 11);
        for (i, f) in written.iter().enumerate() {
            assert_eq!(ds.state(i), &f.state[..]);
            for c in 0..2 {
                let (rgb, (h, w)) = ds.image(c, i).unwrap();
                assert_eq!((h, w), (64, 64));
                let err = rgb
                    .iter()
                    .zip(&f.images[c])
                    .map(|(a, b)| (*a as f64 - *b as f64).abs())
                    .sum::<f64>()
                    / rgb.len() as f64;
                assert!(
                    err < 4.0,
                    "{codec:?} frame {i} camera {c}: mean error {err}"
                );
            }
        }

        // A missing file, and an episode said to start where its file has no frames.
        let video = dir
            .path()
            .join("videos/observation.images.wrist_0_rgb/chunk-000/file-001.mp4");
        let saved = std::fs::read(&video).unwrap();
        std::fs::remove_file(&video).unwrap();
        let e = LeRobotDataset::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("file-001.mp4"), "{e}");
        std::fs::write(&video, saved).unwrap();
    }
    let mut s = spec();
    s.video = Some(Codec::Av1);
    let e = DatasetWriter::create(tempfile::tempdir().unwrap().path(), s)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("use h264"), "{e}");
}

/// A dataset lerobot 0.6.1 wrote itself with `LeRobotDataset.create(use_videos=True)` (its
/// default AV1, both episodes in one MP4 per camera, so the second starts at its
/// `from_timestamp`), and frames as lerobot's own reader decoded them
/// (`tools/make_lerobot_video_dataset.py`, the fixtures `tests/data/lerobot_video{,-expected}`).
#[test]
fn a_video_dataset_lerobot_wrote_reads_as_lerobot_reads_it() {
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let ds = LeRobotDataset::open(&data.join("lerobot_video")).unwrap();
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data.join("lerobot_video-expected/rows.json")).unwrap(),
    )
    .unwrap();
    let rows = expected["rows"].as_array().unwrap();
    assert_eq!(ds.len(), rows.len());
    assert_eq!(ds.episodes.len(), 2);
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(ds.episode_of(i).episode_index as u64, row["episode_index"]);
        assert_eq!(ds.task(i), row["task"]);
        assert!((ds.timestamp(i) as f64 - row["timestamp"].as_f64().unwrap()).abs() < 1e-6);
        let state: Vec<f32> = serde_json::from_value(row["state"].clone()).unwrap();
        assert_eq!(ds.state(i), &state[..], "row {i}");
    }
    let mut compared = 0;
    for (c, key) in ds.image_keys().to_vec().iter().enumerate() {
        let cam = key.strip_prefix("observation.images.").unwrap();
        for i in 0..ds.len() {
            let png = data.join(format!("lerobot_video-expected/frame{i:02}_{cam}.png"));
            if !png.is_file() {
                continue;
            }
            let (want, _) =
                low_level::lerobot::dataset::decode_png(&std::fs::read(&png).unwrap()).unwrap();
            let (got, (h, w)) = ds.image(c, i).unwrap();
            assert_eq!((h, w), (64, 64));
            // Both decode the same AV1 frames (seen here: identical); FFmpeg builds may round the
            // YUV-to-RGB step differently by a level or two.
            let diff = |a: &[u8], b: &[u8]| {
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (*x as i32 - *y as i32).abs())
                    .max()
                    .unwrap()
            };
            let worst = diff(&got, &want);
            assert!(worst <= 2, "frame {i} {cam}: off by up to {worst}");
            // The square moves 4 px a frame: a neighbouring frame is far off.
            let (next, _) = ds.image(c, (i + 1) % ds.len()).unwrap();
            assert!(
                diff(&next, &want) > 100,
                "frame {i} {cam} looks like its neighbour"
            );
            compared += 1;
        }
    }
    assert_eq!(compared, 10);
}
