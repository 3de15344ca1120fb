//! What the planner reads and writes as text: the prompt (the task and the most recent finished
//! commands), the command it answers (or `done`), and their tokens as PaliGemma lays them out:
//! `<bos> prompt "\n"` then `command <eos>`, right-padded.

use std::path::{Path, PathBuf};

use super::{Result, VlmError};

/// The answer that ends the task.
pub const DONE: &str = "done";

/// The prompt: the task, the scene's objects not yet put away, in the order given (the house
/// order of kinds then colours, which the oracle follows), and the last finished command. The
/// planner decides the step: put away what was just picked (and where), pick the next object,
/// or done; a task's order is a convention it is told, not something to guess from the scene.
pub fn prompt(task: &str, objects: &[String], finished: &[String]) -> String {
    let left: Vec<&String> = objects
        .iter()
        .filter(|o| {
            !finished.iter().any(|c| {
                c.strip_prefix("put the ")
                    .is_some_and(|r| r.starts_with(&format!("{o} ")))
            })
        })
        .collect();
    let left = if left.is_empty() {
        "nothing".to_string()
    } else {
        left.iter()
            .map(|s| s.as_str())
            .collect::<Vec<_>>()
            .join(" , ")
    };
    let last = finished.last().map_or("start", |s| s.as_str());
    format!("{task} | left : {left} | last : {last}")
}

pub struct PlannerTokenizer {
    inner: tokenizers::Tokenizer,
    path: PathBuf,
    pub pad: u32,
    pub eos: u32,
}

/// One row of text tokens with its flags (see `model::VlmInputs`).
#[derive(Debug, Clone, PartialEq)]
pub struct TextRow {
    pub ids: Vec<u32>,
    pub valid: Vec<bool>,
    pub is_target: Vec<bool>,
}

impl PlannerTokenizer {
    pub fn from_file(path: &Path) -> Result<PlannerTokenizer> {
        let inner = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| VlmError::Tokenizer(format!("{}: {e}", path.display())))?;
        let id = |names: &[&str]| names.iter().find_map(|n| inner.token_to_id(n));
        let eos = id(&["<eos>", "</s>"]).ok_or_else(|| {
            VlmError::Tokenizer(format!("{}: no <eos> token to stop on", path.display()))
        })?;
        let pad = id(&["<pad>"]).unwrap_or(0);
        Ok(PlannerTokenizer {
            inner,
            path: path.to_path_buf(),
            pad,
            eos,
        })
    }

    /// Trains a word-level tokenizer on the prompts and commands (ids 0-3: `<pad> <unk> <bos>
    /// <eos>`) and writes it to `out`.
    pub fn train(corpus: &[String], out: &Path) -> Result<PlannerTokenizer> {
        let mut corpus = corpus.to_vec();
        // Words that appear in prompts and answers whatever the data holds.
        corpus.push(format!("{DONE} | left : nothing , last : start"));
        low_level::transforms::tokenize::train_word_level_with(&corpus, &["<eos>"], out)?;
        Self::from_file(out)
    }

    /// [`train`](Self::train), with `added` as whole tokens that the words around them never
    /// split (PaliGemma's `<locNNNN>`).
    pub fn train_with_added(
        corpus: &[String],
        added: &[String],
        out: &Path,
    ) -> Result<PlannerTokenizer> {
        Self::train(corpus, out)?;
        let mut inner = tokenizers::Tokenizer::from_file(out)
            .map_err(|e| VlmError::Tokenizer(format!("{}: {e}", out.display())))?;
        let tokens: Vec<tokenizers::AddedToken> = added
            .iter()
            .map(|t| tokenizers::AddedToken::from(t.clone(), false))
            .collect();
        inner
            .add_tokens(tokens)
            .map_err(|e| VlmError::Tokenizer(format!("{}: {e}", out.display())))?;
        inner
            .save(out, false)
            .map_err(|e| VlmError::Tokenizer(format!("{}: {e}", out.display())))?;
        Self::from_file(out)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    fn encode(&self, text: &str, special: bool) -> Result<Vec<u32>> {
        Ok(self
            .inner
            .encode(text, special)
            .map_err(|e| VlmError::Tokenizer(format!("cannot encode {text:?}: {e}")))?
            .get_ids()
            .to_vec())
    }

    /// `<bos> prompt "\n"`, as the prefix of generation.
    pub fn prompt_ids(&self, prompt: &str, max_len: usize) -> Result<Vec<u32>> {
        let ids = self.encode(&format!("{prompt}\n"), true)?;
        if ids.len() > max_len {
            return Err(VlmError::Input(format!(
                "the prompt {prompt:?} has {} tokens; the planner reads at most {max_len}",
                ids.len()
            )));
        }
        Ok(ids)
    }

    /// The training row: prompt, then the command and `<eos>`, padded to both budgets.
    pub fn row(
        &self,
        prompt: &str,
        target: &str,
        max_prompt: usize,
        max_target: usize,
    ) -> Result<TextRow> {
        let p = self.prompt_ids(prompt, max_prompt)?;
        let mut t = self.encode(target, false)?;
        t.push(self.eos);
        if t.len() > max_target {
            return Err(VlmError::Input(format!(
                "the command {target:?} has {} tokens with <eos>; the planner writes at most \
                 {max_target}",
                t.len()
            )));
        }
        let len = max_prompt + max_target;
        let n = p.len() + t.len();
        let mut ids = p.clone();
        ids.extend(&t);
        ids.resize(len, self.pad);
        Ok(TextRow {
            ids,
            valid: (0..len).map(|i| i < n).collect(),
            is_target: (0..len).map(|i| i >= p.len() && i < n).collect(),
        })
    }

    /// Each answer's tokens with `<eos>`, for constrained decoding.
    pub fn answers(&self, answers: &[String]) -> Result<Vec<Vec<u32>>> {
        answers
            .iter()
            .map(|a| {
                let mut t = self.encode(a, false)?;
                t.push(self.eos);
                Ok(t)
            })
            .collect()
    }

    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        let text = self
            .inner
            .decode(ids, true)
            .map_err(|e| VlmError::Tokenizer(format!("cannot decode {ids:?}: {e}")))?;
        Ok(text.split_whitespace().collect::<Vec<_>>().join(" "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_prompt_names_what_is_left_and_the_last_command() {
        let objects: Vec<String> = ["red cup", "blue bowl"].map(String::from).to_vec();
        assert_eq!(
            prompt("bus the table", &objects, &[]),
            "bus the table | left : red cup , blue bowl | last : start"
        );
        let done: Vec<String> = ["pick up the red cup", "put the red cup in the dish bin"]
            .map(String::from)
            .to_vec();
        assert_eq!(
            prompt("bus the table", &objects, &done[..1]),
            "bus the table | left : red cup , blue bowl | last : pick up the red cup"
        );
        assert_eq!(
            prompt("bus the table", &objects, &done),
            "bus the table | left : blue bowl | last : put the red cup in the dish bin"
        );
    }

    #[test]
    fn rows_are_prompt_then_command_then_eos() {
        let dir = tempfile::tempdir().unwrap();
        let corpus = vec![
            "bus the table | pick up the red cup".to_string(),
            "put the red cup in the dish bin".to_string(),
        ];
        let tok = PlannerTokenizer::train(&corpus, &dir.path().join("tokenizer.json")).unwrap();
        assert_eq!((tok.pad, tok.eos), (0, 3));
        let row = tok
            .row("bus the table | start", "pick up the red cup", 10, 7)
            .unwrap();
        // <bos> bus the table | start = 6 prompt tokens, then 5 words + <eos>.
        assert_eq!(row.ids.len(), 17);
        assert_eq!(row.valid.iter().filter(|&&v| v).count(), 12);
        assert_eq!(row.is_target.iter().filter(|&&v| v).count(), 6);
        assert!(row.is_target[6] && !row.is_target[5]);
        assert_eq!(row.ids[11], tok.eos);
        assert_eq!(tok.decode(&row.ids[6..11]).unwrap(), "pick up the red cup");
        assert!(tok
            .row("bus the table | start", "pick up the red cup", 4, 7)
            .is_err());
        assert!(tok
            .row("bus the table", "pick up the red cup", 10, 3)
            .is_err());
    }

    #[test]
    fn location_tokens_are_one_token_each_and_decode_back() {
        let dir = tempfile::tempdir().unwrap();
        let corpus = vec!["base : detect red cup".to_string()];
        let added = crate::vlm::locations::tokens(64);
        let path = dir.path().join("tokenizer.json");
        let tok = PlannerTokenizer::train_with_added(&corpus, &added, &path).unwrap();
        let answer = "<loc0006><loc0016><loc0026><loc0039> red cup";
        let row = tok.row("base : detect red cup", answer, 12, 8).unwrap();
        // 4 locations, 2 words, <eos>.
        assert_eq!(row.is_target.iter().filter(|&&t| t).count(), 7);
        let ids: Vec<u32> = row
            .ids
            .iter()
            .zip(&row.is_target)
            .filter(|(_, &t)| t)
            .map(|(&i, _)| i)
            .collect();
        let text = tok.decode(&ids[..6]).unwrap();
        assert_eq!(
            crate::vlm::locations::decode_boxes(&text, 64),
            crate::vlm::locations::decode_boxes(answer, 64),
            "{text}"
        );
    }
}
