//! Where the model's weights come from: lerobot's `PI0Pytorch` key names (the `model.` prefix
//! optional, the token embedding falling back to `paligemma.lm_head.weight`), the storage
//! dtypes of its bf16 policy, a safetensors file read through mmap, random initialisation, and
//! an in-memory map.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use crate::model::config::WeightDtype;

/// Key prefixes, relative to lerobot's `PI0Pytorch`.
pub mod keys {
    pub const VISION: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model.";
    pub const PROJECTOR: &str =
        "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
    pub const LM: &str = "paligemma_with_expert.paligemma.model.language_model.";
    pub const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
    pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model.";
    /// The `save_pretrained` prefix.
    pub const MODEL_PREFIX: &str = "model.";
}

/// Where model constructors get their weights from. `shape` is what the config needs.
pub trait WeightSource {
    fn get(&mut self, key: &str, shape: &[usize]) -> Result<Tensor>;
}

/// The lerobot bf16 policy: everything in the PaliGemma/expert pair is bf16 except the vision
/// tower, the projector and the norms; π0's own projections stay f32.
pub fn storage_dtype(key: &str, dtype: WeightDtype) -> DType {
    let keep_f32 = [
        "vision_tower",
        "multi_modal_projector",
        "input_layernorm",
        "post_attention_layernorm",
        "model.norm",
    ];
    match dtype {
        WeightDtype::Bf16
            if key.starts_with("paligemma_with_expert.")
                && !keep_f32.iter().any(|k| key.contains(k)) =>
        {
            DType::BF16
        }
        _ => DType::F32,
    }
}

/// A safetensors file read through mmap. Each tensor is copied out on request and its pages
/// are then released, so loading needs about the weights' size in RAM, not twice that.
pub struct SafetensorsSource {
    path: PathBuf,
    mmap: memmap2::Mmap,
    /// name -> (dtype, shape, byte range in the file)
    index: HashMap<String, (safetensors::Dtype, Vec<usize>, std::ops::Range<usize>)>,
    device: Device,
    /// Converts every tensor to this dtype on load (None keeps the stored dtype).
    pub cast: Option<DType>,
    used: HashSet<String>,
}

impl SafetensorsSource {
    pub fn open(path: &Path, device: &Device) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the file is opened read-only; a concurrent writer could change the bytes we
        // copy out, which would give wrong weights but not undefined behaviour in safe code
        // that only reads them through slices we bounds-check below.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        let bad = |message: String| Error::Safetensors {
            path: path.to_path_buf(),
            message,
        };
        let (header_len, meta) =
            safetensors::SafeTensors::read_metadata(&mmap).map_err(|e| bad(e.to_string()))?;
        let base = 8 + header_len;
        let mut index = HashMap::new();
        for (name, info) in meta.tensors() {
            let (s, e) = info.data_offsets;
            let range = base + s..base + e;
            if range.end > mmap.len() {
                return Err(bad(format!(
                    "tensor `{name}` runs past the end of the file"
                )));
            }
            index.insert(name.to_string(), (info.dtype, info.shape.clone(), range));
        }
        Ok(SafetensorsSource {
            path: path.to_path_buf(),
            mmap,
            index,
            device: device.clone(),
            cast: None,
            used: HashSet::new(),
        })
    }

    /// Shapes by key with the `model.` prefix removed (for inferring sizes).
    pub fn shapes(&self) -> HashMap<String, Vec<usize>> {
        self.index
            .iter()
            .map(|(k, (_, s, _))| {
                (
                    k.strip_prefix(keys::MODEL_PREFIX).unwrap_or(k).to_string(),
                    s.clone(),
                )
            })
            .collect()
    }

    /// Keys in the file that no constructor asked for (lm heads are expected here).
    pub fn unused(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .index
            .keys()
            .filter(|k| !self.used.contains(*k))
            .cloned()
            .collect();
        v.sort();
        v
    }

    fn candidates(key: &str) -> Vec<String> {
        let mut names = vec![format!("{}{key}", keys::MODEL_PREFIX), key.to_string()];
        // Older openpi conversions name the action-time MLP `time_mlp_*`.
        if let Some(rest) = key.strip_prefix("action_time_mlp_") {
            names.push(format!("{}time_mlp_{rest}", keys::MODEL_PREFIX));
            names.push(format!("time_mlp_{rest}"));
        }
        // The hub π0 files have no embed_tokens; lerobot copies the LM head into it.
        if key == format!("{}embed_tokens.weight", keys::LM) {
            names.push(format!("{}{}", keys::MODEL_PREFIX, keys::LM_HEAD));
            names.push(keys::LM_HEAD.to_string());
        }
        names
    }
}

impl WeightSource for SafetensorsSource {
    fn get(&mut self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let names = Self::candidates(key);
        let found = names.iter().find(|n| self.index.contains_key(*n)).cloned();
        let Some(name) = found else {
            return Err(Error::MissingKey {
                key: key.to_string(),
                path: self.path.clone(),
                also_tried: names.join(", "),
            });
        };
        let (dtype, got, range) = self.index[&name].clone();
        if got != shape {
            return Err(Error::ShapeMismatch {
                key: name,
                path: self.path.clone(),
                expected: shape.to_vec(),
                got,
            });
        }
        let dt = match dtype {
            safetensors::Dtype::F32 => DType::F32,
            safetensors::Dtype::BF16 => DType::BF16,
            safetensors::Dtype::F16 => DType::F16,
            other => {
                return Err(Error::UnsupportedDtype {
                    key: name,
                    path: self.path.clone(),
                    dtype: format!("{other:?}"),
                })
            }
        };
        let bytes = &self.mmap[range.clone()];
        let mut t = Tensor::from_raw_buffer(bytes, dt, shape, &self.device)?;
        if let Some(c) = self.cast {
            if c != dt {
                t = t.to_dtype(c)?;
            }
        }
        // SAFETY: DontNeed on a read-only file mapping only drops clean pages, which later
        // reads fault back in from the file; no slice into this range outlives this call.
        let _ = unsafe {
            self.mmap.unchecked_advise_range(
                memmap2::UncheckedAdvice::DontNeed,
                range.start,
                range.len(),
            )
        };
        self.used.insert(name);
        Ok(t)
    }
}

/// π0 initialised as the paper does from PaliGemma: the vision tower, projector, token
/// embedding and backbone from a VLM checkpoint under PaliGemma's Hugging Face names (the
/// project's `pi0 pretrain-vlm` output, or a `google/paligemma-*` `model.safetensors`), and the
/// action expert and the action and state projections fresh from `fresh`.
pub struct VlmInitSource<S> {
    vlm: SafetensorsSource,
    fresh: S,
    /// The π0 keys served from the VLM, in the order asked.
    pub from_vlm: Vec<String>,
    /// The π0 keys drawn fresh.
    pub fresh_keys: Vec<String>,
}

/// A π0 key's name in a PaliGemma checkpoint (older and newer transformers layouts), or `None`
/// for the parts PaliGemma does not have.
pub fn paligemma_names(key: &str) -> Option<Vec<String>> {
    let (rest, older, newer) = if let Some(r) = key.strip_prefix(keys::VISION) {
        (
            r,
            "vision_tower.vision_model.",
            "model.vision_tower.vision_model.",
        )
    } else if let Some(r) = key.strip_prefix(keys::PROJECTOR) {
        (
            r,
            "multi_modal_projector.linear",
            "model.multi_modal_projector.linear",
        )
    } else if let Some(r) = key.strip_prefix(keys::LM) {
        (r, "language_model.model.", "model.language_model.")
    } else {
        return None;
    };
    Some(vec![format!("{older}{rest}"), format!("{newer}{rest}")])
}

impl<S: WeightSource> VlmInitSource<S> {
    pub fn open(vlm: &Path, fresh: S, device: &Device) -> Result<Self> {
        Ok(VlmInitSource {
            vlm: SafetensorsSource::open(vlm, device)?,
            fresh,
            from_vlm: Vec::new(),
            fresh_keys: Vec::new(),
        })
    }

    /// The VLM's vocabulary: the rows of its token embedding.
    pub fn vocab_size(&self) -> Result<usize> {
        let key = format!("{}embed_tokens.weight", keys::LM);
        let names = paligemma_names(&key).expect("an LM key");
        names
            .iter()
            .find_map(|n| self.vlm.index.get(n).map(|(_, shape, _)| shape[0]))
            .ok_or_else(|| Error::MissingKey {
                key,
                path: self.vlm.path.clone(),
                also_tried: names.join(", "),
            })
    }
}

impl<S: WeightSource> WeightSource for VlmInitSource<S> {
    fn get(&mut self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let Some(names) = paligemma_names(key) else {
            self.fresh_keys.push(key.to_string());
            return self.fresh.get(key, shape);
        };
        let name = names
            .iter()
            .find(|n| self.vlm.index.contains_key(*n))
            .ok_or_else(|| Error::MissingKey {
                key: key.to_string(),
                path: self.vlm.path.clone(),
                also_tried: names.join(", "),
            })?;
        let t = self.vlm.get(name, shape)?;
        self.from_vlm.push(key.to_string());
        Ok(t)
    }
}

/// Seeded random initialisation (for training from scratch and benchmarks): uniform with the
/// std of PyTorch's defaults (1/sqrt(fan_in) for matrices), zero-centred Gemma norms, unit
/// LayerNorms, zero biases. Uniform draws keep the 3.3B preset quick to build.
pub struct RandomSource {
    state: u64,
    dtype: WeightDtype,
    device: Device,
}

impl RandomSource {
    pub fn new(seed: u64, dtype: WeightDtype, device: &Device) -> Self {
        RandomSource {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
            dtype,
            device: device.clone(),
        }
    }

    fn next(&mut self) -> u64 {
        // splitmix64
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

impl WeightSource for RandomSource {
    fn get(&mut self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let is_norm = key.contains("norm");
        let data: Vec<f32> = if key.ends_with(".bias") {
            vec![0.0; n]
        } else if is_norm {
            // SigLIP LayerNorms scale by w; Gemma RMSNorms by (1 + w).
            vec![
                if key.contains("vision_tower") {
                    1.0
                } else {
                    0.0
                };
                n
            ]
        } else {
            let fan_in: usize = if shape.len() > 1 {
                shape[1..].iter().product()
            } else {
                1
            };
            let std = if key.contains("embed") {
                1.0 / (shape[shape.len() - 1] as f32).sqrt()
            } else {
                1.0 / (fan_in as f32).sqrt()
            };
            let a = std * 3f32.sqrt();
            let mut v = Vec::with_capacity(n);
            while v.len() < n {
                let r = self.next();
                for half in [r as u32, (r >> 32) as u32] {
                    if v.len() < n {
                        v.push((half as f32 / u32::MAX as f32 * 2.0 - 1.0) * a);
                    }
                }
            }
            v
        };
        let t = Tensor::from_vec(data, shape, &self.device)?;
        let dt = storage_dtype(key, self.dtype);
        Ok(if dt == DType::F32 { t } else { t.to_dtype(dt)? })
    }
}

/// Weights from a map (e.g. the tensors of training variables).
pub struct MapSource {
    pub tensors: HashMap<String, Tensor>,
}

impl WeightSource for MapSource {
    fn get(&mut self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let t = self.tensors.get(key).ok_or_else(|| Error::MissingKey {
            key: key.to_string(),
            path: PathBuf::from("<in-memory weights>"),
            also_tried: String::new(),
        })?;
        if t.dims() != shape {
            return Err(Error::ShapeMismatch {
                key: key.to_string(),
                path: PathBuf::from("<in-memory weights>"),
                expected: shape.to_vec(),
                got: t.dims().to_vec(),
            });
        }
        Ok(t.clone())
    }
}
