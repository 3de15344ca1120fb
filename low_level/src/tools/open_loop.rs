//! Open-loop action error: a policy's chunks on a dataset's recorded frames against the actions
//! that were recorded there, beside the trivial baseline of holding the current state. A policy
//! that does no better than holding still has not learned where to move, whatever its loss says;
//! one whose chunk does not change with the prompt does not read the command, and one whose chunk
//! does not change when its cameras are masked does not look.

use std::collections::BTreeMap;

use rand::SeedableRng;

use crate::error::{Error, Result};
use crate::lerobot::dataset::LeRobotDataset;
use crate::{model::flow, Observation, Policy};

/// Mean absolute differences per action dim, over the first `executes` actions of each chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenLoopReport {
    pub frames: usize,
    pub executes: usize,
    /// Prompted with the frame's segment annotation (its task where it has none).
    pub annotation_err: Vec<f64>,
    /// Prompted with the episode's task name.
    pub task_err: Vec<f64>,
    /// Every action = the frame's state (dims without a state count the recorded action's size).
    pub hold_err: Vec<f64>,
    /// Between the two prompts' chunks (same noise): how much the command moves the actions.
    pub prompt_effect: Vec<f64>,
    /// Prompted with the annotation, every camera masked as missing.
    pub no_images_err: Vec<f64>,
    /// Between the annotation-prompted chunks with and without the cameras.
    pub image_effect: Vec<f64>,
}

/// Scores every `every`-th frame whose next `executes` actions lie inside its episode. The three
/// chunks of a frame (annotation, task, annotation without cameras) start from the same noise,
/// drawn from `seed`.
pub fn open_loop(
    policy: &Policy,
    ds: &LeRobotDataset,
    every: usize,
    executes: usize,
    seed: u64,
) -> Result<OpenLoopReport> {
    let cfg = &policy.model.cfg;
    if every == 0 || executes == 0 || executes > cfg.chunk_size {
        return Err(Error::Input(format!(
            "every ({every}) must be >= 1 and executes ({executes}) within 1..={}",
            cfg.chunk_size
        )));
    }
    if ds.action_dim() != cfg.action_dim || ds.state_dim() != cfg.state_dim {
        return Err(Error::Input(format!(
            "the dataset's state/action dims {}/{} are not the policy's {}/{}",
            ds.state_dim(),
            ds.action_dim(),
            cfg.state_dim,
            cfg.action_dim
        )));
    }
    let d = cfg.action_dim;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut sums: [Vec<f64>; 6] = std::array::from_fn(|_| vec![0f64; d]);
    let mut frames = 0;
    for i in (0..ds.len()).step_by(every) {
        if i + executes > ds.episode_of(i).to {
            continue;
        }
        let mut obs = Observation::from_frame(ds, i)?;
        let state = obs.state.clone();
        let task = ds.task(i).to_string();
        let annotation_prompt = obs.prompt.clone();
        let noise = flow::sample_noise(cfg, 1, &mut rng, policy.model.device())?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let by_annotation = policy.infer(&obs, Some(&noise))?;
        obs.prompt = task;
        let by_task = policy.infer(&obs, Some(&noise))?;
        let blind = Observation {
            images: BTreeMap::new(),
            state: state.clone(),
            prompt: annotation_prompt,
        };
        let by_blind = policy.infer(&blind, Some(&noise))?;
        for k in 0..executes {
            let recorded = ds.action(i + k);
            for j in 0..d {
                let hold = state.get(j).copied().unwrap_or(0.0);
                let (a, t) = (by_annotation.actions[k][j], by_task.actions[k][j]);
                sums[0][j] += (a - recorded[j]).abs() as f64;
                sums[1][j] += (t - recorded[j]).abs() as f64;
                sums[2][j] += (hold - recorded[j]).abs() as f64;
                sums[3][j] += (a - t).abs() as f64;
                let b = by_blind.actions[k][j];
                sums[4][j] += (b - recorded[j]).abs() as f64;
                sums[5][j] += (a - b).abs() as f64;
            }
        }
        frames += 1;
    }
    if frames == 0 {
        return Err(Error::Input(format!(
            "no frame has {executes} recorded actions after it"
        )));
    }
    let n = (frames * executes) as f64;
    let [annotation_err, task_err, hold_err, prompt_effect, no_images_err, image_effect] =
        sums.map(|v| v.into_iter().map(|s| s / n).collect());
    Ok(OpenLoopReport {
        frames,
        executes,
        annotation_err,
        task_err,
        hold_err,
        prompt_effect,
        no_images_err,
        image_effect,
    })
}
