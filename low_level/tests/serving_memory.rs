//! Issue 30's amplifying frame, measured: a 40 MB msgpack list of nils took the policy server
//! from 43 MB to 3.9 GB. This binary counts every allocation of its process (one test, so
//! nothing else runs beside it) while a served policy is sent that frame.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::Device;
use low_level::model::weights::RandomSource;
use low_level::serving::ServeConfig;
use low_level::{Pi0Config, Pi0Model, Policy, WeightDtype};
use tungstenite::Message;

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grew(by: usize) {
    let now = LIVE.fetch_add(by, Ordering::SeqCst) + by;
    PEAK.fetch_max(now, Ordering::SeqCst);
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        unsafe { System.dealloc(p, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::SeqCst);
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, layout, new_size) };
        if !q.is_null() {
            if new_size >= layout.size() {
                grew(new_size - layout.size());
            } else {
                LIVE.fetch_sub(layout.size() - new_size, Ordering::SeqCst);
            }
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn tiny_policy(dir: &std::path::Path) -> Policy {
    let mut cfg = Pi0Config::tiny();
    cfg.cameras = vec!["base_0_rgb".into()];
    cfg.state_dim = 7;
    cfg.action_dim = 7;
    cfg.max_token_len = 16;
    let model = Pi0Model::new(
        &cfg,
        &mut RandomSource::new(3, WeightDtype::F32, &Device::Cpu),
    )
    .unwrap();
    let tok = dir.join("tokenizer.json");
    low_level::transforms::tokenize::train_word_level(&["bus the table".to_string()], &tok)
        .unwrap();
    Policy::new(model, None, Some(&tok)).unwrap()
}

#[test]
fn a_40_mb_nil_array_is_refused_within_twice_its_size() {
    let dir = tempfile::tempdir().unwrap();
    let policy = Arc::new(tiny_policy(dir.path()));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let cfg = ServeConfig {
        addr: ([127, 0, 0, 1], 0).into(),
        ..Default::default()
    };
    let (tx, rx) = std::sync::mpsc::channel();
    rt.spawn(async move {
        low_level::serving::serve(policy, cfg, move |a| tx.send(a).unwrap())
            .await
            .unwrap();
    });
    let addr = rx.recv_timeout(Duration::from_secs(10)).unwrap();

    // The websocket frame, built before counting starts: a client's header (masked with the
    // zero key, so the payload goes as it is), then the msgpack list header and 40 MiB of nils.
    let n: u32 = 40 << 20;
    let payload_len = 5 + n as usize;
    let mut raw = vec![0x82, 0x80 | 127];
    raw.extend_from_slice(&(payload_len as u64).to_be_bytes());
    raw.extend_from_slice(&[0; 4]);
    raw.push(0xdd);
    raw.extend_from_slice(&n.to_be_bytes());
    raw.resize(raw.len() + n as usize, 0xc0);

    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
    let base = LIVE.load(Ordering::SeqCst);
    PEAK.store(base, Ordering::SeqCst);
    let t = Instant::now();
    match ws.get_mut() {
        tungstenite::stream::MaybeTlsStream::Plain(s) => s.write_all(&raw).unwrap(),
        _ => unreachable!("plain ws://"),
    }
    let mut texts = Vec::new();
    let code = loop {
        match ws.read().unwrap() {
            Message::Text(t) => texts.push(t.to_string()),
            Message::Close(f) => break f.map(|f| u16::from(f.code)),
            other => panic!("expected a refusal, got {other:?}"),
        }
    };
    let took = t.elapsed();
    let peak = PEAK.load(Ordering::SeqCst) - base;
    eprintln!(
        "refused in {took:?}, peak {:.1} MB above the {:.1} MB before",
        peak as f64 / 1e6,
        base as f64 / 1e6
    );
    assert_eq!(code, Some(1009), "{texts:?}");
    assert!(
        texts.len() == 1 && texts[0].contains("over the limit of 65536 values"),
        "{texts:?}"
    );
    assert!(took < Duration::from_secs(5), "took {took:?}");
    assert!(
        peak < 2 * payload_len,
        "the server held {peak} bytes at its peak for a {payload_len}-byte frame"
    );
}
