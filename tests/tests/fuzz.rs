//! Fuzz targets, one per decoder of outside input: the policy server's msgpack observations,
//! the episode API's and the planner server's JSON bodies, LeRobot parquet files, safetensors
//! headers and checkpoint configs. Each runs under bolero's test engine (stable Rust, plain `cargo test`) and mutates a
//! valid seed, since random bytes rarely get past a structured format's first byte.
//!
//! Every input must end as accepted or refused with an error: a panic, a 5xx, an error body that
//! names no error, or an accepted row that cannot be read back fails the target. The counts are
//! printed as `fuzz <target>: N inputs, A accepted, R refused, 0 panics`; the benchmark-like run
//! is
//!
//! ```text
//! PI0_FUZZ_ITERATIONS=20000 cargo test --release -p e2e --test fuzz -- --nocapture --test-threads 1
//! ```

use std::collections::BTreeMap;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use base64::Engine;
use candle_core::Device;
use low_level::lerobot::checkpoint;
use low_level::lerobot::dataset::{
    DatasetSpec, DatasetWriter, Frame, LeRobotDataset, PromptSource,
};
use low_level::model::weights::RandomSource;
use low_level::serving::numpy::{self, Item, Limits, NdArray};
use low_level::serving::{transforms, Robot};
use low_level::{Pi0Config, Pi0Model, WeightDtype};
use orchestrator::server::{self, Manager, ServerConfig};
use orchestrator::store::Store;
use rand::SeedableRng;
use serde_json::{json, Value};
use tower::ServiceExt;

// ---------------------------------------------------------------------------------------------
// The harness: iterations, the mutator, the counting.

/// Inputs per target: `PI0_FUZZ_ITERATIONS`, else `default` (sized so the file runs in under a
/// minute in release on two cores).
fn iterations(default: usize) -> usize {
    std::env::var("PI0_FUZZ_ITERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Bytes that sit on format boundaries: zero, sign bits, all-ones, and msgpack's nil, bin, str,
/// array and map markers, JSON's structural characters.
const INTERESTING: &[u8] = &[
    0x00, 0x01, 0x7f, 0x80, 0xff, 0xfe, 0xc0, 0xc4, 0xc6, 0xd9, 0xdb, 0xdc, 0xdd, 0xde, 0xdf, 0x90,
    0x9f, 0x80, 0x8f, b'"', b'{', b'}', b'[', b']', b',', b':', b'-', b'0', b'9', b'e', b'\\',
];

/// The input the target decodes, built from the fuzzer's bytes: the first picks a seed (or, one
/// time in sixteen, takes the rest as raw bytes); every following 4 bytes are one edit
/// `[op, position (2 bytes, scaled to the input's length), value]`: overwrite, overwrite with an
/// interesting byte, flip a bit, insert, delete a run, duplicate a run, truncate.
fn mutate(seeds: &[Vec<u8>], input: &[u8]) -> (usize, Vec<u8>) {
    let Some((&pick, edits)) = input.split_first() else {
        return (0, seeds[0].clone());
    };
    let which = pick as usize % seeds.len();
    if pick % 16 == 15 {
        return (which, edits.to_vec());
    }
    let mut out = seeds[which].clone();
    for e in edits.chunks_exact(4) {
        let (op, v) = (e[0], e[3]);
        let at = (u16::from_le_bytes([e[1], e[2]]) as usize * (out.len() + 1)) >> 16;
        let run = 1 + v as usize % 16;
        match op % 8 {
            0 | 1 if at < out.len() => out[at] = v,
            2 if at < out.len() => out[at] = INTERESTING[v as usize % INTERESTING.len()],
            3 if at < out.len() => out[at] ^= 1 << (v % 8),
            4 => out.insert(at, v),
            5 => drop(out.drain(at..(at + run).min(out.len()))),
            6 => {
                let copy = out[at..(at + run).min(out.len())].to_vec();
                out.splice(at..at, copy);
            }
            7 => out.truncate(at),
            _ => {}
        }
    }
    (which, out)
}

/// JSON values that sit on a decoder's boundaries: null and the wrong types, zero, negatives,
/// integers at the i64/u64 limits, huge and tiny floats, empty, control-character, non-ASCII,
/// long and traversal strings, empty and deeply nested containers.
fn interesting_json(x: u8) -> Value {
    let deep = (0..64).fold(json!(0), |v, _| json!([v]));
    let values = [
        json!(null),
        json!(true),
        json!(0),
        json!(-1),
        json!(1),
        json!(3),
        json!(255),
        json!(65536),
        json!(4294967296u64),
        json!(i64::MIN),
        json!(u64::MAX),
        json!(1e308),
        json!(-1e-310),
        json!(0.5),
        json!(""),
        json!(" "),
        json!("\u{0}\n"),
        json!("é中🤖"),
        json!("x".repeat(300)),
        json!("../../etc/passwd"),
        json!([]),
        json!({}),
        json!([1, 2]),
        json!({"a": null}),
        deep,
    ];
    values[x as usize % values.len()].clone()
}

/// [`mutate`] for JSON seeds, which half the time edits values instead of bytes: every 4 bytes
/// `[op, path (2 bytes), value]` walk down from the root, one child per step as `path` says,
/// and replace the value found by an [`interesting_json`] one, remove one of its members or add
/// one (an unknown key in an object).
fn mutate_json(seeds: &[Vec<u8>], input: &[u8]) -> (usize, Vec<u8>) {
    let Some((&pick, edits)) = input.split_first().filter(|(p, _)| **p >= 0x80) else {
        return mutate(seeds, input);
    };
    let which = pick as usize % seeds.len();
    let mut doc: Value = serde_json::from_slice(&seeds[which]).unwrap();
    for e in edits.chunks_exact(4) {
        let (op, mut path, x) = (e[0], u16::from_le_bytes([e[1], e[2]]) as usize, e[3]);
        let mut node = &mut doc;
        while path > 1 {
            let n = match &*node {
                Value::Object(m) => m.len(),
                Value::Array(a) => a.len(),
                _ => 0,
            };
            if n == 0 {
                break;
            }
            let i = path % n;
            path /= n + 1;
            node = match node {
                Value::Object(m) => m.values_mut().nth(i).unwrap(),
                Value::Array(a) => &mut a[i],
                _ => unreachable!(),
            };
        }
        match (op % 4, node) {
            (2, Value::Object(m)) if !m.is_empty() => {
                let key = m.keys().nth(x as usize % m.len()).unwrap().clone();
                m.remove(&key);
            }
            (2, Value::Array(a)) if !a.is_empty() => drop(a.remove(x as usize % a.len())),
            (3, Value::Object(m)) => drop(m.insert(format!("extra{x}"), interesting_json(x))),
            (3, Value::Array(a)) => a.push(interesting_json(x)),
            (_, node) => *node = interesting_json(x),
        }
    }
    (which, serde_json::to_vec(&doc).unwrap())
}

/// Runs `target` on [`iterations`]`(default)` fuzzer inputs of up to 65 bytes (one seed pick and
/// up to 16 edits) and prints the counts. `target` says `Ok` (accepted) or why it refused the
/// input; a panic in it fails the test with the input that caused it. Each input is first kept
/// in `target/tmp/fuzz-<name>.last`, so one that aborts the process (out of memory, stack
/// overflow) can be replayed: copied to `tests/tests/__fuzz__/<name>/crashes/`, bolero runs it
/// before the random inputs.
fn fuzz(name: &str, default: usize, target: impl FnMut(&[u8]) -> Result<(), String>) {
    let n = iterations(default);
    let (inputs, accepted) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let reasons: Mutex<BTreeMap<String, usize>> = Mutex::default();
    let target = Mutex::new(target);
    let last = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("fuzz-{name}.last"));
    let last = std::fs::File::create(&last).unwrap_or_else(|e| panic!("{}: {e}", last.display()));
    let t0 = Instant::now();
    bolero::check!(name = name)
        .with_iterations(n)
        .with_max_len(65)
        .for_each(|input: &[u8]| {
            inputs.fetch_add(1, Relaxed);
            last.set_len(0)
                .and_then(|()| last.write_all_at(input, 0))
                .unwrap();
            // A panic fails the whole target, so a poisoned lock is never taken again.
            let mut target = target.lock().unwrap_or_else(|e| e.into_inner());
            match (*target)(input) {
                Ok(()) => drop(accepted.fetch_add(1, Relaxed)),
                Err(why) => {
                    // Refusals grouped by their wording, without paths and numbers.
                    let words: Vec<&str> = why.split(' ').filter(|w| !w.contains('/')).collect();
                    let kind = words.join(" ").replace(|c: char| c.is_ascii_digit(), "");
                    let kind = kind.chars().take(72).collect();
                    *reasons.lock().unwrap().entry(kind).or_default() += 1;
                }
            }
        });
    let (inputs, accepted) = (inputs.into_inner(), accepted.into_inner());
    let reasons = reasons.into_inner().unwrap();
    println!(
        "fuzz {name}: {inputs} inputs, {accepted} accepted, {} refused, 0 panics ({:.1} s, {} kinds of refusal)",
        reasons.values().sum::<usize>(),
        t0.elapsed().as_secs_f64(),
        reasons.len()
    );
    let mut top: Vec<_> = reasons.into_iter().collect();
    top.sort_by_key(|(_, count)| std::cmp::Reverse(*count));
    for (why, count) in top.iter().take(4) {
        println!("    {count:>6} x {why}");
    }
}

fn tmp(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("pi0-fuzz-{name}-"))
        .tempdir()
        .unwrap()
}

fn write(path: &Path, bytes: &[u8]) {
    std::fs::write(path, bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

// ---------------------------------------------------------------------------------------------
// 1. msgpack observations (the policy server's frames)

/// The tiny preset's cameras, which the server matches observations against.
fn cameras() -> Vec<String> {
    Pi0Config::tiny().cameras
}

/// Observations as openpi clients send them, one per robot layout, with the smallest images
/// taken (16 px a side) so that edits land in the structure as often as in the pixels.
fn observation_seeds() -> Vec<Vec<u8>> {
    let img = |shape: [usize; 3]| {
        let pixels = (0..16 * 16 * 3).map(|i| (i * 7 % 256) as u8).collect();
        Item::Array(NdArray::from_u8(shape.to_vec(), pixels).unwrap())
    };
    let state = |n: usize| {
        let v: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 0.3).collect();
        Item::Array(NdArray::from_f32(vec![n], &v).unwrap())
    };
    let native = Item::map([
        ("images", Item::map([("base_0_rgb", img([16, 16, 3]))])),
        ("state", state(6)),
        ("prompt", Item::Str("pick up the red cup".into())),
    ]);
    let libero = Item::map([
        ("observation/image", img([16, 16, 3])),
        (
            "observation/state",
            Item::List((0..6).map(|i| Item::Float(i as f64 * 0.5)).collect()),
        ),
        ("prompt", Item::Bytes(b"bus the table".to_vec())),
    ]);
    let aloha = Item::map([
        ("images", Item::map([("cam_high", img([3, 16, 16]))])),
        ("state", state(14)),
        ("prompt", Item::Str("set the table".into())),
    ]);
    [native, libero, aloha].iter().map(numpy::encode).collect()
}

/// What the server does with a frame before inference: decode (within the default limits, or
/// tight ones so that their checks are reached too), detect the layout, build the observation,
/// list the missing cameras.
fn observation(frame: &[u8], tight: bool, cameras: &[String]) -> Result<(), String> {
    let limits = if tight {
        Limits {
            max_frame_bytes: 4096,
            max_elements: 24,
            max_depth: 3,
            max_decoded_bytes: 4096,
        }
    } else {
        Limits::default()
    };
    let item = numpy::decode_with(frame, &limits).map_err(|e| e.message)?;
    let Item::Map(m) = item else {
        return Err(format!("not a dict but {}", item.kind()));
    };
    let robot = Robot::detect(&m)?;
    let obs = robot.to_observation(&m, cameras)?;
    let _ = transforms::missing_cameras(&obs, cameras);
    Ok(())
}

#[test]
fn fuzz_msgpack_observations() {
    let seeds = observation_seeds();
    let cams = cameras();
    for s in &seeds {
        observation(s, false, &cams).expect("every seed is a valid observation");
    }
    fuzz("msgpack_observations", 20000, |input| {
        let (_, frame) = mutate(&seeds, input);
        observation(&frame, input.len() % 2 == 1, &cams)
    });
}

// ---------------------------------------------------------------------------------------------
// 2. HTTP bodies (the episode API, then the planner server's chat completions)

/// Bodies for `POST /v1/episodes` (seed 0 is the human episode the commands go to) and, last,
/// for `POST /v1/episodes/{id}/commands`.
fn body_seeds() -> Vec<Vec<u8>> {
    [
        json!({"task": "bag the groceries", "condition": "human", "seed": 1, "max_steps": 2000}),
        json!({"task": "bus_the_table", "condition": "human", "human": "person", "seed": 7,
               "realtime": true, "policy": "expert"}),
        json!({"task": "set the table", "condition": "hl", "planner": "oracle", "seed": 3}),
        json!({"text": "pick up the red cup"}),
    ]
    .iter()
    .map(|v| serde_json::to_vec(v).unwrap())
    .collect()
}

/// One request through the router: its status and JSON body (`Null` when it is not JSON).
async fn call(app: &axum::Router, method: Method, uri: &str, body: Vec<u8>) -> (StatusCode, Value) {
    let req = Request::builder()
        .method(method)
        .uri(uri)
        .header(header::CONTENT_TYPE, "application/json")
        .body(Body::from(body))
        .unwrap();
    let res = app.clone().oneshot(req).await.unwrap();
    let status = res.status();
    let bytes = axum::body::to_bytes(res.into_body(), usize::MAX)
        .await
        .unwrap();
    (
        status,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    )
}

#[test]
fn fuzz_http_bodies() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let dir = tmp("http");
    let mut cfg = ServerConfig::new(dir.path().to_path_buf());
    // One runner, taken by the first (human) episode, which waits for a person: every episode
    // accepted after it stays queued, a stored row that costs no simulation.
    cfg.manager.max_running = 1;
    cfg.manager.max_queued = 1 << 20;
    let manager = Manager::new(
        rt.block_on(Store::open(&cfg.data_dir)).unwrap(),
        cfg.manager.clone(),
    );
    let app = server::router(manager.clone(), &cfg, ([127, 0, 0, 1], 0).into());
    let seeds = body_seeds();
    let commands = seeds.len() - 1;

    let (status, first) = rt.block_on(call(&app, Method::POST, "/v1/episodes", seeds[0].clone()));
    assert_eq!(status, StatusCode::ACCEPTED, "{first}");
    let human = first["id"].as_str().unwrap().to_string();
    let commands_uri = format!("/v1/episodes/{human}/commands");
    let episodes = Mutex::new(vec![human.clone()]);
    let said = AtomicUsize::new(0);

    fuzz("http_bodies", 5000, |input| {
        let (which, body) = mutate_json(&seeds, input);
        let uri = if which == commands {
            commands_uri.as_str()
        } else {
            "/v1/episodes"
        };
        let (status, reply) = rt.block_on(call(&app, Method::POST, uri, body.clone()));
        let body = String::from_utf8_lossy(&body);
        assert!(
            !status.is_server_error(),
            "{status} for POST {uri} {body:?}: {reply}"
        );
        if status.is_client_error() {
            assert!(
                reply["error"].is_string(),
                "{status} for POST {uri} {body:?} names no error: {reply}"
            );
            return Err(format!("{status} {}", reply["error"].as_str().unwrap()));
        }
        assert_eq!(status, StatusCode::ACCEPTED, "POST {uri} {body:?}: {reply}");
        if which == commands {
            said.fetch_add(1, Relaxed);
        } else {
            let id = reply["id"]
                .as_str()
                .unwrap_or_else(|| panic!("202 without an id: {reply}"));
            episodes.lock().unwrap().push(id.to_string());
        }
        Ok(())
    });

    // No row lost: every accepted episode reads back, and every accepted command was taken by
    // the episode or waits in its queue.
    let episodes = episodes.into_inner().unwrap();
    for id in &episodes {
        let (status, e) = rt.block_on(call(
            &app,
            Method::GET,
            &format!("/v1/episodes/{id}"),
            vec![],
        ));
        assert_eq!(status, StatusCode::OK, "accepted episode {id} is lost: {e}");
        assert_eq!(e["id"], id.as_str(), "{e}");
    }
    let said = said.into_inner();
    let deadline = Instant::now() + Duration::from_secs(10);
    let taken = loop {
        let (_, e) = rt.block_on(call(
            &app,
            Method::GET,
            &format!("/v1/episodes/{human}"),
            vec![],
        ));
        let live = &e["live"];
        assert!(live.is_object(), "the human episode ended: {e}");
        let taken =
            live["commands_issued"].as_u64().unwrap() + live["pending_commands"].as_u64().unwrap();
        if taken as usize == said || Instant::now() > deadline {
            break taken as usize;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(taken, said, "accepted commands lost");
    println!(
        "    rows: {} episodes accepted, all read back; {said} commands accepted, all issued or queued",
        episodes.len()
    );
    rt.block_on(manager.stop_all(Duration::from_secs(10)));
}

/// Chat-completions bodies for `pi0 serve-planner`, as the project's `openai` backend and other
/// OpenAI clients send them: text only, and text with a named camera's PNG.
fn chat_seeds() -> Vec<Vec<u8>> {
    let text = "Task: bus the table\nIssued so far: pick up the red cup (4 s)\n\
                Current command: pick up the red cup\n";
    let rgb: Vec<u8> = (0..16 * 16 * 3).map(|i| (i * 37 % 256) as u8).collect();
    let png = low_level::lerobot::dataset::encode_png(&rgb, 16, 16).unwrap();
    let url = format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(png)
    );
    [
        json!({"model": "pi0-planner", "messages": [
            {"role": "system", "content": "rules"},
            {"role": "user", "content": text},
        ]}),
        json!({"model": "pi0-planner", "messages": [{"role": "user", "content": [
            {"type": "text", "text": text},
            {"type": "text", "text": "camera: base_1_rgb"},
            {"type": "image_url", "image_url": {"url": url}},
        ]}]}),
    ]
    .iter()
    .map(|v| serde_json::to_vec(v).unwrap())
    .collect()
}

#[test]
fn fuzz_planner_chat_bodies() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/planner");
    // As `pi0 serve-planner` loads it: answers held to the world's grammar.
    let planner = planner::vlm::VlmPlanner::load(&shipped)
        .unwrap()
        .with_grammar(&orchestrator::planners::grammar())
        .unwrap();
    let app = planner::server::router(planner, "pi0-planner", None);
    let seeds = chat_seeds();
    for s in &seeds {
        let (status, reply) =
            rt.block_on(call(&app, Method::POST, "/v1/chat/completions", s.clone()));
        assert_eq!(status, StatusCode::OK, "a seed is refused: {reply}");
    }
    fuzz("planner_chat_bodies", 3000, |input| {
        let (_, body) = mutate_json(&seeds, input);
        let (status, reply) = rt.block_on(call(
            &app,
            Method::POST,
            "/v1/chat/completions",
            body.clone(),
        ));
        let body = String::from_utf8_lossy(&body);
        assert!(!status.is_server_error(), "{status} for {body:?}: {reply}");
        if status.is_client_error() {
            let why = reply["error"]["message"].as_str();
            assert!(
                why.is_some_and(|w| !w.is_empty()),
                "{status} for {body:?} names no error: {reply}"
            );
            return Err(format!("{status} {}", why.unwrap()));
        }
        assert_eq!(status, StatusCode::OK, "{body:?}: {reply}");
        let answer = reply["choices"][0]["message"]["content"].as_str();
        assert!(
            answer.is_some_and(|a| !a.is_empty()),
            "200 without an answer for {body:?}: {reply}"
        );
        Ok(())
    });
}

// ---------------------------------------------------------------------------------------------
// 3. parquet rows (LeRobot datasets)

fn dataset_spec() -> DatasetSpec {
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

fn dataset_frame(ep: usize, k: usize) -> Frame {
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

const DATASET_FRAMES: usize = 9;

/// Two episodes, of 5 and 4 frames, with two tasks.
fn write_dataset(dir: &Path) {
    let mut w = DatasetWriter::create(dir, dataset_spec()).unwrap();
    for (ep, (len, task)) in [(5, "bus the table"), (4, "set the table")]
        .into_iter()
        .enumerate()
    {
        for k in 0..len {
            w.add_frame(dataset_frame(ep, k)).unwrap();
        }
        w.save_episode(task).unwrap();
    }
    assert_eq!(w.finish().unwrap().total_frames, DATASET_FRAMES);
}

/// Opens the dataset and reads every frame as training does.
fn read_dataset(root: &Path) -> Result<usize, String> {
    let ds = LeRobotDataset::open(root).map_err(|e| e.to_string())?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    for i in 0..ds.len() {
        let s = ds
            .sample(i, 4, PromptSource::default(), &mut rng)
            .map_err(|e| e.to_string())?;
        assert_eq!(s.actions.len(), 4);
        let _ = (ds.timestamp(i), ds.source(i), ds.expert_chunk(i));
    }
    let _ = ds.annotation_counts();
    Ok(ds.len())
}

#[test]
fn fuzz_parquet_rows() {
    let written = tmp("dataset");
    write_dataset(written.path());
    // The parquet files, the frames' one twice as often as the others.
    let files = [
        "data/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/tasks.parquet",
    ];
    let seeds: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(written.path().join(f)).unwrap())
        .collect();
    // A copy without the checksum manifest, so that the parquet decoder sees every change.
    let work = tmp("dataset-work");
    for f in ["meta/info.json", "meta/stats.json"].iter().chain(&files) {
        let to = work.path().join(f);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(written.path().join(f), to).unwrap();
    }
    assert_eq!(read_dataset(work.path()), Ok(DATASET_FRAMES));
    let lost = AtomicUsize::new(0);
    fuzz("parquet_rows", 2000, |input| {
        let (which, bytes) = mutate(&seeds, input);
        for (i, f) in files.iter().enumerate() {
            write(
                &work.path().join(f),
                if files[i] == files[which] {
                    &bytes
                } else {
                    &seeds[i]
                },
            );
        }
        let frames = read_dataset(work.path())?;
        if frames != DATASET_FRAMES {
            lost.fetch_add(1, Relaxed);
            eprintln!(
                "{} frames read of {DATASET_FRAMES}: {} mutated to {}",
                frames,
                files[which],
                hex(&bytes)
            );
        }
        Ok(())
    });
    assert_eq!(lost.into_inner(), 0, "datasets accepted with rows lost");
}

/// Found by `fuzz_parquet_rows` (input `00 00 c4 95 29`: one byte of the frames' parquet
/// footer overwritten): the parquet crate (60.2) panics in `ColumnChunkMetaData::byte_range`
/// ("column start and length should not be negative") under `LeRobotDataset::open`, which now
/// turns that into an error naming the file.
#[test]
fn a_negative_column_chunk_offset_is_an_error() {
    let dir = tmp("parquet-offset");
    write_dataset(dir.path());
    std::fs::remove_file(dir.path().join("meta/checksums.sha256")).ok();
    let data = dir.path().join("data/chunk-000/file-000.parquet");
    let seed = std::fs::read(&data).unwrap();
    let (_, bytes) = mutate(std::slice::from_ref(&seed), &[0x00, 0x00, 0xc4, 0x95, 0x29]);
    let at = (0..seed.len()).find(|&i| seed[i] != bytes[i]).unwrap();
    eprintln!(
        "byte {at} of {}: {:02x} -> {:02x}",
        seed.len(),
        seed[at],
        bytes[at]
    );
    write(&data, &bytes);
    let err = LeRobotDataset::open(dir.path()).unwrap_err().to_string();
    assert!(err.contains("file-000.parquet"), "{err}");
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

// ---------------------------------------------------------------------------------------------
// 4. safetensors headers and 5. config JSON (checkpoint folders)

/// A checkpoint folder of the tiny preset with random weights.
fn tiny_checkpoint(dir: &Path) {
    let cfg = Pi0Config::tiny();
    let model = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(1, WeightDtype::F32, &Device::Cpu),
    )
    .unwrap();
    checkpoint::save(dir, &model, None, None).unwrap();
}

fn load(dir: &Path) -> Result<(), String> {
    checkpoint::load_model(dir, &Device::Cpu)
        .map(drop)
        .map_err(|e| e.to_string())
}

#[test]
fn fuzz_safetensors_headers() {
    let dir = tmp("safetensors");
    tiny_checkpoint(dir.path());
    let file = std::fs::read(dir.path().join("model.safetensors")).unwrap();
    // The u64 header length and the JSON header are mutated; the tensor bytes follow unchanged.
    let header_len = u64::from_le_bytes(file[..8].try_into().unwrap()) as usize;
    let (header, tensors) = file.split_at(8 + header_len);
    let json = vec![header[8..].to_vec()];
    let seeds = vec![header.to_vec()];
    load(dir.path()).expect("the seed checkpoint loads");
    fuzz("safetensors_headers", 2000, |input| {
        // Half the inputs edit the JSON's values under a length that matches it; the others
        // edit the bytes, the length's included.
        let mut bytes = if input.first().is_some_and(|&p| p >= 0x80) {
            let (_, header) = mutate_json(&json, input);
            [&(header.len() as u64).to_le_bytes()[..], &header].concat()
        } else {
            mutate(&seeds, input).1
        };
        bytes.extend_from_slice(tensors);
        write(&dir.path().join("model.safetensors"), &bytes);
        load(dir.path())
    });
}

fn reference_policy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../low_level/tests/data/pi0_reference")
}

#[test]
fn fuzz_config_json() {
    // Our own config beside the tiny preset's weights; lerobot's PI0Config and its
    // `hf_configs.json` beside the reference policy's.
    let ours = tmp("config-ours");
    tiny_checkpoint(ours.path());
    let lerobot = tmp("config-lerobot");
    let reference = reference_policy();
    for (from, to) in [
        ("policy/model.safetensors", "model.safetensors"),
        ("policy/config.json", "config.json"),
        ("hf_configs.json", "hf_configs.json"),
    ] {
        std::fs::copy(reference.join(from), lerobot.path().join(to)).unwrap();
    }
    let files = [
        ours.path().join("config.json"),
        lerobot.path().join("config.json"),
        lerobot.path().join("hf_configs.json"),
    ];
    let seeds: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(f).unwrap()).collect();
    for dir in [ours.path(), lerobot.path()] {
        load(dir).expect("the seed checkpoints load");
    }
    fuzz("config_json", 2000, |input| {
        let (which, bytes) = mutate_json(&seeds, input);
        for (i, f) in files.iter().enumerate() {
            write(f, if i == which { &bytes } else { &seeds[i] });
        }
        load(files[which].parent().unwrap())
    });
}

/// Found by `fuzz_config_json`: a layer count the config names (ours: `vision.num_layers`,
/// `backbone.depth`/`expert.depth`; lerobot's `hf_configs.json`: `num_hidden_layers`) is
/// was reserved with `Vec::with_capacity` (`VisionTower::new`, `GemmaStack::new`) before any
/// weight was read, and 2^32 layers aborted the process ("memory allocation of 1168231104512
/// bytes failed"); now the config is refused naming the field.
#[test]
fn a_huge_layer_count_is_refused_not_reserved() {
    for (section, key) in [("vision", "num_layers"), ("backbone", "depth")] {
        let dir = tmp("layers");
        tiny_checkpoint(dir.path());
        let path = dir.path().join("config.json");
        let mut cfg: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        cfg[section][key] = json!(1u64 << 32);
        if section == "backbone" {
            cfg["expert"][key] = json!(1u64 << 32);
        }
        write(&path, &serde_json::to_vec(&cfg).unwrap());
        let err = load(dir.path()).unwrap_err();
        assert!(err.contains(key), "{section}.{key}: {err}");
    }
}

/// Found by `fuzz_config_json`: lerobot's `empty_cameras` was taken as it came, one camera name
/// pushed per count (`Pi0Config::from_lerobot`), so `18446744073709551615` grew the process
/// until the OOM killer ended it (24 GB resident on a 24 GB machine); 2^22 was taken without a
/// word. Now it is refused naming the field.
#[test]
fn a_huge_empty_camera_count_is_refused() {
    let dir = tmp("empty-cameras");
    let reference = reference_policy();
    std::fs::copy(
        reference.join("policy/model.safetensors"),
        dir.path().join("model.safetensors"),
    )
    .unwrap();
    std::fs::copy(
        reference.join("hf_configs.json"),
        dir.path().join("hf_configs.json"),
    )
    .unwrap();
    let mut cfg: Value =
        serde_json::from_slice(&std::fs::read(reference.join("policy/config.json")).unwrap())
            .unwrap();
    cfg["empty_cameras"] = json!(1u64 << 22);
    write(
        &dir.path().join("config.json"),
        &serde_json::to_vec(&cfg).unwrap(),
    );
    let err = load(dir.path()).unwrap_err();
    assert!(err.contains("empty_cameras"), "{err}");
}
