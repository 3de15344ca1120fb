//! The optimizer side of training, as openpi's π0 recipe: AdamW (decoupled weight decay) whose
//! moments can be saved and restored exactly, a learning rate with linear warmup then cosine
//! decay, clipping by the global gradient norm, and an exponential moving average of the weights.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// openpi's π0 values.
    fn default() -> Self {
        AdamWConfig {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 1e-10,
        }
    }
}

/// Linear warmup from 0 to `peak` over `warmup` steps, then cosine decay to `end` at `total`.
pub fn learning_rate(step: u64, warmup: u64, total: u64, peak: f64, end: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1) as f64;
    let progress = ((step - warmup) as f64 / span).min(1.0);
    end + (peak - end) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// AdamW over named variables. The moments live as plain f32 vectors and the update is one
/// fused pass per weight: as ten tensor ops per weight it took 7x torch's time on the small
/// preset (see docs/perf.md).
pub struct AdamW {
    pub cfg: AdamWConfig,
    /// Steps taken (bias correction uses it).
    pub step: u64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl AdamW {
    pub fn new(cfg: AdamWConfig, vars: &[(String, Var)]) -> Result<AdamW> {
        let zeros = |v: &Var| vec![0f32; v.as_tensor().elem_count()];
        Ok(AdamW {
            cfg,
            step: 0,
            m: vars.iter().map(|(_, v)| zeros(v)).collect(),
            v: vars.iter().map(|(_, v)| zeros(v)).collect(),
        })
    }

    /// One update with these gradients (a variable without one is left alone) at `lr`.
    pub fn update(
        &mut self,
        vars: &[(String, Var)],
        grads: &GradStore,
        scale: f64,
        lr: f64,
    ) -> Result<()> {
        self.step += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        let k = crate::cpu::ops::AdamWStep {
            beta1: c.beta1 as f32,
            beta2: c.beta2 as f32,
            eps: c.eps as f32,
            decay: (1.0 - lr * c.weight_decay) as f32,
            lr: lr as f32,
            grad_scale: scale as f32,
            c1: 1.0 / bc1 as f32,
            c2: 1.0 / bc2 as f32,
        };
        for (i, (_, var)) in vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = g
                .flatten_all()?
                .to_dtype(candle_core::DType::F32)?
                .to_vec1::<f32>()?;
            let w = var.as_tensor();
            let mut wv = w.flatten_all()?.to_vec1::<f32>()?;
            if g.len() != wv.len() || self.m[i].len() != wv.len() {
                return Err(crate::Error::Input(format!(
                    "AdamW: variable {i} has {} values, its gradient {} and its moments {}",
                    wv.len(),
                    g.len(),
                    self.m[i].len()
                )));
            }
            crate::cpu::ops::adamw_slice(&k, &g, &mut self.m[i], &mut self.v[i], &mut wv);
            var.set(&Tensor::from_vec(wv, w.dims(), w.device())?)?;
        }
        Ok(())
    }

    /// The moments as named tensors (`m.<name>`, `v.<name>`), for a checkpoint.
    pub fn state(&self, vars: &[(String, Var)]) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, (k, var)) in vars.iter().enumerate() {
            let t = var.as_tensor();
            for (name, data) in [("m", &self.m[i]), ("v", &self.v[i])] {
                let tensor = Tensor::from_vec(data.clone(), t.dims(), t.device())?;
                out.insert(format!("{name}.{k}"), tensor);
            }
        }
        Ok(out)
    }

    /// Restores moments saved by [`state`](Self::state).
    pub fn restore(
        &mut self,
        vars: &[(String, Var)],
        state: &HashMap<String, Tensor>,
        step: u64,
        path: &Path,
    ) -> Result<()> {
        for (i, (k, var)) in vars.iter().enumerate() {
            for (which, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{which}.{k}");
                let t = state.get(&key).ok_or_else(|| {
                    Error::Input(format!(
                        "{}: optimizer state has no `{key}`",
                        path.display()
                    ))
                })?;
                if t.dims() != var.as_tensor().dims() {
                    return Err(Error::Input(format!(
                        "{}: `{key}` has shape {:?}, the weight {:?}",
                        path.display(),
                        t.dims(),
                        var.as_tensor().dims()
                    )));
                }
                *slot = t.flatten_all()?.to_vec1::<f32>()?;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// The global L2 norm of the gradients of `vars`, and the factor that brings it to `max_norm`
/// (1 when it is already within).
pub fn clip_scale(vars: &[(String, Var)], grads: &GradStore, max_norm: f64) -> Result<(f64, f64)> {
    let mut sq = 0f64;
    for (_, v) in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = sq.sqrt();
    let scale = if norm > max_norm && norm.is_finite() {
        max_norm / norm
    } else {
        1.0
    };
    Ok((norm, scale))
}

/// An exponential moving average of the weights: `ema = decay * ema + (1 - decay) * w`.
pub struct Ema {
    pub decay: f64,
    pub weights: Vec<Tensor>,
}

impl Ema {
    pub fn new(decay: f64, vars: &[(String, Var)]) -> Result<Ema> {
        Ok(Ema {
            decay,
            weights: vars
                .iter()
                .map(|(_, v)| v.as_tensor().detach().copy())
                .collect::<candle_core::Result<_>>()?,
        })
    }

    pub fn update(&mut self, vars: &[(String, Var)]) -> Result<()> {
        for (e, (_, v)) in self.weights.iter_mut().zip(vars) {
            // Detached: an op on a variable records its inputs for backprop, so each average
            // would hold the one before it and a copy of the weights, a model's worth of memory
            // per step (a 6M-parameter run reached 21 GB by step 222).
            let w = v.as_tensor().detach();
            *e = ((&*e * self.decay)? + (w * (1.0 - self.decay))?)?.detach();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ema_keeps_no_graph_of_its_history() {
        let dev = candle_core::Device::Cpu;
        let v = Var::from_tensor(&Tensor::ones(4, candle_core::DType::F32, &dev).unwrap()).unwrap();
        let vars = vec![("w".to_string(), v.clone())];
        let mut ema = Ema::new(0.5, &vars).unwrap();
        for _ in 0..3 {
            v.set(&(v.as_tensor() * 3.0).unwrap().detach()).unwrap();
            ema.update(&vars).unwrap();
        }
        // 1 -> (1+3)/2 = 2 -> (2+9)/2 = 5.5 -> (5.5+27)/2 = 16.25
        assert_eq!(ema.weights[0].to_vec1::<f32>().unwrap()[0], 16.25);
        assert!(
            !ema.weights[0].track_op(),
            "the average records ops (a leak per step)"
        );
    }
    use candle_core::Device;

    #[test]
    fn the_schedule_warms_up_then_decays_to_the_floor() {
        let lr = |s| learning_rate(s, 10, 110, 1e-3, 1e-4);
        assert!((lr(0) - 1e-4).abs() < 1e-12);
        assert!((lr(9) - 1e-3).abs() < 1e-12);
        assert!((lr(10) - 1e-3).abs() < 1e-12);
        assert!((lr(60) - 5.5e-4).abs() < 1e-9);
        assert!((lr(110) - 1e-4).abs() < 1e-12);
        assert!((lr(500) - 1e-4).abs() < 1e-12);
    }

    #[test]
    fn adamw_matches_the_closed_form_first_step_and_clipping_bounds_the_norm() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0], &dev).unwrap()).unwrap();
        let vars = vec![("w".to_string(), w.clone())];
        let loss = (w.as_tensor().sqr().unwrap().sum_all().unwrap() * 3.0).unwrap();
        let grads = loss.backward().unwrap();
        let (norm, scale) = clip_scale(&vars, &grads, 1.0).unwrap();
        // d/dw 3 w^2 = 6w = [6, -12].
        assert!((norm - (36.0f64 + 144.0).sqrt()).abs() < 1e-4);
        assert!((scale - 1.0 / norm).abs() < 1e-9);
        let mut opt = AdamW::new(
            AdamWConfig {
                weight_decay: 0.1,
                ..Default::default()
            },
            &vars,
        )
        .unwrap();
        opt.update(&vars, &grads, scale, 0.01).unwrap();
        // The first Adam step moves each weight by lr * sign(g) (bias-corrected m/sqrt(v) = ±1),
        // after the decoupled decay w * (1 - lr * wd).
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        let want = [1.0 * (1.0 - 0.001) - 0.01, -2.0 * (1.0 - 0.001) + 0.01];
        assert!(
            (got[0] - want[0]).abs() < 1e-5 && (got[1] - want[1]).abs() < 1e-5,
            "{got:?}"
        );
        // Its state restores exactly.
        let state = opt.state(&vars).unwrap();
        let mut again = AdamW::new(opt.cfg, &vars).unwrap();
        again
            .restore(&vars, &state, opt.step, Path::new("x"))
            .unwrap();
        assert_eq!(again.step, 1);
        assert_eq!(again.m[0], opt.m[0]);
    }
}
