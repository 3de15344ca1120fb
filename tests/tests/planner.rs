//! The hierarchy's top with the shipped planner checkpoint: the in-house VLM as a command source,
//! and the `openai` backend driving an HL episode through `pi0 serve-planner`'s real HTTP server
//! (the project's own VLM behind the chat-completions shape), not a mock.

use std::path::{Path, PathBuf};

use orchestrator::episode::{self, Condition, EpisodeConfig};
use orchestrator::policies::LowLevel;
use planner::openai::{OpenAiConfig, OpenAiPlanner, Templates};
use planner::vlm::VlmPlanner;
use planner::{CommandSource, PlanContext, Proposal};

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/planner")
}

/// `pi0 serve-planner` in-process on a free loopback port; returns its `/v1` URL.
fn serve(api_key: Option<&str>) -> String {
    let planner = VlmPlanner::load(&shipped()).unwrap();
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
fn the_openai_backend_drives_an_hl_episode_through_serve_planner() {
    let url = serve(None);
    let mut cfg = OpenAiConfig::new(&url, "pi0-planner");
    // The size the planner was trained at (`#pi0-planner@96` in a --planner spec).
    cfg.image_size = 96;
    let mut source = OpenAiPlanner::new(cfg, Templates::default());
    // Seed 1000 and up are never used for training.
    let cfg = EpisodeConfig::new("bussing", Condition::Hl, 1000);
    let layout = sim::Layout::generate(sim::TaskKind::Bussing, 1000);
    let vocab: Vec<String> = layout.vocabulary().iter().map(|c| c.to_string()).collect();
    let stop = episode::stop_flag();
    let r = episode::run(&cfg, &mut LowLevel::expert(), &mut source, &stop, |_| {}).unwrap();
    assert!(!r.commands.is_empty());
    for c in &r.commands {
        assert!(
            c.source
                .starts_with("openai (pi0-planner at http://127.0.0.1"),
            "{}",
            c.source
        );
        assert!(
            vocab.contains(&c.text),
            "{} is not a command of the scene",
            c.text
        );
    }
    // The learned planner over the expert gets the table (partly) bussed.
    assert!(r.score > 0.0, "{:#?}", r.commands);
}

#[test]
fn a_wrong_key_or_a_dead_server_is_a_clear_error() {
    let url = serve(Some("sesame"));
    let ctx = PlanContext {
        task_prompt: "bus the table".into(),
        vocabulary: vec!["pick up the red cup".into()],
        ..Default::default()
    };
    let mut cfg = OpenAiConfig::new(&url, "pi0-planner");
    cfg.retries = 0;
    let err = OpenAiPlanner::new(cfg.clone(), Templates::default())
        .propose(&ctx)
        .unwrap_err()
        .to_string();
    assert!(err.contains("401"), "{err}");
    cfg.api_key = Some("sesame".into());
    // With the key the server answers; without images the planner still gives a command or
    // done, and the backend accepts only what is in the vocabulary.
    match OpenAiPlanner::new(cfg.clone(), Templates::default()).propose(&ctx) {
        Ok(Proposal::Command(c)) => assert_eq!(c, "pick up the red cup"),
        Ok(p) => assert_eq!(p, Proposal::Done),
        Err(e) => assert!(e.to_string().contains("not `done` nor one of"), "{e}"),
    }
    cfg.base_url = "http://127.0.0.1:9/v1".into();
    let err = OpenAiPlanner::new(cfg, Templates::default())
        .propose(&ctx)
        .unwrap_err()
        .to_string();
    assert!(err.contains("127.0.0.1:9"), "{err}");
}

#[test]
fn the_vlm_planner_starts_each_task_with_the_oracles_first_command() {
    let mut planner = std::sync::Arc::new(VlmPlanner::load(&shipped()).unwrap());
    for task in [
        sim::TaskKind::Bussing,
        sim::TaskKind::TableSetting,
        sim::TaskKind::GroceryBagging,
    ] {
        let mut world = sim::World::new(task.name(), 1001).unwrap();
        let s = planner.image_size().unwrap();
        let obs = world.observe(s, s).unwrap();
        let ctx = PlanContext {
            task_prompt: world.prompt().to_string(),
            objects: world
                .layout()
                .objects
                .iter()
                .map(|o| o.name.clone())
                .collect(),
            vocabulary: world
                .layout()
                .vocabulary()
                .iter()
                .map(|c| c.to_string())
                .collect(),
            images: orchestrator::policies::model_images(obs),
            ..Default::default()
        };
        let want = world.oracle_next().unwrap().to_string();
        assert_eq!(
            planner.propose(&ctx).unwrap(),
            Proposal::Command(want),
            "{}",
            task.name()
        );
    }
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
    let text = json!({"type": "text", "text": "Task: bus the table\nFinished so far: none"});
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
            "image 0 (`base_0_rgb`): not a PNG image",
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
        &body(vec![text, camera("base_0_rgb"), image(png_url(32))]),
    );
    assert_eq!(status, 200, "{reply}");
    assert_eq!(
        reply["warnings"],
        json!(["no image for camera `wrist_0_rgb`: planned without it"])
    );
}
