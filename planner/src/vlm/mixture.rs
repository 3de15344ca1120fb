//! The VLM's pre-training mixture (issue 28), generated from the simulator: camera frames of
//! random layouts at the poses the scripted expert passes through, each with the facts the
//! world's privileged state gives (where every object is in each camera, what is held, where
//! things are, what the next command is), and the questions and answers PaliGemma's format makes
//! of them:
//!
//! | skill | prompt | answer |
//! | --- | --- | --- |
//! | detect | `base : detect blue cup` | `<loc..>x4 blue cup`, or `none` for an object not in the scene |
//! | point | `wrist : point blue cup` | `<loc y><loc x>` of its centre |
//! | list | `base : list` | the objects in view, left to right, ` ; ` between |
//! | holding | `holding ?` | the held object, or `nothing` |
//! | where | `where blue cup ?` | the destination it is at (`dish bin`, `left of the plate`), or `table` |
//! | nearest | `nearest gripper ?` | the object nearest the grasp point |
//! | next | `next : bus the table \| pick up the blue cup 3 s` (the planner's prompt, [`text::prompt`](super::text::prompt)) | the oracle's next command from this state, or `done` |
//!
//! The facts are written by `pi0 mixture` (the orchestrator owns the simulator) beside a LeRobot
//! dataset of the frames, in `meta/vlm_facts.jsonl`, one line per frame; the questions are made
//! here, so the bins and the mix can change without re-rendering.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use low_level::lerobot::dataset::{LeRobotDataset, IMAGE_PREFIX};
use low_level::transforms::preprocess::{image_to_model, missing_image, Image};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::config::VlmConfig;
use super::locations::{self, FracBox};
use super::model::VlmInputs;
use super::text::PlannerTokenizer;
use super::{Result, VlmError};
use crate::PICK;

/// The facts file inside a mixture dataset.
pub const FACTS: &str = "meta/vlm_facts.jsonl";

/// What the world's state says about one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameFacts {
    /// Index of the frame in the dataset.
    pub frame: usize,
    /// The task's prompt ("bus the table").
    pub task: String,
    pub seed: u64,
    pub tick: u64,
    pub objects: Vec<ObjectFacts>,
    /// Objects of the task's kinds and colours that this scene does not have.
    pub absent: Vec<String>,
    /// Per camera, the grasp point as `[y, x]` fractions (`None` out of view).
    pub gripper: BTreeMap<String, Option<[f64; 2]>>,
    pub held: Option<String>,
    pub nearest: Option<String>,
    /// The commands the expert issued up to this frame, oldest first, with how long each ran;
    /// the one in force last (at a decision point, the one that has just ended).
    #[serde(default)]
    pub issued: Vec<crate::Issued>,
    /// The last issued command has just ended here: where an episode asks the planner.
    #[serde(default)]
    pub decision: bool,
    /// Written by mixtures from before `issued`; such a mixture cannot teach the planner's
    /// prompt and is refused.
    #[serde(default, skip_serializing)]
    pub last: Option<String>,
    /// The oracle's next command from this state, or `done`.
    pub next: String,
    /// The scene's destinations, as commands name them (`dish bin`, `left of the plate`).
    pub destinations: Vec<String>,
}

impl FrameFacts {
    /// The cameras the facts cover (every per-camera map has these keys).
    pub fn cameras(&self) -> impl Iterator<Item = &String> {
        self.gripper.keys()
    }

    /// Whether `o` is still to put away here: on the table, not at a destination, not held.
    pub fn is_to_put_away(&self, o: &ObjectFacts) -> bool {
        o.at.is_none() && self.held.as_ref() != Some(&o.name)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectFacts {
    pub name: String,
    /// Per camera, its box as `[y_min, x_min, y_max, x_max]` fractions, clipped to the image
    /// (`None` out of view). Boxes are amodal: an object behind the arm keeps its box.
    pub boxes: BTreeMap<String, Option<FracBox>>,
    /// Per camera, its centre as `[y, x]` fractions.
    pub centres: BTreeMap<String, Option<[f64; 2]>>,
    /// The destination it is at, or `None` on the table.
    pub at: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Skill {
    Detect,
    Point,
    List,
    Holding,
    Where,
    Nearest,
    Next,
    /// The reverse of pointing: the object at a point.
    Name,
}

impl std::str::FromStr for Skill {
    type Err = VlmError;
    fn from_str(s: &str) -> Result<Skill> {
        Skill::ALL
            .into_iter()
            .find(|k| k.name() == s.trim())
            .ok_or_else(|| {
                let names: Vec<&str> = Skill::ALL.iter().map(|k| k.name()).collect();
                VlmError::Input(format!("unknown skill {s:?}: use {}", names.join(", ")))
            })
    }
}

impl Skill {
    pub const ALL: [Skill; 8] = [
        Skill::Detect,
        Skill::Point,
        Skill::List,
        Skill::Holding,
        Skill::Where,
        Skill::Nearest,
        Skill::Next,
        Skill::Name,
    ];

    /// The skills a mixture asks when none are named: all but the last. `name` came later and
    /// is asked only by name: in the default it would change the questions of a run that resumes.
    pub const DEFAULT: &'static [Skill] = Skill::ALL.split_at(7).0;

    pub fn name(self) -> &'static str {
        match self {
            Skill::Detect => "detect",
            Skill::Point => "point",
            Skill::List => "list",
            Skill::Holding => "holding",
            Skill::Where => "where",
            Skill::Nearest => "nearest",
            Skill::Next => "next",
            Skill::Name => "name",
        }
    }
}

/// One question about one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MixtureExample {
    pub frame: usize,
    pub skill: Skill,
    /// The camera a detect, point or list question is about, or the first that sees the object
    /// a next question's pick names.
    pub camera: Option<String>,
    pub prompt: String,
    pub answer: String,
    /// The centre `[y, x]` in `camera` of the object a detect, point or name question is about,
    /// or that a next question's pick names.
    pub referent: Option<[f64; 2]>,
}

impl MixtureExample {
    /// The object a detect, point or name question is about, if it is in the scene, or the one a
    /// next question's pick names where a camera sees it.
    pub fn named(&self) -> Option<&str> {
        match self.skill {
            Skill::Detect if self.answer != "none" => self.prompt.split(" : detect ").nth(1),
            Skill::Point => self.prompt.split(" : point ").nth(1),
            Skill::Name => Some(self.answer.as_str()),
            Skill::Next if self.referent.is_some() => self.answer.strip_prefix(PICK),
            _ => None,
        }
        .map(str::trim)
    }
}

/// The word a prompt uses for a camera: `base_0_rgb` -> `base`, `base_1_rgb` -> `base1` (a
/// view's first camera keeps the bare word the shipped planner was trained with).
pub fn camera_word(camera: &str) -> String {
    let mut parts = camera.split('_');
    let view = parts.next().unwrap_or(camera);
    match parts.next() {
        Some(index) if index != "0" && index.bytes().all(|b| b.is_ascii_digit()) => {
            format!("{view}{index}")
        }
        _ => view.to_string(),
    }
}

/// The questions one frame's facts give: per camera one detect of an object in view, one of an
/// absent object (answer `none`), one point, the name of the object at that point, and one list;
/// then holding, where, nearest and next.
pub fn examples<R: Rng>(f: &FrameFacts, bins: usize, rng: &mut R) -> Vec<MixtureExample> {
    let mut out = Vec::new();
    let mut push = |skill,
                    camera: Option<&str>,
                    prompt: String,
                    answer: String,
                    referent: Option<[f64; 2]>| {
        out.push(MixtureExample {
            frame: f.frame,
            skill,
            camera: camera.map(str::to_string),
            prompt,
            answer,
            referent,
        })
    };
    for camera in f.cameras() {
        let cam = camera_word(camera);
        let seen: Vec<(&ObjectFacts, FracBox)> = f
            .objects
            .iter()
            .filter_map(|o| Some((o, o.boxes.get(camera).copied().flatten()?)))
            .collect();
        if let Some((o, b)) = seen.choose(rng) {
            let centre = o.centres.get(camera).copied().flatten();
            let answer = locations::encode_box(b, &o.name, bins);
            push(
                Skill::Detect,
                Some(camera),
                format!("{cam} : detect {}", o.name),
                answer,
                centre,
            );
            if let Some(c) = centre {
                let answer = locations::encode_point(c, bins);
                push(
                    Skill::Point,
                    Some(camera),
                    format!("{cam} : point {}", o.name),
                    answer.clone(),
                    centre,
                );
                push(
                    Skill::Name,
                    Some(camera),
                    format!("{cam} : name {answer}"),
                    o.name.clone(),
                    centre,
                );
            }
        }
        if let Some(name) = f.absent.choose(rng) {
            push(
                Skill::Detect,
                Some(camera),
                format!("{cam} : detect {name}"),
                "none".into(),
                None,
            );
        }
        let mut left_to_right = seen.clone();
        left_to_right.sort_by(|a, b| a.1[1].total_cmp(&b.1[1]));
        let names: Vec<&str> = left_to_right.iter().map(|(o, _)| o.name.as_str()).collect();
        let list = if names.is_empty() {
            "none".to_string()
        } else {
            names.join(" ; ")
        };
        push(
            Skill::List,
            Some(camera),
            format!("{cam} : list"),
            list,
            None,
        );
    }
    let held = f.held.clone().unwrap_or_else(|| "nothing".into());
    push(Skill::Holding, None, "holding ?".into(), held, None);
    if let Some(o) = f.objects.choose(rng) {
        let at = o.at.clone().unwrap_or_else(|| "table".into());
        push(Skill::Where, None, format!("where {} ?", o.name), at, None);
    }
    if let Some(n) = &f.nearest {
        push(
            Skill::Nearest,
            None,
            "nearest gripper ?".into(),
            n.clone(),
            None,
        );
    }
    // A pick's object, where a camera sees it, is what the decision has to find in the images;
    // a place's object is already named by the pick before it, and `done` names none.
    let picked = f
        .next
        .strip_prefix(PICK)
        .and_then(|name| f.objects.iter().find(|o| o.name == name))
        .and_then(|o| {
            f.cameras()
                .find_map(|c| Some((c.as_str(), o.centres.get(c).copied().flatten()?)))
        });
    push(
        Skill::Next,
        picked.map(|(c, _)| c),
        super::text::prompt(&f.task, &f.issued),
        f.next.clone(),
        picked.map(|(_, centre)| centre),
    );
    out
}

/// Reads a mixture dataset's facts, one frame a line.
pub fn read_facts(root: &Path) -> Result<Vec<FrameFacts>> {
    let path = root.join(FACTS);
    let text = std::fs::read_to_string(&path).map_err(|e| VlmError::Io(path.clone(), e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| VlmError::Input(format!("{} line {}: {e}", path.display(), i + 1)))
        })
        .collect()
}

/// A mixture for training: the frames and every question made of them.
pub struct MixtureData {
    pub root: PathBuf,
    pub dataset: LeRobotDataset,
    pub facts: Vec<FrameFacts>,
    pub examples: Vec<MixtureExample>,
    pub bins: usize,
}

impl MixtureData {
    /// Opens a mixture written by `pi0 mixture`; the questions of `skills` (all when empty) are
    /// drawn once, from `seed`.
    pub fn open(root: &Path, bins: usize, skills: &[Skill], seed: u64) -> Result<MixtureData> {
        if !(2..=1024).contains(&bins) {
            return Err(VlmError::Config(format!(
                "{bins} location bins: PaliGemma's format has 2 to 1024"
            )));
        }
        let dataset = LeRobotDataset::open(root)
            .map_err(|e| VlmError::Input(format!("{}: {e}", root.display())))?;
        let facts = read_facts(root)?;
        if facts.is_empty() {
            return Err(VlmError::Input(format!(
                "{}: no frames in {FACTS}",
                root.display()
            )));
        }
        if let Some(f) = facts.iter().find(|f| f.frame >= dataset.len()) {
            return Err(VlmError::Input(format!(
                "{}: facts for frame {} of a dataset of {} frames",
                root.display(),
                f.frame,
                dataset.len()
            )));
        }
        let asks_next = skills.is_empty() || skills.contains(&Skill::Next);
        if let Some(f) = facts
            .iter()
            .find(|f| asks_next && f.last.is_some() && f.issued.is_empty())
        {
            return Err(VlmError::Input(format!(
                "{}: frame {} has no issued commands (a mixture from before the planner's \
                 history); write it again with `pi0 mixture`",
                root.display(),
                f.frame
            )));
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let examples: Vec<MixtureExample> = facts
            .iter()
            .flat_map(|f| examples(f, bins, &mut rng))
            .filter(|e| {
                skills.contains(&e.skill)
                    || (skills.is_empty() && Skill::DEFAULT.contains(&e.skill))
            })
            .collect();
        if examples.is_empty() {
            return Err(VlmError::Input(format!(
                "{}: no questions of the skills asked for",
                root.display()
            )));
        }
        Ok(MixtureData {
            root: root.to_path_buf(),
            dataset,
            facts,
            examples,
            bins,
        })
    }

    /// Every prompt and answer, and the location tokens, for training a tokenizer.
    pub fn corpus(&self) -> Vec<String> {
        let mut c: Vec<String> = self
            .examples
            .iter()
            .flat_map(|e| [e.prompt.clone(), e.answer.clone()])
            .chain(self.facts.iter().flat_map(|f| f.destinations.clone()))
            // The planner's prompt words, whatever durations this mixture happens to hold.
            .chain(super::text::prompt_words())
            .collect();
        c.sort();
        c.dedup();
        c
    }

    /// The cameras the frames have, by name.
    pub fn cameras(&self) -> Vec<String> {
        self.dataset
            .image_keys()
            .iter()
            .map(|k| k.strip_prefix(IMAGE_PREFIX).unwrap_or(k).to_string())
            .collect()
    }

    /// A frame's image from `camera`, if the dataset has it.
    pub fn image(&self, camera: &str, frame: usize) -> Result<Option<Image>> {
        let Some(c) = self.cameras().iter().position(|k| k == camera) else {
            return Ok(None);
        };
        let (data, (h, w)) = self
            .dataset
            .image(c, frame)
            .map_err(|e| VlmError::Input(e.to_string()))?;
        Ok(Some(Image::U8 {
            height: h as usize,
            width: w as usize,
            data,
        }))
    }

    /// The model's image tensors for one frame, `(1, 3, S, S)` per camera of `cfg`.
    pub fn frame_images(&self, frame: usize, cfg: &VlmConfig, dev: &Device) -> Result<Vec<Tensor>> {
        let s = cfg.image_size;
        cfg.cameras
            .iter()
            .map(|cam| {
                let chw = match self.image(cam, frame)? {
                    Some(img) => image_to_model(&img, cam, s)?,
                    None => missing_image(s),
                };
                Ok(Tensor::from_vec(chw, (1, 3, s, s), dev)?)
            })
            .collect()
    }

    /// A batch of questions as model inputs. No geometric augmentation: the answers are
    /// positions in the images as rendered.
    pub fn batch(
        &self,
        examples: &[&MixtureExample],
        cfg: &VlmConfig,
        tok: &PlannerTokenizer,
    ) -> Result<VlmInputs> {
        let (b, s) = (examples.len(), cfg.image_size);
        let mut images = vec![Vec::with_capacity(b * 3 * s * s); cfg.cameras.len()];
        let mut rows = Vec::with_capacity(b);
        for ex in examples {
            for (c, cam) in cfg.cameras.iter().enumerate() {
                match self.image(cam, ex.frame)? {
                    Some(img) => images[c].extend(image_to_model(&img, cam, s)?),
                    None => images[c].extend(missing_image(s)),
                }
            }
            let row = tok.row(
                &ex.prompt,
                &ex.answer,
                cfg.max_prompt_len,
                cfg.max_target_len,
            )?;
            rows.push(row);
        }
        let mut inputs = VlmInputs::assemble(images, rows, s)?;
        inputs.referents = examples.iter().map(|ex| referent(ex, cfg)).collect();
        Ok(inputs)
    }
}

/// The image token, over all of `cfg`'s cameras in prefix order, whose patch holds the centre
/// of the object `ex` names; `None` for a question that names none or a camera the model lacks.
pub fn referent(ex: &MixtureExample, cfg: &VlmConfig) -> Option<usize> {
    let side = cfg.image_size / cfg.vision.patch_size;
    let camera = cfg
        .cameras
        .iter()
        .position(|c| Some(c) == ex.camera.as_ref())?;
    let patch = super::patch_names::patch_index(ex.referent?, side)?;
    Some(camera * side * side + patch)
}

/// How a model's answers to held-out questions score, per skill.
#[derive(Debug, Clone, Default, Serialize)]
pub struct MixtureScores {
    /// Correct answers / questions per skill (detect: the right label with IoU >= 0.5, or
    /// `none` for an absent object; point: within 2 bins; the rest: exact).
    pub accuracy: BTreeMap<String, (usize, usize)>,
    /// Pointing error in pixels of the model's image, per camera: (sum, count) of answers that
    /// decode to a point, and the count that do not.
    pub point_px: BTreeMap<String, (f64, usize, usize)>,
    /// Correct / questions of the per-camera skills (detect, point, list) by camera, keyed
    /// `"{skill} {camera}"`: the views compared where a skill's total mixes them.
    pub by_camera: BTreeMap<String, (usize, usize)>,
    /// Per camera, what the pointing answers land on among the frame's objects in view.
    pub point_targets: BTreeMap<String, PointTargets>,
    /// Per skill, the questions naming an object in view whose grounding scores (the prompt's
    /// last token against the camera's image tokens, [`Vlm::grounded`](super::Vlm::grounded))
    /// pick the object's centre patch / such questions.
    pub grounding: BTreeMap<String, (usize, usize)>,
    /// Per camera, what the grounding scores' picks land on (the picked patch's centre as the
    /// point), as [`point_targets`](Self::point_targets) for the answers. Read
    /// `nearest_is_named` against `chance`: a patch's centre is rarely within `on_an_object`'s
    /// 2 bins of an object's.
    pub grounding_targets: BTreeMap<String, PointTargets>,
    /// Where asked ([`grounding_by_depth`]): for the decoder's first k layers, k = 1.., the
    /// questions whose picks land on the centre's patch / questions.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub grounding_by_depth: Vec<(usize, usize)>,
    /// Where asked ([`grounding_with_prompt`]): the template, and the picks on the centre's
    /// patch / questions with the prompts rephrased by it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grounding_with_prompt: Option<(String, usize, usize)>,
}

/// Where one camera's pointing answers land among the objects in view of their frames: a
/// model can learn to find objects before it learns which one a name means, and the mean
/// error hides that.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PointTargets {
    /// Answers that decode to a point.
    pub answers: usize,
    /// Of those, within 2 bins of some object's centre.
    pub on_an_object: usize,
    /// Of those, nearer the named object's centre than any other object's in view.
    pub nearest_is_named: usize,
    /// The sum over those answers of 1 / (objects in view): the `nearest_is_named` count of
    /// answers that picked one of the objects at random.
    pub chance: f64,
}

impl PointTargets {
    fn add(&mut self, point: [f64; 2], named: &str, frame: &FrameFacts, camera: &str, bins: usize) {
        let in_view: Vec<(&str, [f64; 2])> = frame
            .objects
            .iter()
            .filter_map(|o| Some((o.name.as_str(), o.centres.get(camera).copied().flatten()?)))
            .collect();
        if in_view.is_empty() {
            return;
        }
        let dist = |c: [f64; 2]| ((c[0] - point[0]).powi(2) + (c[1] - point[1]).powi(2)).sqrt();
        let (nearest, d) = in_view
            .iter()
            .map(|&(name, c)| (name, dist(c)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("objects in view");
        self.answers += 1;
        self.on_an_object += (d <= 2.0 / bins as f64) as usize;
        self.nearest_is_named += (nearest == named) as usize;
        self.chance += 1.0 / in_view.len() as f64;
    }

    pub fn summary(&self, camera: &str) -> String {
        let pct = |k: f64| 100.0 * k / self.answers.max(1) as f64;
        format!(
            "points {}: {:.1}% on an object, {:.1}% nearest the named one (chance {:.1}%)",
            camera_word(camera),
            pct(self.on_an_object as f64),
            pct(self.nearest_is_named as f64),
            pct(self.chance)
        )
    }
}

impl MixtureScores {
    /// Scores one answer to `ex` (a question about `frame`) at image side `side` px.
    pub fn add(
        &mut self,
        ex: &MixtureExample,
        frame: &FrameFacts,
        got: &str,
        bins: usize,
        side: usize,
    ) {
        let correct = match ex.skill {
            Skill::Detect if ex.answer == "none" => got.trim() == "none",
            Skill::Detect => {
                let want = locations::decode_boxes(&ex.answer, bins);
                let gotb = locations::decode_boxes(got, bins);
                match (want.first(), gotb.first()) {
                    (Some((w, wl)), Some((g, gl))) => wl == gl && locations::iou(w, g) >= 0.5,
                    _ => false,
                }
            }
            Skill::Point => {
                let want = locations::decode_point(&ex.answer, bins);
                let cam = ex.camera.clone().unwrap_or_default();
                let named = ex.named();
                if let (Some(g), Some(named)) = (locations::decode_point(got, bins), named) {
                    self.point_targets
                        .entry(cam.clone())
                        .or_default()
                        .add(g, named, frame, &cam, bins);
                }
                let e = self.point_px.entry(cam).or_default();
                match (want, locations::decode_point(got, bins)) {
                    (Some(w), Some(g)) => {
                        let px =
                            ((w[0] - g[0]).powi(2) + (w[1] - g[1]).powi(2)).sqrt() * side as f64;
                        e.0 += px;
                        e.1 += 1;
                        px <= 2.0 * side as f64 / bins as f64
                    }
                    _ => {
                        e.2 += 1;
                        false
                    }
                }
            }
            _ => got.trim() == ex.answer,
        };
        let t = self
            .accuracy
            .entry(ex.skill.name().to_string())
            .or_default();
        t.0 += correct as usize;
        t.1 += 1;
        if let (Some(cam), true) = (&ex.camera, ex.skill != Skill::Next) {
            let t = self
                .by_camera
                .entry(format!("{} {cam}", ex.skill.name()))
                .or_default();
            t.0 += correct as usize;
            t.1 += 1;
        }
    }

    /// One line per skill, and the pointing error per camera.
    pub fn summary(&self) -> String {
        let mut s: Vec<String> = self
            .accuracy
            .iter()
            .map(|(k, (c, n))| {
                format!(
                    "{k} {:.1}% ({c}/{n})",
                    100.0 * *c as f64 / (*n).max(1) as f64
                )
            })
            .collect();
        for (cam, (sum, n, bad)) in &self.point_px {
            s.push(format!(
                "point error {} {:.2} px ({n} points, {bad} unreadable)",
                camera_word(cam),
                sum / (*n).max(1) as f64
            ));
        }
        for (k, (c, n)) in &self.by_camera {
            s.push(format!(
                "{k} {:.1}% ({c}/{n})",
                100.0 * *c as f64 / (*n).max(1) as f64
            ));
        }
        for (cam, t) in &self.point_targets {
            s.push(t.summary(cam));
        }
        for (k, (c, n)) in &self.grounding {
            s.push(format!(
                "{k} grounded on the centre's patch {:.1}% ({c}/{n})",
                100.0 * *c as f64 / (*n).max(1) as f64
            ));
        }
        for (k, (c, n)) in self.grounding_by_depth.iter().enumerate() {
            s.push(format!(
                "grounded from the first {} layers: {:.1}% ({c}/{n})",
                k + 1,
                100.0 * *c as f64 / (*n).max(1) as f64
            ));
        }
        if let Some((template, c, n)) = &self.grounding_with_prompt {
            s.push(format!(
                "grounded with the prompt {template:?}: {:.1}% ({c}/{n})",
                100.0 * *c as f64 / (*n).max(1) as f64
            ));
        }
        for (cam, t) in &self.grounding_targets {
            let pct = |k: f64| 100.0 * k / t.answers.max(1) as f64;
            s.push(format!(
                "grounded {}: {:.1}% nearest the named one (chance {:.1}%)",
                camera_word(cam),
                pct(t.nearest_is_named as f64),
                pct(t.chance)
            ));
        }
        s.join("; ")
    }
}

/// Scores `vlm` on `per_skill` held-out questions of each skill of `data`, spread evenly over
/// the whole set (so over all its layouts), by greedy decoding, free: the answer is whatever
/// the model writes. `blank_cameras` shows every camera as a missing one: what a model scores
/// from the prompt and what layouts usually hold, without looking.
pub fn score(
    vlm: &super::Vlm,
    tok: &PlannerTokenizer,
    data: &MixtureData,
    per_skill: usize,
    blank_cameras: bool,
) -> Result<MixtureScores> {
    let s = vlm.cfg.image_size;
    let blank: Option<Vec<Tensor>> = if blank_cameras {
        let one = Tensor::from_vec(missing_image(s), (1, 3, s, s), vlm.device())?;
        Some(vec![one; vlm.cfg.cameras.len()])
    } else {
        None
    };
    let mut by_skill: BTreeMap<Skill, Vec<&MixtureExample>> = BTreeMap::new();
    for ex in &data.examples {
        by_skill.entry(ex.skill).or_default().push(ex);
    }
    let facts: BTreeMap<usize, &FrameFacts> = data.facts.iter().map(|f| (f.frame, f)).collect();
    let mut scores = MixtureScores::default();
    for all in by_skill.values() {
        let n = per_skill.min(all.len());
        for k in 0..n {
            let ex = all[k * all.len() / n];
            let images = match &blank {
                Some(b) => b.clone(),
                None => data.frame_images(ex.frame, &vlm.cfg, vlm.device())?,
            };
            let ids = tok.prompt_ids(&ex.prompt, vlm.cfg.max_prompt_len)?;
            let got = tok.decode(&vlm.generate(&images, &ids, tok.eos)?)?;
            let frame = facts.get(&ex.frame).ok_or_else(|| {
                VlmError::Input(format!(
                    "{}: no facts for frame {}",
                    data.root.display(),
                    ex.frame
                ))
            })?;
            scores.add(ex, frame, &got, data.bins, vlm.cfg.image_size);
            if let Some(want) = referent(ex, &vlm.cfg) {
                let mut inputs = data.batch(&[ex], &vlm.cfg, tok)?;
                if let Some(b) = &blank {
                    inputs.images = b.clone();
                }
                let got = vlm.grounded(&inputs.to_device(vlm.device())?)?[0];
                let t = scores
                    .grounding
                    .entry(ex.skill.name().to_string())
                    .or_default();
                t.0 += (got == Some(want)) as usize;
                t.1 += 1;
                let side = vlm.cfg.image_size / vlm.cfg.vision.patch_size;
                if let (Some(got), Some(named), Some(cam)) = (got, ex.named(), &ex.camera) {
                    let p = got % (side * side);
                    let at = [(p / side) as f64 + 0.5, (p % side) as f64 + 0.5];
                    scores
                        .grounding_targets
                        .entry(cam.clone())
                        .or_default()
                        .add(at.map(|v| v / side as f64), named, frame, cam, data.bins);
                }
            }
        }
    }
    Ok(scores)
}

/// The grounding picks read after each of the decoder's layers: for k = 1 to its depth, the
/// share of `per_skill` questions of each skill naming an object in view (spread as in
/// [`score`]) whose pick from the first k layers ([`Vlm::first_layers`](super::Vlm::first_layers))
/// lands on the object's centre patch.
pub fn grounding_by_depth(
    vlm: &super::Vlm,
    tok: &PlannerTokenizer,
    data: &MixtureData,
    per_skill: usize,
) -> Result<Vec<(usize, usize)>> {
    // Each question's inputs once, read at every depth.
    let asked = naming_questions(vlm, data, per_skill)
        .into_iter()
        .map(|ex| {
            let inputs = data.batch(&[ex], &vlm.cfg, tok)?.to_device(vlm.device())?;
            Ok((inputs, referent(ex, &vlm.cfg)))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut out = Vec::new();
    for layers in 1..=vlm.decoder.layers.len() {
        let v = vlm.first_layers(layers)?;
        let mut hits = 0;
        for (inputs, want) in &asked {
            hits += (v.grounded(inputs)?[0] == *want) as usize;
        }
        out.push((hits, asked.len()));
    }
    Ok(out)
}

/// `per_skill` questions of each skill that name an object in view of one of `vlm`'s cameras,
/// spread over the whole mixture as in [`score`].
fn naming_questions<'a>(
    vlm: &super::Vlm,
    data: &'a MixtureData,
    per_skill: usize,
) -> Vec<&'a MixtureExample> {
    let mut by_skill: BTreeMap<Skill, Vec<&MixtureExample>> = BTreeMap::new();
    for ex in data
        .examples
        .iter()
        .filter(|e| referent(e, &vlm.cfg).is_some() && e.named().is_some())
    {
        by_skill.entry(ex.skill).or_default().push(ex);
    }
    by_skill
        .into_values()
        .flat_map(|all| {
            let n = per_skill.min(all.len());
            (0..n).map(move |k| all[k * all.len() / n])
        })
        .collect()
}

/// The grounding picks with each question's prompt rephrased by `template`, whose `{object}`
/// becomes the object's name and `{camera}` the camera's word (`pick up the {object}`, π0's
/// command): whether the binding a VLM learned on its own questions carries to the words π0
/// is given. Returns the picks on the object's centre patch and the questions asked.
pub fn grounding_with_prompt(
    vlm: &super::Vlm,
    tok: &PlannerTokenizer,
    data: &MixtureData,
    per_skill: usize,
    template: &str,
) -> Result<(usize, usize)> {
    if !template.contains("{object}") {
        return Err(VlmError::Input(format!(
            "the prompt {template:?} names no {{object}}"
        )));
    }
    let asked = naming_questions(vlm, data, per_skill);
    let mut hits = 0;
    for ex in &asked {
        let mut ex = (*ex).clone();
        let object = ex.named().unwrap_or_default().to_string();
        let camera = camera_word(ex.camera.as_deref().unwrap_or_default());
        ex.prompt = template
            .replace("{object}", &object)
            .replace("{camera}", &camera);
        let inputs = data.batch(&[&ex], &vlm.cfg, tok)?.to_device(vlm.device())?;
        hits += (vlm.grounded(&inputs)?[0] == referent(&ex, &vlm.cfg)) as usize;
    }
    Ok((hits, asked.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_camera_has_its_own_word_and_the_first_ones_keep_theirs() {
        assert_eq!(camera_word("base_0_rgb"), "base");
        assert_eq!(camera_word("wrist_0_rgb"), "wrist");
        assert_eq!(camera_word("base_1_rgb"), "base1");
        assert_eq!(camera_word("top"), "top");
    }

    fn facts() -> FrameFacts {
        let cams = ["base_0_rgb", "wrist_0_rgb"];
        let obj = |name: &str, b: Option<FracBox>, at: Option<&str>| ObjectFacts {
            name: name.into(),
            boxes: cams.iter().map(|c| (c.to_string(), b)).collect(),
            centres: cams
                .iter()
                .map(|c| {
                    (
                        c.to_string(),
                        b.map(|b| [(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0]),
                    )
                })
                .collect(),
            at: at.map(str::to_string),
        };
        FrameFacts {
            frame: 3,
            task: "bus the table".into(),
            seed: 1,
            tick: 40,
            objects: vec![
                obj("blue cup", Some([0.5, 0.6, 0.6, 0.7]), None),
                obj("red bowl", Some([0.2, 0.1, 0.3, 0.2]), Some("dish bin")),
                obj("green cup", None, None),
            ],
            absent: vec!["white cup".into()],
            gripper: cams
                .iter()
                .map(|c| (c.to_string(), Some([0.5, 0.5])))
                .collect(),
            held: Some("blue cup".into()),
            nearest: Some("blue cup".into()),
            issued: vec![crate::Issued {
                text: "pick up the blue cup".into(),
                seconds: 3.2,
                finished: true,
            }],
            decision: true,
            last: None,
            next: "put the blue cup in the dish bin".into(),
            destinations: vec!["dish bin".into(), "trash can".into()],
        }
    }

    #[test]
    fn questions_naming_an_object_in_view_point_at_its_centres_patch() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let f = facts();
        let cfg = VlmConfig {
            cameras: vec!["base_0_rgb".into(), "wrist_0_rgb".into()],
            ..VlmConfig::small()
        };
        // 96 px in patches of 16: six a side, 36 tokens a camera.
        let side = cfg.image_size / cfg.vision.patch_size;
        assert_eq!(side, 6);
        // A next question that picks an object points at it in the first camera that sees
        // it; one that places the held object does not.
        let mut picking = f.clone();
        picking.next = "pick up the red bowl".into();
        let mut asked = examples(&f, 64, &mut rng);
        asked.extend(examples(&picking, 64, &mut rng));
        let next = |e: &&MixtureExample| e.skill == Skill::Next;
        assert_eq!(asked.iter().filter(next).count(), 2);
        assert!(asked
            .iter()
            .filter(next)
            .any(|e| e.named() == Some("red bowl") && e.camera.as_deref() == Some("base_0_rgb")));
        assert!(asked.iter().filter(next).any(|e| e.referent.is_none()));
        for ex in asked {
            let named = match ex.skill {
                Skill::Detect if ex.answer != "none" => ex.prompt.split(" : detect ").nth(1),
                Skill::Point => ex.prompt.split(" : point ").nth(1),
                Skill::Name => Some(ex.answer.as_str()),
                Skill::Next => ex.answer.strip_prefix("pick up the "),
                _ => None,
            };
            assert_eq!(named, ex.named(), "{ex:?}");
            let Some(named) = named else {
                assert_eq!((ex.referent, referent(&ex, &cfg)), (None, None), "{ex:?}");
                continue;
            };
            let o = f.objects.iter().find(|o| o.name == named).unwrap();
            let camera = ex.camera.clone().unwrap();
            let [y, x] = o.centres[&camera].unwrap();
            assert_eq!(ex.referent, Some([y, x]));
            let c = cfg.cameras.iter().position(|k| *k == camera).unwrap();
            let patch = (y * 6.0) as usize * 6 + (x * 6.0) as usize;
            assert_eq!(referent(&ex, &cfg), Some(c * 36 + patch), "{ex:?}");
        }
        // A camera the model does not look through has no token to point at.
        let base_only = VlmConfig {
            cameras: vec!["base_0_rgb".into()],
            ..cfg
        };
        let wrist = examples(&f, 64, &mut rng)
            .into_iter()
            .find(|e| e.skill == Skill::Point && e.camera.as_deref() == Some("wrist_0_rgb"))
            .unwrap();
        assert_eq!(referent(&wrist, &base_only), None);
    }

    #[test]
    fn a_frame_gives_every_skill_with_answers_from_its_facts() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let ex = examples(&facts(), 64, &mut rng);
        for skill in Skill::ALL {
            assert!(
                ex.iter().any(|e| e.skill == skill),
                "{skill:?} missing: {ex:#?}"
            );
        }
        let get = |prompt: &str| {
            ex.iter()
                .find(|e| e.prompt == prompt)
                .map(|e| e.answer.as_str())
        };
        // The name question asks for the object at the point question's answer.
        let point = ex.iter().find(|e| e.skill == Skill::Point).unwrap();
        let name = ex.iter().find(|e| e.skill == Skill::Name).unwrap();
        assert_eq!(name.prompt, format!("base : name {}", point.answer));
        assert_eq!(
            Some(name.answer.as_str()),
            point.prompt.strip_prefix("base : point ")
        );
        assert_eq!(
            get("base : list"),
            Some("red bowl ; blue cup"),
            "left to right"
        );
        assert_eq!(get("base : detect white cup"), Some("none"));
        assert_eq!(get("holding ?"), Some("blue cup"));
        assert_eq!(
            get("next : bus the table | pick up the blue cup 3 s"),
            Some("put the blue cup in the dish bin")
        );
        // The one detect of an object in view decodes back to its box.
        let d = ex
            .iter()
            .find(|e| e.skill == Skill::Detect && e.answer != "none")
            .unwrap();
        let (b, label) = &locations::decode_boxes(&d.answer, 64)[0];
        let want = facts()
            .objects
            .iter()
            .find(|o| &o.name == label)
            .unwrap()
            .boxes["base_0_rgb"];
        assert!(locations::iou(b, &want.unwrap()) > 0.8, "{d:?}");
        assert!(!ex
            .iter()
            .any(|e| e.prompt.contains("green cup") && e.skill == Skill::Detect));
    }

    #[test]
    fn scores_count_a_right_box_a_near_point_and_exact_answers() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let ex = examples(&facts(), 64, &mut rng);
        let f = facts();
        let mut s = MixtureScores::default();
        for e in &ex {
            s.add(e, &f, &e.answer, 64, 96);
        }
        assert!(s.accuracy.values().all(|(c, n)| c == n), "{}", s.summary());
        assert!(s.point_targets.values().all(|t| t.answers > 0
            && t.nearest_is_named == t.answers
            && t.on_an_object == t.answers));
        // The per-camera skills are also counted by camera, and only they.
        let per_camera: usize = s.by_camera.values().map(|(_, n)| n).sum();
        assert_eq!(
            per_camera,
            ex.iter()
                .filter(|e| e.camera.is_some() && e.skill != Skill::Next)
                .count()
        );
        assert!(
            s.by_camera.contains_key("point base_0_rgb"),
            "{:?}",
            s.by_camera
        );
        let mut wrong = MixtureScores::default();
        for e in &ex {
            wrong.add(e, &f, "<loc0000><loc0000>", 64, 96);
        }
        assert!(
            wrong.accuracy.values().all(|(c, _)| *c == 0),
            "{}",
            wrong.summary()
        );
        let (sum, n, _) = wrong.point_px["base_0_rgb"];
        // Every object is over 0.2 of the side from the corner: 19 px at 96.
        assert!(n == 1 && sum > 19.0, "{sum} px");
    }

    #[test]
    fn pointing_at_another_object_is_on_an_object_but_not_the_named_one() {
        let f = facts();
        let point = |name: &str| MixtureExample {
            frame: f.frame,
            skill: Skill::Point,
            camera: Some("base_0_rgb".into()),
            prompt: format!("base : point {name}"),
            answer: locations::encode_point(
                f.objects.iter().find(|o| o.name == name).unwrap().centres["base_0_rgb"].unwrap(),
                64,
            ),
            referent: None,
        };
        let (cup, bowl) = (point("blue cup"), point("red bowl"));
        let mut s = MixtureScores::default();
        s.add(&cup, &f, &cup.answer, 64, 96); // right
        s.add(&cup, &f, &bowl.answer, 64, 96); // the other object
        s.add(&cup, &f, &locations::encode_point([0.55, 0.4], 64), 64, 96); // nearer the cup, on nothing
        s.add(&cup, &f, "none", 64, 96); // no point: not counted
        let t = &s.point_targets["base_0_rgb"];
        // Two objects in view (the green cup is not): chance 1/2 an answer.
        assert_eq!(
            (t.answers, t.on_an_object, t.nearest_is_named, t.chance),
            (3, 2, 2, 1.5),
            "{t:?}"
        );
        assert_eq!(s.accuracy["point"], (1, 4));
        assert!(
            s.summary().contains(
                "points base: 66.7% on an object, 66.7% nearest the named one (chance 50.0%)"
            ),
            "{}",
            s.summary()
        );
    }
}
