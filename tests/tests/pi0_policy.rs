//! The π0 checkpoint path of the episode loop: a tiny random-weight π0 configured for this robot
//! (two cameras, 7-dim state and action), saved as a checkpoint folder, loaded by the orchestrator
//! and driven through an episode. Random weights do not solve the task; this proves the plumbing
//! (observation conversion, tokenization, chunking, action shapes) end to end.

use candle_core::Device;
use low_level::model::weights::RandomSource;
use low_level::{Pi0Config, Pi0Model, Policy, WeightDtype};
use orchestrator::episode::{self, Condition, EndReason, EpisodeConfig, Event};
use orchestrator::models::Models;
use orchestrator::policies::{LowLevel, Pi0Policy, PolicySpec};
use planner::Oracle;

fn tiny_checkpoint(dir: &std::path::Path) {
    tiny_checkpoint_of(dir, &["base_0_rgb", "wrist_0_rgb"]);
}

fn tiny_checkpoint_of(dir: &std::path::Path, cameras: &[&str]) {
    let mut cfg = Pi0Config::tiny();
    cfg.cameras = cameras.iter().map(|c| c.to_string()).collect();
    cfg.state_dim = sim::STATE_DIM;
    cfg.action_dim = sim::ACTION_DIM;
    cfg.max_token_len = 16;
    let model = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(11, WeightDtype::F32, &Device::Cpu),
    )
    .unwrap();
    // A word-level tokenizer over the task's command words.
    let layout = sim::Layout::generate(sim::TaskKind::Bussing, 0);
    let mut words: Vec<String> = layout
        .vocabulary()
        .iter()
        .flat_map(|c| {
            c.to_string()
                .split(' ')
                .map(str::to_string)
                .collect::<Vec<_>>()
        })
        .collect();
    words.sort();
    words.dedup();
    let mut vocab = serde_json::Map::new();
    vocab.insert("<pad>".into(), 0.into());
    vocab.insert("<unk>".into(), 1.into());
    for (i, w) in words.iter().enumerate() {
        vocab.insert(w.clone(), (i + 2).into());
    }
    let tok = serde_json::json!({
        "version": "1.0", "truncation": null, "padding": null, "added_tokens": [],
        "normalizer": null, "pre_tokenizer": {"type": "Whitespace"}, "post_processor": null,
        "decoder": null, "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<unk>"}
    });
    let tok_path = dir.join("tokenizer_src.json");
    std::fs::write(&tok_path, tok.to_string()).unwrap();
    let policy = Policy::new(model, None, Some(&tok_path)).unwrap();
    policy.save(&dir.join("ckpt")).unwrap();
}

#[test]
fn a_pi0_checkpoint_drives_an_episode() {
    let dir = tempfile::tempdir().unwrap();
    tiny_checkpoint(dir.path());
    let policy = Pi0Policy::load(&dir.path().join("ckpt")).unwrap();
    assert_eq!(policy.image_size(), 32);
    assert!(policy.name().starts_with("pi0:"));
    let mut policy = LowLevel::Learned(policy);
    let mut cfg = EpisodeConfig::new("bussing", Condition::Human, 0);
    cfg.max_steps = 40;
    let stop = episode::stop_flag();
    let mut chunk_sizes = Vec::new();
    let report = episode::run(
        &cfg,
        &mut policy,
        &mut Oracle::as_human().into(),
        &stop,
        |e| {
            if let Event::Chunk { actions, .. } = e {
                chunk_sizes.push(*actions);
            }
        },
    )
    .unwrap();
    assert_eq!(report.end, EndReason::StepLimit);
    assert_eq!(report.ticks, 40);
    // Chunks of the checkpoint's H = 8, all executed (n_exec 16 > H).
    assert!(
        chunk_sizes.len() >= 5 && chunk_sizes.iter().all(|&n| n == 8),
        "{chunk_sizes:?}"
    );
    assert_eq!(
        report.commands[0].text,
        sim::Layout::generate(sim::TaskKind::Bussing, 0).oracle_plan()[0].to_string()
    );
}

/// The cameras each frame of an episode held.
struct FrameCameras {
    every: u64,
    seen: std::rc::Rc<std::cell::RefCell<Vec<Vec<String>>>>,
}

impl episode::EpisodeObserver for FrameCameras {
    fn event(&mut self, _: &Event) {}
    fn frame_every(&self) -> u64 {
        self.every
    }
    fn frame(&mut self, _tick: u64, obs: &sim::Observation) {
        self.seen
            .borrow_mut()
            .push(obs.images.iter().map(|(name, _)| name.clone()).collect());
    }
}

/// A checkpoint that takes the table camera gets it rendered, in its own order; a camera of
/// another robot it names stays unrendered (masked, as before); the default pair is not rendered.
#[test]
fn an_episode_renders_the_cameras_its_checkpoint_takes() {
    let dir = tempfile::tempdir().unwrap();
    tiny_checkpoint_of(
        dir.path(),
        &["wrist_0_rgb", "base_1_rgb", "right_wrist_0_rgb"],
    );
    let policy = Pi0Policy::load(&dir.path().join("ckpt")).unwrap();
    assert_eq!(policy.cameras(), ["wrist_0_rgb", "base_1_rgb"]);
    let mut policy = LowLevel::Learned(policy);
    let mut cfg = EpisodeConfig::new("bussing", Condition::Human, 0);
    cfg.max_steps = 12;
    let seen = std::rc::Rc::default();
    let observer = FrameCameras {
        every: 4,
        seen: std::rc::Rc::clone(&seen),
    };
    episode::run_observed(
        &cfg,
        &mut policy,
        &mut Oracle::as_human().into(),
        &episode::stop_flag(),
        observer,
    )
    .unwrap();
    let seen = seen.borrow();
    assert!(seen.len() >= 3, "{seen:?}");
    for frame in seen.iter() {
        assert_eq!(frame, &["wrist_0_rgb", "base_1_rgb"]);
    }
}

#[test]
fn a_missing_checkpoint_is_a_clear_error() {
    let err = "pi0:/nonexistent/ckpt".parse::<PolicySpec>().unwrap_err();
    assert!(err.contains("/nonexistent/ckpt"), "{err}");
    let err = "diffusion".parse::<PolicySpec>().unwrap_err();
    assert!(err.contains("unknown policy"));
}

/// Episodes share one load of a checkpoint: the second episode of a spec reads nothing.
#[test]
fn episodes_of_one_checkpoint_share_one_load() {
    let dir = tempfile::tempdir().unwrap();
    tiny_checkpoint(dir.path());
    let spec: PolicySpec = format!("pi0:{}", dir.path().join("ckpt").display())
        .parse()
        .unwrap();
    let models = Models::new();
    for seed in 0..3 {
        let mut policy = spec.low_level(&models, seed).unwrap();
        let mut cfg = EpisodeConfig::new("bussing", Condition::Human, seed);
        cfg.max_steps = 16;
        let r = episode::run(
            &cfg,
            &mut policy,
            &mut Oracle::as_human().into(),
            &episode::stop_flag(),
            |_| {},
        )
        .unwrap();
        assert_eq!(r.ticks, 16);
        assert_eq!(r.policy, spec.to_string());
    }
    assert_eq!(models.loads(), 1);
}

/// A checkpoint's flow noise comes from the episode's seed: the same seed gives the same chunks
/// call after call, another seed others, so a closed-loop evaluation repeats.
#[test]
fn a_seeded_policy_repeats_its_chunks() {
    let dir = tempfile::tempdir().unwrap();
    tiny_checkpoint(dir.path());
    let policy = std::sync::Arc::new(Policy::load(&dir.path().join("ckpt"), &Device::Cpu).unwrap());
    let obs = low_level::Observation {
        images: Default::default(),
        state: vec![0.1; policy.model.cfg.state_dim],
        prompt: "pick up the red cup".into(),
    };
    let chunks = |seed: u64| -> Vec<low_level::ActionChunk> {
        let mut p = low_level::SeededPolicy::new(policy.clone(), seed);
        (0..3)
            .map(|_| low_level::ChunkPolicy::infer_chunk(&mut p, &obs).unwrap())
            .collect()
    };
    let a = chunks(7);
    assert_eq!(a, chunks(7));
    assert_ne!(a[0], a[1], "each chunk draws fresh noise");
    assert_ne!(a, chunks(8));
}

#[test]
fn an_episode_runs_on_a_policy_server_by_configuration() {
    let dir = tempfile::tempdir().unwrap();
    tiny_checkpoint(dir.path());
    let policy = Policy::load(&dir.path().join("ckpt"), &Device::Cpu).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let cfg = low_level::serving::ServeConfig {
        addr: ([127, 0, 0, 1], 0).into(),
        ..Default::default()
    };
    rt.spawn(low_level::serving::serve(
        std::sync::Arc::new(policy),
        cfg,
        move |a| tx.send(a).unwrap(),
    ));
    let addr = rx.recv_timeout(std::time::Duration::from_secs(10)).unwrap();

    // The same spec string a run, the API or an eval takes.
    let spec: PolicySpec = format!("ws://{addr}").parse().unwrap();
    let mut policy = spec.low_level(&Models::new(), 0).unwrap();
    assert_eq!(
        policy.image_size(),
        32,
        "the server's metadata gives the image size"
    );
    let mut cfg = EpisodeConfig::new("bussing", Condition::Hl, 0);
    cfg.max_steps = 24;
    let mut chunks = 0;
    let report = episode::run(
        &cfg,
        &mut policy,
        &mut Oracle::as_planner_standin().into(),
        &episode::stop_flag(),
        |e| chunks += matches!(e, Event::Chunk { actions: 8, .. }) as usize,
    )
    .unwrap();
    assert_eq!(report.ticks, 24);
    assert_eq!(chunks, 3);
    assert!(report.policy.starts_with("ws://"));
    let spec: PolicySpec = "ws://127.0.0.1:1".parse().unwrap();
    let err = spec.low_level(&Models::new(), 0).err().unwrap();
    assert!(
        err.to_string().contains("connecting to ws://127.0.0.1:1"),
        "{err}"
    );
}

/// The checkpoint the repository ships (`checkpoints/pi0`, trained by `pi0 train`): it loads and
/// gives finite actions of the robot's shape for a held-out scene.
#[test]
fn the_shipped_checkpoint_loads_and_acts() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/pi0");
    let mut policy = Pi0Policy::load(&dir).unwrap();
    let mut world = sim::World::new("bussing", 1000).unwrap();
    let s = policy.image_size();
    assert_eq!(s, 96);
    let obs = world.observe(s, s).unwrap();
    let command = world.oracle_next().unwrap().to_string();
    let chunk = policy.chunk(obs, &command, 50).unwrap();
    assert_eq!(chunk.len(), 50);
    assert!(chunk.iter().flatten().all(|a| a.is_finite()));
    // Joint targets stay near the robot's reach (radians), the gripper in [0, 1] give or take.
    assert!(chunk.iter().flatten().all(|a| a.abs() < 7.0));
}
