//! The hierarchy's top with the shipped planner checkpoint: the in-house VLM as a command source
//! that decides from the cameras alone, the `openai` backend driving an HL episode through
//! `pi0 serve-planner`'s real HTTP server (the project's own VLM behind the chat-completions
//! shape), not a mock, and the grammar the planners answer within.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use orchestrator::episode::{self, Condition, EpisodeConfig};
use orchestrator::planners::grammar;
use orchestrator::policies::LowLevel;
use planner::openai::{OpenAiConfig, OpenAiPlanner, Templates};
use planner::vlm::VlmPlanner;
use planner::{CommandSource, PlanContext, Proposal, Source};

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/planner")
}

fn grammar_commands() -> BTreeSet<String> {
    grammar().commands().into_iter().collect()
}

/// `pi0 serve-planner` in-process on a free loopback port; returns its `/v1` URL.
fn serve(api_key: Option<&str>) -> String {
    let planner = VlmPlanner::load(&shipped())
        .unwrap()
        .with_grammar(&grammar())
        .unwrap();
    let router = planner::server::router(planner, "pi0-planner", api_key.map(Into::into));
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(planner::server::serve(
            "127.0.0.1:0".parse().unwrap(),
            router,
            move |addr| tx.send(addr).unwrap(),
        ))
        .unwrap();
    });
    format!("http://{}/v1", rx.recv().unwrap())
}

#[test]
fn the_grammar_is_the_worlds_every_command_and_the_decoder_answers_nothing_else() {
    let world: BTreeSet<String> = sim::Command::grammar()
        .iter()
        .map(|c| c.to_string())
        .collect();
    assert_eq!(grammar_commands(), world);
    // The planner reads each of the world's commands as the step the world means by it.
    let g = grammar();
    for c in sim::Command::grammar() {
        let text = c.to_string();
        let step = g.step(&text);
        let want = match &c {
            sim::Command::Pick { object } => planner::Step::Pick(object),
            sim::Command::Place { object, .. } => planner::Step::Place(object),
        };
        assert_eq!(step, Some(want), "{c}");
    }
    // Every command (and done) is spelled by the shipped planner's tokenizer, no word unknown,
    // and reads back as itself: the constrained decoder can produce each one.
    let planner = VlmPlanner::load(&shipped()).unwrap();
    let tok = planner.tokenizer();
    let mut answers: Vec<String> = world.iter().cloned().collect();
    answers.push("done".into());
    let seqs = tok.answers(&answers).unwrap();
    let unk = 1;
    for (a, s) in answers.iter().zip(&seqs) {
        assert!(
            !s.contains(&unk),
            "{a:?} has a word the planner does not know"
        );
        assert_eq!(&tok.decode(&s[..s.len() - 1]).unwrap(), a);
    }
    // Held to the grammar, whatever the images and the history, the answer is one of them.
    let planner = planner.with_grammar(&grammar()).unwrap();
    let allowed: BTreeSet<&String> = answers.iter().collect();
    for seed in 0..6u64 {
        let task = sim::TaskKind::ALL[seed as usize % 3];
        let mut world = sim::World::new(task.name(), 3000 + seed).unwrap();
        let s = planner.config().image_size as u32;
        let mut images = orchestrator::policies::model_images(world.observe(s, s).unwrap());
        if seed % 2 == 1 {
            // Scrambled cameras: still an answer of the grammar.
            for img in images.values_mut() {
                if let low_level::Image::U8 { data, .. } = img {
                    data.iter_mut()
                        .enumerate()
                        .for_each(|(i, v)| *v = (i * 97 % 251) as u8);
                }
            }
        }
        let issued = vec![planner::Issued {
            text: "pick up the cyan apple".into(),
            seconds: seed as f64 * 7.0,
            finished: seed % 3 == 0,
        }];
        let got = planner
            .next_command(world.prompt(), &issued, &images)
            .unwrap();
        assert!(
            allowed.contains(&got),
            "{got:?} is not a command of the world"
        );
        // A finished pick is followed by a place of its object.
        if issued[0].finished {
            assert!(got.starts_with("put the cyan apple "), "{got:?}");
        }
    }
}

/// A source that records what it is shown and cycles through fixed commands.
struct Spy {
    seen: Arc<Mutex<Vec<PlanContext>>>,
    commands: [String; 2],
    k: usize,
}

impl CommandSource for Spy {
    fn name(&self) -> &str {
        "spy"
    }
    fn image_size(&self) -> Option<u32> {
        Some(32)
    }
    fn replan_chunks(&self) -> usize {
        6
    }
    fn propose(&mut self, ctx: &PlanContext) -> planner::Result<Proposal> {
        self.seen.lock().unwrap().push(ctx.clone());
        self.k += 1;
        Ok(Proposal::Command(self.commands[self.k % 2].clone()))
    }
}

#[test]
fn a_planner_under_hl_is_shown_nothing_of_the_worlds_state() {
    let seen = Arc::new(Mutex::new(Vec::new()));
    // A pick the expert finishes (the scene's first), and a place it cannot carry out.
    let first = sim::World::new("bussing", 1000)
        .unwrap()
        .oracle_next()
        .unwrap()
        .to_string();
    let mut source: Source = Spy {
        seen: seen.clone(),
        commands: ["put the cyan apple in the bag".into(), first.clone()],
        k: 0,
    }
    .into();
    assert!(!source.is_privileged());
    let mut cfg = EpisodeConfig::new("bussing", Condition::Hl, 1000);
    cfg.max_steps = 300;
    let report = episode::run(
        &cfg,
        &mut LowLevel::expert(),
        &mut source,
        &episode::stop_flag(),
        |_| {},
    )
    .unwrap();
    let layout = sim::Layout::generate(sim::TaskKind::Bussing, 1000);
    let seen = seen.lock().unwrap();
    assert!(seen.len() >= 3, "asked {} times", seen.len());
    for (k, ctx) in seen.iter().enumerate() {
        // What it is told: the task, its own commands with their times, the cameras.
        assert_eq!(ctx.task_prompt, "bus the table");
        assert_eq!(ctx.issued.len(), k);
        assert!(ctx.images.contains_key("base_0_rgb"));
        // Nothing names the scene's objects, in the context or in the planner's prompt, but
        // the commands it gave itself.
        let text = format!(
            "{} {:?} {}",
            ctx.task_prompt,
            ctx.issued,
            planner::vlm::text::prompt(&ctx.task_prompt, &ctx.issued)
        )
        .replace(&first, "");
        for o in &layout.objects {
            assert!(!text.contains(&o.name), "{} leaked into {text}", o.name);
        }
    }
    assert!(seen[2].issued[0].seconds > 0.0);
    // Each command it is shown says whether the episode called it finished, as the report
    // closed it: the one in force when it was asked included.
    let mut finished = 0;
    for ctx in seen.iter() {
        for (c, log) in ctx.issued.iter().zip(&report.commands) {
            assert_eq!(c.text, log.text);
            assert_eq!(c.finished, log.ended_by == episode::EndedBy::Done, "{c:?}");
            finished += c.finished as usize;
        }
    }
    assert!(
        finished > 0,
        "no command was finished in {} asks",
        seen.len()
    );
}

#[test]
fn the_openai_backend_drives_an_hl_episode_through_serve_planner() {
    let url = serve(None);
    let mut cfg = OpenAiConfig::new(&url, "pi0-planner");
    // The size the planner was trained at (`#pi0-planner@96` in a --planner spec), and its
    // cameras (`PI0_PLANNER_CAMERAS`).
    cfg.image_size = 96;
    cfg.cameras = Some(VlmPlanner::load(&shipped()).unwrap().cameras_read());
    let mut source: Source = OpenAiPlanner::new(cfg, Templates::default(), grammar()).into();
    // Seed 1000 and up are never used for training.
    let mut cfg = EpisodeConfig::new("bussing", Condition::Hl, 1000);
    cfg.max_steps = 600;
    let stop = episode::stop_flag();
    let r = episode::run(&cfg, &mut LowLevel::expert(), &mut source, &stop, |_| {}).unwrap();
    assert!(!r.commands.is_empty());
    let world = grammar_commands();
    for c in &r.commands {
        assert!(
            c.source
                .starts_with("openai (pi0-planner at http://127.0.0.1"),
            "{}",
            c.source
        );
        assert!(
            world.contains(&c.text),
            "{} is not a command of the world",
            c.text
        );
    }
}

#[test]
fn a_wrong_key_or_a_dead_server_is_a_clear_error() {
    let url = serve(Some("sesame"));
    let ctx = PlanContext {
        task_prompt: "bus the table".into(),
        ..Default::default()
    };
    let mut cfg = OpenAiConfig::new(&url, "pi0-planner");
    cfg.retries = 0;
    let err = OpenAiPlanner::new(cfg.clone(), Templates::default(), grammar())
        .propose(&ctx)
        .unwrap_err()
        .to_string();
    assert!(err.contains("401"), "{err}");
    cfg.api_key = Some("sesame".into());
    // With the key the server answers; without images the planner still gives a command of
    // the grammar or done.
    match OpenAiPlanner::new(cfg.clone(), Templates::default(), grammar())
        .propose(&ctx)
        .unwrap()
    {
        Proposal::Command(c) => assert!(grammar_commands().contains(&c), "{c}"),
        p => assert_eq!(p, Proposal::Done),
    }
    cfg.base_url = "http://127.0.0.1:9/v1".into();
    let err = OpenAiPlanner::new(cfg, Templates::default(), grammar())
        .propose(&ctx)
        .unwrap_err()
        .to_string();
    assert!(err.contains("127.0.0.1:9"), "{err}");
}

/// One chat-completions request through `pi0 serve-planner`'s router: its status and body.
fn chat(app: &axum::Router, body: &serde_json::Value) -> (u16, serde_json::Value) {
    use tower::ServiceExt;
    let req = axum::http::Request::post("/v1/chat/completions")
        .header("content-type", "application/json")
        .body(axum::body::Body::from(body.to_string()))
        .unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let res = app.clone().oneshot(req).await.unwrap();
        let status = res.status().as_u16();
        let bytes = axum::body::to_bytes(res.into_body(), usize::MAX)
            .await
            .unwrap();
        (status, serde_json::from_slice(&bytes).unwrap())
    })
}

fn png_url(side: u32) -> String {
    use base64::Engine;
    let rgb = vec![128u8; (side * side * 3) as usize];
    let png = low_level::lerobot::dataset::encode_png(&rgb, side, side).unwrap();
    let b64 = base64::engine::general_purpose::STANDARD.encode(png);
    format!("data:image/png;base64,{b64}")
}

#[test]
fn the_planner_server_names_every_bad_input() {
    use serde_json::json;
    let app = planner::server::router(VlmPlanner::load(&shipped()).unwrap(), "pi0-planner", None);
    let text = json!({"type": "text", "text": "Task: bus the table\nIssued so far: none"});
    let camera = |name: &str| json!({"type": "text", "text": format!("camera: {name}")});
    let image = |url: String| json!({"type": "image_url", "image_url": {"url": url}});
    let body = |parts: Vec<serde_json::Value>| json!({"model": "pi0-planner", "messages": [{"role": "user", "content": parts}]});
    let garbage = format!("data:image/png;base64,{}", "QUJD".repeat(8));
    let cases = [
        (
            body(vec![text.clone(), camera("top_cam"), image(png_url(32))]),
            "`top_cam`, which is not one of the planner's cameras",
        ),
        (
            body(vec![text.clone(), image(png_url(8))]),
            "is 8x8: each side must be 16 to 4096 px",
        ),
        (
            body(vec![text.clone(), image(garbage)]),
            "image 0 (`base_1_rgb`): not a PNG image",
        ),
        (
            body(vec![
                text.clone(),
                image(png_url(32)),
                image(png_url(32)),
                image(png_url(32)),
            ]),
            "image 2 is unnamed and the planner has only 2 cameras",
        ),
        (
            body(vec![
                text.clone(),
                camera("wrist_0_rgb"),
                image(png_url(32)),
                camera("wrist_0_rgb"),
                image(png_url(32)),
            ]),
            "two images for camera `wrist_0_rgb`",
        ),
        (
            body(vec![
                text.clone(),
                image("data:image/jpeg;base64,AAAA".into()),
            ]),
            "images must be PNG data URLs",
        ),
        (
            body(vec![json!({"type": "text", "text": "Task: "})]),
            "the `Task:` line is empty",
        ),
        (json!({"messages": "hello"}), "`messages` must be an array"),
    ];
    for (request, want) in cases {
        let (status, reply) = chat(&app, &request);
        let message = reply["error"]["message"].as_str().unwrap_or_default();
        assert_eq!(status, 400, "{reply}");
        assert!(message.contains(want), "wanted {want:?} in {message:?}");
    }
    // One camera given: planned for without the other, and the reply says so.
    let (status, reply) = chat(
        &app,
        &body(vec![text, camera("base_1_rgb"), image(png_url(32))]),
    );
    assert_eq!(status, 200, "{reply}");
    assert_eq!(
        reply["warnings"],
        json!(["no image for camera `wrist_0_rgb`: planned without it"])
    );
}

/// The fixture frame's description and its cameras' images by name.
fn fixture_frame() -> (
    serde_json::Value,
    std::collections::BTreeMap<String, low_level::Image>,
) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/planner-frame");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("frame.json")).unwrap()).unwrap();
    let mut images = std::collections::BTreeMap::new();
    for cam in meta["cameras"].as_array().unwrap() {
        let cam = cam.as_str().unwrap();
        let png = std::fs::read(dir.join(format!("{cam}.png"))).unwrap();
        let (data, (h, w)) = low_level::lerobot::dataset::decode_png(&png).unwrap();
        images.insert(
            cam.to_string(),
            low_level::Image::U8 {
                height: h as usize,
                width: w as usize,
                data,
            },
        );
    }
    (meta, images)
}

/// A held-out scene (fixtures/planner-frame: `pi0 sim render` of a layout seed never trained
/// on, its cameras at 96 px, with the scene's objects from `pi0 sim info`) is answered from
/// the images alone: the planner is told the task and that nothing has been issued, never
/// which objects there are, and it picks one of them. The shipped planner's first pick names
/// an object of the scene in 9 of the 12 start scenes of seeds 1000-1003
/// (checkpoints/planner/README.md); this is one, kept so that the capability cannot silently
/// go. Blind, it names none of them.
#[test]
fn a_scene_the_planner_is_not_told_about_is_named_from_its_cameras() {
    let (meta, images) = fixture_frame();
    let mut planner: Source = Arc::new(
        VlmPlanner::load(&shipped())
            .unwrap()
            .with_grammar(&grammar())
            .unwrap(),
    )
    .into();
    let ctx = PlanContext {
        task_prompt: meta["task"].as_str().unwrap().into(),
        images,
        ..Default::default()
    };
    let Source::Observing(planner) = &mut planner else {
        panic!("the VLM planner observes")
    };
    let scene: Vec<&str> = meta["objects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o.as_str().unwrap())
        .collect();
    let picks_of_the_scene = |p: Proposal| match p {
        Proposal::Command(c) => c
            .strip_prefix(planner::PICK)
            .is_some_and(|o| scene.contains(&o)),
        _ => false,
    };
    let seeing = planner.propose(&ctx).unwrap();
    assert!(picks_of_the_scene(seeing.clone()), "{seeing:?}");
    // The same question with the cameras blank gets no pick of the scene's.
    let blank = PlanContext {
        images: Default::default(),
        ..ctx
    };
    let blind = planner.propose(&blank).unwrap();
    assert!(!picks_of_the_scene(blind.clone()), "{blind:?}");
}

/// A scene reader made by hand: a tiny random tower and a head whose bias says `class`
/// everywhere (0: nothing to put away; k: `names[k - 1]`), written and loaded as
/// `probe-vision --to-put-away --save` would.
fn reader_saying(dir: &Path, names: &[&str], class: usize) -> planner::vlm::SceneReader {
    use candle_core::{DType, Device, Tensor, Var};
    use planner::vlm::patch_names::{PatchHead, PatchNames};
    let cfg = planner::vlm::VlmConfig {
        vocab_size: 2,
        ..planner::vlm::VlmConfig::tiny()
    };
    let dev = Device::Cpu;
    let vlm = planner::vlm::Vlm::new(
        &cfg,
        &mut low_level::model::weights::RandomSource::new(0, low_level::WeightDtype::F32, &dev),
        planner::vlm::model::LM,
    )
    .unwrap();
    let tower: Vec<(String, Tensor)> = vlm
        .params()
        .unwrap()
        .into_iter()
        .filter(|(k, _)| k.starts_with(planner::vlm::model::VISION))
        .collect();
    let classes = names.len() + 1;
    let mut bias = vec![0f32; classes];
    bias[class] = 20.0;
    let head = PatchHead {
        weight: Var::zeros((classes, cfg.vision.hidden_size), DType::F32, &dev).unwrap(),
        bias: Var::from_tensor(&Tensor::new(bias, &dev).unwrap()).unwrap(),
    };
    let names = PatchNames {
        names: names.iter().map(|n| n.to_string()).collect(),
        to_put_away: true,
    };
    planner::vlm::SceneReader::save(dir, &cfg, &tower, &head, &names, "base_1_rgb").unwrap();
    planner::vlm::SceneReader::load(dir, &dev).unwrap()
}

/// With a scene reader, the planner's picks name only what the reader reads in the camera,
/// whatever its decoder would prefer; reading nothing, it does not pick; a pick the history
/// shows given up is not made again, and one it shows finished is followed by a place of its
/// object. A head that names every object, put away or not, is refused as a reader.
#[test]
fn a_scene_reader_holds_the_planners_picks_to_what_it_reads() {
    let (meta, images) = fixture_frame();
    let task = meta["task"].as_str().unwrap();
    let oracle = meta["oracle"].as_str().unwrap();
    let object = oracle.strip_prefix(planner::PICK).unwrap();
    let other = if object == "red bowl" {
        "blue cup"
    } else {
        "red bowl"
    };
    let tmp = tempfile::tempdir().unwrap();
    let ask = |class: usize, issued: &[planner::Issued]| {
        let reader = reader_saying(
            &tmp.path().join(format!("r{class}")),
            &[other, object],
            class,
        );
        VlmPlanner::load(&shipped())
            .unwrap()
            .with_grammar(&grammar())
            .unwrap()
            .with_reader(reader)
            .next_command(task, issued, &images)
            .unwrap()
    };
    assert_eq!(ask(2, &[]), oracle);
    assert_eq!(ask(1, &[]), format!("{}{other}", planner::PICK));
    assert!(!ask(0, &[]).starts_with(planner::PICK));
    // A pick in force past the time any pick took is given up: its object is not named again.
    let issued = |seconds: f64, finished: bool| {
        vec![planner::Issued {
            text: oracle.to_string(),
            seconds,
            finished,
        }]
    };
    assert_ne!(ask(2, &issued(planner::vlm::GIVEN_UP_S, false)), oracle);
    assert_ne!(ask(2, &issued(40.0, false)), oracle);
    // Finished, it is held: the object is put somewhere, whatever the reader reads.
    for class in [0, 1, 2] {
        let next = ask(class, &issued(3.0, true));
        assert!(
            next.starts_with(&format!("{}{object} ", planner::PLACE)),
            "{next:?} after a finished {oracle:?}"
        );
    }

    let all = tmp.path().join("every-object");
    reader_saying(&all, &[object], 1);
    let file = all.join(planner::vlm::scene_reader::READER);
    let text = std::fs::read_to_string(&file)
        .unwrap()
        .replace("\"to_put_away\": true", "\"to_put_away\": false");
    std::fs::write(&file, text).unwrap();
    let err = planner::vlm::SceneReader::load(&all, &candle_core::Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("to-put-away"), "{err}");
}
