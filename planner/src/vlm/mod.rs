//! The in-house high-level planner: a PaliGemma-style VLM (SigLIP tower, projector, Gemma decoder
//! with its token embedding as the language-model head) that looks at the cameras, reads the task,
//! the scene's objects still to put away and the last finished command, and writes the next
//! command, or `done`.
//!
//! - [`config`]: sizes and presets (`paligemma` is the real 3B shape; `small` trains on a CPU);
//! - [`model`]: the network, its loss and greedy decoding with a KV cache;
//! - [`text`]: the prompt and the token layout;
//! - [`data`]: examples from the demonstration datasets (targets are segment annotations);
//! - [`train`]: the training run, on π0's optimizer machinery;
//! - [`checkpoint`]: the project's checkpoints and Hugging Face PaliGemma folders;
//! - [`VlmPlanner`]: the command source the orchestrator runs.

pub mod accuracy;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod locations;
pub mod mixture;
pub mod model;
pub mod text;
pub mod train;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::Tensor;
use low_level::transforms::preprocess::{image_to_model, missing_image, Image};

pub use config::VlmConfig;
pub use model::Vlm;
pub use text::PlannerTokenizer;

use crate::{CommandSource, PlanContext, Proposal};

#[derive(Debug, thiserror::Error)]
pub enum VlmError {
    #[error("planner config: {0}")]
    Config(String),
    #[error("planner tokenizer: {0}")]
    Tokenizer(String),
    #[error("planner input: {0}")]
    Input(String),
    #[error("cannot read or write {0}: {1}")]
    Io(PathBuf, #[source] std::io::Error),
    #[error(transparent)]
    Model(#[from] low_level::Error),
    #[error("tensor op failed: {0}")]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, VlmError>;

/// The trained VLM as a command source.
pub struct VlmPlanner {
    model: Vlm,
    tok: PlannerTokenizer,
    label: String,
}

impl VlmPlanner {
    pub fn load(dir: &Path) -> Result<VlmPlanner> {
        let (model, tok) = checkpoint::load(dir, &low_level::device::default())?;
        let tok = PlannerTokenizer::from_file(&tok)?;
        if tok.vocab_size() > model.cfg.vocab_size {
            return Err(VlmError::Config(format!(
                "{}: the tokenizer has {} tokens, the model's vocabulary {}",
                dir.display(),
                tok.vocab_size(),
                model.cfg.vocab_size
            )));
        }
        Ok(VlmPlanner {
            label: format!("vlm ({})", dir.display()),
            model,
            tok,
        })
    }

    pub fn config(&self) -> &VlmConfig {
        &self.model.cfg
    }

    /// The next command (or [`text::DONE`]) for a task, the scene's objects, the commands
    /// finished so far and the camera images by name; missing cameras are blank. Free greedy
    /// decoding.
    pub fn next_command(
        &self,
        task: &str,
        objects: &[String],
        finished: &[String],
        images: &BTreeMap<String, Image>,
    ) -> Result<String> {
        self.next_command_within(task, objects, finished, images, None)
    }

    /// [`next_command`](Self::next_command) with decoding held to `answers` (the scene's
    /// commands and `done`) when given.
    pub fn next_command_within(
        &self,
        task: &str,
        objects: &[String],
        finished: &[String],
        images: &BTreeMap<String, Image>,
        answers: Option<&[String]>,
    ) -> Result<String> {
        let cfg = &self.model.cfg;
        let s = cfg.image_size;
        let mut tensors = Vec::with_capacity(cfg.cameras.len());
        for cam in &cfg.cameras {
            let chw = match images.get(cam) {
                Some(img) => image_to_model(img, cam, s)?,
                None => missing_image(s),
            };
            tensors.push(Tensor::from_vec(chw, (1, 3, s, s), self.model.device())?);
        }
        let prompt = text::prompt(task, objects, finished);
        let ids = self.tok.prompt_ids(&prompt, cfg.max_prompt_len)?;
        let allowed = answers.map(|a| self.tok.answers(a)).transpose()?;
        let out = self
            .model
            .generate_within(&tensors, &ids, self.tok.eos, allowed.as_deref())?;
        self.tok.decode(&out)
    }
}

impl VlmPlanner {
    /// The answer to a decision point of an episode.
    fn answer(&self, ctx: &PlanContext) -> crate::Result<Proposal> {
        // In an episode the scene's commands are known: the answer is held to them (or done).
        let answers: Vec<String> = ctx
            .vocabulary
            .iter()
            .cloned()
            .chain([text::DONE.to_string()])
            .collect();
        let within = (!ctx.vocabulary.is_empty()).then_some(answers.as_slice());
        let text = self.next_command_within(
            &ctx.task_prompt,
            &ctx.objects,
            &ctx.finished(),
            &ctx.images,
            within,
        )?;
        Ok(if text == text::DONE {
            Proposal::Done
        } else {
            Proposal::Command(text)
        })
    }
}

/// The planner as a command source, one load shared by several episodes: it keeps nothing
/// between calls.
impl CommandSource for std::sync::Arc<VlmPlanner> {
    fn name(&self) -> &str {
        &self.label
    }

    fn replan_chunks(&self) -> usize {
        crate::PLANNER_REPLAN_CHUNKS
    }

    fn image_size(&self) -> Option<u32> {
        Some(self.model.cfg.image_size as u32)
    }

    fn propose(&mut self, ctx: &PlanContext) -> crate::Result<Proposal> {
        self.answer(ctx)
    }
}
