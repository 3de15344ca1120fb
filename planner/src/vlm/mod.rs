//! The in-house high-level planner: a PaliGemma-style VLM (SigLIP tower, projector, Gemma decoder
//! with its token embedding as the language-model head) that looks at the cameras, reads the task
//! and the commands it has issued with how long each ran, and writes the next command, or
//! `done`. What is on the table and what is put away it reads from the images. The same model
//! answers the progress questions of the pre-training mixture ("holding ?", "where blue cup ?"),
//! which the episode loop asks to judge a command finished from observations.
//!
//! - [`config`]: sizes and presets (`paligemma` is the real 3B shape; `small` trains on a CPU);
//! - [`model`]: the network, its loss and greedy decoding with a KV cache;
//! - [`text`]: the prompt and the token layout;
//! - [`patch_names`]: each patch named by the object in it, a probe of what the tower resolves;
//! - [`history`]: what the commands it issued say is held, put away or given up;
//! - [`progress`]: a command judged finished from the cameras, by the mixture's questions;
//! - [`scene_reader`]: what a camera shows still to put away, patch by patch, which the
//!   planner's picks are held to when its checkpoint has one;
//! - [`data`]: examples from the demonstration datasets (targets are segment annotations);
//! - [`train`]: the training run, on π0's optimizer machinery;
//! - [`checkpoint`]: the project's checkpoints and Hugging Face PaliGemma folders;
//! - [`VlmPlanner`]: the command source the orchestrator runs.

pub mod accuracy;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod grounding;
pub mod history;
pub mod locations;
pub mod mixture;
pub mod model;
pub mod patch_names;
pub mod progress;
pub mod scene_reader;
pub mod text;
pub mod train;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::Tensor;
use low_level::transforms::preprocess::{image_to_model, missing_image, Image};

pub use config::VlmConfig;
pub use history::{History, GIVEN_UP_S};
pub use model::Vlm;
pub use scene_reader::{SceneReader, SceneReading};
pub use text::PlannerTokenizer;

use crate::{CommandSource, Grammar, PlanContext, Proposal};

/// The folder in a planner checkpoint that holds its scene reader, when it has one.
pub const SCENE_READER: &str = "scene_reader";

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

/// An answer the planner may give, as text and as tokens ending in `<eos>`: a command of the
/// grammar, or `done`.
type Answer = (String, Vec<u32>);

/// The trained VLM as a command source.
pub struct VlmPlanner {
    model: Vlm,
    tok: PlannerTokenizer,
    label: String,
    /// The world's command grammar, and what answers may be in it.
    grammar: Option<(Grammar, Vec<Answer>)>,
    /// When set, a pick may name only what it reads in the scene.
    reader: Option<SceneReader>,
}

impl VlmPlanner {
    /// Loads a checkpoint, with the scene reader in its [`SCENE_READER`] folder if it has one.
    pub fn load(dir: &Path) -> Result<VlmPlanner> {
        let dev = low_level::device::default();
        let (model, tok) = checkpoint::load(dir, &dev)?;
        let tok = PlannerTokenizer::from_file(&tok)?;
        if tok.vocab_size() > model.cfg.vocab_size {
            return Err(VlmError::Config(format!(
                "{}: the tokenizer has {} tokens, the model's vocabulary {}",
                dir.display(),
                tok.vocab_size(),
                model.cfg.vocab_size
            )));
        }
        let reader = dir.join(SCENE_READER);
        let reader = if reader.join(scene_reader::READER).exists() {
            Some(SceneReader::load(&reader, &dev)?)
        } else {
            None
        };
        Ok(VlmPlanner {
            label: format!("vlm ({})", dir.display()),
            model,
            tok,
            grammar: None,
            reader,
        })
    }

    /// Holds the planner's picks to what `reader` reads in the scene.
    pub fn with_reader(mut self, reader: SceneReader) -> VlmPlanner {
        self.reader = Some(reader);
        self
    }

    /// Sets the scene reader's presence threshold; an error without a reader.
    pub fn with_reader_threshold(mut self, seen: f32) -> Result<VlmPlanner> {
        let reader = self.reader.take().ok_or_else(|| {
            VlmError::Config(format!(
                "{} has no scene reader to set a threshold for",
                self.label
            ))
        })?;
        self.reader = Some(reader.with_threshold(seen)?);
        Ok(self)
    }

    pub fn reader(&self) -> Option<&SceneReader> {
        self.reader.as_ref()
    }

    /// The cameras it looks through: the model's, and the scene reader's.
    pub fn cameras_read(&self) -> Vec<String> {
        let mut cams = self.model.cfg.cameras.clone();
        if let Some(r) = &self.reader {
            if !cams.iter().any(|c| c == r.camera()) {
                cams.push(r.camera().to_string());
            }
        }
        cams
    }

    /// Holds the planner's answers to the world's whole command grammar and `done`: the
    /// world's commands, never a scene's; which of them a scene can carry out is for the
    /// planner to see.
    pub fn with_grammar(mut self, grammar: &Grammar) -> Result<VlmPlanner> {
        let mut answers = grammar.commands();
        answers.push(text::DONE.to_string());
        let ids = self.tok.answers(&answers)?;
        self.grammar = Some((grammar.clone(), answers.into_iter().zip(ids).collect()));
        Ok(self)
    }

    pub fn config(&self) -> &VlmConfig {
        &self.model.cfg
    }

    /// `vlm (DIR)`, as reports name it.
    pub fn label(&self) -> &str {
        &self.label
    }

    pub fn tokenizer(&self) -> &PlannerTokenizer {
        &self.tok
    }

    /// The camera images as the model takes them; missing cameras are blank.
    fn image_tensors(&self, images: &BTreeMap<String, Image>) -> Result<Vec<Tensor>> {
        let s = self.model.cfg.image_size;
        self.model
            .cfg
            .cameras
            .iter()
            .map(|cam| {
                let chw = match images.get(cam) {
                    Some(img) => image_to_model(img, cam, s)?,
                    None => missing_image(s),
                };
                Ok(Tensor::from_vec(chw, (1, 3, s, s), self.model.device())?)
            })
            .collect()
    }

    /// The model's answer to `prompt` about `images`, by greedy decoding held to `answers`
    /// (token sequences ending in `<eos>`, from [`PlannerTokenizer::answers`]) when given.
    pub fn ask(
        &self,
        prompt: &str,
        images: &BTreeMap<String, Image>,
        answers: Option<&[Vec<u32>]>,
    ) -> Result<String> {
        let tensors = self.image_tensors(images)?;
        let ids = self.tok.prompt_ids(prompt, self.model.cfg.max_prompt_len)?;
        let out = self
            .model
            .generate_within(&tensors, &ids, self.tok.eos, answers)?;
        self.tok.decode(&out)
    }

    /// The next command (or [`text::DONE`]) for a task, the commands issued so far and the
    /// camera images by name, held to the grammar when one is set (else free), and within it
    /// to what the planner's own [`History`] and its scene reader's reading, when it has one,
    /// leave open ([`History::allows`]).
    pub fn next_command(
        &self,
        task: &str,
        issued: &[crate::Issued],
        images: &BTreeMap<String, Image>,
    ) -> Result<String> {
        let Some((grammar, answers)) = &self.grammar else {
            return self.ask(&text::prompt(task, issued), images, None);
        };
        let reading = match &self.reader {
            Some(r) => Some(r.read(images)?),
            None => None,
        };
        let history = History::read(issued, grammar);
        let open: Vec<Vec<u32>> = answers
            .iter()
            .filter(|(cmd, _)| {
                grammar
                    .step(cmd)
                    .is_some_and(|step| history.allows(step, reading.as_ref()))
            })
            .map(|(_, ids)| ids.clone())
            .collect();
        if open.is_empty() {
            return Err(VlmError::Input(format!(
                "no command of the grammar is open after {issued:?}: the grammar has no place for \
                 the object held, or the scene reader's names are not the grammar's objects"
            )));
        }
        self.ask(&text::prompt(task, issued), images, Some(&open))
    }

    /// [`next_command`](Self::next_command) by free greedy decoding.
    pub fn next_command_free(
        &self,
        task: &str,
        issued: &[crate::Issued],
        images: &BTreeMap<String, Image>,
    ) -> Result<String> {
        self.ask(&text::prompt(task, issued), images, None)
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

    fn cameras(&self) -> Option<Vec<String>> {
        Some(self.cameras_read())
    }

    fn propose(&mut self, ctx: &PlanContext) -> crate::Result<Proposal> {
        let text = self.next_command(&ctx.task_prompt, &ctx.issued, &ctx.images)?;
        Ok(if text == text::DONE {
            Proposal::Done
        } else {
            Proposal::Command(text)
        })
    }
}
