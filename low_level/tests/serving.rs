//! The openpi websocket protocol: a tiny random-weight π0 served on loopback, driven by openpi's
//! own Python client (`openpi-client` from PyPI, in the venv `scripts/setup.sh` makes), by the Rust
//! `RemotePolicy`, and by a fuzzer throwing bad frames at it.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use candle_core::Device;
use low_level::model::weights::RandomSource;
use low_level::serving::numpy::{self, Item, NdArray};
use low_level::serving::{RemoteError, RemotePolicy, ServeConfig};
use low_level::{Image, Observation, Pi0Config, Pi0Model, Policy, WeightDtype};
use rand::{Rng, SeedableRng};
use tungstenite::Message;

const CAMERAS: [&str; 2] = ["base_0_rgb", "wrist_0_rgb"];

fn tiny_policy(dir: &Path) -> Policy {
    let mut cfg = Pi0Config::tiny();
    cfg.cameras = CAMERAS.iter().map(|c| c.to_string()).collect();
    cfg.state_dim = 7;
    cfg.action_dim = 7;
    cfg.chunk_size = 50;
    cfg.max_token_len = 16;
    let model = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(3, WeightDtype::F32, &Device::Cpu),
    )
    .unwrap();
    let tok = dir.join("tokenizer.json");
    let corpus: Vec<String> = [
        "pick up the red cup",
        "put the red cup in the dish bin",
        "bus the table",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    low_level::transforms::tokenize::train_word_level(&corpus, &tok).unwrap();
    Policy::new(model, None, Some(&tok)).unwrap()
}

struct Served {
    addr: SocketAddr,
    _rt: tokio::runtime::Runtime,
    _dir: tempfile::TempDir,
}

fn serve(api_key: Option<&str>) -> Served {
    let dir = tempfile::tempdir().unwrap();
    let policy = Arc::new(tiny_policy(dir.path()));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let cfg = ServeConfig {
        addr: ([127, 0, 0, 1], 0).into(),
        api_key: api_key.map(str::to_string),
        ..Default::default()
    };
    let (tx, rx) = std::sync::mpsc::channel();
    rt.spawn(async move {
        low_level::serving::serve(policy, cfg, move |a| tx.send(a).unwrap())
            .await
            .unwrap();
    });
    let addr = rx.recv_timeout(Duration::from_secs(10)).unwrap();
    Served {
        addr,
        _rt: rt,
        _dir: dir,
    }
}

fn observation(prompt: &str) -> Observation {
    let images = CAMERAS
        .iter()
        .map(|c| {
            (
                c.to_string(),
                Image::U8 {
                    height: 40,
                    width: 48,
                    data: vec![100; 40 * 48 * 3],
                },
            )
        })
        .collect();
    Observation {
        images,
        state: vec![0.1; 7],
        prompt: prompt.into(),
    }
}

fn openpi_python() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv-openpi/bin/python");
    assert!(
        p.is_file(),
        "{} is missing: run scripts/setup.sh",
        p.display()
    );
    p
}

#[test]
fn openpis_own_client_gets_metadata_actions_and_clear_errors() {
    let s = serve(Some("k3y"));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/openpi_client_check.py");
    let out = std::process::Command::new(openpi_python())
        .arg(script)
        .args(["--port", &s.addr.port().to_string(), "--api-key", "k3y"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(r["metadata"]["action_dim"], 7);
    assert_eq!(r["metadata"]["action_horizon"], 50);
    assert_eq!(r["metadata"]["cameras"], serde_json::json!(CAMERAS));
    assert_eq!(r["native_shape"], serde_json::json!([50, 7]));
    assert_eq!(r["libero_shape"], serde_json::json!([50, 7]));
    assert!(r["server_timing"]["infer_ms"].as_f64().unwrap() > 0.0);
    assert!(r["wrong_key"].as_str().unwrap().contains("401"));
    assert_eq!(r["errors"]["missing_key"], "missing key `prompt`");
    assert!(r["errors"]["long_prompt"]
        .as_str()
        .unwrap()
        .contains("tokens"));
    assert_eq!(r["served_after_errors"], true);
}

#[test]
fn the_rust_client_is_a_policy_and_sees_server_errors() {
    let s = serve(Some("k3y"));
    let url = format!("ws://{}", s.addr);
    match RemotePolicy::connect(&url, None) {
        Err(RemoteError::Connect { message, .. }) => assert!(message.contains("401"), "{message}"),
        other => panic!("connected without the key: {:?}", other.map(|_| ())),
    }
    let mut remote = RemotePolicy::connect(&url, Some("k3y")).unwrap();
    assert_eq!(remote.metadata_int("action_dim"), Some(7));
    let chunk = remote.infer(&observation("pick up the red cup")).unwrap();
    assert_eq!(chunk.actions.len(), 50);
    assert!(chunk
        .actions
        .iter()
        .all(|a| a.len() == 7 && a.iter().all(|v| v.is_finite())));
    let t = remote.last;
    assert!(
        t.round_trip_ms >= t.server_infer_ms && t.server_infer_ms >= t.policy_infer_ms,
        "{t:?}"
    );

    let mut bad = observation("pick up the red cup");
    bad.state = vec![0.0; 3];
    match remote.infer(&bad) {
        Err(RemoteError::Server { message, .. }) => {
            assert!(message.contains("state has 3 dims"), "{message}")
        }
        other => panic!("expected the server's refusal, got {:?}", other.map(|_| ())),
    }
    // That connection is closed; a new one is served.
    let mut again = RemotePolicy::connect(&url, Some("k3y")).unwrap();
    assert_eq!(
        again
            .infer(&observation("bus the table"))
            .unwrap()
            .actions
            .len(),
        50
    );
}

/// Sends one frame on a fresh connection and returns what came back before the close.
fn send_raw(addr: SocketAddr, frame: Message) -> (Vec<Message>, Option<u16>) {
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    let meta = ws.read().unwrap();
    assert!(matches!(meta, Message::Binary(_)));
    ws.send(frame).unwrap();
    let mut got = Vec::new();
    loop {
        match ws.read() {
            Ok(Message::Close(f)) => return (got, f.map(|f| u16::from(f.code))),
            // Served: the connection stays open for the next observation.
            Ok(m @ Message::Binary(_)) if got.is_empty() => return (vec![m], None),
            Ok(m) => got.push(m),
            Err(_) => return (got, None),
        }
    }
}

#[test]
fn fuzzed_frames_get_a_reason_and_code_1011_and_the_server_stays_up() {
    let s = serve(None);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let good =
        low_level::serving::transforms::native_dict(&observation("pick up the red cup")).unwrap();
    let good = numpy::encode(&good);
    let trailing = numpy::encode(&Item::map([
        ("images", Item::map([])),
        (
            "state",
            Item::Array(NdArray::from_f32(vec![1], &[0.0]).unwrap()),
        ),
    ]))
    .iter()
    .chain(&[0u8])
    .copied()
    .collect::<Vec<u8>>();
    let mut frames: Vec<(Message, &str)> = vec![
        (Message::binary(good[..good.len() / 2].to_vec()), "msgpack"),
        // rmpv reads msgpack's reserved 0xc1 as nil.
        (Message::binary(vec![0xc1]), "dict"),
        (Message::binary(trailing), "after the msgpack message"),
        (Message::text("hello"), "binary"),
        (Message::binary(numpy::encode(&Item::Int(3))), "dict"),
    ];
    // An image claiming a shape far larger than its bytes, and one with a refused dtype.
    let img = |dtype: &str, shape: Vec<u64>| {
        let v = rmpv::Value::Map(vec![(
            rmpv::Value::from("images"),
            rmpv::Value::Map(vec![(
                rmpv::Value::from("base_0_rgb"),
                rmpv::Value::Map(vec![
                    (
                        rmpv::Value::Binary(b"__ndarray__".to_vec()),
                        rmpv::Value::Boolean(true),
                    ),
                    (
                        rmpv::Value::Binary(b"data".to_vec()),
                        rmpv::Value::Binary(vec![0; 12]),
                    ),
                    (
                        rmpv::Value::Binary(b"dtype".to_vec()),
                        rmpv::Value::from(dtype),
                    ),
                    (
                        rmpv::Value::Binary(b"shape".to_vec()),
                        rmpv::Value::Array(shape.into_iter().map(rmpv::Value::from).collect()),
                    ),
                ]),
            )]),
        )]);
        let mut b = Vec::new();
        rmpv::encode::write_value(&mut b, &v).unwrap();
        Message::binary(b)
    };
    frames.push((img("|u1", vec![1 << 40, 1 << 40, 3]), "overflows"));
    frames.push((img("|u1", vec![1 << 20, 1 << 20, 3]), "bytes"));
    frames.push((img("|O", vec![12]), "object"));
    frames.push((img("<c8", vec![1]), "complex"));
    for _ in 0..30 {
        let mut b = good.clone();
        for _ in 0..rng.gen_range(1..6) {
            let i = rng.gen_range(0..b.len());
            b[i] = rng.gen();
        }
        frames.push((Message::binary(b), ""));
        let random: Vec<u8> = (0..rng.gen_range(1..200)).map(|_| rng.gen()).collect();
        frames.push((Message::binary(random), ""));
    }
    for (frame, why) in frames {
        let (got, code) = send_raw(s.addr, frame);
        match got.as_slice() {
            // A mutation can leave a frame valid: then it is served.
            [Message::Binary(_)] if why.is_empty() => continue,
            [Message::Text(t)] => {
                assert!(t.contains(why), "{t:?} should mention {why:?}");
                assert_eq!(code, Some(1011));
            }
            other => panic!("unexpected reply {other:?}"),
        }
    }
    // Still serving.
    let mut remote = RemotePolicy::connect(&format!("ws://{}", s.addr), None).unwrap();
    assert_eq!(
        remote
            .infer(&observation("bus the table"))
            .unwrap()
            .actions
            .len(),
        50
    );
    let health = std::net::TcpStream::connect(s.addr).map(|mut t| {
        use std::io::{Read, Write};
        t.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
            .unwrap();
        let mut r = String::new();
        t.read_to_string(&mut r).unwrap();
        r
    });
    let health = health.unwrap();
    assert!(
        health.starts_with("HTTP/1.1 200") && health.ends_with("OK"),
        "{health}"
    );
}
