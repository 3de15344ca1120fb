//! SigLIP vision tower (no pooling head) and the PaliGemma projector.
//!
//! Written on plain tensor ops rather than candle-transformers' `siglip::VisionModel` because
//! that one uses candle_nn's fused LayerNorm and softmax, which have no backward, so the tower
//! could not be fine-tuned; the inference path still uses the fused kernels (`Mode::Infer`).

use candle_core::Tensor;

use crate::error::{Error, Result};
use crate::model::config::VisionConfig;
use crate::model::nn::{attention, gelu_tanh, layer_norm, Linear, Mode};
use crate::model::weights::{keys, WeightSource};

#[derive(Debug, Clone)]
struct Norm {
    weight: Tensor,
    bias: Tensor,
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: Norm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    layer_norm2: Norm,
    fc1: Linear,
    fc2: Linear,
}

impl EncoderLayer {
    /// `gelu_tanh(fc1(h))`, fused on the tile units where fc1's weight is there.
    fn mlp_input(&self, h: &Tensor, mode: Mode) -> Result<Tensor> {
        if mode == Mode::Infer {
            if let Some(w) = self.fc1.tile_operand() {
                if let Some(y) = crate::cpu::amx::gelu_linear(h, w, self.fc1.bias.as_ref())? {
                    return Ok(y);
                }
            }
        }
        gelu_tanh(&self.fc1.forward(h)?, mode)
    }
}

#[derive(Debug, Clone)]
pub struct VisionTower {
    cfg: VisionConfig,
    image_size: usize,
    /// The conv kernel flattened to [width, 3*p*p], with its bias: a stride-p "valid" conv is
    /// a matmul over non-overlapping patches.
    patch: Linear,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: Norm,
    projector: Linear,
    /// bf16 attention products: mixed-precision training (`set_bf16_products`) or a bf16
    /// model's inference (`set_bf16_attention`).
    bf16_attention: bool,
}

fn norm(src: &mut dyn WeightSource, p: &str, w: usize) -> Result<Norm> {
    Ok(Norm {
        weight: src.get(&format!("{p}.weight"), &[w])?,
        bias: src.get(&format!("{p}.bias"), &[w])?,
    })
}

fn linear(src: &mut dyn WeightSource, p: &str, out: usize, inp: usize) -> Result<Linear> {
    Ok(Linear::new(
        src.get(&format!("{p}.weight"), &[out, inp])?,
        Some(src.get(&format!("{p}.bias"), &[out])?),
    ))
}

impl VisionTower {
    pub fn new(
        cfg: &VisionConfig,
        image_size: usize,
        text_width: usize,
        src: &mut dyn WeightSource,
    ) -> Result<Self> {
        let v = keys::VISION;
        let (w, p) = (cfg.hidden_size, cfg.patch_size);
        let side = image_size / p;
        let patch = src.get(
            &format!("{v}embeddings.patch_embedding.weight"),
            &[w, 3, p, p],
        )?;
        let mut layers = Vec::new();
        for i in 0..cfg.num_layers {
            let l = format!("{v}encoder.layers.{i}.");
            layers.push(EncoderLayer {
                layer_norm1: norm(src, &format!("{l}layer_norm1"), w)?,
                q_proj: linear(src, &format!("{l}self_attn.q_proj"), w, w)?,
                k_proj: linear(src, &format!("{l}self_attn.k_proj"), w, w)?,
                v_proj: linear(src, &format!("{l}self_attn.v_proj"), w, w)?,
                out_proj: linear(src, &format!("{l}self_attn.out_proj"), w, w)?,
                layer_norm2: norm(src, &format!("{l}layer_norm2"), w)?,
                fc1: linear(src, &format!("{l}mlp.fc1"), cfg.intermediate_size, w)?,
                fc2: linear(src, &format!("{l}mlp.fc2"), w, cfg.intermediate_size)?,
            });
        }
        Ok(VisionTower {
            cfg: cfg.clone(),
            image_size,
            patch: Linear::new(
                patch.reshape((w, 3 * p * p))?,
                Some(src.get(&format!("{v}embeddings.patch_embedding.bias"), &[w])?),
            ),
            position_embedding: src.get(
                &format!("{v}embeddings.position_embedding.weight"),
                &[side * side, w],
            )?,
            layers,
            post_layernorm: norm(src, &format!("{v}post_layernorm"), w)?,
            projector: linear(src, keys::PROJECTOR, text_width, w)?,
            bf16_attention: false,
        })
    }

    /// The attention's two products alone in bf16 on AMX (a bf16 model's inference).
    pub fn set_bf16_attention(&mut self, on: bool) {
        self.bf16_attention = on;
    }

    /// Products in bf16 on AMX for training (`Pi0Model::set_bf16_products`): every linear
    /// layer's and the attention's.
    pub fn set_bf16_products(&mut self, on: bool) {
        self.bf16_attention = on;
        for l in self.linears_mut() {
            l.set_bf16_products(on);
        }
    }

    pub fn params(&self, out: &mut Vec<(String, Tensor)>) -> Result<()> {
        let v = keys::VISION;
        let (w, p) = (self.cfg.hidden_size, self.cfg.patch_size);
        let mut push = |k: String, t: &Tensor| out.push((k, t.clone()));
        push(
            format!("{v}embeddings.patch_embedding.weight"),
            &self.patch.weight()?.reshape((w, 3, p, p))?,
        );
        if let Some(b) = &self.patch.bias {
            push(format!("{v}embeddings.patch_embedding.bias"), b);
        }
        push(
            format!("{v}embeddings.position_embedding.weight"),
            &self.position_embedding,
        );
        for (i, l) in self.layers.iter().enumerate() {
            let pre = format!("{v}encoder.layers.{i}.");
            for (name, n) in [
                ("layer_norm1", &l.layer_norm1),
                ("layer_norm2", &l.layer_norm2),
            ] {
                push(format!("{pre}{name}.weight"), &n.weight);
                push(format!("{pre}{name}.bias"), &n.bias);
            }
            for (name, lin) in [
                ("self_attn.q_proj", &l.q_proj),
                ("self_attn.k_proj", &l.k_proj),
                ("self_attn.v_proj", &l.v_proj),
                ("self_attn.out_proj", &l.out_proj),
                ("mlp.fc1", &l.fc1),
                ("mlp.fc2", &l.fc2),
            ] {
                push(format!("{pre}{name}.weight"), &lin.weight()?);
                if let Some(b) = &lin.bias {
                    push(format!("{pre}{name}.bias"), b);
                }
            }
        }
        push(
            format!("{v}post_layernorm.weight"),
            &self.post_layernorm.weight,
        );
        push(format!("{v}post_layernorm.bias"), &self.post_layernorm.bias);
        push(
            format!("{}.weight", keys::PROJECTOR),
            &self.projector.weight()?,
        );
        if let Some(b) = &self.projector.bias {
            push(format!("{}.bias", keys::PROJECTOR), b);
        }
        Ok(())
    }

    /// Every linear layer, for `crate::exec::InferencePlan`.
    pub fn linears_mut(&mut self) -> Vec<&mut Linear> {
        let mut out = vec![&mut self.patch, &mut self.projector];
        for l in &mut self.layers {
            out.extend([
                &mut l.q_proj,
                &mut l.k_proj,
                &mut l.v_proj,
                &mut l.out_proj,
                &mut l.fc1,
                &mut l.fc2,
            ]);
        }
        out
    }

    /// Patch embedding + position embedding: (B, 3, S, S) in [-1, 1] -> (B, N, width).
    fn embed(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let s = self.image_size;
        if c != 3 || h != s || w != s {
            return Err(Error::Input(format!(
                "vision tower expects images of shape (B, 3, {s}, {s}), got {:?}",
                images.dims()
            )));
        }
        let p = self.cfg.patch_size;
        let n = s / p;
        // A "valid" conv ignores the pixels past the last whole patch.
        let img = images.narrow(2, 0, n * p)?.narrow(3, 0, n * p)?;
        let patches = img
            .reshape((b, 3, n, p, n, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b, n * n, 3 * p * p))?;
        let x = self.patch.forward(&patches)?;
        Ok(x.broadcast_add(&crate::model::nn::cast(
            &self.position_embedding,
            x.dtype(),
        )?)?)
    }

    /// The tower's output after `post_layernorm`: (B, N, vision width).
    pub fn encode(&self, images: &Tensor, mode: Mode) -> Result<Tensor> {
        let mut x = self.embed(images)?;
        let (b, n, _) = x.dims3()?;
        let nh = self.cfg.num_heads;
        let hd = self.cfg.hidden_size / nh;
        let eps = self.cfg.layer_norm_eps;
        let no_mask = Tensor::zeros((b, 1, n, n), x.dtype(), x.device())?;
        let split = |t: Tensor| -> Result<Tensor> {
            crate::model::nn::swap_heads(&t.reshape((b, n, nh, hd))?)
        };
        for l in &self.layers {
            let h = layer_norm(&x, &l.layer_norm1.weight, &l.layer_norm1.bias, eps, mode)?;
            let q = split(l.q_proj.forward(&h)?)?;
            let k = split(l.k_proj.forward(&h)?)?;
            let v = split(l.v_proj.forward(&h)?)?;
            let a = attention(&q, &k, &v, &no_mask, mode, self.bf16_attention)?;
            x = (x + l.out_proj.forward(&a)?)?;
            let h = layer_norm(&x, &l.layer_norm2.weight, &l.layer_norm2.bias, eps, mode)?;
            x = (&x + l.fc2.forward(&l.mlp_input(&h, mode)?)?)?;
        }
        layer_norm(
            &x,
            &self.post_layernorm.weight,
            &self.post_layernorm.bias,
            eps,
            mode,
        )
    }

    /// Image tokens in the backbone's width (projector output, not scaled).
    pub fn project(&self, hidden: &Tensor) -> Result<Tensor> {
        self.projector.forward(hidden)
    }
}
