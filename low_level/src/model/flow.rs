//! Flow matching in the openpi/lerobot convention (t = 1 is noise, t = 0 the actions):
//! the training loss and the KV-cached Euler sampler.

use candle_core::{Tensor, D};
use rand::Rng;
use rand_distr::{Beta, Distribution, StandardNormal};

use crate::error::{Error, Result};
use crate::model::config::Pi0Config;
use crate::model::nn::Mode;
use crate::model::{ModelInputs, Pi0Model};

/// What a sampling run passed through, for layer-by-layer checks.
#[derive(Debug, Clone, Default)]
pub struct SampleTrace {
    /// x at each step, starting with the noise (N + 1 entries).
    pub x: Vec<Tensor>,
    /// The flow time of each step.
    pub times: Vec<f32>,
    /// The velocity of each step.
    pub v: Vec<Tensor>,
    pub prefix: Option<crate::model::Prefix>,
    pub prefix_final_norm: Option<Tensor>,
    pub cache: Option<crate::model::gemma::KvCache>,
    pub first_suffix: Option<crate::model::embed::Suffix>,
    pub first_expert_out: Option<Tensor>,
}

/// Samples an action chunk (B, H, max_action_dim) from `noise` (x at t = 1): the prefix runs
/// once and fills the KV cache, then N Euler steps recompute only the suffix. Cameras missing
/// and prompt slots padded in every sample are left out of the prefix (no token attends them).
pub fn sample_actions(model: &Pi0Model, inputs: &ModelInputs, noise: &Tensor) -> Result<Tensor> {
    sample_actions_traced(model, inputs, noise, None)
}

pub fn sample_actions_traced(
    model: &Pi0Model,
    inputs: &ModelInputs,
    noise: &Tensor,
    mut trace: Option<&mut SampleTrace>,
) -> Result<Tensor> {
    let cfg = &model.cfg;
    check_noise(cfg, inputs.batch(), noise)?;
    // A trace keeps every slot, so its tensors line up with lerobot's; sampling alone leaves
    // out what no token attends.
    let prefix = if trace.is_some() {
        model.embed_prefix(inputs, Mode::Infer)?
    } else {
        model.embed_prefix_attended(inputs)?
    };
    // Only a trace keeps the prefix's final-norm output, which sampling never reads.
    let (final_norm, cache) = if trace.is_some() {
        let (out, cache) = model.prefill_with_output(&prefix, Mode::Infer)?;
        (Some(out), cache)
    } else {
        (None, model.prefill(&prefix, Mode::Infer)?)
    };
    let n = cfg.num_steps;
    let dt = -1.0 / n as f64;
    let b = inputs.batch();
    let ctx = model.step_context(&prefix.flags.pad)?;
    let mut x = crate::model::nn::cast(noise, model.compute)?;
    if let Some(tr) = trace.as_deref_mut() {
        tr.x.push(x.clone());
    }
    for step in 0..n {
        // The time grid is recomputed per step in f64 (as lerobot does), not accumulated.
        let t = (1.0 + step as f64 * dt) as f32;
        let (v, suffix, out) =
            model.denoise_step(&inputs.state, &ctx, &cache, &x, &vec![t; b], Mode::Infer)?;
        x = (x + (&v * dt)?)?;
        if let Some(tr) = trace.as_deref_mut() {
            tr.times.push(t);
            tr.v.push(v);
            tr.x.push(x.clone());
            if step == 0 {
                tr.first_suffix = Some(suffix);
                tr.first_expert_out = Some(out);
            }
        }
    }
    if let Some(tr) = trace {
        tr.prefix = Some(prefix);
        tr.prefix_final_norm = final_norm;
        tr.cache = Some(cache);
    }
    Ok(x)
}

fn check_noise(cfg: &Pi0Config, b: usize, noise: &Tensor) -> Result<()> {
    let want = [b, cfg.chunk_size, cfg.max_action_dim];
    if noise.dims() != want {
        return Err(Error::Input(format!(
            "noise has shape {:?}, expected {want:?} (batch, chunk_size, max_action_dim)",
            noise.dims()
        )));
    }
    Ok(())
}

/// The quantities of one training forward.
#[derive(Debug, Clone)]
pub struct LossOutput {
    /// (B, H, max_action_dim): (u_t - v_t)².
    pub per_element: Tensor,
    pub x_t: Tensor,
    pub u_t: Tensor,
    pub v_t: Tensor,
    pub expert_out: Tensor,
    pub prefix_embs: Tensor,
    pub suffix: crate::model::embed::Suffix,
}

/// The flow-matching loss at fixed noise and time: x_t = t*eps + (1-t)*A, target u = eps - A,
/// one joint forward over [prefix ; suffix], per-element squared error.
pub fn loss(
    model: &Pi0Model,
    inputs: &ModelInputs,
    actions: &Tensor,
    noise: &Tensor,
    t: &[f32],
    mode: Mode,
) -> Result<LossOutput> {
    let b = inputs.batch();
    check_noise(&model.cfg, b, noise)?;
    if actions.dims() != noise.dims() || t.len() != b {
        return Err(Error::Input(format!(
            "actions {:?}, noise {:?} and {} times must agree (batch {b})",
            actions.dims(),
            noise.dims(),
            t.len()
        )));
    }
    let (noise, actions) = (
        &crate::model::nn::cast(noise, model.compute)?,
        &crate::model::nn::cast(actions, model.compute)?,
    );
    let tt = Tensor::from_vec(t.to_vec(), (b, 1, 1), noise.device())?.to_dtype(model.compute)?;
    let x_t = (noise.broadcast_mul(&tt)? + actions.broadcast_mul(&(1.0 - &tt)?)?)?;
    let u_t = (noise - actions)?;
    let prefix = model.embed_prefix(inputs, mode)?;
    let suffix = model.embed_suffix(&inputs.state, &x_t, t)?;
    let (v_t, expert_out) = model.joint_velocity(&prefix, &suffix, mode)?;
    let per_element = (&u_t - &v_t)?.sqr()?;
    Ok(LossOutput {
        per_element,
        x_t,
        u_t,
        v_t,
        expert_out,
        prefix_embs: prefix.embs,
        suffix,
    })
}

/// One (noise, flow time) draw for an observation batch: noise (B, H, max_action_dim) and a
/// time per sample.
#[derive(Debug, Clone)]
pub struct Draw {
    pub noise: Tensor,
    pub t: Vec<f32>,
}

/// The per-element losses of several (noise, time) draws on one batch, with the prefix (images
/// and prompt through the backbone, most of a step's cost) computed once and its keys and
/// values shared by every draw's suffix pass, gradients included. Since no prefix token attends
/// the suffix, each draw's loss is the one [`loss`] gives at that draw, up to the order of the
/// floating-point sums; flow matching's gradient is noisy in t, so more draws per observation
/// give more signal per prefix pass.
pub fn loss_draws(
    model: &Pi0Model,
    inputs: &ModelInputs,
    actions: &Tensor,
    draws: &[Draw],
    mode: Mode,
) -> Result<Vec<Tensor>> {
    let b = inputs.batch();
    if draws.is_empty() {
        return Err(Error::Input("loss_draws needs at least one draw".into()));
    }
    let actions = &crate::model::nn::cast(actions, model.compute)?;
    let prefix = model.embed_prefix(inputs, mode)?;
    let cache = model.prefill(&prefix, mode)?;
    let ctx = model.step_context(&prefix.flags.pad)?;
    draws
        .iter()
        .map(|d| {
            check_noise(&model.cfg, b, &d.noise)?;
            if actions.dims() != d.noise.dims() || d.t.len() != b {
                return Err(Error::Input(format!(
                    "actions {:?}, noise {:?} and {} times must agree (batch {b})",
                    actions.dims(),
                    d.noise.dims(),
                    d.t.len()
                )));
            }
            let noise = &crate::model::nn::cast(&d.noise, model.compute)?;
            let tt = Tensor::from_vec(d.t.clone(), (b, 1, 1), noise.device())?
                .to_dtype(model.compute)?;
            let x_t = (noise.broadcast_mul(&tt)? + actions.broadcast_mul(&(1.0 - &tt)?)?)?;
            let u_t = (noise - actions)?;
            let (v_t, _, _) = model.denoise_step(&inputs.state, &ctx, &cache, &x_t, &d.t, mode)?;
            Ok((&u_t - &v_t)?.sqr()?)
        })
        .collect()
}

/// The mean over the first `dims` action dims (lerobot's convention: the robot's real dims);
/// `dims = max_action_dim` gives openpi's mean over all padded dims.
pub fn mean_over_dims(per_element: &Tensor, dims: usize) -> Result<Tensor> {
    let total = per_element.dim(D::Minus1)?;
    if dims == 0 || dims > total {
        return Err(Error::Input(format!(
            "cannot average over {dims} action dims of {total}"
        )));
    }
    Ok(per_element.narrow(D::Minus1, 0, dims)?.mean_all()?)
}

/// t = offset + scale * Beta(alpha, beta), one per sample.
pub fn sample_time(cfg: &Pi0Config, b: usize, rng: &mut impl Rng) -> Result<Vec<f32>> {
    let beta = Beta::new(cfg.time_beta_alpha, cfg.time_beta_beta).map_err(|e| {
        Error::Config(format!(
            "time_beta_alpha/time_beta_beta ({}, {}): {e}",
            cfg.time_beta_alpha, cfg.time_beta_beta
        ))
    })?;
    Ok((0..b)
        .map(|_| (cfg.time_offset + cfg.time_scale * beta.sample(rng)) as f32)
        .collect())
}

/// Standard normal noise (B, H, max_action_dim).
pub fn sample_noise(
    cfg: &Pi0Config,
    b: usize,
    rng: &mut impl Rng,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    Ok(Tensor::from_vec(
        noise_values(cfg, b, rng),
        (b, cfg.chunk_size, cfg.max_action_dim),
        dev,
    )?)
}

/// [`sample_noise`]'s values, row-major.
pub fn noise_values(cfg: &Pi0Config, b: usize, rng: &mut impl Rng) -> Vec<f32> {
    let n = b * cfg.chunk_size * cfg.max_action_dim;
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn flow_time_is_the_shifted_beta() {
        let cfg = Pi0Config::tiny();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let t = sample_time(&cfg, 20000, &mut rng).unwrap();
        assert!(t.iter().all(|&x| (0.001..=1.0).contains(&x)));
        // E[0.001 + 0.999 * Beta(1.5, 1)] = 0.001 + 0.999 * 0.6
        let mean = t.iter().map(|&x| x as f64).sum::<f64>() / t.len() as f64;
        assert!((mean - 0.6004).abs() < 0.01, "mean {mean}");
        let bad = Pi0Config {
            time_beta_alpha: -1.0,
            ..cfg
        };
        assert!(sample_time(&bad, 1, &mut rng)
            .unwrap_err()
            .to_string()
            .contains("time_beta_alpha"));
    }
}
