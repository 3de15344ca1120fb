//! The suffix embedding: the state token, and the action tokens fused with the flow time
//! (`mlp_out(swish(mlp_in([action_in(x_t), sincos(t)])))`), plus the output projection.

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::model::config::Pi0Config;
use crate::model::mask::TokenFlags;
use crate::model::nn::Linear;
use crate::model::weights::WeightSource;

/// Sin-cos embedding of the flow time with periods from `min_period` to `max_period`,
/// computed in f64 as the reference does and returned as f32 (B, dim).
pub fn sincos(
    t: &[f32],
    dim: usize,
    min_period: f64,
    max_period: f64,
    dev: &Device,
) -> Result<Tensor> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(t.len() * dim);
    let scale: Vec<f64> = (0..half)
        .map(|i| {
            let frac = if half > 1 {
                i as f64 / (half - 1) as f64
            } else {
                0.0
            };
            let period = min_period * (max_period / min_period).powf(frac);
            1.0 / period * 2.0 * std::f64::consts::PI
        })
        .collect();
    for &ti in t {
        let ti = ti as f64;
        out.extend(scale.iter().map(|s| (s * ti).sin() as f32));
        out.extend(scale.iter().map(|s| (s * ti).cos() as f32));
    }
    Ok(Tensor::from_vec(out, (t.len(), 2 * half), dev)?)
}

/// The suffix's flags: all valid; [state] then [actions], the first action opening the second block.
pub fn suffix_flags(b: usize, chunk: usize) -> TokenFlags {
    let ar_row: Vec<bool> = (0..1 + chunk).map(|i| i < 2).collect();
    TokenFlags {
        pad: vec![vec![true; 1 + chunk]; b],
        ar: vec![ar_row; b],
    }
}

#[derive(Debug, Clone)]
pub struct SuffixEmbedding {
    pub state_proj: Linear,
    pub action_in_proj: Linear,
    pub action_time_mlp_in: Linear,
    pub action_time_mlp_out: Linear,
    pub action_out_proj: Linear,
    width: usize,
    min_period: f64,
    max_period: f64,
}

/// The suffix and the pieces it is made of (kept for layer-by-layer checks).
#[derive(Debug, Clone)]
pub struct Suffix {
    /// (B, 1 + H, expert width): [state token ; action-time tokens].
    pub embs: Tensor,
    pub flags: TokenFlags,
    pub state_emb: Tensor,
    pub action_emb: Tensor,
    pub time_emb: Tensor,
    pub action_time_emb: Tensor,
}

fn linear(src: &mut dyn WeightSource, name: &str, out: usize, inp: usize) -> Result<Linear> {
    Ok(Linear::new(
        src.get(&format!("{name}.weight"), &[out, inp])?,
        Some(src.get(&format!("{name}.bias"), &[out])?),
    ))
}

impl SuffixEmbedding {
    pub fn new(cfg: &Pi0Config, src: &mut dyn WeightSource) -> Result<Self> {
        let w = cfg.expert.width;
        Ok(SuffixEmbedding {
            state_proj: linear(src, "state_proj", w, cfg.max_state_dim)?,
            action_in_proj: linear(src, "action_in_proj", w, cfg.max_action_dim)?,
            action_time_mlp_in: linear(src, "action_time_mlp_in", w, 2 * w)?,
            action_time_mlp_out: linear(src, "action_time_mlp_out", w, w)?,
            action_out_proj: linear(src, "action_out_proj", cfg.max_action_dim, w)?,
            width: w,
            min_period: cfg.min_period,
            max_period: cfg.max_period,
        })
    }

    pub fn params(&self, out: &mut Vec<(String, Tensor)>) -> Result<()> {
        for (name, l) in [
            ("state_proj", &self.state_proj),
            ("action_in_proj", &self.action_in_proj),
            ("action_time_mlp_in", &self.action_time_mlp_in),
            ("action_time_mlp_out", &self.action_time_mlp_out),
            ("action_out_proj", &self.action_out_proj),
        ] {
            out.push((format!("{name}.weight"), l.weight()?));
            if let Some(b) = &l.bias {
                out.push((format!("{name}.bias"), b.clone()));
            }
        }
        Ok(())
    }

    /// Every projection, for `crate::exec::InferencePlan`.
    pub fn linears_mut(&mut self) -> Vec<&mut Linear> {
        vec![
            &mut self.state_proj,
            &mut self.action_in_proj,
            &mut self.action_time_mlp_in,
            &mut self.action_time_mlp_out,
            &mut self.action_out_proj,
        ]
    }

    /// state: (B, max_state_dim), x_t: (B, H, max_action_dim), t: B flow times.
    pub fn forward(&self, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Suffix> {
        let (b, h, _) = x_t.dims3()?;
        if t.len() != b || state.dim(0)? != b {
            return Err(Error::Input(format!(
                "suffix: batch sizes differ (state {}, x_t {b}, t {})",
                state.dim(0)?,
                t.len()
            )));
        }
        let state_emb = self.state_proj.forward(state)?;
        let action_emb = self.action_in_proj.forward(x_t)?;
        let time_emb = sincos(
            t,
            self.width,
            self.min_period,
            self.max_period,
            x_t.device(),
        )?
        .to_dtype(x_t.dtype())?;
        let te = time_emb.unsqueeze(1)?.broadcast_as((b, h, self.width))?;
        let x = Tensor::cat(&[&action_emb, &te], 2)?;
        let action_time_emb = self
            .action_time_mlp_out
            .forward(&self.action_time_mlp_in.forward(&x)?.silu()?)?;
        let embs = Tensor::cat(&[&state_emb.unsqueeze(1)?, &action_time_emb], 1)?;
        let flags = suffix_flags(b, h);
        Ok(Suffix {
            embs,
            flags,
            state_emb,
            action_emb,
            time_emb,
            action_time_emb,
        })
    }

    /// The velocity from the expert's output on the last H tokens.
    pub fn velocity(&self, expert_out: &Tensor, chunk: usize) -> Result<Tensor> {
        let l = expert_out.dim(1)?;
        self.action_out_proj
            .forward(&expert_out.narrow(1, l - chunk, chunk)?)
    }
}
