//! Whether the command in force is finished, judged from the cameras: the VLM's answers to the
//! pre-training mixture's progress questions. A pick is finished when the answer to `holding ?`
//! is its object; a place when the answer to `where OBJECT ?` is its destination (an object
//! held is nowhere yet). Answers are held to the world's objects and destinations, so a reply is
//! always one the check can read.

use std::collections::BTreeMap;
use std::sync::Arc;

use low_level::Image;

use super::{Result, VlmPlanner};

/// What finishing a command looks like.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Check {
    /// `holding ?` answers this object.
    Holding(String),
    /// `where OBJECT ?` answers this destination (as the mixture names it: `dish bin`).
    At { object: String, destination: String },
}

/// Judges commands finished from observations with a VLM planner checkpoint.
pub struct ProgressJudge {
    vlm: Arc<VlmPlanner>,
    objects: Vec<String>,
    destinations: Vec<String>,
    holding: Vec<Vec<u32>>,
    at: Vec<Vec<u32>>,
}

/// What a `where` answer calls a destination phrase: `in the dish bin` -> `dish bin`.
pub fn destination_words(phrase: &str) -> &str {
    phrase.strip_prefix("in the ").unwrap_or(phrase)
}

impl ProgressJudge {
    /// Judges the commands of the world's `grammar`.
    pub fn new(vlm: Arc<VlmPlanner>, grammar: &crate::Grammar) -> Result<ProgressJudge> {
        let (objects, destinations) = (&grammar.objects, &grammar.destinations);
        let tok = vlm.tokenizer();
        let mut holding = objects.to_vec();
        holding.push("nothing".into());
        let mut at: Vec<String> = destinations
            .iter()
            .map(|d| destination_words(d).to_string())
            .collect();
        at.push("table".into());
        Ok(ProgressJudge {
            holding: tok.answers(&holding)?,
            at: tok.answers(&at)?,
            objects: objects.to_vec(),
            destinations: destinations.to_vec(),
            vlm,
        })
    }

    /// The name reports give the judge.
    pub fn name(&self) -> String {
        self.vlm.label().to_string()
    }

    /// The camera size the judge looks at.
    pub fn image_size(&self) -> u32 {
        self.vlm.config().image_size as u32
    }

    /// The cameras the judge looks at.
    pub fn cameras(&self) -> Vec<String> {
        self.vlm.config().cameras.clone()
    }

    /// What finishing `command` looks like (see [`check`]).
    pub fn check(&self, command: &str) -> Option<Check> {
        check(command, &self.objects, &self.destinations)
    }

    /// Whether `command` is finished in `images`; `None` when it cannot be checked.
    pub fn finished(
        &self,
        command: &str,
        images: &BTreeMap<String, Image>,
    ) -> Result<Option<bool>> {
        Ok(match self.check(command) {
            None => None,
            Some(Check::Holding(o)) => {
                Some(self.vlm.ask("holding ?", images, Some(&self.holding))? == o)
            }
            Some(Check::At {
                object,
                destination,
            }) => Some(
                self.vlm
                    .ask(&format!("where {object} ?"), images, Some(&self.at))?
                    == destination,
            ),
        })
    }
}

/// What finishing `command` looks like, among the world's `objects` and destination phrases;
/// `None` for text that is not a pick or a place of them (the task prompt under `flat`).
pub fn check(command: &str, objects: &[String], destinations: &[String]) -> Option<Check> {
    if let Some(o) = command.strip_prefix(crate::PICK) {
        return objects
            .iter()
            .any(|x| x == o)
            .then(|| Check::Holding(o.to_string()));
    }
    let rest = command.strip_prefix(crate::PLACE)?;
    destinations.iter().find_map(|phrase| {
        let object = rest.strip_suffix(phrase.as_str())?.strip_suffix(' ')?;
        objects.iter().any(|x| x == object).then(|| Check::At {
            object: object.to_string(),
            destination: destination_words(phrase).to_string(),
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_become_the_questions_that_tell_them_finished() {
        let objects = ["red cup", "blue chip bag"].map(String::from);
        let destinations = ["in the dish bin", "to the left of the mat"].map(String::from);
        let c = |s: &str| check(s, &objects, &destinations);
        assert_eq!(
            c("pick up the blue chip bag"),
            Some(Check::Holding("blue chip bag".into()))
        );
        assert_eq!(
            c("put the red cup in the dish bin"),
            Some(Check::At {
                object: "red cup".into(),
                destination: "dish bin".into()
            })
        );
        assert_eq!(
            c("put the red cup to the left of the mat"),
            Some(Check::At {
                object: "red cup".into(),
                destination: "to the left of the mat".into()
            })
        );
        assert_eq!(c("bus the table"), None);
        assert_eq!(c("pick up the green cup"), None);
        assert_eq!(c("put the red cup in the sink"), None);
    }
}
