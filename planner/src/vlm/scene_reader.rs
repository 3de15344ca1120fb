//! What a scene still holds to put away, read from one camera: a vision tower and a linear head
//! that name, patch by patch, the objects not yet at their destination nor in the gripper
//! (`pi0 probe-vision --to-put-away --save DIR` trains and writes one). A name is read as in
//! the scene where one of its patches gives it the reader's threshold or more ([`SEEN`]
//! unless its `reader.json` says otherwise: a higher one reads fewer objects that are not
//! there, and misses more that are), and read surely at [`SEEN`] or more (or its threshold,
//! when higher).
//!
//! The planner's decoder, trained on one answer token per question, learns to read object
//! names from image tokens far more slowly than a head trained on every patch of every frame
//! (`docs/vlm-pretraining.md`); the reader is that head, kept beside the planner so that its
//! picks name what the camera shows. It reads pixels only, so a planner that uses it still
//! decides from observations.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor, Var};
use low_level::model::weights::RandomSource;
use low_level::transforms::preprocess::{image_to_model, missing_image, Image};
use low_level::WeightDtype;
use serde::{Deserialize, Serialize};

use super::checkpoint::WithTower;
use super::model::{Vlm, LM};
use super::patch_names::{PatchHead, PatchNames, SEEN};
use super::{Result, VlmConfig, VlmError};

/// The reader's description in its folder, beside `model.safetensors` (the tower under
/// PaliGemma's keys) and [`HEAD`].
pub const READER: &str = "reader.json";
/// The head's weights (`weight`, `bias`).
pub const HEAD: &str = "head.safetensors";

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ReaderFile {
    camera: String,
    names: PatchNames,
    /// The model the tower belongs to; only its vision part is built from the folder.
    vlm: VlmConfig,
    /// The presence a name needs to be read.
    #[serde(default = "default_seen")]
    seen: f32,
}

fn default_seen() -> f32 {
    SEEN
}

pub struct SceneReader {
    vlm: Vlm,
    head: PatchHead,
    names: PatchNames,
    camera: String,
    seen: f32,
}

impl SceneReader {
    /// Writes a trained tower (PaliGemma's keys) and head into `dir`.
    pub fn save(
        dir: &Path,
        vlm_cfg: &VlmConfig,
        tower: &[(String, Tensor)],
        head: &PatchHead,
        names: &PatchNames,
        camera: &str,
    ) -> Result<()> {
        let io = |p: &Path, e| VlmError::Io(p.to_path_buf(), e);
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let tensors: HashMap<String, Tensor> = tower.iter().cloned().collect();
        candle_core::safetensors::save(&tensors, dir.join("model.safetensors"))?;
        let head_tensors: HashMap<String, Tensor> = [
            ("weight".to_string(), head.weight.as_tensor().clone()),
            ("bias".to_string(), head.bias.as_tensor().clone()),
        ]
        .into();
        candle_core::safetensors::save(&head_tensors, dir.join(HEAD))?;
        // The decoder is never run: the smallest vocabulary keeps the rebuilt model light.
        let mut vlm = vlm_cfg.clone();
        vlm.vocab_size = 2;
        let file = ReaderFile {
            camera: camera.to_string(),
            names: names.clone(),
            vlm,
            seen: SEEN,
        };
        let path = dir.join(READER);
        std::fs::write(
            &path,
            serde_json::to_string_pretty(&file).expect("reader serializes"),
        )
        .map_err(|e| io(&path, e))
    }

    pub fn load(dir: &Path, dev: &Device) -> Result<SceneReader> {
        let path = dir.join(READER);
        let text = std::fs::read_to_string(&path).map_err(|e| VlmError::Io(path.clone(), e))?;
        let file: ReaderFile = serde_json::from_str(&text)
            .map_err(|e| VlmError::Config(format!("{}: {e}", path.display())))?;
        if !file.names.to_put_away {
            return Err(VlmError::Config(format!(
                "{}: its head names every object, not what is still to put away \
                 (train it with `probe-vision --to-put-away`)",
                path.display()
            )));
        }
        let mut src = WithTower::open(dir, RandomSource::new(0, WeightDtype::F32, dev), dev)?;
        let vlm = Vlm::new(&file.vlm, &mut src, LM)?;
        src.check_all_taken()?;
        let head_path = dir.join(HEAD);
        let mut head = candle_core::safetensors::load(&head_path, dev)?;
        let mut take = |key: &str| -> Result<Var> {
            let t = head.remove(key).ok_or_else(|| {
                VlmError::Input(format!("{}: no `{key}` tensor", head_path.display()))
            })?;
            Ok(Var::from_tensor(&t)?)
        };
        let head = PatchHead {
            weight: take("weight")?,
            bias: take("bias")?,
        };
        let (classes, width) = head.weight.as_tensor().dims2()?;
        if classes != file.names.classes() || width != file.vlm.vision.hidden_size {
            return Err(VlmError::Config(format!(
                "{}: a head of {classes} x {width} for {} names and a tower {} wide",
                head_path.display(),
                file.names.names.len(),
                file.vlm.vision.hidden_size
            )));
        }
        SceneReader {
            vlm,
            head,
            names: file.names,
            camera: file.camera,
            seen: SEEN,
        }
        .with_threshold(file.seen)
        .map_err(|e| VlmError::Config(format!("{}: `seen`: {e}", path.display())))
    }

    /// The same reader with another presence threshold.
    pub fn with_threshold(self, seen: f32) -> Result<SceneReader> {
        if !(0.0..=1.0).contains(&seen) {
            return Err(VlmError::Config(format!(
                "a presence threshold of {seen}: it is a probability"
            )));
        }
        Ok(SceneReader { seen, ..self })
    }

    /// The presence a name needs to be read.
    pub fn threshold(&self) -> f32 {
        self.seen
    }

    /// The camera it reads.
    pub fn camera(&self) -> &str {
        &self.camera
    }

    /// Every name it knows with its presence in the camera's image, most present first; a
    /// missing camera is blank, as it is to the planner.
    pub fn presence(&self, images: &BTreeMap<String, Image>) -> Result<Vec<(String, f32)>> {
        let s = self.vlm.cfg.image_size;
        let chw = match images.get(&self.camera) {
            Some(img) => image_to_model(img, &self.camera, s)?,
            None => missing_image(s),
        };
        let x = Tensor::from_vec(chw, (1, 3, s, s), self.vlm.device())?;
        let tokens = self
            .vlm
            .vision
            .encode(&x, low_level::model::nn::Mode::Infer)?;
        let row = self.head.presence(&tokens)?.remove(0);
        let mut out: Vec<(String, f32)> = self.names.names.iter().cloned().zip(row).collect();
        out.sort_by(|a, b| b.1.total_cmp(&a.1));
        Ok(out)
    }

    /// What it reads in the images, at its threshold and at [`SEEN`].
    pub fn read(&self, images: &BTreeMap<String, Image>) -> Result<SceneReading> {
        let presence = self.presence(images)?;
        let names = |t: f32| -> Vec<String> {
            presence
                .iter()
                .take_while(|(_, p)| *p >= t)
                .map(|(n, _)| n.clone())
                .collect()
        };
        Ok(SceneReading {
            seen: names(self.seen),
            sure: names(self.seen.max(SEEN)),
        })
    }
}

/// What a scene reader reads still to put away in one frame, most present first.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SceneReading {
    /// Read at the reader's threshold.
    pub seen: Vec<String>,
    /// Read at [`SEEN`] or more (or the reader's threshold, when higher): enough to overturn
    /// what the planner's history says of an object.
    pub sure: Vec<String>,
}
