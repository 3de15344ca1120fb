//! Policy latency benchmark: one action chunk split as in the π0 paper's table (image
//! encoders, prefix forward, the suffix steps), peak memory, and the matmul FLOPs per chunk
//! next to this CPU's measured matmul throughput.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};

use crate::error::Result;
use crate::model::config::{Pi0Config, WeightDtype};
use crate::model::nn::Mode;
use crate::model::weights::RandomSource;
use crate::model::{ModelInputs, Pi0Model};

#[derive(Debug, Clone)]
pub struct PolicyBench {
    pub name: String,
    pub dtype: WeightDtype,
    pub params: usize,
    pub weight_bytes: usize,
    pub iters: usize,
    /// Medians over `iters` chunks, in milliseconds.
    pub image_encoders_ms: f64,
    pub prefix_ms: f64,
    pub suffix_ms: f64,
    pub total_ms: f64,
    /// Peak resident set size while building and running this model, in MiB.
    pub peak_rss_mib: f64,
    pub flops_per_chunk: f64,
    pub build_s: f64,
    /// What the timed observation holds.
    pub observed: Observed,
}

/// How much of the model's input an observation fills: the sampler leaves missing cameras and
/// padded prompt slots out of the prefix, where lerobot computes every slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Observed {
    /// Valid prompt tokens, of `max_token_len` slots.
    pub prompt_tokens: usize,
    /// Cameras present, the first ones of `Pi0Config::cameras`.
    pub cameras: usize,
}

impl Observed {
    /// Every camera and every token slot: the configuration lerobot's bench times.
    pub fn full(cfg: &Pi0Config) -> Self {
        Observed {
            prompt_tokens: cfg.max_token_len,
            cameras: cfg.cameras.len(),
        }
    }

    fn check(&self, cfg: &Pi0Config) -> Result<()> {
        let bad = |what: String| Err(crate::error::Error::Input(what));
        if self.prompt_tokens == 0 || self.prompt_tokens > cfg.max_token_len {
            return bad(format!(
                "a prompt of {} tokens does not fit the model's 1..={} token slots",
                self.prompt_tokens, cfg.max_token_len
            ));
        }
        if self.cameras > cfg.cameras.len() {
            return bad(format!(
                "{} cameras present, but the model has {}",
                self.cameras,
                cfg.cameras.len()
            ));
        }
        Ok(())
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Peak RSS (VmHWM) of this process in MiB.
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Resets the peak-RSS counter so each model's peak is its own (Linux `clear_refs` 5).
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Measured f32 matmul throughput of this CPU with candle's kernels, in GFLOP/s.
pub fn matmul_gflops(n: usize) -> Result<f64> {
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), &dev)?;
    let _ = a.matmul(&b)?;
    let mut times = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        let c = a.matmul(&b)?;
        let _ = c.dims();
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (n as f64).powi(3) / median(times) / 1e9)
}

/// Matmul FLOPs of one chunk for one observation, as this sampler computes them (without the
/// cameras missing and the prompt slots padded).
pub fn flops_per_chunk(cfg: &Pi0Config, observed: Observed) -> f64 {
    let f = |x: usize| x as f64;
    let v = &cfg.vision;
    let n = f(cfg.image_tokens_per_camera());
    let (w, fv) = (f(v.hidden_size), f(v.intermediate_size));
    let p = f(v.patch_size);
    let vision_layer = 2.0 * n * (4.0 * w * w + 2.0 * w * fv) + 4.0 * n * n * w;
    let per_image = f(v.num_layers) * vision_layer
        + 2.0 * n * 3.0 * p * p * w
        + 2.0 * n * w * f(cfg.backbone.width);
    let vision = f(observed.cameras) * per_image;
    let gemma = |c: &crate::model::config::GemmaConfig, l: f64, keys: f64| {
        let (w, q, kv) = (
            f(c.width),
            f(c.num_heads * c.head_dim),
            f(c.num_kv_heads * c.head_dim),
        );
        let proj = 2.0 * l * (w * q + 2.0 * w * kv + q * w + 3.0 * w * f(c.mlp_dim));
        let att = 4.0 * f(c.num_heads) * l * keys * f(c.head_dim);
        f(c.depth) * (proj + att)
    };
    let lp = f(observed.cameras * cfg.image_tokens_per_camera() + observed.prompt_tokens.max(1));
    let ls = f(cfg.suffix_len());
    // The backbone's last layer computes its keys and values only (`gemma::Want`).
    let c = &cfg.backbone;
    let last_kv = 2.0 * lp * 2.0 * f(c.width) * f(c.num_kv_heads * c.head_dim);
    let prefix = gemma(c, lp, lp) * (f(c.depth) - 1.0) / f(c.depth) + last_kv;
    let we = f(cfg.expert.width);
    let suffix_embed = 2.0
        * (f(cfg.max_state_dim) * we
            + f(cfg.chunk_size)
                * (f(cfg.max_action_dim) * we + 3.0 * we * we + we * f(cfg.max_action_dim)));
    let step = gemma(&cfg.expert, ls, lp + ls) + suffix_embed;
    vision + prefix + f(cfg.num_steps) * step
}

/// One observation of random images and tokens holding what `observed` says: the first
/// cameras and the first token slots.
pub fn example_inputs(cfg: &Pi0Config, observed: Observed, dev: &Device) -> Result<ModelInputs> {
    let s = cfg.image_size;
    Ok(ModelInputs {
        images: (0..cfg.cameras.len())
            .map(|_| Tensor::rand(-1f32, 1.0, (1, 3, s, s), dev))
            .collect::<candle_core::Result<_>>()?,
        image_masks: (0..cfg.cameras.len())
            .map(|c| vec![c < observed.cameras])
            .collect(),
        tokens: Tensor::from_vec(
            (0..cfg.max_token_len)
                .map(|i| (i * 31 % cfg.vocab_size) as u32)
                .collect::<Vec<_>>(),
            (1, cfg.max_token_len),
            dev,
        )?,
        token_masks: vec![(0..cfg.max_token_len)
            .map(|i| i < observed.prompt_tokens)
            .collect()],
        state: Tensor::randn(0f32, 1.0, (1, cfg.max_state_dim), dev)?,
    })
}

/// Builds `cfg` with random weights in `dtype` and times `iters` chunks (after one warm-up) of
/// an observation holding what `observed` says.
pub fn policy(
    name: &str,
    cfg: &Pi0Config,
    dtype: WeightDtype,
    iters: usize,
    observed: Observed,
) -> Result<PolicyBench> {
    observed.check(cfg)?;
    let dev = crate::device::default();
    reset_peak_rss();
    let t = Instant::now();
    let mut model = Pi0Model::new(cfg, &mut RandomSource::new(0, dtype, &dev))?;
    // Counted before packing: the weights it lays out as tiles would be rebuilt to be listed.
    let params = model.params()?;
    let weight_bytes = params
        .iter()
        .map(|(_, t)| t.elem_count() * t.dtype().size_in_bytes())
        .sum();
    let n_params = params.iter().map(|(_, t)| t.elem_count()).sum();
    drop(params);
    crate::exec::prepare(&mut model)?;
    let build_s = t.elapsed().as_secs_f64();
    let inputs = example_inputs(cfg, observed, &dev)?;
    let noise = Tensor::randn(0f32, 1.0, (1, cfg.chunk_size, cfg.max_action_dim), &dev)?;
    let (mut enc, mut pre, mut suf, mut tot) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..iters + 1 {
        let t0 = Instant::now();
        let prefix = model.embed_prefix_attended(&inputs)?;
        crate::device::synchronize(&dev)?;
        let t1 = Instant::now();
        let cache = model.prefill(&prefix, Mode::Infer)?;
        crate::device::synchronize(&dev)?;
        let t2 = Instant::now();
        let ctx = model.step_context(&prefix.flags.pad)?;
        let dt = -1.0 / cfg.num_steps as f64;
        let mut x = noise.clone();
        for step in 0..cfg.num_steps {
            let tt = (1.0 + step as f64 * dt) as f32;
            let (v, _, _) =
                model.denoise_step(&inputs.state, &ctx, &cache, &x, &[tt], Mode::Infer)?;
            x = (x + (v * dt)?)?;
        }
        let _ = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let t3 = Instant::now();
        if i > 0 {
            enc.push((t1 - t0).as_secs_f64() * 1e3);
            pre.push((t2 - t1).as_secs_f64() * 1e3);
            suf.push((t3 - t2).as_secs_f64() * 1e3);
            tot.push((t3 - t0).as_secs_f64() * 1e3);
        }
        tracing::info!(
            "{name} {dtype:?} chunk {i}: {:.0} ms",
            (t3 - t0).as_secs_f64() * 1e3
        );
    }
    Ok(PolicyBench {
        name: name.to_string(),
        dtype,
        params: n_params,
        weight_bytes,
        iters,
        image_encoders_ms: median(enc),
        prefix_ms: median(pre),
        suffix_ms: median(suf),
        total_ms: median(tot),
        peak_rss_mib: peak_rss_mib(),
        flops_per_chunk: flops_per_chunk(cfg, observed),
        build_s,
        observed,
    })
}

/// The table `pi0 bench policy` and `cargo bench` print.
pub fn format_table(rows: &[PolicyBench], matmul_gflops: f64) -> String {
    let mut s = format!(
        "{:<8} {:<5} {:>4} {:>6} {:>8} {:>10} {:>10} {:>12} {:>10} {:>9} {:>9} {:>9}\n",
        "preset",
        "dtype",
        "cams",
        "tokens",
        "params",
        "images ms",
        "prefix ms",
        "suffix ms",
        "total ms",
        "peak MiB",
        "GFLOP",
        "GFLOP/s"
    );
    for r in rows {
        s.push_str(&format!(
            "{:<8} {:<5} {:>4} {:>6} {:>7.1}M {:>10.1} {:>10.1} {:>12.1} {:>10.1} {:>9.0} {:>9.1} {:>9.1}\n",
            r.name,
            format!("{:?}", r.dtype).to_lowercase(),
            r.observed.cameras,
            r.observed.prompt_tokens,
            r.params as f64 / 1e6,
            r.image_encoders_ms,
            r.prefix_ms,
            r.suffix_ms,
            r.total_ms,
            r.peak_rss_mib,
            r.flops_per_chunk / 1e9,
            r.flops_per_chunk / 1e9 / (r.total_ms / 1e3),
        ));
    }
    s.push_str(&format!(
        "measured f32 matmul throughput (2048³, candle): {matmul_gflops:.1} GFLOP/s\n"
    ));
    s
}

/// One training step's times: the flow-matching forward, the backward, the AdamW update.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainBench {
    pub preset: String,
    pub batch: usize,
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
    pub step_ms: f64,
    pub samples_per_s: f64,
    /// Matmul FLOPs of one draw's step (forward + 2x for the backward) over the step's time:
    /// with several draws the extra suffix passes are not counted.
    pub gflops: f64,
    /// Whether the linear layers' and attention's products ran in bf16 (`amx_train`).
    pub bf16_products: bool,
    /// (noise, time) draws per observation, sharing one prefix pass (`flow::loss_draws`).
    pub draws: usize,
    /// Observations x draws per second: the loss terms a second of training gives.
    pub draws_per_s: f64,
}

/// Times `iters` training steps (after one warm-up) of `cfg` with random weights on a random
/// batch of `batch`: the same work as `pi0 train`'s step without the data loading. With
/// `bf16_products`, the linear layers and attention multiply in bf16 on AMX where the CPU has
/// it, as `pi0 train --bf16-products` does.
pub fn train_step(
    name: &str,
    cfg: &Pi0Config,
    batch: usize,
    iters: usize,
    bf16_products: bool,
    draws: usize,
) -> Result<TrainBench> {
    use crate::train::optim::{AdamW, AdamWConfig};
    let dev = crate::device::default();
    let base = Pi0Model::new(cfg, &mut RandomSource::new(0, WeightDtype::F32, &dev))?;
    let (mut model, vars) = base.to_trainable()?;
    let bf16_products = bf16_products && crate::cpu::amx::available();
    model.set_bf16_products(bf16_products);
    let mut opt = AdamW::new(AdamWConfig::default(), &vars)?;
    let one = example_inputs(cfg, Observed::full(cfg), &dev)?;
    let cat = |t: &Tensor| Tensor::cat(&vec![t.clone(); batch], 0);
    let inputs = ModelInputs {
        images: one
            .images
            .iter()
            .map(cat)
            .collect::<candle_core::Result<_>>()?,
        image_masks: vec![vec![true; batch]; cfg.cameras.len()],
        tokens: cat(&one.tokens)?,
        token_masks: vec![one.token_masks[0].clone(); batch],
        state: cat(&one.state)?,
    };
    let shape = (batch, cfg.chunk_size, cfg.max_action_dim);
    let actions = Tensor::randn(0f32, 1.0, shape, &dev)?;
    let noise = Tensor::randn(0f32, 1.0, shape, &dev)?;
    let t: Vec<f32> = (0..batch)
        .map(|i| 0.1 + 0.8 * i as f32 / batch as f32)
        .collect();
    let draws = draws.max(1);
    let multi: Vec<crate::model::flow::Draw> = (0..draws)
        .map(|d| {
            Ok(crate::model::flow::Draw {
                noise: Tensor::randn(0f32, 1.0, shape, &dev)?,
                t: t.iter()
                    .map(|x| (x + 0.37 * d as f32).fract().max(0.001))
                    .collect(),
            })
        })
        .collect::<Result<_>>()?;
    let (mut fwd, mut bwd, mut upd) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..=iters {
        let t0 = Instant::now();
        let mode = crate::model::nn::Mode::Train;
        let loss = if draws == 1 {
            let out = crate::model::flow::loss(&model, &inputs, &actions, &noise, &t, mode)?;
            crate::model::flow::mean_over_dims(&out.per_element, cfg.action_dim)?
        } else {
            let per = crate::model::flow::loss_draws(&model, &inputs, &actions, &multi, mode)?
                .iter()
                .map(|p| crate::model::flow::mean_over_dims(p, cfg.action_dim))
                .collect::<Result<Vec<_>>>()?;
            Tensor::stack(&per, 0)?.mean_all()?
        };
        let _ = loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        crate::device::synchronize(&dev)?;
        let t2 = Instant::now();
        opt.update(&vars, &grads, 1.0, 1e-4)?;
        crate::device::synchronize(&dev)?;
        let t3 = Instant::now();
        if i > 0 {
            fwd.push((t1 - t0).as_secs_f64());
            bwd.push((t2 - t1).as_secs_f64());
            upd.push((t3 - t2).as_secs_f64());
        }
    }
    let (f, b, u) = (median(fwd), median(bwd), median(upd));
    let step = f + b + u;
    let mut one_step = cfg.clone();
    one_step.num_steps = 1;
    let flops = 3.0 * batch as f64 * flops_per_chunk(&one_step, Observed::full(&one_step));
    Ok(TrainBench {
        preset: name.to_string(),
        batch,
        forward_ms: f * 1e3,
        backward_ms: b * 1e3,
        optimizer_ms: u * 1e3,
        step_ms: step * 1e3,
        samples_per_s: batch as f64 / step,
        gflops: flops / step / 1e9,
        bf16_products,
        draws,
        draws_per_s: (batch * draws) as f64 / step,
    })
}
