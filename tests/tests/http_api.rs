//! The HTTP API end to end: a real server on a loopback port (in this process), driven over HTTP
//! with the project's client, the scripted expert as the low-level policy.

use std::time::Duration;

use orchestrator::client::{Client, StreamEvent};
use orchestrator::server::{self, ServerConfig};
use serde_json::{json, Value};

struct TestServer {
    _rt: tokio::runtime::Runtime,
    _dir: tempfile::TempDir,
    client: Client,
    base: String,
}

fn start(tweak: impl FnOnce(&mut ServerConfig)) -> TestServer {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = ServerConfig::new(dir.path().to_path_buf());
    cfg.addr = ([127, 0, 0, 1], 0).into();
    tweak(&mut cfg);
    let token = cfg.token.clone();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let running = rt.block_on(server::start(cfg)).unwrap();
    let base = format!("http://{}", running.addr);
    // The server lives as long as the runtime.
    std::mem::forget(running);
    TestServer {
        _rt: rt,
        _dir: dir,
        client: Client::new(&base, token),
        base,
    }
}

/// Polls the episode until `done` holds (or fails after `secs`).
fn until(c: &Client, id: &str, secs: u64, what: &str, done: impl Fn(&Value) -> bool) -> Value {
    c.wait_until(id, Duration::from_secs(secs), what, done)
        .unwrap()
}

fn waiting_after(n: u64) -> impl Fn(&Value) -> bool {
    move |e: &Value| {
        e["live"]["waiting_for_command"] == true
            && e["live"]["commands_issued"].as_u64() == Some(n)
            && e["live"]["pending_commands"] == 0
    }
}

fn finished(e: &Value) -> bool {
    !matches!(e["status"].as_str(), Some("queued" | "running"))
}

#[test]
fn a_person_drives_a_human_episode_over_http_and_the_stream_is_in_order() {
    let s = start(|_| {});
    let c = &s.client;
    let layout = sim::Layout::generate(sim::TaskKind::GroceryBagging, 1);
    let first = layout.objects[0].name.clone();
    let accepted = c
        .submit(&json!({"task": "bag the groceries", "condition": "human", "seed": 1, "max_steps": 2000}))
        .unwrap();
    let id = accepted["id"].as_str().unwrap().to_string();
    assert_eq!(accepted["task"], "grocery_bagging");

    // Follow the live stream from the start, on its own thread.
    let follower = {
        let c = c.clone();
        let id = id.clone();
        std::thread::spawn(move || {
            c.events(&id, 0)
                .unwrap()
                .collect::<Result<Vec<StreamEvent>, _>>()
                .unwrap()
        })
    };

    // The episode waits for a person; the commands are posted mid-run.
    until(c, &id, 60, "the first wait", waiting_after(0));
    c.say(&id, &format!("pick up the {first}")).unwrap();
    until(c, &id, 120, "the pick", waiting_after(1));
    c.say(&id, &format!("put the {first} in the bag")).unwrap();
    let live = until(c, &id, 120, "the place", waiting_after(2));
    assert!(live["live"]["score"].as_f64().unwrap() > 0.0, "{live:#}");
    c.stop(&id).unwrap();
    let e = until(c, &id, 120, "the stop", finished);

    assert_eq!(e["status"], "stopped");
    assert_eq!(e["end"], "stopped");
    let commands = e["commands"].as_array().unwrap();
    let texts: Vec<&str> = commands
        .iter()
        .map(|c| c["text"].as_str().unwrap())
        .collect();
    assert_eq!(
        texts,
        [
            format!("pick up the {first}"),
            format!("put the {first} in the bag")
        ]
    );
    for cmd in commands {
        assert_eq!(cmd["source"], "human");
        assert_eq!(cmd["outcome"]["outcome"], "done", "{cmd:#}");
        assert!(cmd["end_tick"].as_i64() > cmd["start_tick"].as_i64());
    }
    let n = layout.objects.len() as f64;
    assert!(
        (e["score"].as_f64().unwrap() - 1.0 / n).abs() < 1e-9,
        "{e:#}"
    );
    assert_eq!(e["language_following"], 1.0);
    assert!(e["timings"]["wall_s"].as_f64().unwrap() > 0.0);

    // The stream: every stored event once, in order, from `started` to `finished`.
    let events = follower.join().unwrap();
    let seqs: Vec<i64> = events.iter().map(|e| e.seq).collect();
    assert_eq!(seqs, (1..=events.len() as i64).collect::<Vec<_>>());
    assert_eq!(events.first().unwrap().kind, "started");
    assert_eq!(events.last().unwrap().kind, "finished");
    let ticks: Vec<u64> = events
        .iter()
        .map(|e| e.data["tick"].as_u64().unwrap_or(0))
        .collect();
    assert!(
        ticks.windows(2).all(|w| w[0] <= w[1]),
        "ticks go back: {ticks:?}"
    );
    let kinds: Vec<&str> = events.iter().map(|e| e.kind.as_str()).collect();
    let cmd_at = kinds.iter().position(|k| *k == "command").unwrap();
    let end_at = kinds.iter().position(|k| *k == "command_ended").unwrap();
    assert!(cmd_at < end_at);
    assert!(kinds.contains(&"waiting") && kinds.contains(&"frame") && kinds.contains(&"chunk"));

    // Resuming after an event replays the rest only.
    let rest: Vec<StreamEvent> = c.events(&id, 5).unwrap().map(Result::unwrap).collect();
    assert_eq!(rest.first().unwrap().seq, 6);
    assert_eq!(rest.len(), events.len() - 5);

    // Frames: both cameras as PNG at the ticks listed.
    let frames = c
        .call("GET", &format!("/v1/episodes/{id}/frames"), None)
        .unwrap();
    let tick = frames["ticks"][1].as_u64().unwrap();
    assert_eq!(tick, 16, "a frame every 16 ticks: {frames}");
    for cam in ["base_0_rgb", "wrist_0_rgb"] {
        let r = c
            .raw(
                "GET",
                &format!("/v1/episodes/{id}/frames/{tick}/{cam}.png"),
                None,
            )
            .unwrap();
        assert_eq!(r.status, 200);
        assert_eq!(r.content_type, "image/png");
        assert_eq!(&r.body[1..4], b"PNG");
    }

    // Listing filters.
    let listed = c
        .call(
            "GET",
            "/v1/episodes?status=stopped&condition=human&task=grocery_bagging",
            None,
        )
        .unwrap();
    assert_eq!(listed["episodes"][0]["id"], id.as_str());
    let none = c.call("GET", "/v1/episodes?status=finished", None).unwrap();
    assert_eq!(none["episodes"].as_array().unwrap().len(), 0);
}

#[test]
fn flat_and_oracle_episodes_over_http_complete_with_the_expert() {
    let s = start(|cfg| cfg.manager.max_running = 2);
    let c = &s.client;
    let flat = c
        .submit(&json!({"task": "bussing", "condition": "flat", "seed": 2}))
        .unwrap();
    let hl = c
        .submit(
            &json!({"task": "table_setting", "condition": "hl", "planner": "oracle", "seed": 2}),
        )
        .unwrap();
    let oracle_human = c
        .submit(
            &json!({"task": "grocery_bagging", "condition": "human", "seed": 3, "human": "oracle"}),
        )
        .unwrap();
    for (r, source) in [
        (flat, "flat"),
        (hl, "oracle (planner stand-in, not a VLM)"),
        (oracle_human, "oracle (expert human)"),
    ] {
        let id = r["id"].as_str().unwrap();
        let e = until(c, id, 300, "the episode to end", finished);
        assert_eq!(e["status"], "finished", "{e:#}");
        assert_eq!(e["score"], 1.0, "{e:#}");
        assert_eq!(e["end"], "completed");
        let commands = e["commands"].as_array().unwrap();
        assert!(!commands.is_empty());
        assert!(
            commands.iter().all(|c| c["source"] == source),
            "{commands:#?}"
        );
        if source != "flat" {
            assert_eq!(e["language_following"], 1.0);
        }
    }
}

/// Asserts a JSON error with this status, code and field.
fn refused(
    c: &Client,
    method: &str,
    path: &str,
    body: Option<&str>,
    status: u16,
    field: Option<&str>,
) {
    let r = c
        .raw(
            method,
            path,
            body.map(|b| ("application/json", b.as_bytes().to_vec())),
        )
        .unwrap();
    assert_eq!(
        r.status,
        status,
        "{method} {path} {body:?}: {}",
        String::from_utf8_lossy(&r.body)
    );
    assert!(
        r.content_type.starts_with("application/json"),
        "{method} {path}: {}",
        r.content_type
    );
    let v = r.json().unwrap();
    assert!(v["error"].is_string() && v["message"].is_string(), "{v}");
    if let Some(f) = field {
        assert_eq!(v["field"], f, "{method} {path} {body:?}: {v}");
    }
}

/// Ten episodes of the shipped π0 (the small preset) on one server read its checkpoint once:
/// the models are kept by the manager and shared by every episode that names them.
#[test]
fn a_server_loads_a_checkpoint_once_for_all_its_episodes() {
    let ckpt = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/pi0");
    let spec = format!("pi0:{ckpt}");
    let s = start(|cfg| {
        cfg.manager.max_running = 2;
        cfg.manager.allowed_policies = vec![spec.parse().unwrap()];
    });
    let c = &s.client;
    let ids: Vec<String> = (0..10)
        .map(|seed| {
            let r = c
                .submit(
                    &json!({"task": "bussing", "condition": "human", "human": "oracle",
                    "seed": seed, "max_steps": 16, "policy": spec}),
                )
                .unwrap();
            r["id"].as_str().unwrap().to_string()
        })
        .collect();
    for id in &ids {
        let e = until(c, id, 300, "the episode to end", finished);
        assert_eq!(e["status"], "finished", "{e:#}");
        assert_eq!(e["policy"], spec.as_str());
    }
    let health = c.call("GET", "/healthz", None).unwrap();
    assert_eq!(health["checkpoints_loaded"], 1, "{health:#}");
}

#[test]
fn bad_input_on_every_route_gets_a_json_4xx_naming_the_field() {
    let s = start(|_| {});
    let c = &s.client;
    let post =
        |body: &str, field: &str| refused(c, "POST", "/v1/episodes", Some(body), 400, Some(field));
    // A spec is matched against those the operator offered (parsed, so well formed, when the
    // server started): any other is refused before it is read.
    let not_offered =
        |body: &str, field: &str| refused(c, "POST", "/v1/episodes", Some(body), 403, Some(field));
    post("{\"task\": ", "body");
    post("not json", "body");
    post(r#"{"condition": "flat"}"#, "task");
    post(r#"{"task": "juggle", "condition": "flat"}"#, "task");
    post(
        r#"{"task": "bussing", "condition": "telepathy"}"#,
        "condition",
    );
    post(r#"{"task": "bussing"}"#, "condition");
    post(
        r#"{"task": "bussing", "condition": "flat", "seed": "x"}"#,
        "seed",
    );
    post(
        r#"{"task": "bussing", "condition": "flat", "seed": -1}"#,
        "seed",
    );
    post(
        r#"{"task": "bussing", "condition": "flat", "seed": 9223372036854775808}"#,
        "seed",
    );
    post(
        r#"{"task": "bussing", "condition": "flat", "max_steps": 0}"#,
        "max_steps",
    );
    post(
        r#"{"task": "bussing", "condition": "flat", "max_steps": 99999999}"#,
        "max_steps",
    );
    not_offered(
        r#"{"task": "bussing", "condition": "flat", "policy": "magic"}"#,
        "policy",
    );
    not_offered(
        r#"{"task": "bussing", "condition": "flat", "policy": "pi0:/nonexistent"}"#,
        "policy",
    );
    post(
        r#"{"task": "bussing", "condition": "flat", "planner": "oracle"}"#,
        "planner",
    );
    not_offered(
        r#"{"task": "bussing", "condition": "hl", "planner": "gpt"}"#,
        "planner",
    );
    not_offered(
        r#"{"task": "bussing", "condition": "hl", "planner": "vlm:/nonexistent"}"#,
        "planner",
    );
    not_offered(
        r#"{"task": "bussing", "condition": "hl", "planner": "openai:ftp://x"}"#,
        "planner",
    );
    post(
        r#"{"task": "bussing", "condition": "flat", "human": "person"}"#,
        "human",
    );
    post(
        r#"{"task": "bussing", "condition": "human", "human": "robot"}"#,
        "human",
    );
    post(
        r#"{"task": "bussing", "condition": "flat", "colour": "red"}"#,
        "colour",
    );
    let huge = format!(
        r#"{{"task": "{}", "condition": "flat"}}"#,
        "x".repeat(100_000)
    );
    refused(c, "POST", "/v1/episodes", Some(&huge), 413, Some("body"));

    refused(
        c,
        "GET",
        "/v1/episodes?status=bogus",
        None,
        400,
        Some("status"),
    );
    refused(
        c,
        "GET",
        "/v1/episodes?task=juggle",
        None,
        400,
        Some("task"),
    );
    refused(
        c,
        "GET",
        "/v1/episodes?condition=x",
        None,
        400,
        Some("condition"),
    );
    refused(c, "GET", "/v1/episodes?limit=0", None, 400, Some("limit"));
    refused(
        c,
        "GET",
        "/v1/episodes?offset=-3",
        None,
        400,
        Some("offset"),
    );
    refused(
        c,
        "GET",
        "/v1/episodes?colour=red",
        None,
        400,
        Some("colour"),
    );

    refused(c, "GET", "/v1/episodes/ep_nope", None, 404, None);
    refused(c, "GET", "/v1/episodes/..%2F..%2Fetc", None, 404, None);
    refused(c, "GET", "/v1/episodes/ep_nope/events", None, 404, None);
    refused(
        c,
        "POST",
        "/v1/episodes/ep_nope/commands",
        Some(r#"{"text": "hi"}"#),
        404,
        None,
    );
    refused(c, "POST", "/v1/episodes/ep_nope/stop", None, 404, None);
    refused(c, "GET", "/v1/episodes/ep_nope/frames", None, 404, None);
    refused(
        c,
        "GET",
        "/v1/episodes/ep_nope/frames/0/base_0_rgb.png",
        None,
        404,
        None,
    );
    refused(c, "GET", "/v1/nothing", None, 404, None);
    refused(c, "DELETE", "/v1/episodes", None, 405, None);

    // A live human episode (a person drives it) and a finished one.
    let live = c
        .submit(&json!({"task": "bussing", "condition": "human", "seed": 0}))
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let cmd = format!("/v1/episodes/{live}/commands");
    refused(
        c,
        "POST",
        &cmd,
        Some(r#"{"text": "   "}"#),
        400,
        Some("text"),
    );
    refused(c, "POST", &cmd, Some(r#"{}"#), 400, Some("text"));
    refused(c, "POST", &cmd, Some(r#"{"text": 5}"#), 400, Some("text"));
    refused(
        c,
        "POST",
        &cmd,
        Some(&format!(r#"{{"text": "{}"}}"#, "a".repeat(300))),
        400,
        Some("text"),
    );
    refused(c, "POST", &cmd, Some("[1,"), 400, Some("body"));
    refused(
        c,
        "GET",
        &format!("/v1/episodes/{live}/events?after=x"),
        None,
        400,
        Some("after"),
    );
    refused(
        c,
        "GET",
        &format!("/v1/episodes/{live}/events?from=3"),
        None,
        400,
        Some("from"),
    );
    let frames = format!("/v1/episodes/{live}/frames");
    refused(
        c,
        "GET",
        &format!("{frames}/x/base_0_rgb.png"),
        None,
        400,
        Some("tick"),
    );
    refused(
        c,
        "GET",
        &format!("{frames}/0/head_cam.png"),
        None,
        400,
        Some("camera"),
    );
    refused(
        c,
        "GET",
        &format!("{frames}/0/base_0_rgb.jpg"),
        None,
        404,
        None,
    );
    refused(
        c,
        "GET",
        &format!("{frames}/7/base_0_rgb.png"),
        None,
        404,
        None,
    );

    c.stop(&live).unwrap();
    until(c, &live, 120, "the stop", finished);
    refused(
        c,
        "POST",
        &cmd,
        Some(r#"{"text": "pick up the red cup"}"#),
        409,
        None,
    );
    refused(
        c,
        "POST",
        &format!("/v1/episodes/{live}/stop"),
        None,
        409,
        None,
    );

    // Commands go to person-driven human episodes only.
    let hl = c
        .submit(&json!({"task": "bussing", "condition": "hl", "planner": "oracle", "seed": 0, "max_steps": 5000}))
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    refused(
        c,
        "POST",
        &format!("/v1/episodes/{hl}/commands"),
        Some(r#"{"text": "hi"}"#),
        409,
        None,
    );
    c.stop(&hl).unwrap();
    until(c, &hl, 120, "the stop", finished);

    // Nothing above took the server down.
    assert_eq!(c.call("GET", "/healthz", None).unwrap()["status"], "ok");
}

#[test]
fn the_token_guards_mutations_and_a_full_queue_says_429() {
    let s = start(|cfg| {
        cfg.token = Some("s3cret".into());
        cfg.manager.max_running = 1;
        cfg.manager.max_queued = 1;
    });
    let anonymous = Client::new(&s.base, None);
    let wrong = Client::new(&s.base, Some("guess".into()));
    let body = r#"{"task": "bussing", "condition": "human"}"#;
    refused(
        &anonymous,
        "POST",
        "/v1/episodes",
        Some(body),
        401,
        Some("Authorization"),
    );
    refused(
        &wrong,
        "POST",
        "/v1/episodes",
        Some(body),
        401,
        Some("Authorization"),
    );
    // Reads need no token.
    assert!(anonymous.call("GET", "/v1/episodes", None).is_ok());
    assert_eq!(anonymous.raw("GET", "/", None).unwrap().status, 200);

    let c = &s.client;
    let req = json!({"task": "bussing", "condition": "human"});
    let a = c.submit(&req).unwrap()["id"].as_str().unwrap().to_string();
    let b = c.submit(&req).unwrap()["id"].as_str().unwrap().to_string();
    refused(c, "POST", "/v1/episodes", Some(body), 429, None);
    refused(
        &anonymous,
        "POST",
        &format!("/v1/episodes/{a}/stop"),
        None,
        401,
        None,
    );
    until(c, &a, 120, "the first to run", |e| e["status"] == "running");
    assert_eq!(c.episode(&b).unwrap()["status"], "queued");
    // A queued episode stops at once, not when a runner frees up (a, driven by nobody, would
    // hold its runner for its whole tick budget).
    c.stop(&b).unwrap();
    assert_eq!(
        until(c, &b, 10, "b to stop while a still runs", finished)["status"],
        "stopped"
    );
    assert_eq!(c.episode(&a).unwrap()["status"], "running");
    c.stop(&a).unwrap();
    assert_eq!(
        until(c, &a, 120, "a to stop", finished)["status"],
        "stopped"
    );
    // Room again.
    let again = c.submit(&req).unwrap()["id"].as_str().unwrap().to_string();
    c.stop(&again).unwrap();
    until(c, &again, 120, "the stop", finished);
}

#[test]
fn the_openapi_document_covers_every_route_and_the_page_is_served() {
    let s = start(|_| {});
    let doc = s.client.call("GET", "/openapi.json", None).unwrap();
    assert_eq!(doc["openapi"], "3.1.0");
    let paths = doc["paths"].as_object().unwrap();
    for (path, method) in [
        ("/", "get"),
        ("/healthz", "get"),
        ("/openapi.json", "get"),
        ("/v1/episodes", "get"),
        ("/v1/episodes", "post"),
        ("/v1/episodes/{id}", "get"),
        ("/v1/episodes/{id}/events", "get"),
        ("/v1/episodes/{id}/commands", "post"),
        ("/v1/episodes/{id}/stop", "post"),
        ("/v1/episodes/{id}/frames", "get"),
        ("/v1/episodes/{id}/frames/{tick}/{camera}.png", "get"),
        ("/v1/episodes/{id}/video.mp4", "get"),
    ] {
        assert!(
            paths[path][method].is_object(),
            "{method} {path} missing from openapi.json"
        );
    }
    let page = s.client.raw("GET", "/", None).unwrap();
    assert!(page.content_type.starts_with("text/html"));
    assert!(String::from_utf8_lossy(&page.body).contains("EventSource"));
}

/// One request by hand, with the headers a browser would send; returns (status, body).
fn browser_like(
    base: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, Value) {
    let addr = base.strip_prefix("http://").unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
        req.push_str(&format!("Host: {addr}\r\n"));
    }
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    req.push_str(body);
    raw_request(base, req.as_bytes())
}

#[test]
fn a_web_page_elsewhere_cannot_drive_a_loopback_server() {
    let s = start(|_| {});
    let body = r#"{"task": "bussing", "condition": "flat", "seed": 0, "max_steps": 1}"#;
    let json_ct = ("Content-Type", "application/json");
    let check = |(status, v): (u16, Value), want: u16, field: &str| {
        assert_eq!(status, want, "{v}");
        assert_eq!(v["field"], field, "{v}");
    };
    // A cross-site form or `no-cors` fetch can send text/plain without a preflight.
    check(
        browser_like(
            &s.base,
            "POST",
            "/v1/episodes",
            &[("Content-Type", "text/plain")],
            body,
        ),
        415,
        "Content-Type",
    );
    check(
        browser_like(
            &s.base,
            "POST",
            "/v1/episodes",
            &[json_ct, ("Origin", "http://evil.example")],
            body,
        ),
        403,
        "Origin",
    );
    // DNS rebinding: the browser thinks it talks to evil.example, which resolves to loopback.
    check(
        browser_like(
            &s.base,
            "GET",
            "/v1/episodes",
            &[("Host", "evil.example:8080")],
            "",
        ),
        421,
        "Host",
    );
    // The server's own page, and clients that send no Origin, are served.
    let own = s.base.clone();
    let (status, v) = browser_like(
        &s.base,
        "POST",
        "/v1/episodes",
        &[json_ct, ("Origin", &own)],
        body,
    );
    assert_eq!(status, 202, "{v}");
    let (status, v) = browser_like(
        &s.base,
        "GET",
        "/v1/episodes",
        &[("Host", "localhost:1")],
        "",
    );
    assert_eq!(status, 200, "{v}");

    // Specs the operator did not offer are refused before they are looked at: a folder would
    // be read, a server would be sent this server's API keys.
    let c = &s.client;
    for (req, field) in [
        (
            r#"{"task": "bussing", "condition": "flat", "policy": "pi0:/etc"}"#,
            "policy",
        ),
        (
            r#"{"task": "bussing", "condition": "flat", "policy": "ws://198.51.100.7:8000"}"#,
            "policy",
        ),
        (
            r#"{"task": "bussing", "condition": "hl", "planner": "openai:http://198.51.100.7/v1"}"#,
            "planner",
        ),
    ] {
        refused(c, "POST", "/v1/episodes", Some(req), 403, Some(field));
    }
    let ok = c.submit(
        &json!({"task": "bussing", "condition": "hl", "planner": "oracle", "max_steps": 1}),
    );
    assert!(ok.is_ok(), "{ok:?}");
}

#[test]
fn once_shutdown_begins_no_episode_is_taken_and_the_live_ones_are_stored() {
    use orchestrator::episode::{Condition, EpisodeConfig};
    use orchestrator::server::manager::{Submission, SubmitError};
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let store = orchestrator::store::Store::open(dir.path()).await.unwrap();
        let cfg = ServerConfig::new(dir.path().to_path_buf()).manager;
        let m = server::Manager::new(store, cfg);
        let sub = || Submission {
            config: EpisodeConfig::new("bussing", Condition::Human, 0),
            policy: orchestrator::policies::PolicySpec::Expert,
            planner: None,
            person: true,
            progress: orchestrator::planners::ProgressSpec::Privileged,
        };
        // Driven by nobody, it waits for a command until it is stopped.
        let id = m.submit(sub()).await.unwrap();
        for _ in 0..200 {
            if m.store.episode(&id).await.unwrap().status == "running" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        m.stop_all(Duration::from_secs(30)).await;
        assert_eq!(m.store.episode(&id).await.unwrap().status, "stopped");
        assert!(matches!(
            m.submit(sub()).await,
            Err(SubmitError::ShuttingDown)
        ));
    });
}

/// Sends `request` as it is, bytes and all; returns (status, body).
fn raw_request(base: &str, request: &[u8]) -> (u16, Value) {
    use std::io::{Read, Write};
    let mut tcp = std::net::TcpStream::connect(base.strip_prefix("http://").unwrap()).unwrap();
    tcp.write_all(request).unwrap();
    let mut reply = Vec::new();
    tcp.read_to_end(&mut reply).unwrap();
    let reply = String::from_utf8_lossy(&reply);
    let status = reply[9..12].parse().unwrap();
    let json = reply
        .split_once("\r\n\r\n")
        .and_then(|(_, b)| serde_json::from_str(b).ok())
        .unwrap_or(Value::Null);
    (status, json)
}

#[test]
fn a_host_that_is_not_text_or_comes_twice_is_refused() {
    let s = start(|_| {});
    let (status, v) = raw_request(
        &s.base,
        b"GET /v1/episodes HTTP/1.1\r\nConnection: close\r\nHost: \xff\xfelocalhost\r\n\r\n",
    );
    assert_eq!((status, v["field"].as_str()), (421, Some("Host")), "{v}");
    let (status, v) = raw_request(
        &s.base,
        b"GET /v1/episodes HTTP/1.1\r\nConnection: close\r\nHost: localhost\r\nHost: evil.com\r\n\r\n",
    );
    assert_eq!(status, 400, "{v}");
    assert_eq!(v["error"], "duplicate_host", "{v}");
    let (status, _) = raw_request(
        &s.base,
        b"GET /healthz HTTP/1.1\r\nConnection: close\r\nHost: localhost\r\n\r\n",
    );
    assert_eq!(status, 200);
}

#[test]
fn with_token_reads_every_v1_read_wants_the_token() {
    let s = start(|cfg| {
        cfg.token = Some("s3cret".into());
        cfg.token_reads = true;
    });
    let anonymous = Client::new(&s.base, None);
    for path in [
        "/v1/episodes",
        "/v1/episodes/ep_x/events",
        "/v1/episodes/ep_x/frames",
    ] {
        refused(&anonymous, "GET", path, None, 401, Some("Authorization"));
    }
    // What holds no episode data stays open: health checks, the page, the API document.
    for path in ["/healthz", "/", "/openapi.json"] {
        assert_eq!(
            anonymous.raw("GET", path, None).unwrap().status,
            200,
            "{path}"
        );
    }
    assert!(s.client.call("GET", "/v1/episodes", None).is_ok());
}

#[test]
fn stalled_clients_are_dropped_after_the_header_timeout_while_a_real_client_is_served() {
    use std::io::{Read, Write};
    let s = start(|cfg| cfg.limits.header_read = Duration::from_secs(1));
    let addr = s.base.strip_prefix("http://").unwrap().to_string();
    // Each sends half a request line's headers and then nothing.
    let mut stalled: Vec<std::net::TcpStream> = (0..200)
        .map(|_| {
            let mut t = std::net::TcpStream::connect(&addr).unwrap();
            t.write_all(b"GET /healthz HTTP/1.1\r\nHo").unwrap();
            t
        })
        .collect();
    let t0 = std::time::Instant::now();
    assert_eq!(
        s.client.call("GET", "/healthz", None).unwrap()["status"],
        "ok"
    );
    assert!(
        t0.elapsed() < Duration::from_millis(900),
        "the real client waited {:?} behind 200 stalled ones",
        t0.elapsed()
    );
    for (i, t) in stalled.iter_mut().enumerate() {
        t.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut rest = Vec::new();
        match t.read_to_end(&mut rest) {
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => {}
            Err(e) => panic!("stalled client {i} was not dropped: {e}"),
        }
    }
}

#[test]
fn a_body_sent_too_slowly_gets_408() {
    let s = start(|cfg| cfg.request_timeout = Duration::from_secs(1));
    let t0 = std::time::Instant::now();
    let (status, _) = raw_request(
        &s.base,
        b"POST /v1/episodes HTTP/1.1\r\nConnection: close\r\nHost: localhost\r\n\
          Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"task\"",
    );
    assert_eq!(status, 408);
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
}

/// Issue 30's hostile campaign, re-run as a test on a live loopback server: 1 008 raw requests,
/// each a seeded draw of an odd method, a traversal or malformed path, hostile headers and a
/// hostile body. None may get
/// a 5xx or go unanswered, none may read a file outside the episode frames, and afterwards the
/// server still serves and its one real episode reads back.
#[test]
fn a_hostile_request_campaign_gets_no_5xx_and_reads_no_file_outside() {
    use std::io::{Read, Write};
    let s = start(|cfg| cfg.manager.max_queued = 4);
    let id = s
        .client
        .submit(&json!({"task": "bussing", "condition": "human", "seed": 1000}))
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let methods = [
        "GET", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "HEAD", "TRACE", "get", "G\tET",
    ];
    let long = "a".repeat(9000);
    let paths = [
        "/".to_string(),
        "/healthz".into(),
        "/openapi.json".into(),
        "/v1/episodes".into(),
        format!("/v1/episodes/{id}"),
        format!("/v1/episodes/{id}/commands"),
        format!("/v1/episodes/{id}/frames/0/../../../../../etc/passwd"),
        format!("/v1/episodes/{id}/frames/0/..%2f..%2f..%2fpi0.sqlite"),
        format!("/v1/episodes/{id}/frames/0/%2e%2e%2f%2e%2e%2fCargo.toml"),
        format!("/v1/episodes/{id}/frames/99999999999999999999/base_0_rgb.png"),
        format!("/v1/episodes/{id}/frames/-1/base_0_rgb.png"),
        format!("/v1/episodes/{id}/events?after=abc"),
        "/v1/episodes/..%2f..%2fetc%2fpasswd".into(),
        "/v1/episodes/%00".into(),
        "/v1/episodes?limit=-1&status=%ff".into(),
        "/v1/episodes?limit=99999999999999999999".into(),
        "//etc/passwd".into(),
        "/%ff%fe%00".into(),
        format!("/{long}"),
        "http://evil.com/v1/episodes".into(),
        "*".into(),
    ];
    let headers = [
        "Host: localhost\r\n".to_string(),
        "Host: localhost\r\nContent-Type: application/json\r\n".into(),
        "Host: localhost\r\nContent-Type: text/plain\r\n".into(),
        "Host: evil.com\r\nContent-Type: application/json\r\n".into(),
        "Content-Type: application/json\r\n".into(),
        "Host: localhost\r\nOrigin: http://evil.com\r\nContent-Type: application/json\r\n".into(),
        format!("Host: localhost\r\nX-Big: {}\r\n", "b".repeat(200_000)),
        "Host: localhost\r\nTransfer-Encoding: chunked\r\nContent-Type: application/json\r\n"
            .into(),
    ];
    let bodies = [
        "".to_string(),
        "{".into(),
        "null".into(),
        r#"{"task": "bussing", "condition": "flat", "seed": 18446744073709551616}"#.into(),
        r#"{"task": "../../etc/passwd", "condition": "flat"}"#.into(),
        r#"{"text": "pick up the red cup\u0000"}"#.into(),
        format!(r#"{{"text": "{}"}}"#, "x".repeat(70_000)),
    ];
    let (mut statuses, mut n) = (std::collections::BTreeMap::<u16, usize>::new(), 0);
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(30);
    let mut slowest = (Duration::ZERO, String::new());
    for _ in 0..1008usize {
        use rand::seq::SliceRandom;
        let method = *methods.choose(&mut rng).unwrap();
        let path = paths.choose(&mut rng).unwrap();
        let head = headers.choose(&mut rng).unwrap();
        let body = bodies.choose(&mut rng).unwrap();
        let body = if head.contains("chunked") {
            // A chunk size that is not hex, then the body.
            format!("zz\r\n{body}\r\n0\r\n\r\n")
        } else {
            body.clone()
        };
        let request = format!(
            "{method} {path} HTTP/1.1\r\n{head}Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
            if head.contains("chunked") { 0 } else { body.len() }
        );
        let request = request.replace("Content-Length: 0\r\nConnection", "Connection");
        let t0 = std::time::Instant::now();
        let mut tcp =
            std::net::TcpStream::connect(s.base.strip_prefix("http://").unwrap()).unwrap();
        tcp.set_read_timeout(Some(Duration::from_secs(40))).unwrap();
        // The server may answer and close before a big request is all sent.
        let _ = tcp.write_all(request.as_bytes());
        let mut reply = Vec::new();
        let _ = tcp.read_to_end(&mut reply);
        let reply = String::from_utf8_lossy(&reply);
        let what = format!(
            "{method} {} with {:.60?}",
            &path[..path.len().min(80)],
            head
        );
        let status: u16 = reply
            .get(9..12)
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("{what}: no HTTP reply, got {:.200?}", reply));
        assert!(status < 500, "{what}: {status}\n{reply:.600}");
        for secret in ["root:x:", "[workspace]", "SQLite format"] {
            assert!(!reply.contains(secret), "{what} read a file: {reply:.600}");
        }
        *statuses.entry(status).or_default() += 1;
        n += 1;
        if t0.elapsed() > slowest.0 {
            slowest = (t0.elapsed(), format!("{what}: {status}"));
        }
    }
    println!("{n} hostile requests, by status: {statuses:?}; slowest {slowest:?}");
    assert_eq!(n, 1008);
    let (status, _) = raw_request(
        &s.base,
        b"GET /healthz HTTP/1.1\r\nConnection: close\r\nHost: localhost\r\n\r\n",
    );
    assert_eq!(status, 200);
    assert_eq!(s.client.episode(&id).unwrap()["id"], id.as_str());
    s.client.stop(&id).unwrap();
    until(&s.client, &id, 30, "stopped", finished);
}
