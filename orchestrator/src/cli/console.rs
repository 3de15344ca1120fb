//! `pi0 console`: an interactive prompt over the HTTP API (line editing and history). It talks
//! to a running server (`--server`) or starts one in-process on a loopback port; either way the
//! episodes land in a store and can be read back over the API.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use clap::Args;
use orchestrator::client::Client;
use orchestrator::episode::Condition;
use orchestrator::server::{self, ServerConfig};
use rustyline::error::ReadlineError;
use serde_json::{json, Value};

/// Prints a line above the prompt (rustyline's external printer, or plain stdout).
type Printer = Arc<Mutex<Box<dyn FnMut(String) + Send>>>;

#[derive(Debug, Args)]
pub struct ConsoleArgs {
    /// A running server (http://127.0.0.1:8080); without it the console starts its own.
    #[arg(long)]
    server: Option<String>,
    /// Bearer token of the server (also from PI0_API_TOKEN).
    #[arg(long, env = "PI0_API_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Store of the in-process server.
    #[arg(long, default_value = "data/console")]
    data_dir: PathBuf,
    /// Low-level policy of the episodes started here.
    #[arg(long, default_value = "expert")]
    policy: String,
    /// Planner of `hl` episodes started here (`vlm:DIR`, `openai:URL[#MODEL]`, `oracle`).
    #[arg(long, default_value = orchestrator::planners::DEFAULT_PLANNER)]
    planner: String,
}

const HELP: &str = "\
commands:
  task <task>          start an episode: bussing, table_setting, grocery_bagging, or its prompt
                       (\"task bus the table\"), under the current condition
  condition <c>        flat, human (you type the commands) or hl, for the next episode
  seed <n>|random      layout seed for the next episode
  say <command>        give the running episode a command (\"say pick up the blue cup\")
  wait                 until the robot has done what it was told and waits, or the episode ends
  status               the episode's state, current command and latest outcome
  stop                 stop the episode
  list                 recent episodes
  help, quit";

/// What the event printer has seen, shared with the prompt.
#[derive(Default)]
struct Seen {
    episode: Option<String>,
}

pub fn run(a: ConsoleArgs) -> anyhow::Result<ExitCode> {
    let (base, in_process) = match &a.server {
        Some(url) => (url.clone(), None),
        None => {
            let (url, server) = start_in_process(&a)?;
            (url, Some(server))
        }
    };
    let client = Client::new(&base, a.token.clone().filter(|t| !t.is_empty()));
    client
        .call("GET", "/healthz", None)
        .map_err(|e| anyhow::anyhow!("no pi0 server at {base}: {e:#}"))?;
    println!("pi0 console on {base} (type `help`)");

    let mut rl = rustyline::DefaultEditor::new()?;
    let history = a.data_dir.join("console_history.txt");
    let _ = rl.load_history(&history);
    let printer: Printer = Arc::new(Mutex::new(match rl.create_external_printer() {
        Ok(mut p) => Box::new(move |s: String| {
            use rustyline::ExternalPrinter;
            let _ = p.print(s);
        }),
        Err(_) => Box::new(|s: String| {
            println!("{s}");
            let _ = std::io::stdout().flush();
        }),
    }));
    let seen = Arc::new(Mutex::new(Seen::default()));
    let mut c = Session {
        client,
        condition: Condition::Human,
        seed: None,
        policy: a.policy.clone(),
        episode: None,
        said: 0,
        printer,
        seen,
    };
    loop {
        let line = match rl.readline("pi0> ") {
            Ok(l) => l,
            Err(ReadlineError::Interrupted) => continue,
            Err(ReadlineError::Eof) => break,
            Err(e) => return Err(e.into()),
        };
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let _ = rl.add_history_entry(line);
        let (verb, rest) = line.split_once(' ').unwrap_or((line, ""));
        let rest = rest.trim();
        let result = match verb {
            "quit" | "exit" => break,
            "help" | "?" => {
                println!("{HELP}");
                Ok(())
            }
            "task" => c.start(rest),
            "condition" => c.set_condition(rest),
            "seed" => c.set_seed(rest),
            "say" => c.say(rest),
            "wait" => c.wait(),
            "status" => c.status(),
            "stop" => c.stop(),
            "list" => c.list(),
            other => Err(anyhow::anyhow!("unknown command {other:?} (type `help`)")),
        };
        if let Err(e) = result {
            println!("error: {e:#}");
        }
    }
    if let Some(dir) = history.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    let _ = rl.save_history(&history);
    drop(in_process);
    Ok(ExitCode::SUCCESS)
}

/// The console's own server, running on its thread until this is dropped (on every way out of
/// the console): the episodes still running are then stopped and stored with their reports.
struct InProcess {
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for InProcess {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Starts the server on a free loopback port on its own thread; returns its URL.
fn start_in_process(a: &ConsoleArgs) -> anyhow::Result<(String, InProcess)> {
    let mut cfg = ServerConfig::new(a.data_dir.clone());
    cfg.addr = ([127, 0, 0, 1], 0).into();
    cfg.manager.default_policy = a
        .policy
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--policy: {e}"))?;
    cfg.manager.default_planner = match a.planner.parse() {
        Ok(p) => Some(p),
        Err(e) => {
            tracing::warn!("--planner: {e}; hl episodes will not start");
            None
        }
    };
    let (tx, rx) = std::sync::mpsc::channel();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::spawn(move || {
        let rt = match tokio::runtime::Runtime::new() {
            Ok(rt) => rt,
            Err(e) => {
                let _ = tx.send(Err(anyhow::anyhow!(e)));
                return;
            }
        };
        rt.block_on(async move {
            match server::start(cfg).await {
                Ok(running) => {
                    let _ = tx.send(Ok(running.addr));
                    let _ = stopped.await;
                    if running.manager.active() > 0 {
                        println!("stopping the episodes still running");
                    }
                    if let Err(e) = running.shutdown().await {
                        eprintln!("stopping the console's server: {e:#}");
                    }
                }
                Err(e) => {
                    let _ = tx.send(Err(e));
                }
            }
        });
        rt.shutdown_timeout(std::time::Duration::from_secs(1));
    });
    let addr = rx.recv()??;
    Ok((
        format!("http://{addr}"),
        InProcess {
            stop: Some(stop),
            thread: Some(thread),
        },
    ))
}

struct Session {
    client: Client,
    condition: Condition,
    seed: Option<u64>,
    policy: String,
    episode: Option<String>,
    /// Commands typed into the current episode.
    said: usize,
    printer: Printer,
    seen: Arc<Mutex<Seen>>,
}

impl Session {
    fn current(&self) -> anyhow::Result<&str> {
        self.episode
            .as_deref()
            .ok_or_else(|| anyhow::anyhow!("no episode yet: start one with `task <task>`"))
    }

    fn start(&mut self, task: &str) -> anyhow::Result<()> {
        if task.is_empty() {
            anyhow::bail!("which task? bussing, table_setting or grocery_bagging");
        }
        let task: sim::TaskKind = task.parse()?;
        let mut req = json!({
            "task": task.name(),
            "condition": self.condition.name(),
            "policy": self.policy,
        });
        if let Some(s) = self.seed {
            req["seed"] = json!(s);
        }
        let r = self.client.submit(&req)?;
        let id = r["id"].as_str().unwrap_or_default().to_string();
        println!(
            "episode {id}: {} under {}, seed {}{}",
            task.prompt(),
            self.condition.name(),
            r["seed"],
            if self.condition == Condition::Human {
                " (you give the commands: `say ...`)"
            } else {
                ""
            }
        );
        self.episode = Some(id.clone());
        self.said = 0;
        self.seen.lock().unwrap_or_else(|p| p.into_inner()).episode = Some(id.clone());
        self.follow(id);
        Ok(())
    }

    /// Prints the episode's commands, outcomes and end as they happen.
    fn follow(&self, id: String) {
        let client = self.client.clone();
        let printer = self.printer.clone();
        let seen = self.seen.clone();
        std::thread::spawn(move || {
            let Ok(events) = client.events(&id, 0) else {
                return;
            };
            for ev in events.flatten() {
                if seen
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .episode
                    .as_deref()
                    != Some(&id)
                {
                    return; // a newer episode took over
                }
                let d = &ev.data;
                let tick = d["tick"].as_u64().unwrap_or(0);
                let line = match ev.kind.as_str() {
                    "command" => {
                        format!("[{:>5}] {}: {}", tick, text(&d["source"]), text(&d["text"]))
                    }
                    "command_ended" => format!(
                        "[{:>5}]   -> {} ({})",
                        tick,
                        outcome(&d["outcome"]),
                        text(&d["ended_by"])
                    ),
                    "waiting" => format!("[{tick:>5}] waiting for a command"),
                    "finished" => format!(
                        "[{:>5}] finished: {}, score {:.2}",
                        tick,
                        text(&d["end"]),
                        d["score"].as_f64().unwrap_or(0.0)
                    ),
                    _ => continue,
                };
                (printer.lock().unwrap_or_else(|p| p.into_inner()))(line);
            }
        });
    }

    fn set_condition(&mut self, c: &str) -> anyhow::Result<()> {
        self.condition = c.parse().map_err(|e: String| anyhow::anyhow!(e))?;
        println!("condition {} for the next episode", self.condition.name());
        Ok(())
    }

    fn set_seed(&mut self, s: &str) -> anyhow::Result<()> {
        self.seed = match s {
            "random" | "" => None,
            n => Some(
                n.parse()
                    .map_err(|_| anyhow::anyhow!("seed must be a number or `random`, not {n:?}"))?,
            ),
        };
        Ok(())
    }

    fn say(&mut self, text: &str) -> anyhow::Result<()> {
        let id = self.current()?.to_string();
        let r = self.client.say(&id, text)?;
        self.said += 1;
        if r["pending"].as_u64().unwrap_or(0) > 1 {
            println!("queued ({} waiting)", r["pending"]);
        }
        Ok(())
    }

    fn wait(&self) -> anyhow::Result<()> {
        let id = self.current()?;
        let said = self.said;
        self.client
            .wait_until(id, Duration::from_secs(600), "the robot", |e| {
                let live = &e["live"];
                let taken = live["commands_issued"].as_u64().unwrap_or(0) as usize;
                !matches!(e["status"].as_str(), Some("queued" | "running"))
                    || (e["condition"] == "human"
                        && taken >= said
                        && live["pending_commands"] == 0
                        && live["waiting_for_command"] == true)
            })?;
        Ok(())
    }

    fn status(&self) -> anyhow::Result<()> {
        let e = self.client.episode(self.current()?)?;
        let live = &e["live"];
        println!(
            "{} {} under {}: {}, score {}, tick {}",
            text(&e["id"]),
            text(&e["task"]),
            text(&e["condition"]),
            text(&e["status"]),
            score(e["score"].as_f64().or(live["score"].as_f64())),
            live["tick"]
                .as_u64()
                .or(e["timings"]["ticks"].as_u64())
                .unwrap_or(0)
        );
        if live["command"].is_string() {
            println!(
                "  now: {} (from {}){}",
                text(&live["command"]),
                text(&live["source"]),
                if live["waiting_for_command"] == true {
                    ", done and waiting for a command"
                } else {
                    ""
                }
            );
        }
        if let Some(last) = e["commands"].as_array().and_then(|c| c.last()) {
            println!(
                "  last: {} -> {}",
                text(&last["text"]),
                outcome(&last["outcome"])
            );
        }
        if let Some(lf) = e["language_following"].as_f64() {
            println!("  language following {:.0}%", lf * 100.0);
        }
        Ok(())
    }

    /// Stops the episode and waits until it is stored.
    fn stop(&self) -> anyhow::Result<()> {
        let id = self.current()?;
        self.client.stop(id)?;
        let e = self
            .client
            .wait_until(id, Duration::from_secs(30), "the stop", |e| {
                !matches!(e["status"].as_str(), Some("queued" | "running"))
            })?;
        println!("{}", text(&e["status"]));
        Ok(())
    }

    fn list(&self) -> anyhow::Result<()> {
        let r = self.client.call("GET", "/v1/episodes?limit=10", None)?;
        for e in r["episodes"].as_array().into_iter().flatten() {
            println!(
                "{}  {:<16} {:<6} {:<12} {}",
                text(&e["id"]),
                text(&e["task"]),
                text(&e["condition"]),
                text(&e["status"]),
                score(e["score"].as_f64())
            );
        }
        Ok(())
    }
}

fn score(s: Option<f64>) -> String {
    s.map_or("–".into(), |s| format!("{s:.2}"))
}

fn text(v: &Value) -> String {
    v.as_str().map_or_else(|| v.to_string(), str::to_string)
}

fn outcome(v: &Value) -> String {
    match v["outcome"].as_str() {
        Some("wrong_object") => format!("wrong object ({})", text(&v["moved"])),
        Some("wrong_destination") => format!("wrong destination ({})", text(&v["at"])),
        Some(o) => o.replace('_', " "),
        None => "n/a".into(),
    }
}
