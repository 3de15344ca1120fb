//! The planner VLM end to end on a tiny fixture dataset: cached greedy decoding equals a full
//! recomputation, training lowers the loss and resumes bit-exactly, and the trained checkpoint
//! answers each scene with its command.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use low_level::lerobot::dataset::{DatasetSpec, DatasetWriter, Frame};
use low_level::model::nn::Mode;
use low_level::model::weights::RandomSource;
use planner::vlm::data::PlannerData;
use planner::vlm::model::{Vlm, VlmInputs, LM};
use planner::vlm::train::{PlannerRun, PlannerTrainConfig};
use planner::vlm::{PlannerTokenizer, VlmConfig, VlmPlanner};

const SIZE: u32 = 32;

/// The largest absolute difference between two tensors of one shape.
fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// A scene whose colour says which command comes next.
fn image(rgb: [u8; 3]) -> Vec<u8> {
    rgb.iter()
        .copied()
        .cycle()
        .take((SIZE * SIZE * 3) as usize)
        .collect()
}

const SEGMENTS: [(&str, [u8; 3]); 3] = [
    ("pick up the red cup", [220, 30, 30]),
    ("put the red cup in the dish bin", [30, 220, 30]),
    ("pick up the blue bowl", [30, 30, 220]),
];

fn fixture(dir: &Path) -> PathBuf {
    let root = dir.join("ds");
    let spec = DatasetSpec {
        robot_type: "test".into(),
        fps: 20,
        cameras: vec!["base_0_rgb".into()],
        image_size: (SIZE, SIZE),
        state_names: vec!["j".into()],
        action_names: vec!["j".into()],
        expert_horizon: 0,
        video: None,
    };
    let mut w = DatasetWriter::create(&root, spec).unwrap();
    for _ in 0..4 {
        for (text, rgb) in SEGMENTS {
            for _ in 0..4 {
                w.add_frame(Frame {
                    images: vec![image(rgb)],
                    state: vec![0.0],
                    action: vec![0.0],
                    annotation: text.into(),
                    relabel: None,
                })
                .unwrap();
            }
        }
        w.save_episode("bus the table").unwrap();
    }
    w.finish().unwrap();
    root
}

fn tiny(vocab: usize) -> VlmConfig {
    VlmConfig {
        vocab_size: vocab,
        ..VlmConfig::tiny()
    }
}

#[test]
fn cached_greedy_decoding_equals_full_recomputation() {
    let cfg = tiny(40);
    let m = Vlm::new(
        &cfg,
        &mut RandomSource::new(3, low_level::WeightDtype::F32, &Device::Cpu),
        LM,
    )
    .unwrap();
    let img = Tensor::randn(0f32, 1.0, (1, 3, 32, 32), &Device::Cpu).unwrap();
    let prompt = vec![2u32, 7, 9, 11, 5];
    // A stop token the model cannot produce: it writes to the length bound.
    let out = m
        .generate(std::slice::from_ref(&img), &prompt, 1000)
        .unwrap();
    assert_eq!(out.len(), cfg.max_target_len);
    // Recompute the whole sequence at once: each generated token is the argmax after its prefix.
    let mut ids = prompt.clone();
    ids.extend(&out);
    let l = ids.len();
    let inputs = VlmInputs {
        images: vec![img],
        tokens: Tensor::from_vec(ids.clone(), (1, l), &Device::Cpu).unwrap(),
        valid: vec![vec![true; l]],
        is_target: vec![(0..l).map(|i| i >= prompt.len()).collect()],
        referents: vec![None],
    };
    let hidden = m.forward_text(&inputs, Mode::Train).unwrap();
    let logits = m.logits(&hidden).unwrap();
    for (k, &tok) in out.iter().enumerate() {
        let p = prompt.len() - 1 + k;
        let arg = logits.get(0).unwrap().get(p).unwrap().argmax(0).unwrap();
        assert_eq!(arg.to_scalar::<u32>().unwrap(), tok, "token {k}");
    }
}

#[test]
fn constrained_decoding_answers_one_of_the_allowed_sequences() {
    let cfg = tiny(40);
    let m = Vlm::new(
        &cfg,
        &mut RandomSource::new(5, low_level::WeightDtype::F32, &Device::Cpu),
        LM,
    )
    .unwrap();
    let allowed = vec![vec![7u32, 8, 3], vec![7, 9, 10, 3], vec![11, 3]];
    for seed in 0..6u64 {
        let img = Tensor::randn(seed as f32 * 0.1, 1.0, (1, 3, 32, 32), &Device::Cpu).unwrap();
        let out = m
            .generate_within(&[img], &[2, 5, 6], 3, Some(&allowed))
            .unwrap();
        let mut with_eos = out.clone();
        with_eos.push(3);
        assert!(allowed.contains(&with_eos), "{out:?}");
    }
    // Sampled at a high temperature (candle-transformers' LogitsProcessor), the answer is
    // still held to the allowed sequences, and over many draws it is not always the same one.
    let img = Tensor::randn(0f32, 1.0, (1, 3, 32, 32), &Device::Cpu).unwrap();
    let mut sampler = candle_transformers::generation::LogitsProcessor::from_sampling(
        7,
        candle_transformers::generation::Sampling::All { temperature: 50.0 },
    );
    let mut seen = std::collections::HashSet::new();
    for _ in 0..24 {
        let mut out = m
            .generate_with(
                std::slice::from_ref(&img),
                &[2, 5, 6],
                3,
                Some(&allowed),
                &mut sampler,
            )
            .unwrap();
        out.push(3);
        assert!(allowed.contains(&out), "{out:?}");
        seen.insert(out);
    }
    assert!(seen.len() > 1, "{seen:?}");
}

#[test]
fn training_lowers_the_loss_resumes_exactly_and_plans() {
    let dir = tempfile::tempdir().unwrap();
    let ds = fixture(dir.path());
    let data = PlannerData::open(std::slice::from_ref(&ds), 0.0, 0).unwrap();
    // 4 episodes x (3 segments + done): decision points are flagged.
    assert_eq!(data.train.iter().filter(|e| e.decision).count(), 16);
    let done = data.train.iter().filter(|e| e.target == "done").count();
    assert_eq!(done, 4);
    // The first frame of the second segment: the pick before it, 4 frames at 20 fps.
    let ex = &data.train[4];
    assert!(ex.decision);
    assert_eq!(
        ex.issued,
        vec![planner::Issued {
            text: "pick up the red cup".into(),
            seconds: 0.2,
            finished: true,
        }]
    );
    assert_eq!(data.train[5].issued.len(), 2, "the one in force, so far");

    let cfg = PlannerTrainConfig {
        steps: 120,
        batch: 8,
        peak_lr: 3e-3,
        end_lr: 3e-4,
        warmup: 10,
        save_every: 60,
        val_every: 0,
        val_fraction: 0.0,
        augment: false,
        image_dropout: 0.0,
        ..Default::default()
    };
    let out = dir.path().join("run");
    let mut run = PlannerRun::new(
        cfg.clone(),
        VlmConfig::tiny(),
        planner::vlm::train::DataSpec::Planner(vec![ds.clone()]),
        &out,
        None,
    )
    .unwrap();
    let mut losses = Vec::new();
    run.run_until(60, |l| losses.push(l.loss)).unwrap();
    // Resume from step 60 in a second run and compare the next steps with the first.
    let mut resumed = PlannerRun::resume(&out).unwrap();
    assert_eq!(resumed.step, 60);
    let a = run.step_once().unwrap();
    let b = resumed.step_once().unwrap();
    assert_eq!(a.loss.to_bits(), b.loss.to_bits(), "resumed step differs");
    run.run_until(120, |l| losses.push(l.loss)).unwrap();
    let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    assert!(last < first * 0.3, "loss {first} -> {last}");

    // The checkpoint plans: each scene's command, then done.
    let planner = VlmPlanner::load(&out.join("latest")).unwrap();
    let mut issued: Vec<planner::Issued> = Vec::new();
    let camera = |rgb| {
        let image = low_level::Image::U8 {
            height: SIZE as usize,
            width: SIZE as usize,
            data: image(rgb),
        };
        std::collections::BTreeMap::from([("base_0_rgb".to_string(), image)])
    };
    for (text, rgb) in SEGMENTS {
        let images = camera(rgb);
        let got = planner
            .next_command("bus the table", &issued, &images)
            .unwrap();
        assert_eq!(got, text);
        issued.push(planner::Issued {
            text: text.to_string(),
            seconds: 0.2,
            finished: true,
        });
    }
    let images = camera(SEGMENTS[2].1);
    assert_eq!(
        planner
            .next_command("bus the table", &issued, &images)
            .unwrap(),
        "done"
    );
    // A tokenizer from the run reads back.
    assert!(PlannerTokenizer::from_file(&out.join("latest/tokenizer.json")).is_ok());
}

/// A Hugging Face PaliGemma folder (`config.json` with `model_type: paligemma`, weights under the
/// hub's names, or nested as newer transformers exports write them) loads through the same code.
#[test]
fn paligemma_folders_load_in_both_key_layouts() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = VlmConfig {
        vocab_size: 40,
        image_size: 32,
        ..VlmConfig::tiny()
    };
    let m = Vlm::new(
        &cfg,
        &mut RandomSource::new(9, low_level::WeightDtype::F32, &Device::Cpu),
        LM,
    )
    .unwrap();
    let tok = PlannerTokenizer::train(
        &["pick up the red cup".to_string()],
        &dir.path().join("t.json"),
    )
    .unwrap();
    let hf = serde_json::json!({
        "model_type": "paligemma",
        "text_config": {"hidden_size": cfg.decoder.width, "intermediate_size": cfg.decoder.mlp_dim,
            "num_hidden_layers": cfg.decoder.depth, "num_attention_heads": cfg.decoder.num_heads,
            "num_key_value_heads": cfg.decoder.num_kv_heads, "head_dim": cfg.decoder.head_dim},
        "vision_config": {"hidden_size": cfg.vision.hidden_size, "intermediate_size": cfg.vision.intermediate_size,
            "num_hidden_layers": cfg.vision.num_layers, "num_attention_heads": cfg.vision.num_heads,
            "patch_size": cfg.vision.patch_size, "image_size": cfg.image_size},
    });
    for nested in [false, true] {
        let d = dir.path().join(if nested { "nested" } else { "hub" });
        std::fs::create_dir_all(&d).unwrap();
        let tensors: std::collections::HashMap<String, Tensor> = m
            .params()
            .unwrap()
            .into_iter()
            .map(|(k, t)| {
                let k = if nested {
                    // transformers >= 4.52: model.vision_tower…, model.language_model.layers…
                    format!(
                        "model.{}",
                        k.replace("language_model.model.", "language_model.")
                    )
                } else {
                    k
                };
                (k, t)
            })
            .collect();
        candle_core::safetensors::save(&tensors, d.join("model.safetensors")).unwrap();
        std::fs::write(d.join("config.json"), hf.to_string()).unwrap();
        std::fs::copy(tok.path(), d.join("tokenizer.json")).unwrap();
        let (loaded, _) = planner::vlm::checkpoint::load(&d, &Device::Cpu).unwrap();
        assert_eq!(loaded.cfg.vocab_size, 40);
        assert_eq!(loaded.cfg.decoder, cfg.decoder);
        let img = Tensor::zeros((1, 3, 32, 32), candle_core::DType::F32, &Device::Cpu).unwrap();
        // The PaliGemma preset writes longer answers than `tiny`; the tokens they share agree.
        let (a, b) = (
            loaded
                .generate(std::slice::from_ref(&img), &[2, 5], 3)
                .unwrap(),
            m.generate(&[img], &[2, 5], 3).unwrap(),
        );
        let n = a.len().min(b.len());
        assert_eq!(a[..n], b[..n]);
    }
}

// ---------------------------------------------------------------------------------------------
// Pre-training on the simulator's mixture, and π0 starting from the result (issue 28).

use planner::vlm::mixture::{FrameFacts, ObjectFacts, FACTS};

/// A mixture of 12 frames: the scene's colour says which object is where, and the facts agree.
fn mixture_fixture(dir: &Path, name: &str) -> PathBuf {
    let root = dir.join(name);
    let spec = DatasetSpec {
        robot_type: "test".into(),
        fps: 20,
        cameras: vec!["base_0_rgb".into()],
        image_size: (SIZE, SIZE),
        state_names: vec!["j".into()],
        action_names: vec!["j".into()],
        expert_horizon: 0,
        video: None,
    };
    let mut w = DatasetWriter::create(&root, spec).unwrap();
    let mut facts = String::new();
    for i in 0..12usize {
        let (cmd, rgb) = SEGMENTS[i % 3];
        w.add_frame(Frame {
            images: vec![image(rgb)],
            state: vec![0.0],
            action: vec![0.0],
            annotation: cmd.into(),
            relabel: None,
        })
        .unwrap();
        let y = 0.1 + 0.25 * (i % 3) as f64;
        let cup = ObjectFacts {
            name: "red cup".into(),
            boxes: [("base_0_rgb".to_string(), Some([y, 0.2, y + 0.2, 0.4]))].into(),
            centres: [("base_0_rgb".to_string(), Some([y + 0.1, 0.3]))].into(),
            at: (i % 3 == 2).then(|| "dish bin".to_string()),
        };
        let f = FrameFacts {
            frame: i,
            task: "bus the table".into(),
            seed: i as u64,
            tick: 0,
            objects: vec![cup],
            absent: vec!["blue cup".into()],
            gripper: [("base_0_rgb".to_string(), Some([0.5, 0.5]))].into(),
            held: (i % 3 == 1).then(|| "red cup".to_string()),
            nearest: Some("red cup".into()),
            issued: vec![planner::Issued {
                text: SEGMENTS[(i + 2) % 3].0.into(),
                seconds: 1.0,
                finished: i % 2 == 0,
            }],
            decision: i % 2 == 0,
            last: None,
            next: cmd.into(),
            destinations: vec!["dish bin".into()],
        };
        facts.push_str(&serde_json::to_string(&f).unwrap());
        facts.push('\n');
        if i % 6 == 5 {
            w.save_episode("bus the table").unwrap();
        }
    }
    w.finish().unwrap();
    std::fs::write(root.join(FACTS), facts).unwrap();
    root
}

/// A mixture run's data at the fixtures' 16 location bins.
fn mixture_spec(
    train: PathBuf,
    val: Option<PathBuf>,
    skills: Vec<planner::vlm::mixture::Skill>,
) -> planner::vlm::train::DataSpec {
    planner::vlm::train::DataSpec::Mixture {
        train,
        val,
        bins: 16,
        skills,
    }
}

fn pretrain_config() -> PlannerTrainConfig {
    PlannerTrainConfig {
        steps: 120,
        batch: 8,
        peak_lr: 3e-3,
        end_lr: 3e-4,
        warmup: 10,
        save_every: 60,
        val_every: 0,
        augment: false,
        ..Default::default()
    }
}

/// The VLM at the tiny π0's shapes, on the fixture's one camera.
fn pi0_shaped() -> (low_level::Pi0Config, VlmConfig) {
    let mut pi0 = low_level::Pi0Config::tiny();
    pi0.cameras = vec!["base_0_rgb".into()];
    let vlm = VlmConfig::for_pi0(&pi0);
    (pi0, vlm)
}

#[test]
fn a_tiny_pretraining_run_lowers_its_loss_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let spec = mixture_spec(
        mixture_fixture(dir.path(), "train"),
        Some(mixture_fixture(dir.path(), "val")),
        Vec::new(),
    );
    let out = dir.path().join("run");
    let (_, shape) = pi0_shaped();
    let mut run = PlannerRun::new(pretrain_config(), shape, spec, &out, None).unwrap();
    // The location tokens are whole tokens of the run's tokenizer.
    assert!(run.tokenizer().vocab_size() > 16);
    let mut losses = Vec::new();
    run.run_until(60, |l| losses.push(l.loss)).unwrap();
    let mut resumed = PlannerRun::resume(&out).unwrap();
    assert_eq!(resumed.step, 60);
    let a = run.step_once().unwrap();
    let b = resumed.step_once().unwrap();
    assert_eq!(a.loss.to_bits(), b.loss.to_bits(), "resumed step differs");
    run.run_until(120, |l| losses.push(l.loss)).unwrap();
    let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    assert!(last < first * 0.5, "loss {first} -> {last}");
    assert!(run.validate().unwrap().is_some());
}

/// Three steps of batch 4 naming the fixture's `base_0_rgb` patches, scored once at the end.
fn tiny_probe(to_put_away: bool) -> planner::vlm::patch_names::ProbeConfig {
    planner::vlm::patch_names::ProbeConfig {
        camera: "base_0_rgb".into(),
        steps: 3,
        batch: 4,
        peak_lr: 1e-2,
        warmup: 0,
        freeze: false,
        eval_every: 0,
        eval_frames: 0,
        seed: 0,
        to_put_away,
    }
}

/// A random VLM at the tiny π0's shapes, its decoder as small as it goes (a probe never runs it).
fn probe_vlm() -> (VlmConfig, Vlm) {
    let (_, mut shape) = pi0_shaped();
    shape.vocab_size = 2;
    let vlm = Vlm::new(
        &shape,
        &mut RandomSource::new(5, low_level::WeightDtype::F32, &Device::Cpu),
        LM,
    )
    .unwrap();
    (shape, vlm)
}

/// A probe trains the tower alone and hands it on: a run from random weights that starts its
/// tower from the probe's has exactly the probe's tower and, everywhere else, exactly the
/// weights the same run from scratch has; another preset's tower is refused by name.
#[test]
fn a_probed_tower_starts_a_pretraining_run_and_nothing_else_changes() {
    use planner::vlm::mixture::MixtureData;
    use planner::vlm::model::VISION;
    use planner::vlm::patch_names::probe;
    let dir = tempfile::tempdir().unwrap();
    let train = mixture_fixture(dir.path(), "train");
    let data = MixtureData::open(&train, 16, &[], 0).unwrap();
    let (_, vlm) = probe_vlm();
    let cfg = tiny_probe(false);
    let probed = probe(&vlm, std::slice::from_ref(&data), &data, &cfg, |_| {}).unwrap();
    assert_eq!(probed.scores.len(), 1);
    // The fixture's one object is the red cup, its centre in one patch of every frame.
    assert_eq!(probed.scores[0].named_patches, 12);
    let tower: std::collections::HashMap<String, Tensor> = probed.tower.into_iter().collect();
    let before: std::collections::HashMap<String, Tensor> =
        vlm.params().unwrap().into_iter().collect();
    assert!(tower.keys().all(|k| k.starts_with(VISION)));
    let moved = tower.iter().any(|(k, t)| max_abs_diff(t, &before[k]) > 0.0);
    assert!(moved, "the probe left the tower as it was");
    let tower_dir = dir.path().join("tower");
    std::fs::create_dir_all(&tower_dir).unwrap();
    candle_core::safetensors::save(&tower, tower_dir.join("model.safetensors")).unwrap();

    let spec = mixture_spec(train, None, Vec::new());
    let (_, shape) = pi0_shaped();
    let scratch = PlannerRun::new(
        pretrain_config(),
        shape.clone(),
        spec.clone(),
        &dir.path().join("scratch"),
        None,
    )
    .unwrap();
    let cfg = PlannerTrainConfig {
        init_tower: Some(tower_dir.clone()),
        ..pretrain_config()
    };
    let from_tower = PlannerRun::new(
        cfg.clone(),
        shape,
        spec.clone(),
        &dir.path().join("t"),
        None,
    )
    .unwrap();
    let a: std::collections::HashMap<String, Tensor> =
        scratch.model().params().unwrap().into_iter().collect();
    let b = from_tower.model().params().unwrap();
    assert_eq!(a.len(), b.len());
    for (k, t) in &b {
        let want = tower.get(k).unwrap_or(&a[k]);
        assert_eq!(max_abs_diff(t, want), 0.0, "{k}");
    }
    assert_eq!(
        b.iter().filter(|(k, _)| tower.contains_key(k)).count(),
        tower.len()
    );
    // The small preset's tower does not fit the tiny one.
    let small = VlmConfig::for_pi0(&low_level::Pi0Config::small());
    let err = match PlannerRun::new(cfg, small, spec, &dir.path().join("s"), None) {
        Ok(_) => panic!("another preset's tower was taken"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("vision_tower"), "{err}");
}

/// A probe trained on what is still to put away, over two mixtures, writes a scene reader:
/// loaded back, it holds the probe's tower and head, and reads a frame's names with them.
#[test]
fn a_to_put_away_probe_over_two_mixtures_writes_a_scene_reader_that_reads_as_it_trained() {
    use planner::vlm::mixture::MixtureData;
    use planner::vlm::patch_names::probe;
    use planner::vlm::SceneReader;
    let dir = tempfile::tempdir().unwrap();
    let (train_root, val_root) = (
        mixture_fixture(dir.path(), "train"),
        mixture_fixture(dir.path(), "val"),
    );
    let open = |root: &Path| MixtureData::open(root, 16, &[], 0).unwrap();
    let (shape, vlm) = probe_vlm();
    let cfg = tiny_probe(true);
    let val = open(&val_root);
    let probed = probe(
        &vlm,
        &[open(&train_root), open(&val_root)],
        &val,
        &cfg,
        |_| {},
    )
    .unwrap();
    assert!(probed.names.to_put_away);
    assert_eq!(probed.names.names, ["red cup"]);
    let s = &probed.scores[0];
    assert_eq!(s.frames_named + s.frames_clear, val.facts.len());
    let out = dir.path().join("reader");
    SceneReader::save(
        &out,
        &shape,
        &probed.tower,
        &probed.head,
        &probed.names,
        "base_0_rgb",
    )
    .unwrap();
    let reader = SceneReader::load(&out, &Device::Cpu).unwrap();
    assert_eq!(reader.camera(), "base_0_rgb");
    // What it reads is the probe's head on the probe's tower.
    let img = val.image("base_0_rgb", 0).unwrap().unwrap();
    let images = [("base_0_rgb".to_string(), img.clone())].into();
    let read = reader.presence(&images).unwrap();
    let trained = Vlm::new(
        &shape,
        &mut planner::vlm::checkpoint::WithTower::open(
            &out,
            RandomSource::new(0, low_level::WeightDtype::F32, &Device::Cpu),
            &Device::Cpu,
        )
        .unwrap(),
        LM,
    )
    .unwrap();
    let s = shape.image_size;
    let x = Tensor::from_vec(
        low_level::transforms::preprocess::image_to_model(&img, "base_0_rgb", s).unwrap(),
        (1, 3, s, s),
        &Device::Cpu,
    )
    .unwrap();
    let tokens = trained.vision.encode(&x, Mode::Infer).unwrap();
    let want = probed.head.presence(&tokens).unwrap()[0][0];
    assert_eq!(read.len(), 1);
    assert_eq!(read[0].0, "red cup");
    assert!((read[0].1 - want).abs() < 1e-6, "{read:?} vs {want}");
}

/// With the tower frozen, its weights leave a run as they came, in the weights and in the EMA,
/// while the rest trains, and the run still resumes exactly.
#[test]
fn a_frozen_tower_keeps_its_weights_while_the_rest_trains_and_resumes_exactly() {
    use planner::vlm::model::VISION;
    let dir = tempfile::tempdir().unwrap();
    let spec = mixture_spec(mixture_fixture(dir.path(), "train"), None, Vec::new());
    let cfg = PlannerTrainConfig {
        freeze_tower: true,
        steps: 6,
        save_every: 3,
        ..pretrain_config()
    };
    let out = dir.path().join("run");
    let (_, shape) = pi0_shaped();
    let mut run = PlannerRun::new(cfg, shape, spec, &out, None).unwrap();
    let before: std::collections::HashMap<String, Tensor> =
        run.model().params().unwrap().into_iter().collect();
    run.run_until(3, |_| {}).unwrap();
    let mut resumed = PlannerRun::resume(&out).unwrap();
    let (a, b) = (run.step_once().unwrap(), resumed.step_once().unwrap());
    assert_eq!(a.loss.to_bits(), b.loss.to_bits(), "resumed step differs");
    let ema = planner::vlm::checkpoint::load(&out.join("latest/ema"), &Device::Cpu)
        .unwrap()
        .0;
    let (mut tower, mut moved) = (0, 0);
    for params in [run.model().params().unwrap(), ema.params().unwrap()] {
        for (k, t) in params {
            if k.starts_with(VISION) {
                tower += 1;
                assert_eq!(max_abs_diff(&t, &before[&k]), 0.0, "{k} moved");
            } else if max_abs_diff(&t, &before[&k]) > 0.0 {
                moved += 1;
            }
        }
    }
    assert!(
        tower > 0 && moved > 0,
        "{tower} tower weights, {moved} others moved"
    );
}

/// Saves a VLM of random weights at the tiny π0's shapes, with a tokenizer, into `dir`.
fn saved_vlm(dir: &Path) -> Vlm {
    let corpus = vec![
        "pick up the red cup".to_string(),
        "bus the table".to_string(),
    ];
    let tok = PlannerTokenizer::train(&corpus, &dir.join("tok.json")).unwrap();
    let (_, mut shape) = pi0_shaped();
    shape.vocab_size = tok.vocab_size();
    let vlm = Vlm::new(
        &shape,
        &mut RandomSource::new(11, low_level::WeightDtype::F32, &Device::Cpu),
        LM,
    )
    .unwrap();
    planner::vlm::checkpoint::save(&dir.join("vlm"), &vlm, tok.path()).unwrap();
    vlm
}

#[test]
fn init_vlm_takes_exactly_the_vlms_tensors_and_leaves_the_expert_fresh() {
    use low_level::model::weights::{paligemma_names, VlmInitSource};
    let dir = tempfile::tempdir().unwrap();
    let vlm = saved_vlm(dir.path());
    let vlm_params: std::collections::HashMap<String, Tensor> =
        vlm.params().unwrap().into_iter().collect();
    let (mut pi0_cfg, _) = pi0_shaped();
    pi0_cfg.vocab_size = vlm.cfg.vocab_size;
    let fresh = RandomSource::new(12, low_level::WeightDtype::F32, &Device::Cpu);
    let mut src = VlmInitSource::open(
        &dir.path().join("vlm/model.safetensors"),
        fresh,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(src.vocab_size().unwrap(), vlm.cfg.vocab_size);
    let pi0 = low_level::Pi0Model::new(&pi0_cfg, &mut src).unwrap();
    // Every VLM tensor is taken once, under its π0 name, with its values.
    assert_eq!(src.from_vlm.len(), vlm_params.len(), "{:?}", src.from_vlm);
    let params: std::collections::HashMap<String, Tensor> =
        pi0.params().unwrap().into_iter().collect();
    for key in &src.from_vlm {
        let name = &paligemma_names(key).unwrap()[0];
        let (a, b) = (&params[key], &vlm_params[name]);
        assert_eq!(max_abs_diff(a, b), 0.0, "{key}");
    }
    // Everything else is fresh: the expert, the action and state projections, the time MLP.
    assert!(src.fresh_keys.iter().all(|k| paligemma_names(k).is_none()));
    assert!(src
        .fresh_keys
        .iter()
        .any(|k| k.starts_with(low_level::model::weights::keys::EXPERT)));
    assert_eq!(src.from_vlm.len() + src.fresh_keys.len(), params.len());
}

#[test]
fn a_train_run_with_init_vlm_starts_from_the_vlm_and_its_tokenizer() {
    let dir = tempfile::tempdir().unwrap();
    let vlm = saved_vlm(dir.path());
    let ds = fixture(dir.path());
    let (mut pi0_cfg, _) = pi0_shaped();
    pi0_cfg.state_dim = 1;
    pi0_cfg.action_dim = 1;
    let cfg = low_level::train::TrainConfig {
        steps: 2,
        batch: 2,
        val_every: 0,
        init_vlm: Some(dir.path().join("vlm")),
        ..Default::default()
    };
    let out = dir.path().join("pi0");
    let run = low_level::train::Run::new(cfg, pi0_cfg, &[ds], &out, None, None).unwrap();
    assert_eq!(run.model_cfg.vocab_size, vlm.cfg.vocab_size);
    assert_eq!(
        std::fs::read(out.join("tokenizer.json")).unwrap(),
        std::fs::read(dir.path().join("vlm/tokenizer.json")).unwrap()
    );
    let saved = run.save().unwrap();
    let model = low_level::lerobot::checkpoint::load_model(&saved, &Device::Cpu).unwrap();
    let params: std::collections::HashMap<String, Tensor> =
        model.params().unwrap().into_iter().collect();
    let key = format!("{}embed_tokens.weight", low_level::model::weights::keys::LM);
    let vlm_embed = vlm
        .params()
        .unwrap()
        .into_iter()
        .find(|(k, _)| k == "language_model.model.embed_tokens.weight")
        .unwrap()
        .1;
    assert_eq!(max_abs_diff(&params[&key], &vlm_embed), 0.0);
}

/// The planner fine-tunes from a pre-trained VLM on the mixture's `next` and progress
/// questions: the words of its prompts the VLM's tokenizer lacks (the durations) are added with
/// new embedding rows, the pre-trained rows and every other weight start as they were, and only
/// the asked skills are drawn.
#[test]
fn a_fine_tune_adds_the_words_its_data_needs_and_keeps_the_pretrained_weights() {
    use planner::vlm::mixture::Skill;
    let dir = tempfile::tempdir().unwrap();
    let base = saved_vlm(dir.path());
    let base_dir = dir.path().join("vlm");
    let base_tok = PlannerTokenizer::from_file(&base_dir.join("tokenizer.json")).unwrap();
    let spec = mixture_spec(
        mixture_fixture(dir.path(), "train"),
        None,
        vec![Skill::Next, Skill::Holding, Skill::Where],
    );
    let (_, shape) = pi0_shaped();
    let out = dir.path().join("planner");
    let mut run = PlannerRun::new(pretrain_config(), shape, spec, &out, Some(&base_dir)).unwrap();
    let planner::vlm::train::RunData::Mixture { train, .. } = &run.data else {
        panic!("a mixture run")
    };
    assert!(train
        .examples
        .iter()
        .all(|e| matches!(e.skill, Skill::Next | Skill::Holding | Skill::Where)));
    assert!(train.examples.iter().any(|e| e.skill == Skill::Next
        && e.prompt.starts_with("next : bus the table | ")
        && e.prompt.ends_with(" 1 s")));
    let tok = run.tokenizer();
    assert!(tok.vocab_size() > base_tok.vocab_size());
    // The words the base knew keep their ids.
    let row = base_tok
        .row("bus the table", "pick up the red cup", 8, 8)
        .unwrap();
    assert_eq!(
        tok.row("bus the table", "pick up the red cup", 8, 8)
            .unwrap(),
        row
    );
    let m = run.model();
    assert_eq!(m.cfg.vocab_size, tok.vocab_size());
    let old = base.embed_tokens.dims2().unwrap().0;
    let kept = m.embed_tokens.narrow(0, 0, old).unwrap();
    assert_eq!(max_abs_diff(&kept, &base.embed_tokens), 0.0);
    let base_params: std::collections::HashMap<String, Tensor> =
        base.params().unwrap().into_iter().collect();
    for (k, t) in m.params().unwrap() {
        if k.ends_with("embed_tokens.weight") {
            continue;
        }
        assert_eq!(max_abs_diff(&t, &base_params[&k]), 0.0, "{k}");
    }
    // It trains, and saves a checkpoint whose planner reads the new words.
    run.run_until(2, |_| {}).unwrap();
    run.save().unwrap();
    let p = VlmPlanner::load(&out.join("latest/ema")).unwrap();
    assert!(p.config().max_prompt_len >= 64);
}

/// The grounding loss is the cross-entropy of the referent among its own camera's image tokens,
/// scored by the dot product with the prompt's last token's output, over the rows that have a
/// referent; `grounded` picks within the same camera, and the answer's loss is unchanged.
#[test]
fn the_grounding_loss_scores_the_referent_among_its_cameras_tokens() {
    let tok = PlannerTokenizer::train_with_added(
        &[
            "base : point red cup".to_string(),
            "wrist : list".to_string(),
        ],
        &planner::vlm::locations::tokens(16),
        &tempfile::tempdir().unwrap().path().join("tokenizer.json"),
    )
    .unwrap();
    let cfg = VlmConfig {
        cameras: vec!["base_0_rgb".into(), "wrist_0_rgb".into()],
        ..tiny(tok.vocab_size())
    };
    let m = Vlm::new(
        &cfg,
        &mut RandomSource::new(3, low_level::WeightDtype::F32, &Device::Cpu),
        LM,
    )
    .unwrap();
    let rows = [
        "base : point red cup",
        "base : point red cup",
        "wrist : list",
    ]
    .iter()
    .map(|p| tok.row(p, "<loc0003><loc0007>", 16, 8).unwrap())
    .collect();
    let shades: Vec<Vec<f32>> = (0..2)
        .map(|c| {
            (0..3 * 3 * 32 * 32)
                .map(|i| ((i * (7 + c)) % 13) as f32 / 6.5 - 1.0)
                .collect()
        })
        .collect();
    let mut inputs = VlmInputs::assemble(shades, rows, 32).unwrap();
    // Four tokens a camera: the first row names base's patch 1, the second wrist's patch 2.
    inputs.referents = vec![Some(1), Some(6), None];
    let losses = m.losses(&inputs, Mode::Infer).unwrap();
    let answer = m.loss(&inputs, Mode::Infer).unwrap();
    assert_eq!(max_abs_diff(&losses.answer, &answer), 0.0);

    let (img, text) = m.forward_all(&inputs, Mode::Infer).unwrap();
    let (img, text) = (
        img.to_vec3::<f32>().unwrap(),
        text.to_vec3::<f32>().unwrap(),
    );
    let mut nll = 0.0f64;
    let mut argmax = Vec::new();
    for (r, (camera, target)) in [(0usize, 1usize), (1, 2)].into_iter().enumerate() {
        let q = inputs.is_target[r].iter().position(|&t| t).unwrap() - 1;
        let scores: Vec<f64> = (0..4)
            .map(|p| {
                let key = &img[r][camera * 4 + p];
                let dot: f64 = key
                    .iter()
                    .zip(&text[r][q])
                    .map(|(a, b)| (*a as f64) * (*b as f64))
                    .sum();
                dot / (48f64).sqrt()
            })
            .collect();
        let max = scores.iter().cloned().fold(f64::MIN, f64::max);
        let lse = max + scores.iter().map(|s| (s - max).exp()).sum::<f64>().ln();
        nll += lse - scores[target];
        let best = (0..4)
            .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
            .unwrap();
        argmax.push(Some(camera * 4 + best));
    }
    let got = losses.grounding.unwrap().to_scalar::<f32>().unwrap() as f64;
    assert!((got - nll / 2.0).abs() < 1e-4, "{got} vs {}", nll / 2.0);
    argmax.push(None);
    assert_eq!(m.grounded(&inputs).unwrap(), argmax);
    // The whole depth is the model itself; a shorter stack reads its own outputs; none or more
    // layers than the decoder has are refused.
    let depth = cfg.decoder.depth;
    let full = m.first_layers(depth).unwrap();
    assert_eq!(full.grounded(&inputs).unwrap(), argmax);
    let first = m.first_layers(1).unwrap();
    assert_eq!(first.decoder.layers.len(), 1);
    assert_eq!(first.grounded(&inputs).unwrap().len(), 3);
    assert!(m.first_layers(0).is_err() && m.first_layers(depth + 1).is_err());

    inputs.referents = vec![None; 3];
    assert!(m.losses(&inputs, Mode::Infer).unwrap().grounding.is_none());
}

/// With a grounding weight the mixture's detect and point questions train it: the logged
/// grounding loss falls, the answers' loss still falls, and the run resumes bit-exactly.
#[test]
fn a_pretraining_run_with_the_grounding_loss_learns_it_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let spec = mixture_spec(
        mixture_fixture(dir.path(), "train"),
        None,
        vec![
            planner::vlm::mixture::Skill::Detect,
            planner::vlm::mixture::Skill::Point,
        ],
    );
    let cfg = PlannerTrainConfig {
        grounding_weight: 1.0,
        steps: 80,
        save_every: 40,
        ..pretrain_config()
    };
    let out = dir.path().join("run");
    let (_, shape) = pi0_shaped();
    let mut run = PlannerRun::new(cfg, shape, spec, &out, None).unwrap();
    let mut logs = Vec::new();
    run.run_until(40, |l| logs.push(l.clone())).unwrap();
    let mut resumed = PlannerRun::resume(&out).unwrap();
    assert_eq!(resumed.cfg.grounding_weight, 1.0);
    let (a, b) = (run.step_once().unwrap(), resumed.step_once().unwrap());
    assert_eq!(a.loss.to_bits(), b.loss.to_bits(), "resumed step differs");
    assert_eq!(
        a.aux_loss.map(f64::to_bits),
        b.aux_loss.map(f64::to_bits),
        "resumed grounding loss differs"
    );
    logs.push(a);
    run.run_until(80, |l| logs.push(l.clone())).unwrap();
    let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len().max(1) as f64;
    // Points and detections of the cup name it; detections of the absent cup name nothing.
    let aux =
        |ls: &[low_level::train::StepLog]| mean(ls.iter().filter_map(|l| l.aux_loss).collect());
    assert!(logs.iter().filter(|l| l.aux_loss.is_some()).count() > 70);
    let (first, last) = (aux(&logs[..10]), aux(&logs[70..]));
    assert!(last < first * 0.5, "grounding loss {first} -> {last}");
    let answer = |ls: &[low_level::train::StepLog]| mean(ls.iter().map(|l| l.loss).collect());
    let (first, last) = (answer(&logs[..10]), answer(&logs[70..]));
    assert!(last < first * 0.5, "answer loss {first} -> {last}");
}
