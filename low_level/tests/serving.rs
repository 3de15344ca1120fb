//! The openpi websocket protocol: a tiny random-weight π0 served on loopback, driven by openpi's
//! own Python client (`openpi-client` from PyPI, in the venv `scripts/setup.sh` makes), by the Rust
//! `RemotePolicy`, and by a fuzzer throwing bad frames at it.

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::Device;
use low_level::model::weights::RandomSource;
use low_level::serving::numpy::{self, Item, NdArray, MAX_ELEMENTS, MAX_FRAME_BYTES};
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
    serve_on(api_key, 2)
}

fn serve_on(api_key: Option<&str>, workers: usize) -> Served {
    let dir = tempfile::tempdir().unwrap();
    let policy = Arc::new(tiny_policy(dir.path()));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(workers)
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
    assert_eq!(r["noise_shape"], serde_json::json!([50, 32]));
    assert_eq!(r["fixed_noise_repeats"], true);
    assert!(
        r["errors"]["noise_shape"]
            .as_str()
            .unwrap()
            .contains("this policy takes [50, 32]"),
        "{}",
        r["errors"]["noise_shape"]
    );
}

/// A chunk from a fixed noise over the wire is the local policy's from the same noise: what
/// makes exact parity with lerobot or openpi checkable through the server.
#[test]
fn a_fixed_noise_gives_the_local_policys_chunk_over_the_wire() {
    let s = serve(None);
    let dir = tempfile::tempdir().unwrap();
    let local = tiny_policy(dir.path());
    let mut remote = RemotePolicy::connect(&format!("ws://{}", s.addr), None).unwrap();
    assert_eq!(remote.noise_shape(), Some((50, 32)));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let noise: Vec<f32> = (0..50 * 32).map(|_| rng.gen_range(-2.0..2.0)).collect();
    let obs = observation("pick up the red cup");
    let want = local.infer(&obs, Some(&noise)).unwrap();
    let got = remote.infer_with_noise(&obs, Some(&noise)).unwrap();
    let worst = want
        .actions
        .iter()
        .flatten()
        .zip(got.actions.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 1e-6, "served and local chunks differ by {worst}");
    let other: Vec<f32> = noise.iter().map(|v| -v).collect();
    let moved = remote.infer_with_noise(&obs, Some(&other)).unwrap();
    assert_ne!(moved, got, "another noise gave the same chunk");

    match remote.infer_with_noise(&obs, Some(&noise[..10])) {
        Err(RemoteError::Protocol { message, .. }) => {
            assert!(message.contains("noise"), "{message}")
        }
        other => panic!("a short noise was sent: {:?}", other.map(|_| ())),
    }
    let mut dict = low_level::serving::transforms::native_dict(&obs).unwrap();
    if let Item::Map(m) = &mut dict {
        let nan = vec![f32::NAN; 50 * 32];
        m.insert(
            "noise".into(),
            Item::Array(NdArray::from_f32(vec![50, 32], &nan).unwrap()),
        );
    }
    match remote.infer_dict(&dict) {
        Err(RemoteError::Server { message, .. }) => {
            assert!(message.contains("not finite"), "{message}")
        }
        other => panic!("a NaN noise was served: {:?}", other.map(|_| ())),
    }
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
        (Message::binary(vec![0xc1]), "0xc1"),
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

/// A connection past the metadata frame.
fn connect(
    addr: SocketAddr,
) -> tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>> {
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
    ws
}

/// The header of a client's binary frame of `len` bytes, masked with the zero key so that the
/// payload goes as it is.
fn frame_header(len: usize) -> Vec<u8> {
    let mut h = vec![0x82, 0x80 | 127];
    h.extend_from_slice(&(len as u64).to_be_bytes());
    h.extend_from_slice(&[0; 4]);
    h
}

fn write_raw(
    ws: &mut tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>,
    bytes: &[u8],
) -> std::io::Result<()> {
    match ws.get_mut() {
        tungstenite::stream::MaybeTlsStream::Plain(t) => t.write_all(bytes),
        _ => unreachable!("plain ws://"),
    }
}

/// What came back before the close: the text frames and the close code.
fn refusal(
    ws: &mut tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>,
) -> (Vec<String>, Option<u16>) {
    let mut texts = Vec::new();
    loop {
        match ws.read() {
            Ok(Message::Text(t)) => texts.push(t.to_string()),
            Ok(Message::Close(f)) => return (texts, f.map(|f| u16::from(f.code))),
            Ok(other) => panic!("expected a refusal, got {other:?}"),
            Err(e) => panic!("connection ended without a close frame ({e}) after {texts:?}"),
        }
    }
}

fn still_serving(addr: SocketAddr) {
    let mut remote = RemotePolicy::connect(&format!("ws://{addr}"), None).unwrap();
    let chunk = remote.infer(&observation("bus the table")).unwrap();
    assert_eq!(chunk.actions.len(), 50);
}

#[test]
fn frames_over_a_limit_get_a_reason_and_code_1009() {
    let s = serve(None);

    // Just over the frame cap: read whole, then refused.
    let mut ws = connect(s.addr);
    ws.send(Message::binary(vec![0xc0; MAX_FRAME_BYTES + 1]))
        .unwrap();
    let (texts, code) = refusal(&mut ws);
    assert_eq!(code, Some(1009));
    assert_eq!(
        texts,
        [format!(
            "a frame of {} bytes is over the policy server's limit of {MAX_FRAME_BYTES} bytes",
            MAX_FRAME_BYTES + 1
        )]
    );

    // Far over: the header alone is enough, the client need not send the rest.
    let mut ws = connect(s.addr);
    write_raw(&mut ws, &frame_header(1 << 30)).unwrap();
    write_raw(&mut ws, &[0xc0; 1000]).unwrap();
    let (texts, code) = refusal(&mut ws);
    assert_eq!(code, Some(1009));
    assert!(
        texts.len() == 1 && texts[0].contains(&format!("a frame of {} bytes", 1u64 << 30)),
        "{texts:?}"
    );

    // Issue 30's amplifying frame: 40 MB holding one list of nils, refused at its header.
    let n: u32 = 40 << 20;
    let mut frame = vec![0xdd];
    frame.extend_from_slice(&n.to_be_bytes());
    frame.resize(5 + n as usize, 0xc0);
    let mut ws = connect(s.addr);
    let t = Instant::now();
    ws.send(Message::binary(frame)).unwrap();
    let (texts, code) = refusal(&mut ws);
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    assert_eq!(code, Some(1009));
    assert_eq!(
        texts,
        [format!(
            "a list of {n} values is over the limit of {MAX_ELEMENTS} values in a message"
        )]
    );
    still_serving(s.addr);
}

fn u8_image(h: usize, w: usize) -> Item {
    Item::Array(NdArray::from_u8(vec![h, w, 3], vec![100; h * w * 3]).unwrap())
}

fn float_image(h: usize, w: usize, v: f32) -> Item {
    Item::Array(NdArray::from_f32(vec![h, w, 3], &vec![v; h * w * 3]).unwrap())
}

fn native(images: Vec<(&str, Item)>, state: &[f32], prompt: &str) -> Message {
    let images = images
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
    Message::binary(numpy::encode(&Item::map([
        ("images", Item::Map(images)),
        (
            "state",
            Item::Array(NdArray::from_f32(vec![state.len()], state).unwrap()),
        ),
        ("prompt", Item::Str(prompt.into())),
    ])))
}

#[test]
fn observations_taken_silently_before_are_refused_by_name() {
    let s = serve(None);
    let ok = || ("wrist_0_rgb", u8_image(40, 48));
    let mut nan = float_image(40, 48, 0.5);
    if let Item::Array(a) = &mut nan {
        a.data[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
    }
    let state = [0.1; 7];
    let mut nan_state = state;
    nan_state[3] = f32::NAN;
    let cases = [
        (
            native(vec![("base_0_rgb", nan), ok()], &state, "bus the table"),
            "`images.base_0_rgb` has a NaN pixel; float images must be finite",
        ),
        (
            native(
                vec![("base_0_rgb", float_image(40, 48, 200.0)), ok()],
                &state,
                "bus the table",
            ),
            "`images.base_0_rgb` is a float image with values in [200, 200]; float images must be in [0, 1]; send 0-255 pixels as uint8",
        ),
        (
            native(vec![("base_0_rgb", u8_image(1, 1)), ok()], &state, "bus the table"),
            "`images.base_0_rgb` is 1x1 px; images are 16 to 4096 px a side",
        ),
        (
            native(
                vec![("base_0_rgb", u8_image(40, 48)), ok()],
                &state,
                "",
            ),
            "`prompt` is empty",
        ),
        (
            native(
                vec![("base_0_rgb", u8_image(40, 48)), ok()],
                &nan_state,
                "bus the table",
            ),
            "`state` has NaN or infinite values",
        ),
    ];
    for (frame, why) in cases {
        let (got, code) = send_raw(s.addr, frame);
        match got.as_slice() {
            [Message::Text(t)] => {
                assert!(t.starts_with(why), "{t:?} should say {why:?}");
                assert_eq!(code, Some(1011));
            }
            other => panic!("{why:?}: unexpected reply {other:?}"),
        }
    }
    // A float image in [0, 1] is taken.
    let (got, _) = send_raw(
        s.addr,
        native(
            vec![("base_0_rgb", float_image(40, 48, 0.25)), ok()],
            &state,
            "bus the table",
        ),
    );
    assert!(matches!(got.as_slice(), [Message::Binary(_)]), "{got:?}");
}

fn reply(got: &[Message]) -> std::collections::BTreeMap<String, Item> {
    match got {
        [Message::Binary(b)] => match numpy::decode(b).unwrap() {
            Item::Map(m) => m,
            other => panic!("reply {other:?}"),
        },
        other => panic!("expected a reply, got {other:?}"),
    }
}

#[test]
fn a_missing_camera_is_reported_in_the_reply() {
    let s = serve(None);
    let state = [0.1; 7];
    let (got, _) = send_raw(
        s.addr,
        native(
            vec![("base_0_rgb", u8_image(40, 48))],
            &state,
            "bus the table",
        ),
    );
    let r = reply(&got);
    assert!(matches!(&r["actions"], Item::Array(a) if a.shape == [50, 7]));
    assert_eq!(
        r["warnings"],
        Item::List(vec![Item::Str(
            "camera `wrist_0_rgb` has no image in this observation; the policy masks it".into()
        )])
    );
    // With every camera the reply has openpi's keys and no others.
    let (got, _) = send_raw(
        s.addr,
        native(
            vec![
                ("base_0_rgb", u8_image(40, 48)),
                ("wrist_0_rgb", u8_image(40, 48)),
            ],
            &state,
            "bus the table",
        ),
    );
    assert_eq!(
        reply(&got).keys().collect::<Vec<_>>(),
        ["actions", "policy_timing", "server_timing"]
    );
}

fn healthz_ms(addr: SocketAddr) -> f64 {
    let t = Instant::now();
    let mut c = TcpStream::connect(addr).unwrap();
    c.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
        .unwrap();
    let mut r = String::new();
    c.read_to_string(&mut r).unwrap();
    assert!(r.starts_with("HTTP/1.1 200"), "{r}");
    t.elapsed().as_secs_f64() * 1e3
}

/// Issue 30: decoding ran on the runtime's threads, so big frames stalled `/healthz`. Here the
/// server has one async worker; each big frame takes `work` to decode and transform (measured
/// here, in this process, the same way) before its state is refused, and a health check during
/// it must not wait for that.
#[test]
fn decoding_does_not_stall_the_health_check() {
    let s = serve_on(None, 1);
    let (h, w) = (2048, 2048);
    let frame = {
        let Message::Binary(b) = native(
            vec![("base_0_rgb", float_image(h, w, 0.5))],
            &[f32::NAN; 7],
            "bus the table",
        ) else {
            unreachable!()
        };
        b.to_vec()
    };
    let cameras: Vec<String> = CAMERAS.iter().map(|c| c.to_string()).collect();
    let work = (0..3)
        .map(|_| {
            let t = Instant::now();
            let Item::Map(m) = numpy::decode(&frame).unwrap() else {
                unreachable!()
            };
            let e = low_level::serving::Robot::Native
                .to_observation(&m, &cameras)
                .unwrap_err();
            assert!(e.contains("NaN"), "{e}");
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min);
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = {
        let (addr, done) = (s.addr, done.clone());
        let mut raw = frame_header(frame.len());
        raw.extend_from_slice(&frame);
        std::thread::spawn(move || {
            for _ in 0..6 {
                let mut ws = connect(addr);
                write_raw(&mut ws, &raw).unwrap();
                let (texts, code) = refusal(&mut ws);
                assert_eq!(code, Some(1011), "{texts:?}");
            }
            done.store(true, std::sync::atomic::Ordering::SeqCst);
        })
    };
    let mut polls = Vec::new();
    while !done.load(std::sync::atomic::Ordering::SeqCst) {
        polls.push(healthz_ms(s.addr));
    }
    sender.join().unwrap();
    polls.sort_by(f64::total_cmp);
    let at = |q: f64| polls[((polls.len() - 1) as f64 * q) as usize];
    let (p90, worst) = (at(0.9), at(1.0));
    eprintln!(
        "decode+transform {work:.1} ms; /healthz over {} polls: p90 {p90:.1} ms, worst {worst:.1} ms",
        polls.len()
    );
    // Stalled, most polls wait for a decode; a scheduler hiccup on a busy machine can delay
    // one poll, not one in ten.
    assert!(
        p90 < work / 4.0 && worst < work * 2.0,
        "/healthz waited {p90:.1} ms (p90), {worst:.1} ms (worst) while frames taking {work:.1} ms were decoded"
    );
}
