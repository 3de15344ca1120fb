//! High-level planners for the `hl` condition, named by a spec wherever a planner is taken (the
//! CLI's `--planner`, the API's `planner` field) and parsed once there: `vlm:DIR` (the in-house
//! VLM checkpoint, the default), `openai:URL[#MODEL[@SIZE]]` (an OpenAI-compatible
//! chat-completions server, images sent at SIZE px, 224 by default; the key, if it wants one,
//! from `PI0_PLANNER_API_KEY`; the cameras sent from `PI0_PLANNER_CAMERAS`, comma-separated,
//! else the episode's default ones; prompt templates from the folder `PI0_PLANNER_PROMPTS`
//! names, else those compiled in from `prompts/`), or `oracle` (the privileged oracle standing
//! in, for checks of the pipeline; labelled as such in every report).
//!
//! Every planner but the oracle is given the world's command grammar ([`grammar`]), never the
//! scene's commands, and [`ProgressSpec`] names what judges a command finished: the task's
//! predicates (`privileged`) or a VLM looking at the cameras (`vlm`, `vlm:DIR`).

use std::path::{Path, PathBuf};

use anyhow::Context;
use planner::openai::{OpenAiConfig, OpenAiPlanner, Templates};
use planner::{Grammar, Oracle, Source};

use crate::episode::{Condition, Progress};
use crate::models::Models;

/// The world's command grammar from the simulator: every object name and destination phrase.
pub fn grammar() -> Grammar {
    Grammar {
        objects: sim::task::grammar_objects(),
        destinations: sim::Destination::all()
            .into_iter()
            .map(|d| d.phrase())
            .collect(),
    }
}

/// The shipped planner checkpoint.
pub const DEFAULT_PLANNER: &str = "vlm:checkpoints/planner";

/// A planner as a user names it; its `Display` gives back the text it was parsed from.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum PlannerSpec {
    Oracle,
    Vlm(PathBuf),
    OpenAi {
        url: String,
        /// `None`: `pi0-planner`, the name `pi0 serve-planner` answers to.
        model: Option<String>,
        image_size: Option<u32>,
    },
}

impl std::str::FromStr for PlannerSpec {
    type Err = String;

    /// Checks the spec (a `vlm:` folder must exist) without loading anything.
    fn from_str(spec: &str) -> Result<PlannerSpec, String> {
        if spec == "oracle" {
            return Ok(PlannerSpec::Oracle);
        }
        if let Some(dir) = spec.strip_prefix("vlm:") {
            if dir.is_empty() || !Path::new(dir).is_dir() {
                return Err(format!("planner checkpoint folder {dir:?} does not exist"));
            }
            return Ok(PlannerSpec::Vlm(PathBuf::from(dir)));
        }
        if let Some(rest) = spec.strip_prefix("openai:") {
            let (url, model) = match rest.split_once('#') {
                Some((url, model)) => (url, Some(model)),
                None => (rest, None),
            };
            let (model, image_size) = match model.map(|m| m.split_once('@')) {
                Some(Some((m, size))) => match size.parse::<u32>() {
                    Ok(s) if (16..=1024).contains(&s) => (Some(m), Some(s)),
                    _ => {
                        return Err(format!(
                            "openai planner image size {size:?} must be a number of pixels, \
                             16 to 1024"
                        ))
                    }
                },
                _ => (model, None),
            };
            if !(url.starts_with("http://") || url.starts_with("https://")) {
                return Err(format!(
                    "openai planner URL {url:?} must start with http:// or https:// (e.g. \
                     openai:http://127.0.0.1:8090/v1#pi0-planner@96)"
                ));
            }
            return Ok(PlannerSpec::OpenAi {
                url: url.to_string(),
                model: model.map(str::to_string),
                image_size,
            });
        }
        Err(format!(
            "unknown planner {spec:?}: use vlm:DIR, openai:URL[#MODEL[@SIZE]] or oracle"
        ))
    }
}

impl std::fmt::Display for PlannerSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PlannerSpec::Oracle => write!(f, "oracle"),
            PlannerSpec::Vlm(dir) => write!(f, "vlm:{}", dir.display()),
            PlannerSpec::OpenAi {
                url,
                model,
                image_size,
            } => {
                write!(f, "openai:{url}")?;
                if let Some(m) = model {
                    write!(f, "#{m}")?;
                }
                match image_size {
                    Some(s) => write!(f, "@{s}"),
                    None => Ok(()),
                }
            }
        }
    }
}

impl PlannerSpec {
    /// The planner for one episode; a VLM checkpoint comes from `models`, loaded once.
    pub fn source(&self, models: &Models) -> anyhow::Result<Source> {
        Ok(match self {
            PlannerSpec::Oracle => Oracle::as_planner_standin().into(),
            PlannerSpec::Vlm(dir) => models.planner(dir)?.into(),
            PlannerSpec::OpenAi {
                url,
                model,
                image_size,
            } => {
                let mut cfg = OpenAiConfig::new(url, model.as_deref().unwrap_or("pi0-planner"));
                if let Some(s) = image_size {
                    cfg.image_size = *s;
                }
                cfg.api_key = std::env::var("PI0_PLANNER_API_KEY")
                    .ok()
                    .filter(|k| !k.is_empty());
                if let Ok(cams) = std::env::var("PI0_PLANNER_CAMERAS") {
                    let cams: Vec<String> = cams
                        .split(',')
                        .map(str::trim)
                        .filter(|c| !c.is_empty())
                        .map(str::to_string)
                        .collect();
                    if !cams.is_empty() {
                        let cams =
                            crate::recording::cameras(&cams).context("PI0_PLANNER_CAMERAS")?;
                        cfg.cameras = Some(cams);
                    }
                }
                let templates = match std::env::var_os("PI0_PLANNER_PROMPTS") {
                    Some(dir) => Templates::from_dir(Path::new(&dir))?,
                    None => Templates::default(),
                };
                OpenAiPlanner::new(cfg, templates, grammar()).into()
            }
        })
    }
}

/// What judges that a command is finished, as a user names it (`--progress`, the API's
/// `progress`): `privileged` (the task's predicates on the world's state), `vlm` (the planner's
/// VLM checkpoint under a `vlm:` planner, else the shipped planner) or `vlm:DIR`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum ProgressSpec {
    Privileged,
    Vlm(Option<PathBuf>),
}

impl ProgressSpec {
    /// `vlm` under `hl` with a planner that looks, which then decides from observations
    /// alone; `privileged` under `flat` and `human`, whose commands come from no planner, and
    /// with the oracle standing in for the planner (a check of the pipeline on privileged
    /// state).
    pub fn default_for(condition: Condition, planner: &PlannerSpec) -> ProgressSpec {
        match (condition, planner) {
            (Condition::Hl, PlannerSpec::Oracle) => ProgressSpec::Privileged,
            (Condition::Hl, _) => ProgressSpec::Vlm(None),
            (Condition::Flat | Condition::Human, _) => ProgressSpec::Privileged,
        }
    }

    /// The judge for episodes whose planner is `planner`; a VLM comes from `models`, loaded
    /// once.
    pub fn progress(&self, planner: &PlannerSpec, models: &Models) -> anyhow::Result<Progress> {
        let dir = match (self, planner) {
            (ProgressSpec::Privileged, _) => return Ok(Progress::Privileged),
            (ProgressSpec::Vlm(Some(dir)), _) => dir.clone(),
            (ProgressSpec::Vlm(None), PlannerSpec::Vlm(dir)) => dir.clone(),
            (ProgressSpec::Vlm(None), _) => PathBuf::from(
                DEFAULT_PLANNER
                    .strip_prefix("vlm:")
                    .expect("the default planner is a vlm: spec"),
            ),
        };
        Ok(Progress::Vlm(models.progress_judge(&dir)?))
    }
}

impl std::str::FromStr for ProgressSpec {
    type Err = String;

    fn from_str(spec: &str) -> Result<ProgressSpec, String> {
        match spec {
            "privileged" => Ok(ProgressSpec::Privileged),
            "vlm" => Ok(ProgressSpec::Vlm(None)),
            _ => match spec.strip_prefix("vlm:") {
                Some(dir) if !dir.is_empty() && Path::new(dir).is_dir() => {
                    Ok(ProgressSpec::Vlm(Some(PathBuf::from(dir))))
                }
                Some(dir) => Err(format!(
                    "progress judge checkpoint folder {dir:?} does not exist"
                )),
                None => Err(format!(
                    "unknown progress judge {spec:?}: use privileged, vlm or vlm:DIR"
                )),
            },
        }
    }
}

impl std::fmt::Display for ProgressSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ProgressSpec::Privileged => write!(f, "privileged"),
            ProgressSpec::Vlm(None) => write!(f, "vlm"),
            ProgressSpec::Vlm(Some(d)) => write!(f, "vlm:{}", d.display()),
        }
    }
}
