//! `openai`: any OpenAI-compatible chat-completions endpoint with image input (a served VLM) as
//! the planner. Each turn sends the system and user prompts of `prompts/` with the cameras as
//! base64 PNG data URLs, and reads the reply back into one command of the world's grammar (or
//! `done`). Like every source that looks, it is told nothing of the scene: the prompts hold the
//! task, the commands issued so far and the grammar. Transport failures, 5xx answers and replies that are not a command are retried;
//! past the retries the error names what came back.

use std::path::Path;
use std::time::Duration;

use base64::Engine;
use serde_json::{json, Value};

use crate::{CommandSource, Error, Grammar, PlanContext, Proposal, Result};

/// The templates compiled in, from the repository's `prompts/`.
const SYSTEM: &str = include_str!("../../prompts/planner_system.txt");
const USER: &str = include_str!("../../prompts/planner_user.txt");

#[derive(Debug, Clone)]
pub struct Templates {
    pub system: String,
    pub user: String,
}

impl Default for Templates {
    fn default() -> Self {
        Templates {
            system: SYSTEM.to_string(),
            user: USER.to_string(),
        }
    }
}

impl Templates {
    /// `planner_system.txt` and `planner_user.txt` from `dir`.
    pub fn from_dir(dir: &Path) -> Result<Templates> {
        let read = |name: &str| {
            let p = dir.join(name);
            std::fs::read_to_string(&p)
                .map_err(|e| Error::Backend(format!("cannot read {}: {e}", p.display())))
        };
        Ok(Templates {
            system: read("planner_system.txt")?,
            user: read("planner_user.txt")?,
        })
    }

    /// The system message: the rules, with the world's objects and destinations.
    pub fn system_message(&self, grammar: &Grammar) -> String {
        self.system
            .replace("{objects}", &grammar.objects.join(", "))
            .replace("{destinations}", &grammar.destinations.join("; "))
    }

    /// The user message for a context.
    pub fn user_message(&self, ctx: &PlanContext) -> String {
        let issued = if ctx.issued.is_empty() {
            "none".to_string()
        } else {
            ctx.issued
                .iter()
                .map(|c| {
                    let finished = if c.finished { ", finished" } else { "" };
                    format!("{} ({:.1} s{finished})", c.text, c.seconds)
                })
                .collect::<Vec<_>>()
                .join("; ")
        };
        let current = match (ctx.current(), ctx.current_finished()) {
            (Some(c), false) => c.to_string(),
            _ => "none".into(),
        };
        let cameras: Vec<&str> = ctx.images.keys().map(String::as_str).collect();
        self.user
            .replace("{task}", &ctx.task_prompt)
            .replace("{issued}", &issued)
            .replace("{current}", &current)
            .replace("{cameras}", &cameras.join(", "))
    }
}

#[derive(Debug, Clone)]
pub struct OpenAiConfig {
    /// The API root, e.g. `http://127.0.0.1:8090/v1`; requests go to `{base}/chat/completions`.
    pub base_url: String,
    pub model: String,
    pub api_key: Option<String>,
    pub timeout: Duration,
    /// Tries after the first one.
    pub retries: usize,
    /// Square size the camera images are sent at.
    pub image_size: u32,
    /// The cameras sent, by name; `None`: the episode's default cameras.
    pub cameras: Option<Vec<String>>,
}

impl OpenAiConfig {
    pub fn new(base_url: &str, model: &str) -> OpenAiConfig {
        OpenAiConfig {
            base_url: base_url.trim_end_matches('/').to_string(),
            model: model.to_string(),
            api_key: None,
            timeout: Duration::from_secs(30),
            retries: 2,
            image_size: 224,
            cameras: None,
        }
    }
}

pub struct OpenAiPlanner {
    cfg: OpenAiConfig,
    templates: Templates,
    grammar: Grammar,
    commands: Vec<String>,
    agent: ureq::Agent,
    label: String,
}

/// The command a reply names: the command of `commands` (the grammar's) it equals after dropping
/// case, quotes, trailing punctuation and a leading "command:"; or `done`.
pub fn parse_reply(reply: &str, commands: &[String]) -> Option<Proposal> {
    let norm = |s: &str| {
        s.trim()
            .trim_matches(|c: char| c == '"' || c == '\'' || c == '`' || c == '.' || c == '*')
            .trim()
            .to_lowercase()
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
    };
    let first = reply.lines().map(str::trim).find(|l| !l.is_empty())?;
    let mut text = norm(first);
    for prefix in ["command:", "next command:", "answer:"] {
        if let Some(rest) = text.strip_prefix(prefix) {
            text = norm(rest);
        }
    }
    if text == crate::vlm::text::DONE {
        return Some(Proposal::Done);
    }
    commands
        .iter()
        .find(|v| norm(v) == text)
        .map(|v| Proposal::Command(v.clone()))
}

impl OpenAiPlanner {
    pub fn new(cfg: OpenAiConfig, templates: Templates, grammar: Grammar) -> OpenAiPlanner {
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(cfg.timeout))
            .build()
            .into();
        OpenAiPlanner {
            label: format!("openai ({} at {})", cfg.model, cfg.base_url),
            cfg,
            templates,
            commands: grammar.commands(),
            grammar,
            agent,
        }
    }

    /// The chat-completions request body for a context.
    pub fn request(&self, ctx: &PlanContext) -> Result<Value> {
        let mut content = vec![json!({"type": "text", "text": self.templates.user_message(ctx)})];
        for (name, img) in &ctx.images {
            let (h, w) = img.dims();
            let b64 = base64::engine::general_purpose::STANDARD.encode(
                low_level::lerobot::dataset::encode_png(&img.to_u8(), w as u32, h as u32)
                    .map_err(|e| Error::Backend(format!("camera {name}: {e}")))?,
            );
            content.push(json!({"type": "text", "text": format!("camera: {name}")}));
            content.push(json!({
                "type": "image_url",
                "image_url": {"url": format!("data:image/png;base64,{b64}")}
            }));
        }
        Ok(json!({
            "model": self.cfg.model,
            "temperature": 0,
            "max_tokens": 32,
            "messages": [
                {"role": "system", "content": self.templates.system_message(&self.grammar)},
                {"role": "user", "content": content},
            ],
        }))
    }

    /// One round trip: the reply's text, or why there is none.
    fn ask(&self, body: &Value) -> std::result::Result<String, Failed> {
        let url = format!("{}/chat/completions", self.cfg.base_url);
        let mut req = ureq::http::Request::builder()
            .method("POST")
            .uri(&url)
            .header("Content-Type", "application/json");
        if let Some(k) = &self.cfg.api_key {
            req = req.header("Authorization", format!("Bearer {k}"));
        }
        let req = req
            .body(body.to_string().into_bytes())
            .map_err(|e| Failed::retry(e.to_string()))?;
        let mut resp = self
            .agent
            .run(req)
            .map_err(|e| Failed::retry(format!("POST {url}: {e}")))?;
        let status = resp.status().as_u16();
        let text = resp
            .body_mut()
            .with_config()
            .limit(16 * 1024 * 1024)
            .read_to_string()
            .map_err(|e| Failed::retry(format!("reading the reply of {url}: {e}")))?;
        if status >= 400 {
            let msg = format!("{url} answered {status}: {}", clip(&text));
            // A refused key or a malformed request fails the same way every time; a timeout
            // or a rate limit may not.
            let transient = status >= 500 || status == 408 || status == 429;
            return Err(Failed { msg, transient });
        }
        let v: Value = serde_json::from_str(&text).map_err(|e| {
            Failed::retry(format!(
                "{url} answered invalid JSON ({e}): {}",
                clip(&text)
            ))
        })?;
        v["choices"][0]["message"]["content"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| {
                Failed::retry(format!(
                    "{url}: no choices[0].message.content in {}",
                    clip(&text)
                ))
            })
    }
}

/// Why a round trip gave no reply, and whether asking again may help.
struct Failed {
    msg: String,
    transient: bool,
}

impl Failed {
    fn retry(msg: String) -> Failed {
        Failed {
            msg,
            transient: true,
        }
    }
}

fn clip(s: &str) -> String {
    let t: String = s.chars().take(300).collect();
    if t.len() < s.len() {
        format!("{t}…")
    } else {
        t
    }
}

impl CommandSource for OpenAiPlanner {
    fn name(&self) -> &str {
        &self.label
    }

    fn replan_chunks(&self) -> usize {
        crate::PLANNER_REPLAN_CHUNKS
    }

    fn image_size(&self) -> Option<u32> {
        Some(self.cfg.image_size)
    }

    fn cameras(&self) -> Option<Vec<String>> {
        self.cfg.cameras.clone()
    }

    fn propose(&mut self, ctx: &PlanContext) -> Result<Proposal> {
        let body = self.request(ctx)?;
        let mut last = String::new();
        for attempt in 0..=self.cfg.retries {
            if attempt > 0 {
                std::thread::sleep(Duration::from_millis(200 * attempt as u64));
            }
            match self.ask(&body) {
                Ok(reply) => match parse_reply(&reply, &self.commands) {
                    Some(p) => return Ok(p),
                    None => {
                        last = format!(
                            "the planner's reply {:?} is not `done` nor one of the world's {} \
                             commands",
                            clip(&reply),
                            self.commands.len()
                        )
                    }
                },
                Err(Failed { msg, transient }) => {
                    if !transient {
                        return Err(Error::Backend(msg));
                    }
                    last = msg;
                }
            }
            tracing::warn!("planner attempt {} failed: {last}", attempt + 1);
        }
        Err(Error::Backend(format!(
            "no valid command after {} tries: {last}",
            self.cfg.retries + 1
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replies_are_read_into_commands() {
        let vocab = vec![
            "pick up the red cup".to_string(),
            "put the red cup in the dish bin".to_string(),
        ];
        let cmd = |s: &str| Some(Proposal::Command(s.to_string()));
        assert_eq!(
            parse_reply("pick up the red cup", &vocab),
            cmd("pick up the red cup")
        );
        assert_eq!(
            parse_reply("  \"Put the red cup in the dish bin.\"\nbecause…", &vocab),
            cmd("put the red cup in the dish bin")
        );
        assert_eq!(
            parse_reply("Command: pick up the red cup", &vocab),
            cmd("pick up the red cup")
        );
        assert_eq!(parse_reply("Done.", &vocab), Some(Proposal::Done));
        assert_eq!(parse_reply("pick up the blue cup", &vocab), None);
        assert_eq!(parse_reply("", &vocab), None);
    }

    #[test]
    fn the_messages_fill_the_templates_with_nothing_of_the_scene() {
        let ctx = PlanContext {
            task_prompt: "bus the table".into(),
            issued: vec![
                crate::Issued {
                    text: "pick up the red cup".into(),
                    seconds: 4.2,
                    finished: true,
                },
                crate::Issued {
                    text: "put the red cup in the dish bin".into(),
                    seconds: 6.0,
                    finished: true,
                },
            ],
            images: [(
                "base_0_rgb".to_string(),
                low_level::Image::U8 {
                    height: 2,
                    width: 2,
                    data: vec![0; 12],
                },
            )]
            .into(),
        };
        let m = Templates::default().user_message(&ctx);
        assert!(m.contains("Task: bus the table"));
        assert!(m.contains(
            "Issued so far: pick up the red cup (4.2 s, finished); put the red cup in the dish \
             bin (6.0 s, finished)"
        ));
        assert!(m.contains("Current command: none"));
        assert!(m.contains("(base_0_rgb)"));
        let grammar = Grammar {
            objects: vec!["red cup".into(), "blue bowl".into()],
            destinations: vec!["in the dish bin".into()],
        };
        let sys = Templates::default().system_message(&grammar);
        assert!(
            sys.contains("red cup, blue bowl") && sys.contains("in the dish bin"),
            "{sys}"
        );
        let p = OpenAiPlanner::new(
            OpenAiConfig::new("http://127.0.0.1:9/v1", "m"),
            Templates::default(),
            grammar,
        );
        let body = p.request(&ctx).unwrap();
        let url = body["messages"][1]["content"][2]["image_url"]["url"]
            .as_str()
            .unwrap();
        assert!(url.starts_with("data:image/png;base64,iVBOR"));
    }
}
