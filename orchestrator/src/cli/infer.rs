//! `pi0 infer`: one action chunk from a checkpoint (ours or a lerobot `PI0Policy` folder) for
//! one recorded frame or an observation kept as files, from a fixed noise when one is given.
//! The noise is an `.npy` of shape `[chunk_size, max_action_dim]` (a leading 1 allowed), in the
//! model's normalised action space: the array lerobot's `predict_action_chunk(batch, noise=...)`
//! takes, so the same frame and noise can be run through both and compared number for number.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use clap::Args;
use low_level::lerobot::dataset::LeRobotDataset;
use low_level::model::flow;
use rand::SeedableRng;

#[derive(Debug, Args)]
pub struct InferArgs {
    /// The π0 checkpoint folder (this project's, or a lerobot `PI0Policy` folder).
    #[arg(long, default_value = "checkpoints/pi0")]
    checkpoint: PathBuf,
    /// The LeRobot dataset holding the frame.
    #[arg(
        long,
        required_unless_present = "observation",
        conflicts_with = "observation"
    )]
    data: Option<PathBuf>,
    /// The frame's global index in the dataset.
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// An observation kept as files instead of a dataset frame: `<camera>.png` per camera
    /// and `observation.json` (`{"state": [...], "prompt": "..."}`), as
    /// `tools/check_lerobot_export.py` reads it.
    #[arg(long)]
    observation: Option<PathBuf>,
    /// The command; by default the frame's segment annotation (its task where it has none).
    #[arg(long)]
    prompt: Option<String>,
    /// A fixed noise (`.npy`, float32 or float64); without it one is drawn from `--seed`.
    #[arg(long)]
    noise: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the noise used to this `.npy`, to run the same chunk elsewhere.
    #[arg(long)]
    write_noise: Option<PathBuf>,
    /// Write the chunk (`[chunk_size, action_dim]` float32, the robot's units) to this `.npy`;
    /// it is printed as JSON either way.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The noise from its file, checked against the model's shape.
fn read_noise(path: &std::path::Path, h: usize, d: usize) -> anyhow::Result<Vec<f32>> {
    let t = Tensor::read_npy(path).with_context(|| format!("reading {}", path.display()))?;
    let dims = t.dims().to_vec();
    let ok = matches!(dims.as_slice(), [a, b] if (*a, *b) == (h, d))
        || matches!(dims.as_slice(), [1, a, b] if (*a, *b) == (h, d));
    if !ok {
        anyhow::bail!(
            "{}: noise of shape {dims:?}; this checkpoint takes [{h}, {d}] (chunk_size x max_action_dim)",
            path.display()
        );
    }
    if !matches!(
        t.dtype(),
        DType::F32 | DType::F64 | DType::F16 | DType::BF16
    ) {
        anyhow::bail!(
            "{}: noise of dtype {:?}; save it as float32",
            path.display(),
            t.dtype()
        );
    }
    let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        anyhow::bail!(
            "{}: noise value {i} is {} (not finite)",
            path.display(),
            v[i]
        );
    }
    Ok(v)
}

pub fn run(a: InferArgs) -> anyhow::Result<ExitCode> {
    let policy = low_level::Policy::load(&a.checkpoint, &low_level::device::default())
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let (mut obs, source) = match (&a.data, &a.observation) {
        (Some(data), _) => {
            let ds = LeRobotDataset::open(data)
                .map_err(|e| anyhow::anyhow!("{}: {e}", data.display()))?;
            let obs = low_level::Observation::from_frame(&ds, a.frame)
                .with_context(|| data.display().to_string())?;
            (obs, format!("frame {} of {}", a.frame, data.display()))
        }
        (None, Some(dir)) => {
            let obs = low_level::Observation::from_folder(dir, &policy.model.cfg.cameras)?;
            (obs, dir.display().to_string())
        }
        (None, None) => anyhow::bail!("give --data (with --frame) or --observation"),
    };
    if let Some(p) = &a.prompt {
        obs.prompt = p.clone();
    }
    let cfg = &policy.model.cfg;
    let (h, d) = (cfg.chunk_size, cfg.max_action_dim);
    let (noise, noise_from) = match &a.noise {
        Some(p) => (read_noise(p, h, d)?, p.display().to_string()),
        None => {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
            let n = flow::sample_noise(cfg, 1, &mut rng, &Device::Cpu)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            (n, format!("seed {}", a.seed))
        }
    };
    if let Some(p) = &a.write_noise {
        Tensor::from_vec(noise.clone(), (h, d), &Device::Cpu)?
            .write_npy(p)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let chunk = policy
        .infer(&obs, Some(&noise))
        .with_context(|| source.clone())?;
    if let Some(p) = &a.out {
        let rows = chunk.actions.len();
        let flat: Vec<f32> = chunk.actions.iter().flatten().copied().collect();
        let cols = flat.len() / rows.max(1);
        Tensor::from_vec(flat, (rows, cols), &Device::Cpu)?
            .write_npy(p)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let report = serde_json::json!({
        "checkpoint": a.checkpoint,
        "observation": source,
        "prompt": obs.prompt,
        "noise": noise_from,
        "actions": chunk.actions,
    });
    println!("{}", serde_json::to_string(&report)?);
    Ok(ExitCode::SUCCESS)
}
