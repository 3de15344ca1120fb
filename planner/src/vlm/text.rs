//! What the planner reads and writes as text: the prompt (the task and the commands issued so
//! far, with how long each ran), the command it answers (or `done`), and their tokens as
//! PaliGemma lays them out: `<bos> prompt "\n"` then `command <eos>`, right-padded.

use std::path::{Path, PathBuf};

use super::{Result, VlmError};
use crate::Issued;

/// The answer that ends the task.
pub const DONE: &str = "done";

/// The most recent issued commands the prompt shows; what was done before them is for the
/// cameras to show.
pub const PROMPT_HISTORY: usize = 4;

/// Durations are whole seconds up to this; longer ones read as this many.
pub const MAX_SECONDS: u64 = 30;

/// The planner's prompt: `next : TASK | COMMAND N s ; COMMAND N s` with the most recent issued
/// commands, oldest first, the one in force last (`| start` before the first). Nothing of the
/// world's state: which objects there are and which are put away is read from the cameras.
pub fn prompt(task: &str, issued: &[Issued]) -> String {
    let recent = &issued[issued.len().saturating_sub(PROMPT_HISTORY)..];
    let history = if recent.is_empty() {
        "start".to_string()
    } else {
        recent
            .iter()
            .map(|c| format!("{} {} s", c.text, seconds_word(c.seconds)))
            .collect::<Vec<_>>()
            .join(" ; ")
    };
    format!("next : {task} | {history}")
}

/// A duration as the prompt writes it: whole seconds, at most [`MAX_SECONDS`].
pub fn seconds_word(seconds: f64) -> u64 {
    if seconds.is_finite() && seconds > 0.0 {
        (seconds.round() as u64).min(MAX_SECONDS)
    } else {
        0
    }
}

/// Every word a prompt can hold whatever the data: the duration words and the separators, for
/// the tokenizer's corpus.
pub fn prompt_words() -> Vec<String> {
    let mut w: Vec<String> = (0..=MAX_SECONDS).map(|s| s.to_string()).collect();
    w.extend(["next : s ; | start", DONE].map(String::from));
    w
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
        let inner = low_level::transforms::tokenize::read_tokenizer(path)
            .map_err(|e| VlmError::Tokenizer(e.to_string()))?;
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
        corpus.extend(prompt_words());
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

    /// The tokenizer at `from`, written to `out`; a word-level one with the words of `words` it
    /// lacks appended as new ids. The ids it had stay the same, so a model trained with it
    /// keeps its embedding rows. (A subword tokenizer, PaliGemma's, spells any word already.)
    pub fn extended(from: &Path, words: &[String], out: &Path) -> Result<PlannerTokenizer> {
        let base = Self::from_file(from)?;
        let fail = |e: String| VlmError::Tokenizer(format!("{}: {e}", from.display()));
        let text =
            std::fs::read_to_string(from).map_err(|e| VlmError::Io(from.to_path_buf(), e))?;
        let mut json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| fail(e.to_string()))?;
        if json["model"]["type"] == "WordLevel" {
            let unk = base.inner.token_to_id("<unk>");
            // The pieces the tokenizer's own pre-tokenizer makes that it has no id for.
            let mut missing: Vec<String> = Vec::new();
            for text in words {
                let enc = base
                    .inner
                    .encode(text.as_str(), false)
                    .map_err(|e| fail(format!("cannot encode {text:?}: {e}")))?;
                for (&id, &(a, b)) in enc.get_ids().iter().zip(enc.get_offsets()) {
                    let piece = &text[a..b];
                    if Some(id) == unk && !missing.iter().any(|m| m == piece) {
                        missing.push(piece.to_string());
                    }
                }
            }
            let vocab = json["model"]["vocab"]
                .as_object_mut()
                .ok_or_else(|| fail("no model.vocab".into()))?;
            for (id, w) in (base.vocab_size() as u64..).zip(missing) {
                vocab.insert(w, serde_json::Value::from(id));
            }
        }
        std::fs::write(
            out,
            serde_json::to_string(&json).map_err(|e| fail(e.to_string()))?,
        )
        .map_err(|e| VlmError::Io(out.to_path_buf(), e))?;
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
    fn the_prompt_holds_the_task_and_the_recent_commands_with_their_durations() {
        let issued = |n: usize| -> Vec<Issued> {
            (0..n)
                .map(|i| Issued {
                    text: format!("pick up the red cup{i}"),
                    seconds: 2.4 + i as f64 * 20.0,
                    finished: true,
                })
                .collect()
        };
        assert_eq!(prompt("bus the table", &[]), "next : bus the table | start");
        assert_eq!(
            prompt("bus the table", &issued(2)),
            "next : bus the table | pick up the red cup0 2 s ; pick up the red cup1 22 s"
        );
        let long = prompt("bus the table", &issued(6));
        assert!(
            long.starts_with("next : bus the table | pick up the red cup2 30 s ;"),
            "{long}"
        );
        assert_eq!(long.matches(" ; ").count(), PROMPT_HISTORY - 1);
        assert_eq!(seconds_word(f64::NAN), 0);
        // The longest prompt the world can give fits the presets' 64 slots with <bos>.
        let longest = vec![
            Issued {
                text: "put the yellow cereal box to the right of the mat".into(),
                seconds: 99.0,
                finished: false,
            };
            6
        ];
        let words = prompt("bag the groceries", &longest)
            .split_whitespace()
            .count();
        assert!(words < 64, "{words} words");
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

    /// A tokenizer of one detect question with 64 location tokens, written to `path`.
    fn with_locations(path: &Path) -> (PlannerTokenizer, Vec<String>) {
        let corpus = vec!["base : detect red cup".to_string()];
        let added = crate::vlm::locations::tokens(64);
        let tok = PlannerTokenizer::train_with_added(&corpus, &added, path).unwrap();
        (tok, added)
    }

    #[test]
    fn location_tokens_are_one_token_each_and_decode_back() {
        let dir = tempfile::tempdir().unwrap();
        let (tok, _) = with_locations(&dir.path().join("tokenizer.json"));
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

    /// The fine-tune's words come after the locations and keep ids of their own: read back,
    /// every word and every location decodes to itself (`tokenizers` alone would give the
    /// last locations the new words' ids).
    #[test]
    fn an_extended_tokenizer_keeps_its_locations_apart_from_its_new_words() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("base.json");
        let (before, added) = with_locations(&base);
        let out = dir.path().join("tokenizer.json");
        let words = ["pick up the red cup".to_string(), "put it in".to_string()];
        let tok = PlannerTokenizer::extended(&base, &words, &out).unwrap();
        assert_eq!(
            tok.vocab_size(),
            before.vocab_size() + 6,
            "pick up the put it in"
        );
        for text in added.iter().chain(words.iter()) {
            let ids = tok.encode(text, false).unwrap();
            assert_eq!(tok.decode(&ids).unwrap(), *text, "{ids:?}");
        }
        let loc = |t: &PlannerTokenizer| t.encode("<loc0063>", false).unwrap();
        assert_eq!(loc(&tok), loc(&before), "the locations keep their ids");
    }
}
