//! `pi0 serve` as a process: killed mid-episode and restarted, and its web page in headless
//! Chromium.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use orchestrator::client::{Client, StreamEvent};
use serde_json::{json, Value};

struct Server {
    child: Child,
    client: Client,
    base: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `pi0 serve` on a free loopback port over `data`, and reads its address off stdout.
fn serve(data: &Path) -> Server {
    serve_with(data, &[])
}

fn serve_with(data: &Path, flags: &[&str]) -> Server {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pi0"));
    cmd.args(["serve", "--addr", "127.0.0.1:0", "--data-dir"])
        .arg(data)
        .args(flags);
    started(cmd)
}

/// Runs `cmd`, a `pi0 serve` however it is launched, and reads its address off stdout.
fn started(mut cmd: Command) -> Server {
    let mut child = cmd
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .expect("pi0 serve starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let base = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    Server {
        child,
        client: Client::new(&base, None),
        base,
    }
}

fn until(c: &Client, id: &str, secs: u64, what: &str, done: impl Fn(&Value) -> bool) -> Value {
    c.wait_until(id, Duration::from_secs(secs), what, done)
        .unwrap()
}

fn finished(e: &Value) -> bool {
    !matches!(e["status"].as_str(), Some("queued" | "running"))
}

fn all_events(c: &Client, id: &str) -> Vec<StreamEvent> {
    c.events(id, 0).unwrap().map(Result::unwrap).collect()
}

#[test]
fn a_killed_server_loses_no_rows_and_marks_the_running_episode_interrupted() {
    let dir = tempfile::tempdir().unwrap();
    let first = serve(dir.path());
    let c = first.client.clone();

    // One finished episode, and one a person is driving when the server dies.
    let done = c
        .submit(&json!({"task": "bussing", "condition": "hl", "planner": "oracle", "seed": 0}))
        .unwrap();
    let done = done["id"].as_str().unwrap().to_string();
    let before = until(&c, &done, 120, "the hl episode", finished);
    assert_eq!(before["status"], "finished");
    let done_events = all_events(&c, &done);

    let layout = sim::Layout::generate(sim::TaskKind::Bussing, 1);
    let live = c
        .submit(&json!({"task": "bussing", "condition": "human", "seed": 1}))
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let follower = {
        let c = c.clone();
        let id = live.clone();
        // Reads until the server dies under it.
        std::thread::spawn(move || {
            c.events(&id, 0)
                .unwrap()
                .map_while(Result::ok)
                .collect::<Vec<_>>()
        })
    };
    until(&c, &live, 60, "the wait for a person", |e| {
        e["live"]["waiting_for_command"] == true
    });
    c.say(&live, &format!("pick up the {}", layout.objects[0].name))
        .unwrap();
    until(&c, &live, 60, "the command to start", |e| {
        e["live"]["commands_issued"] == 1
    });
    std::thread::sleep(Duration::from_millis(500));

    drop(first); // SIGKILL: no graceful anything
    let seen = follower.join().unwrap();
    assert!(seen.len() >= 3, "{seen:?}");

    let second = serve(dir.path());
    let c = &second.client;
    let after = c.episode(&live).unwrap();
    assert_eq!(after["status"], "interrupted", "{after:#}");
    assert_eq!(
        after["error"],
        orchestrator::store::PROCESS_DIED,
        "{after:#}"
    );
    assert!(after["finished_at"].is_string());
    // Every event a subscriber saw before the kill is still there, in the same order.
    let stored = all_events(c, &live);
    assert!(stored.len() >= seen.len());
    assert_eq!(&stored[..seen.len()], &seen[..]);
    // The finished episode is untouched.
    let again = c.episode(&done).unwrap();
    assert_eq!(again["status"], "finished");
    assert_eq!(again["commands"], before["commands"]);
    assert_eq!(all_events(c, &done), done_events);
    let listed = c
        .call("GET", "/v1/episodes?status=interrupted", None)
        .unwrap();
    assert_eq!(listed["episodes"].as_array().unwrap().len(), 1);
}

#[test]
fn a_second_server_on_the_same_data_dir_is_refused_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let first = serve(dir.path());
    let second = Command::new(env!("CARGO_BIN_EXE_pi0"))
        .args(["serve", "--addr", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!second.status.success());
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("is in use by process") && err.contains(&first.child.id().to_string()),
        "{err}"
    );
    // The first is unharmed.
    assert_eq!(
        first.client.call("GET", "/healthz", None).unwrap()["status"],
        "ok"
    );
}

#[test]
fn an_empty_token_is_an_error_not_an_open_server() {
    let dir = tempfile::tempdir().unwrap();
    for (args, env) in [
        (vec!["--token", ""], None),
        (vec![], Some("")),
        (vec![], Some("  ")),
    ] {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_pi0"));
        cmd.args(["serve", "--addr", "127.0.0.1:0", "--data-dir"])
            .arg(dir.path())
            .args(&args)
            .env_remove("PI0_API_TOKEN");
        if let Some(v) = env {
            cmd.env("PI0_API_TOKEN", v);
        }
        let out = cmd.output().unwrap();
        assert!(!out.status.success(), "{args:?} {env:?} served");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("is empty"), "{err}");
    }
}

#[test]
fn sigterm_with_a_stalled_client_exits_within_20_s() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    // A header timeout longer than the test, so only the shutdown's own bound can end it.
    let mut s = serve_with(dir.path(), &["--header-timeout", "600"]);
    let addr = s.base.strip_prefix("http://").unwrap().to_string();
    let mut stalled = std::net::TcpStream::connect(&addr).unwrap();
    stalled
        .write_all(b"POST /v1/episodes HTTP/1.1\r\nHost: loc")
        .unwrap();
    // And one kept-alive connection in the middle of a live event stream.
    let id = s
        .client
        .submit(&json!({"task": "bussing", "condition": "human", "seed": 0}))
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let follower = {
        let c = s.client.clone();
        std::thread::spawn(move || c.events(&id, 0).map(|e| e.map_while(Result::ok).count()))
    };
    std::thread::sleep(Duration::from_millis(500));
    let t0 = Instant::now();
    // SAFETY: signalling a child process this test owns.
    assert_eq!(unsafe { libc::kill(s.child.id() as i32, libc::SIGTERM) }, 0);
    let status = loop {
        if let Some(status) = s.child.try_wait().unwrap() {
            break status;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "still running 20 s after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "{status:?}");
    assert!(follower.join().unwrap().unwrap() >= 1);
    drop(stalled);
}

/// Issue 30's first reproduction: with the descriptor limit lowered, stalled clients made the
/// server refuse connections and a running episode lose its frames. Now the connection cap
/// leaves the store its descriptors, and the header timeout frees the stalled clients' slots.
#[test]
fn stalled_clients_under_a_low_descriptor_limit_cost_no_frames() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let mut sh = Command::new("sh");
    sh.arg("-c")
        .arg(r#"ulimit -n 96 && exec "$0" serve --addr 127.0.0.1:0 --header-timeout 2 --data-dir "$1""#)
        .arg(env!("CARGO_BIN_EXE_pi0"))
        .arg(dir.path());
    let s = started(sh);
    let c = &s.client;
    let id = c
        .submit(&json!({"task": "bussing", "condition": "hl", "planner": "oracle", "seed": 0}))
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let addr = s.base.strip_prefix("http://").unwrap().to_string();
    let stalled: Vec<std::net::TcpStream> = (0..70)
        .filter_map(|_| {
            let mut t = std::net::TcpStream::connect(&addr).ok()?;
            t.write_all(b"GET /healthz HTTP/1.1\r\nHo").ok()?;
            Some(t)
        })
        .collect();
    assert!(
        stalled.len() >= 60,
        "{} stalled clients connected",
        stalled.len()
    );
    let end = until(c, &id, 180, "the hl episode", finished);
    assert_eq!(end["status"], "finished", "{end:#}");
    let frames = c
        .call("GET", &format!("/v1/episodes/{id}/frames"), None)
        .unwrap();
    let ticks: Vec<u64> = frames["ticks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_u64().unwrap())
        .collect();
    let every = frames["frame_every"].as_u64().unwrap();
    assert!(ticks.len() > 3, "{ticks:?}");
    let want: Vec<u64> = (0..ticks.len() as u64).map(|k| k * every).collect();
    assert_eq!(ticks, want, "frames were lost");
    for t in &ticks {
        for cam in frames["cameras"].as_array().unwrap() {
            let png = c
                .raw(
                    "GET",
                    &format!("/v1/episodes/{id}/frames/{t}/{}.png", cam.as_str().unwrap()),
                    None,
                )
                .unwrap();
            assert_eq!(png.status, 200, "tick {t} {cam}");
        }
    }
    drop(stalled);
}

/// A page open in headless Chromium, read through the DevTools protocol while it stays open, so
/// that the test sees the page update itself from the live event stream.
struct Browser {
    child: Child,
    ws: tungstenite::WebSocket<std::net::TcpStream>,
    next_id: u64,
    _profile: tempfile::TempDir,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Browser {
    fn open(url: &str) -> Browser {
        let profile = tempfile::tempdir().unwrap();
        let mut child = Command::new("chromium")
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--remote-debugging-port=0",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg(url)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("chromium runs (scripts/setup.sh installs Debian's chromium)");
        // Chromium says where its DevTools endpoint is on stderr; keep draining it after.
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let port = loop {
            let line = lines
                .next()
                .expect("chromium exited before its DevTools endpoint was up")
                .unwrap();
            if let Some(rest) = line.split("ws://127.0.0.1:").nth(1) {
                break rest.split('/').next().unwrap().to_string();
            }
        };
        std::thread::spawn(move || lines.for_each(drop));
        let list = Client::new(&format!("http://127.0.0.1:{port}"), None);
        let t0 = Instant::now();
        let page_ws = loop {
            let targets = list.raw("GET", "/json/list", None).unwrap().json().unwrap();
            let page = targets
                .as_array()
                .unwrap()
                .iter()
                .find(|t| {
                    t["type"] == "page" && t["url"].as_str().is_some_and(|u| u.starts_with("http"))
                })
                .and_then(|t| t["webSocketDebuggerUrl"].as_str().map(str::to_string));
            if let Some(ws) = page {
                break ws;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "no page target: {targets}"
            );
            std::thread::sleep(Duration::from_millis(100));
        };
        let stream = std::net::TcpStream::connect(format!("127.0.0.1:{port}")).unwrap();
        let (ws, _) = tungstenite::client(page_ws.as_str(), stream).unwrap();
        Browser {
            child,
            ws,
            next_id: 1,
            _profile: profile,
        }
    }

    fn eval(&mut self, expression: &str) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let msg = json!({"id": id, "method": "Runtime.evaluate",
            "params": {"expression": expression, "returnByValue": true}});
        self.ws
            .send(tungstenite::Message::text(msg.to_string()))
            .unwrap();
        loop {
            let reply = self.ws.read().unwrap();
            let Ok(text) = reply.to_text() else { continue };
            let v: Value = serde_json::from_str(text).unwrap();
            if v["id"] == id {
                return v["result"]["result"]["value"].clone();
            }
        }
    }

    /// The page's DOM once `ready` holds of it (or a failure quoting it after `secs`).
    fn dom_when(&mut self, secs: u64, what: &str, ready: impl Fn(&str) -> bool) -> String {
        let t0 = Instant::now();
        loop {
            let dom = self
                .eval("document.documentElement.outerHTML")
                .as_str()
                .unwrap_or("")
                .to_string();
            if ready(&dom) {
                return dom;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(secs),
                "the page never showed {what}: {dom}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

#[test]
fn the_web_page_shows_a_submitted_episode_and_follows_it_in_chromium() {
    let dir = tempfile::tempdir().unwrap();
    let s = serve(dir.path());
    let c = &s.client;
    let layout = sim::Layout::generate(sim::TaskKind::Bussing, 4);
    let plan = layout.plan_in_order(&[0]);
    let (pick, place) = (plan[0].to_string(), plan[1].to_string());
    let id = c
        .submit(&json!({"task": "bussing", "condition": "human", "seed": 4}))
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    until(c, &id, 60, "the wait for a person", |e| {
        e["live"]["waiting_for_command"] == true
    });

    // The list shows it, and the detail follows it over the event stream.
    let mut page = Browser::open(&format!("{}/?episode={id}", s.base));
    let row = format!("<tr data-id=\"{id}\" data-status=\"running\"");
    let running = format!("id=\"detail\" data-id=\"{id}\" data-status=\"running\"");
    let frames = format!("src=\"/v1/episodes/{id}/frames/");
    page.dom_when(30, "the running episode", |d| {
        d.contains(&row)
            && d.contains(&running)
            && d.contains("(waiting for a command)")
            && d.contains(&frames)
    });

    // Commands typed elsewhere show up on the open page as the robot carries them out.
    c.say(&id, &pick).unwrap();
    c.say(&id, &place).unwrap();
    let done = |cmd: &str| {
        format!("<td>{cmd}</td><td class=\"open\">human</td><td class=\"done\">done</td>")
    };
    let now = format!("<b id=\"command\">{place}</b>");
    page.dom_when(60, "the pick done and the place under way", |d| {
        d.contains(&done(&pick)) && d.contains(&now)
    });
    until(c, &id, 60, "the place", |e| {
        e["live"]["waiting_for_command"] == true && e["live"]["commands_issued"] == 2
    });
    c.stop(&id).unwrap();
    let stopped = format!("id=\"detail\" data-id=\"{id}\" data-status=\"stopped\"");
    let score = format!(
        "<span id=\"score\">{:.2}</span>",
        1.0 / layout.objects.len() as f64
    );
    page.dom_when(30, "the stopped episode with both commands done", |d| {
        d.contains(&stopped) && d.contains(&done(&place)) && d.contains(&score)
    });
    // The ended episode's video, on the page and served with byte ranges.
    let video = format!(
        "<video id=\"video\" controls=\"\" width=\"576\" src=\"/v1/episodes/{id}/video.mp4\""
    );
    page.dom_when(30, "the episode's video on the page", |d| {
        d.contains(&video)
    });
    let mp4 = c
        .raw("GET", &format!("/v1/episodes/{id}/video.mp4"), None)
        .unwrap();
    assert_eq!(mp4.content_type, "video/mp4");
    assert_eq!(&mp4.body[4..8], b"ftyp");
}
