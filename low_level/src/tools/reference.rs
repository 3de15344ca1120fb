//! `pi0 reference-check DIR`: runs a golden folder made by `make_golden.py` (lerobot layout in
//! `DIR/policy/`, inputs and expected outputs as safetensors) and reports the max abs difference
//! of every expected output.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use crate::lerobot::checkpoint;
use crate::model::flow;
use crate::model::nn::Mode;
use crate::model::{ModelInputs, Pi0Model};
use crate::transforms::preprocess;

#[derive(Debug, Clone, PartialEq)]
pub struct TensorDiff {
    pub name: String,
    pub max_abs_diff: f32,
}

/// The golden inputs, loaded.
pub struct Golden {
    pub model: Pi0Model,
    pub inputs: HashMap<String, Tensor>,
    pub outputs: HashMap<String, Tensor>,
}

fn load_st(path: &Path) -> Result<HashMap<String, Tensor>> {
    if !path.is_file() {
        return Err(Error::Reference(format!(
            "{} does not exist",
            path.display()
        )));
    }
    // On the device the check runs on (`--device`), so a GPU's kernels are what is compared.
    Ok(candle_core::safetensors::load(
        path,
        &crate::device::default(),
    )?)
}

impl Golden {
    pub fn load(dir: &Path) -> Result<Self> {
        let hf = dir.join("hf_configs.json");
        let model = checkpoint::load_model_with_sizes(
            &dir.join("policy"),
            hf.is_file().then_some(hf.as_path()),
            &crate::device::default(),
        )?;
        let mut model = match std::env::var("PI0_REFERENCE_F64") {
            Ok(_) => model.with_compute_dtype(DType::F64)?,
            Err(_) => model,
        };
        // Checked as `Policy` runs it: with the packed CPU matmul where this CPU has it.
        crate::exec::prepare(&mut model)?;
        Ok(Golden {
            model,
            inputs: load_st(&dir.join("inputs.safetensors"))?,
            outputs: load_st(&dir.join("outputs.safetensors"))?,
        })
    }

    pub fn input(&self, name: &str) -> Result<&Tensor> {
        self.inputs
            .get(name)
            .ok_or_else(|| Error::Reference(format!("inputs.safetensors has no `{name}`")))
    }

    /// `[rows][cols]` of a u8 0/1 tensor.
    pub fn flags(&self, name: &str) -> Result<Vec<Vec<bool>>> {
        let t = self.input(name)?.to_dtype(DType::U8)?;
        let rows: Vec<Vec<u8>> = t.to_vec2()?;
        Ok(rows
            .into_iter()
            .map(|r| r.into_iter().map(|x| x != 0).collect())
            .collect())
    }

    /// Case A: images already in [-1, 1] with the given camera masks.
    pub fn model_inputs(&self) -> Result<ModelInputs> {
        let images = self.input("images")?;
        let n_cam = images.dim(0)?;
        Ok(ModelInputs {
            images: (0..n_cam)
                .map(|c| images.get(c))
                .collect::<candle_core::Result<_>>()?,
            image_masks: self.flags("img_masks")?,
            tokens: self.input("lang_tokens")?.to_dtype(DType::U32)?,
            token_masks: self.flags("lang_masks")?,
            state: self.input("state")?.clone(),
        })
    }

    /// Case B: images in [0, 1] go through the policy's pre-processing (resize-with-pad when the
    /// size differs, then to [-1, 1]), every camera is valid, the raw state is zero-padded.
    pub fn policy_inputs(&self) -> Result<ModelInputs> {
        let cfg = &self.model.cfg;
        let imgs = self.input("images_01")?;
        let (n_cam, b, _, h, w) = imgs.dims5()?;
        let mut images = Vec::new();
        for c in 0..n_cam {
            let mut batch = Vec::new();
            for i in 0..b {
                let chw: Vec<f32> = imgs.get(c)?.get(i)?.flatten_all()?.to_vec1()?;
                let mut hwc = vec![0.0; chw.len()];
                for y in 0..h {
                    for x in 0..w {
                        for ch in 0..3 {
                            hwc[(y * w + x) * 3 + ch] = chw[(ch * h + y) * w + x];
                        }
                    }
                }
                let img = preprocess::Image::F32 {
                    height: h,
                    width: w,
                    data: hwc,
                };
                batch.extend(preprocess::image_to_model(
                    &img,
                    &format!("camera {c}"),
                    cfg.image_size,
                )?);
            }
            images.push(Tensor::from_vec(
                batch,
                (b, 3, cfg.image_size, cfg.image_size),
                &crate::device::default(),
            )?);
        }
        let raw: Vec<Vec<f32>> = self.input("state_raw")?.to_vec2()?;
        let mut state = Vec::new();
        for r in &raw {
            state.extend(preprocess::pad_vector(r, cfg.max_state_dim, "state")?);
        }
        Ok(ModelInputs {
            images,
            image_masks: vec![vec![true; b]; n_cam],
            tokens: self.input("lang_tokens")?.to_dtype(DType::U32)?,
            token_masks: self.flags("lang_masks")?,
            state: Tensor::from_vec(state, (b, cfg.max_state_dim), &crate::device::default())?,
        })
    }

    /// The raw actions (B, H, action_dim) zero-padded to max_action_dim.
    pub fn padded_raw_actions(&self) -> Result<Tensor> {
        let a = self.input("actions_raw")?;
        let (_, _, d) = a.dims3()?;
        let pad = self.model.cfg.max_action_dim - d;
        Ok(if pad > 0 {
            a.pad_with_zeros(2, 0, pad)?
        } else {
            a.clone()
        })
    }

    pub fn train_time(&self) -> Result<Vec<f32>> {
        Ok(self.input("train_time")?.to_vec1()?)
    }
}

/// Runs every tensor of `DIR/outputs.safetensors` and returns its max abs difference, in name order.
pub fn check(dir: &Path) -> Result<Vec<TensorDiff>> {
    let g = Golden::load(dir)?;
    let cfg = &g.model.cfg;
    let ad = cfg.action_dim;
    let mut computed: HashMap<&str, Tensor> = HashMap::new();
    let need = |n: &str| g.outputs.contains_key(n);

    if need("sample_actions") {
        let x = flow::sample_actions(&g.model, &g.model_inputs()?, g.input("sample_noise")?)?;
        computed.insert("sample_actions", x);
    }
    if [
        "train_loss_per_element",
        "train_loss_mean_all_dims",
        "train_loss_mean_action_dims",
    ]
    .iter()
    .any(|n| need(n))
    {
        let out = flow::loss(
            &g.model,
            &g.model_inputs()?,
            g.input("actions")?,
            g.input("train_noise")?,
            &g.train_time()?,
            Mode::Infer,
        )?;
        let pe = out.per_element;
        computed.insert(
            "train_loss_mean_all_dims",
            flow::mean_over_dims(&pe, cfg.max_action_dim)?.reshape(1)?,
        );
        computed.insert(
            "train_loss_mean_action_dims",
            flow::mean_over_dims(&pe, ad)?.reshape(1)?,
        );
        computed.insert("train_loss_per_element", pe);
    }
    if need("policy_predict_action_chunk") {
        let x = flow::sample_actions(&g.model, &g.policy_inputs()?, g.input("sample_noise")?)?;
        computed.insert("policy_predict_action_chunk", x.narrow(2, 0, ad)?);
    }
    if need("policy_forward_loss") || need("policy_forward_loss_per_element") {
        let out = flow::loss(
            &g.model,
            &g.policy_inputs()?,
            &g.padded_raw_actions()?,
            g.input("train_noise")?,
            &g.train_time()?,
            Mode::Infer,
        )?;
        computed.insert(
            "policy_forward_loss",
            flow::mean_over_dims(&out.per_element, ad)?.reshape(1)?,
        );
        computed.insert(
            "policy_forward_loss_per_element",
            out.per_element.narrow(2, 0, ad)?,
        );
    }
    if need("resize_out") {
        let inp = g.input("resize_in")?;
        let want = &g.outputs["resize_out"];
        let (n, h, w, c) = inp.dims4()?;
        let (_, oh, ow, _) = want.dims4()?;
        let mut out = Vec::new();
        for i in 0..n {
            let img: Vec<f32> = inp.get(i)?.flatten_all()?.to_vec1()?;
            out.extend(preprocess::resize_with_pad(&img, h, w, c, oh, ow));
        }
        computed.insert(
            "resize_out",
            Tensor::from_vec(out, (n, oh, ow, c), &Device::Cpu)?,
        );
    }

    let mut names: Vec<&String> = g.outputs.keys().collect();
    names.sort();
    names
        .into_iter()
        .map(|name| {
            let got = computed.get(name.as_str()).ok_or_else(|| {
                Error::Reference(format!("outputs.safetensors has `{name}`, which this port does not know how to compute"))
            })?;
            Ok(TensorDiff {
                name: name.clone(),
                max_abs_diff: crate::compare::max_abs_diff(name, got, &g.outputs[name])?,
            })
        })
        .collect()
}
