//! High-level planners for the `hl` condition, named by a spec wherever a planner is taken (the
//! CLI's `--planner`, the API's `planner` field): `vlm:DIR` (the in-house VLM checkpoint, the
//! default), `openai:URL[#MODEL[@SIZE]]` (an OpenAI-compatible chat-completions server, images
//! sent at SIZE px, 224 by default; the key, if it wants one, from `PI0_PLANNER_API_KEY`; prompt
//! templates from the folder `PI0_PLANNER_PROMPTS` names, else those compiled in from
//! `prompts/`), or `oracle` (the privileged oracle standing in, for checks of the pipeline;
//! labelled as such in every report).

use std::path::Path;

use anyhow::Context;
use planner::openai::{OpenAiConfig, OpenAiPlanner, Templates};
use planner::vlm::VlmPlanner;
use planner::{CommandSource, Oracle};

/// The shipped planner checkpoint.
pub const DEFAULT_PLANNER: &str = "vlm:checkpoints/planner";

pub fn from_spec(spec: &str) -> anyhow::Result<Box<dyn CommandSource>> {
    check_spec(spec).map_err(anyhow::Error::msg)?;
    if spec == "oracle" {
        return Ok(Box::new(Oracle::as_planner_standin()));
    }
    if let Some(dir) = spec.strip_prefix("vlm:") {
        let p = VlmPlanner::load(Path::new(dir))
            .with_context(|| format!("loading the planner checkpoint {dir}"))?;
        return Ok(Box::new(p));
    }
    let rest = spec.strip_prefix("openai:").unwrap_or(spec);
    let (url, model) = rest.split_once('#').unwrap_or((rest, "pi0-planner"));
    let (model, size) = match model.split_once('@') {
        Some((m, s)) => (m, Some(s.parse::<u32>().context("the planner image size")?)),
        None => (model, None),
    };
    let mut cfg = OpenAiConfig::new(url, model);
    if let Some(s) = size {
        cfg.image_size = s;
    }
    cfg.api_key = std::env::var("PI0_PLANNER_API_KEY")
        .ok()
        .filter(|k| !k.is_empty());
    let templates = match std::env::var_os("PI0_PLANNER_PROMPTS") {
        Some(dir) => Templates::from_dir(Path::new(&dir))?,
        None => Templates::default(),
    };
    Ok(Box::new(OpenAiPlanner::new(cfg, templates)))
}

/// Whether a spec is well formed (and a `vlm:` folder exists), with the reason if not.
pub fn check_spec(spec: &str) -> Result<(), String> {
    if spec == "oracle" {
        return Ok(());
    }
    if let Some(dir) = spec.strip_prefix("vlm:") {
        let p = Path::new(dir);
        if dir.is_empty() || !p.is_dir() {
            return Err(format!("planner checkpoint folder {dir:?} does not exist"));
        }
        return Ok(());
    }
    if let Some(rest) = spec.strip_prefix("openai:") {
        let (url, model) = rest.split_once('#').unwrap_or((rest, ""));
        if let Some((_, size)) = model.split_once('@') {
            if !size.parse::<u32>().is_ok_and(|s| (16..=1024).contains(&s)) {
                return Err(format!(
                    "openai planner image size {size:?} must be a number of pixels, 16 to 1024"
                ));
            }
        }
        if url.starts_with("http://") || url.starts_with("https://") {
            return Ok(());
        }
        return Err(format!(
            "openai planner URL {url:?} must start with http:// or https:// (e.g. \
             openai:http://127.0.0.1:8090/v1#pi0-planner@96)"
        ));
    }
    Err(format!(
        "unknown planner {spec:?}: use vlm:DIR, openai:URL[#MODEL[@SIZE]] or oracle"
    ))
}
