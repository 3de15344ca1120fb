//! A blocking client of the HTTP API, for the console and for tests: JSON in and out, API errors
//! surfaced with their code and field, and the live event stream as an iterator.

use std::io::{BufRead, BufReader, Read};
use std::time::Duration;

use anyhow::Context;
use serde_json::{json, Value};

#[derive(Clone)]
pub struct Client {
    base: String,
    agent: ureq::Agent,
    token: Option<String>,
}

/// A response as it came: status and body.
#[derive(Debug, Clone)]
pub struct Reply {
    pub status: u16,
    pub content_type: String,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn json(&self) -> anyhow::Result<Value> {
        serde_json::from_slice(&self.body).with_context(|| {
            format!(
                "a {} reply that is not JSON: {}",
                self.status,
                String::from_utf8_lossy(&self.body[..self.body.len().min(200)])
            )
        })
    }
}

/// One server-sent event.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamEvent {
    pub seq: i64,
    pub kind: String,
    pub data: Value,
}

impl Client {
    /// `base` is the server's root, e.g. `http://127.0.0.1:8080`.
    pub fn new(base: &str, token: Option<String>) -> Client {
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(30)))
            .build()
            .into();
        Client {
            base: base.trim_end_matches('/').to_string(),
            agent,
            token,
        }
    }

    pub fn base(&self) -> &str {
        &self.base
    }

    /// Any request, answered whatever its status. `body` is (content type, bytes).
    pub fn raw(
        &self,
        method: &str,
        path: &str,
        body: Option<(&str, Vec<u8>)>,
    ) -> anyhow::Result<Reply> {
        let url = format!("{}{path}", self.base);
        let mut req = ureq::http::Request::builder().method(method).uri(&url);
        if let Some(t) = &self.token {
            req = req.header("Authorization", format!("Bearer {t}"));
        }
        let result = match body {
            Some((ct, bytes)) => {
                let req = req.header("Content-Type", ct).body(bytes)?;
                self.agent.run(req)
            }
            None => self.agent.run(req.body(())?),
        };
        let mut resp = result.with_context(|| format!("{method} {url}"))?;
        let content_type = resp
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let status = resp.status().as_u16();
        let body = resp
            .body_mut()
            .with_config()
            .limit(64 * 1024 * 1024)
            .read_to_vec()
            .with_context(|| format!("reading the reply to {method} {url}"))?;
        Ok(Reply {
            status,
            content_type,
            body,
        })
    }

    /// A JSON request whose reply must be a success; an API error becomes an error that quotes
    /// the server's code, field and message.
    pub fn call(&self, method: &str, path: &str, body: Option<&Value>) -> anyhow::Result<Value> {
        let body = body.map(|b| ("application/json", b.to_string().into_bytes()));
        let reply = self.raw(method, path, body)?;
        let v = reply.json()?;
        if reply.status >= 400 {
            let field = v["field"]
                .as_str()
                .map_or(String::new(), |f| format!(" ({f})"));
            anyhow::bail!(
                "{} {}{}: {}",
                reply.status,
                v["error"].as_str().unwrap_or("error"),
                field,
                v["message"].as_str().unwrap_or("")
            );
        }
        Ok(v)
    }

    /// Queues an episode; returns the server's answer (`id`, `seed`, ...).
    pub fn submit(&self, request: &Value) -> anyhow::Result<Value> {
        self.call("POST", "/v1/episodes", Some(request))
    }

    pub fn episode(&self, id: &str) -> anyhow::Result<Value> {
        self.call("GET", &format!("/v1/episodes/{id}"), None)
    }

    pub fn say(&self, id: &str, text: &str) -> anyhow::Result<Value> {
        self.call(
            "POST",
            &format!("/v1/episodes/{id}/commands"),
            Some(&json!({ "text": text })),
        )
    }

    pub fn stop(&self, id: &str) -> anyhow::Result<Value> {
        self.call("POST", &format!("/v1/episodes/{id}/stop"), None)
    }

    /// Polls the episode until `done` holds of it, and returns it; an error naming `what` after
    /// `timeout`.
    pub fn wait_until(
        &self,
        id: &str,
        timeout: Duration,
        what: &str,
        done: impl Fn(&Value) -> bool,
    ) -> anyhow::Result<Value> {
        let t0 = std::time::Instant::now();
        loop {
            let e = self.episode(id)?;
            if done(&e) {
                return Ok(e);
            }
            if t0.elapsed() > timeout {
                anyhow::bail!(
                    "waited {:.0} s for {what}; episode {id} is {}",
                    timeout.as_secs_f64(),
                    e["status"]
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The episode's events after `after`, following it live until it ends.
    pub fn events(
        &self,
        id: &str,
        after: i64,
    ) -> anyhow::Result<impl Iterator<Item = anyhow::Result<StreamEvent>>> {
        let url = format!("{}/v1/episodes/{id}/events?after={after}", self.base);
        let mut req = self
            .agent
            .get(&url)
            .config()
            .timeout_global(None)
            .build()
            .header("Accept", "text/event-stream");
        if let Some(t) = &self.token {
            req = req.header("Authorization", format!("Bearer {t}"));
        }
        let resp = req.call().with_context(|| format!("GET {url}"))?;
        if resp.status().as_u16() != 200 {
            let status = resp.status().as_u16();
            let mut text = String::new();
            let _ = resp.into_body().into_reader().read_to_string(&mut text);
            anyhow::bail!("{status} from {url}: {text}");
        }
        Ok(SseReader {
            lines: BufReader::new(Box::new(resp.into_body().into_reader())),
        })
    }
}

struct SseReader {
    lines: BufReader<Box<dyn Read + Send>>,
}

impl Iterator for SseReader {
    type Item = anyhow::Result<StreamEvent>;

    fn next(&mut self) -> Option<Self::Item> {
        let (mut seq, mut kind, mut data) = (None, String::from("message"), String::new());
        let mut line = String::new();
        loop {
            line.clear();
            match self.lines.read_line(&mut line) {
                Ok(0) => return None,
                Ok(_) => {}
                Err(e) => return Some(Err(e.into())),
            }
            let l = line.trim_end_matches(['\r', '\n']);
            if l.is_empty() {
                if data.is_empty() {
                    continue; // a keep-alive or comment-only block
                }
                let parsed = serde_json::from_str(&data)
                    .with_context(|| format!("event data is not JSON: {data}"));
                return Some(parsed.map(|data| StreamEvent {
                    seq: seq.unwrap_or(-1),
                    kind,
                    data,
                }));
            }
            if l.starts_with(':') {
                continue;
            }
            let (field, value) = l.split_once(':').unwrap_or((l, ""));
            let value = value.strip_prefix(' ').unwrap_or(value);
            match field {
                "id" => seq = value.parse().ok(),
                "event" => kind = value.to_string(),
                "data" => {
                    if !data.is_empty() {
                        data.push('\n');
                    }
                    data.push_str(value);
                }
                _ => {}
            }
        }
    }
}
