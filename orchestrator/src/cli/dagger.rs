//! `pi0 dagger`: rounds of DAgger from a π0 checkpoint. Each round rolls the current policy out
//! under `human` on fresh layouts (β-mixed with the expert, β decaying over rounds), records
//! every visited step with the expert's chunk as a relabelled LeRobot dataset, fine-tunes on the
//! demonstrations plus every round's data so far, and evaluates the result on held-out seeds.
//!
//! Every phase resumes: a round's rollout is redone only if its dataset was not finished, its
//! training continues from its last save (bit-exactly, as `pi0 train --resume`), its evaluation
//! is skipped once written. Run the same command again to go on, or with a larger `--rounds`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use low_level::lerobot::dataset::DatasetWriter;
use low_level::train::{Run, TrainConfig, Trainable, TrainingRun};
use orchestrator::charts::RoundFigures;
use orchestrator::dagger::{self, Rollout, RolloutConfig};
use orchestrator::episode::Condition;
use orchestrator::eval::{self, EvalSpec};
use orchestrator::models::Models;
use orchestrator::policies::{LowLevel, PolicySpec};
use serde::{Deserialize, Serialize};

/// Ticks a rollout's command runs before the oracle is asked again (the expert's own picks and
/// places take 150-400).
const COMMAND_TICKS: u64 = 400;

#[derive(Debug, Args)]
pub struct DaggerArgs {
    /// The π0 checkpoint folder the first round starts from.
    #[arg(long)]
    policy: PathBuf,
    /// The demonstrations (comma-separated LeRobot datasets) every fine-tune also trains on.
    #[arg(long, value_delimiter = ',', required = true)]
    demos: Vec<PathBuf>,
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "bussing,table_setting,grocery_bagging"
    )]
    tasks: Vec<String>,
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Rollout episodes per task and round.
    #[arg(long, default_value_t = 4)]
    episodes: usize,
    /// β of the first round: the probability that a chunk is the expert's.
    #[arg(long, default_value_t = 0.5)]
    beta: f64,
    /// β is multiplied by this each round.
    #[arg(long, default_value_t = 0.5)]
    beta_decay: f64,
    /// Layout seed of the rollouts (round r, task t, episode i: seed + 1000 r + 100 t + i).
    /// Keep it away from the demonstrations' and the evaluation's seeds.
    #[arg(long, default_value_t = 5000)]
    seed: u64,
    /// Fine-tuning steps per round.
    #[arg(long, default_value_t = 300)]
    steps: u64,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0.8)]
    annotation_prob: f64,
    /// (noise, flow time) draws per observation in a step (`pi0 train --draws`).
    #[arg(long, default_value_t = 1)]
    draws: usize,
    #[arg(long)]
    bf16_products: bool,
    /// Held-out evaluation episodes per task after each round (0: none).
    #[arg(long, default_value_t = 4)]
    eval_episodes: usize,
    /// First layout seed of the held-out evaluation (the same scenes every round).
    #[arg(long, default_value_t = 1000)]
    eval_seed: u64,
    /// Control ticks per episode, rollouts and evaluation alike.
    #[arg(long, default_value_t = 1200)]
    max_steps: u64,
    /// Actions executed from each chunk before the policy is asked again.
    #[arg(long, default_value_t = 16)]
    execute: usize,
    /// Rollouts (and evaluation episodes) simulated at once (default: the CPU count).
    #[arg(long)]
    jobs: Option<usize>,
    #[arg(long)]
    out: PathBuf,
}

/// What fixes a DAgger run's results, saved in OUT on the first start; a later start must
/// agree on all of it but the number of rounds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct DaggerConfig {
    policy: PathBuf,
    demos: Vec<PathBuf>,
    tasks: Vec<String>,
    episodes: usize,
    beta: f64,
    beta_decay: f64,
    seed: u64,
    steps: u64,
    batch: usize,
    lr: f64,
    annotation_prob: f64,
    draws: usize,
    bf16_products: bool,
    eval_episodes: usize,
    eval_seed: u64,
    max_steps: u64,
    execute: usize,
}

/// One round's figures, as `dagger.json` lists them.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RoundSummary {
    /// -1 for the starting checkpoint.
    round: i64,
    beta: f64,
    episodes: usize,
    frames_added: usize,
    expert_frames: usize,
    policy_frames: usize,
    unlabelled: usize,
    /// Share of the rollouts' commands the privileged predicate judged done.
    rollout_commands_done: f64,
    rollout_s: f64,
    train_s: f64,
    /// Last validation loss of the round's fine-tune.
    val_loss: Option<f64>,
    eval_s: f64,
    /// Per task, held-out under `human`.
    eval: Vec<TaskEval>,
}

/// A task's held-out means under `human`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TaskEval {
    task: String,
    language_following: Option<f64>,
    progress: Option<f64>,
}

pub fn run(a: DaggerArgs) -> anyhow::Result<ExitCode> {
    let tasks = a
        .tasks
        .iter()
        .map(|t| t.parse::<sim::TaskKind>())
        .collect::<Result<Vec<_>, _>>()?;
    anyhow::ensure!(a.episodes > 0, "--episodes must be at least 1");
    anyhow::ensure!(
        (0.0..=1.0).contains(&a.beta) && (0.0..=1.0).contains(&a.beta_decay),
        "--beta and --beta-decay must be in [0, 1]"
    );
    let cfg = DaggerConfig {
        policy: a.policy.clone(),
        demos: a.demos.clone(),
        tasks: a.tasks.clone(),
        episodes: a.episodes,
        beta: a.beta,
        beta_decay: a.beta_decay,
        seed: a.seed,
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        annotation_prob: a.annotation_prob,
        draws: a.draws.max(1),
        bf16_products: a.bf16_products,
        eval_episodes: a.eval_episodes,
        eval_seed: a.eval_seed,
        max_steps: a.max_steps,
        execute: a.execute,
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    check_same_run(&a.out, &cfg)?;
    let jobs = a
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));

    let mut summaries = Vec::new();
    if cfg.eval_episodes > 0 {
        let (evals, eval_s) = evaluate(&cfg, &tasks, &cfg.policy, &a.out.join("start"), jobs)?;
        summaries.push(RoundSummary {
            round: -1,
            beta: 0.0,
            episodes: 0,
            frames_added: 0,
            expert_frames: 0,
            policy_frames: 0,
            unlabelled: 0,
            rollout_commands_done: 0.0,
            rollout_s: 0.0,
            train_s: 0.0,
            val_loss: None,
            eval_s,
            eval: evals,
        });
    }
    let mut policy = cfg.policy.clone();
    let mut data = cfg.demos.clone();
    for round in 0..a.rounds {
        let dir = a.out.join(format!("round-{round:03}"));
        let beta = dagger::beta_schedule(cfg.beta, cfg.beta_decay, round);
        println!(
            "round {round}: β = {beta:.3}, rolling out {}",
            policy.display()
        );
        let rolled = roll_out(&cfg, &tasks, &policy, round, beta, &dir, jobs)?;
        data.push(dir.join("data"));
        let (checkpoint, train_s, val_loss) = fine_tune(&cfg, &data, &policy, round, &dir)?;
        let (evals, eval_s) = if cfg.eval_episodes > 0 {
            evaluate(&cfg, &tasks, &checkpoint, &dir, jobs)?
        } else {
            (Vec::new(), 0.0)
        };
        for e in &evals {
            println!(
                "round {round}: {}: human language following {}, progress {}",
                e.task,
                pct(e.language_following),
                pct(e.progress)
            );
        }
        summaries.push(RoundSummary {
            round: round as i64,
            beta,
            episodes: rolled.episodes,
            frames_added: rolled.frames,
            expert_frames: rolled.expert_frames,
            policy_frames: rolled.policy_frames,
            unlabelled: rolled.unlabelled,
            rollout_commands_done: rolled.commands_done,
            rollout_s: rolled.wall_s,
            train_s,
            val_loss,
            eval_s,
            eval: evals,
        });
        write_summary(&a.out, &summaries)?;
        policy = checkpoint;
    }
    write_summary(&a.out, &summaries)?;
    println!("policy after {} rounds: {}", a.rounds, policy.display());
    Ok(ExitCode::SUCCESS)
}

fn check_same_run(out: &Path, cfg: &DaggerConfig) -> anyhow::Result<()> {
    let path = out.join("dagger_config.json");
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            let saved: DaggerConfig = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a DAgger run's config", path.display()))?;
            if &saved != cfg {
                let (s, c) = (serde_json::to_value(&saved)?, serde_json::to_value(cfg)?);
                let differ: Vec<String> = c
                    .as_object()
                    .into_iter()
                    .flatten()
                    .filter(|(k, v)| s.get(k.as_str()) != Some(v))
                    .map(|(k, v)| format!("{k} (was {}, now {v})", s[k.as_str()]))
                    .collect();
                anyhow::bail!(
                    "{} holds a DAgger run with other settings: {}; use another --out or the \
                     same flags",
                    out.display(),
                    differ.join(", ")
                );
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::write(&path, serde_json::to_string_pretty(cfg)?)
                .with_context(|| format!("writing {}", path.display()))
        }
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// What a round's rollouts added, as saved in `rollout.json` once its dataset is finished.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct RolloutSummary {
    episodes: usize,
    frames: usize,
    expert_frames: usize,
    policy_frames: usize,
    unlabelled: usize,
    /// Rollouts ended early because the command's object left the arm's reach.
    #[serde(default)]
    out_of_reach: usize,
    commands_done: f64,
    wall_s: f64,
    policy_s: f64,
    seeds: Vec<(String, u64)>,
}

fn roll_out(
    cfg: &DaggerConfig,
    tasks: &[sim::TaskKind],
    policy: &Path,
    round: usize,
    beta: f64,
    dir: &Path,
    jobs: usize,
) -> anyhow::Result<RolloutSummary> {
    let marker = dir.join("rollout.json");
    if let Ok(text) = std::fs::read_to_string(&marker) {
        println!(
            "round {round}: rollouts already written ({})",
            marker.display()
        );
        return Ok(serde_json::from_str(&text)?);
    }
    let data = dir.join("data");
    if data.exists() {
        // An interrupted rollout: its dataset was never finished.
        std::fs::remove_dir_all(&data).with_context(|| format!("removing {}", data.display()))?;
    }
    let models = Models::new();
    let spec: PolicySpec = format!("pi0:{}", policy.display())
        .parse()
        .map_err(|e: String| anyhow::anyhow!(e))?;
    let loaded = models.policy(policy)?;
    let (horizon, size) = (
        loaded.model.cfg.chunk_size,
        loaded.model.cfg.image_size as u32,
    );
    // The rollouts observe through the policy's cameras; the relabelled data keeps them.
    let cameras = orchestrator::policies::scene_cameras(Some(loaded.model.cfg.cameras.clone()));
    drop(loaded);
    let mut work = Vec::new();
    for (t, &task) in tasks.iter().enumerate() {
        for i in 0..cfg.episodes {
            let seed = cfg.seed + 1000 * round as u64 + 100 * t as u64 + i as u64;
            work.push(RolloutConfig {
                task,
                seed,
                beta,
                max_steps: cfg.max_steps,
                n_exec: cfg.execute,
                horizon,
                command_ticks: COMMAND_TICKS,
            });
        }
    }
    let started = Instant::now();
    let bar = indicatif::ProgressBar::new(work.len() as u64);
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<anyhow::Result<Rollout>>>> =
        Mutex::new((0..work.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..jobs.clamp(1, work.len()) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(w) = work.get(i) else { break };
                let r = match spec.low_level(&models, w.seed) {
                    Ok(LowLevel::Learned(mut p)) => dagger::rollout(&mut p, w),
                    Ok(LowLevel::Privileged(_)) => Err(anyhow::anyhow!("not a π0 policy")),
                    Err(e) => Err(e),
                };
                results.lock().unwrap_or_else(|p| p.into_inner())[i] = Some(r);
                bar.inc(1);
            });
        }
    });
    bar.finish_and_clear();
    let mut writer = DatasetWriter::create(
        &data,
        orchestrator::recording::dataset_spec(size, horizon, &cameras),
    )?;
    let mut sum = RolloutSummary::default();
    let (mut commands, mut done) = (0, 0);
    for (w, r) in work
        .iter()
        .zip(results.into_inner().unwrap_or_else(|p| p.into_inner()))
    {
        let r = r
            .expect("every rollout ran")
            .with_context(|| format!("rollout of {} seed {}", w.task.name(), w.seed))?;
        sum.frames += r.frames.len();
        sum.expert_frames += r.expert_frames;
        sum.policy_frames += r.policy_frames;
        sum.unlabelled += r.unlabelled;
        sum.out_of_reach += usize::from(r.out_of_reach);
        sum.policy_s += r.policy_s;
        commands += r.commands;
        done += r.commands_done;
        sum.seeds.push((w.task.name().to_string(), w.seed));
        if r.frames.is_empty() {
            continue;
        }
        for f in r.frames {
            writer.add_frame(f)?;
        }
        writer.save_episode(w.task.prompt())?;
        sum.episodes += 1;
    }
    writer.finish()?;
    sum.commands_done = done as f64 / commands.max(1) as f64;
    sum.wall_s = started.elapsed().as_secs_f64();
    println!(
        "round {round}: {} episodes, {} frames ({} expert, {} policy, {} unlabelled; {} ended with \
         the object out of reach), {:.0}% of commands done, {:.0} s ({:.0} s of π0 inference)",
        sum.episodes,
        sum.frames,
        sum.expert_frames,
        sum.policy_frames,
        sum.unlabelled,
        sum.out_of_reach,
        100.0 * sum.commands_done,
        sum.wall_s,
        sum.policy_s
    );
    std::fs::write(&marker, serde_json::to_string_pretty(&sum)?)
        .with_context(|| format!("writing {}", marker.display()))?;
    Ok(sum)
}

/// Fine-tunes `policy` on `data` in DIR/train (resuming a started one); returns the EMA
/// checkpoint, the wall time of this call's steps and the last validation loss.
fn fine_tune(
    cfg: &DaggerConfig,
    data: &[PathBuf],
    policy: &Path,
    round: usize,
    dir: &Path,
) -> anyhow::Result<(PathBuf, f64, Option<f64>)> {
    let out = dir.join("train");
    let mut run = if out.join("latest/train_state.json").exists() {
        Run::resume(&out)?
    } else {
        let train = TrainConfig {
            steps: cfg.steps,
            batch: cfg.batch,
            peak_lr: cfg.lr,
            end_lr: cfg.lr * 0.1,
            warmup: (cfg.steps / 10).min(50),
            save_every: 100,
            val_every: cfg.steps.max(1),
            annotation_prob: cfg.annotation_prob,
            bf16_products: cfg.bf16_products,
            draws: cfg.draws,
            // The simulator's cameras never move (the shipped checkpoint's last runs).
            augment: false,
            trainable: Trainable::All,
            seed: cfg.seed + round as u64,
            val_seed: Some(cfg.seed),
            ..TrainConfig::default()
        };
        // The architecture and the delta-action mask come from the checkpoint.
        let mut model_cfg = low_level::Pi0Config::preset("small")?;
        model_cfg.delta_action_mask.clear();
        let tokenizer = policy.join("tokenizer.json");
        Run::new(
            train,
            model_cfg,
            data,
            &out,
            Some(policy),
            tokenizer.exists().then_some(tokenizer.as_path()),
        )?
    };
    let started = Instant::now();
    let total = run.progress().total_steps;
    let bar = indicatif::ProgressBar::new(total).with_position(run.progress().step);
    let mut val_loss = None;
    low_level::train::train_until(&mut run, total, |log| {
        bar.set_position(log.step);
        bar.set_message(format!("loss {:.4}", log.loss));
        if log.val_loss.is_some() {
            val_loss = log.val_loss;
        }
    })?;
    bar.finish_and_clear();
    let metrics = out.join("metrics.jsonl");
    orchestrator::charts::loss_curve(&metrics, &out.join("loss.png"))?;
    if val_loss.is_none() {
        val_loss = last_val_loss(&metrics);
    }
    let train_s = started.elapsed().as_secs_f64();
    println!(
        "round {round}: fine-tuned to step {total} in {train_s:.0} s, validation loss {}",
        val_loss.map_or("n/a".into(), |v| format!("{v:.4}"))
    );
    Ok((out.join("latest/ema"), train_s, val_loss))
}

fn last_val_loss(metrics: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(metrics).ok()?;
    text.lines()
        .rev()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find_map(|v| v["val_loss"].as_f64())
}

/// The held-out `human` evaluation of `checkpoint` in DIR/eval (skipped when written), and its
/// wall time.
fn evaluate(
    cfg: &DaggerConfig,
    tasks: &[sim::TaskKind],
    checkpoint: &Path,
    dir: &Path,
    jobs: usize,
) -> anyhow::Result<(Vec<TaskEval>, f64)> {
    let out = dir.join("eval");
    let path = out.join("results.json");
    if !path.exists() {
        let spec = EvalSpec {
            tasks: tasks.to_vec(),
            conditions: vec![Condition::Human],
            episodes: cfg.eval_episodes,
            seed: cfg.eval_seed,
            policy: format!("pi0:{}", checkpoint.display()),
            planner: orchestrator::planners::DEFAULT_PLANNER.into(),
            progress: None,
            max_steps: cfg.max_steps,
            n_exec: cfg.execute,
            jobs,
        };
        let results = eval::run(&spec, |_, _| {})?;
        eval::write(&results, &out)?;
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text)?;
    let cells = v["cells"].as_array().cloned().unwrap_or_default();
    let evals = cells
        .iter()
        .map(|c| TaskEval {
            task: c["task"].as_str().unwrap_or("").to_string(),
            language_following: c["language_following"]["mean"].as_f64(),
            progress: c["progress"]["mean"].as_f64(),
        })
        .collect();
    Ok((evals, v["wall_s"].as_f64().unwrap_or(0.0)))
}

fn pct(x: Option<f64>) -> String {
    x.map_or("n/a".into(), |x| format!("{:.0}%", 100.0 * x))
}

/// `dagger.json` and a markdown table of the rounds, and the curve across them.
fn write_summary(out: &Path, rounds: &[RoundSummary]) -> anyhow::Result<()> {
    let json = out.join("dagger.json");
    std::fs::write(&json, serde_json::to_string_pretty(rounds)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let tasks: Vec<String> = rounds
        .iter()
        .flat_map(|r| r.eval.iter().map(|e| e.task.clone()))
        .fold(Vec::new(), |mut v, t| {
            if !v.contains(&t) {
                v.push(t);
            }
            v
        });
    let mut md = String::from("| round | β | frames added (expert / policy) | rollout commands done | rollout s | train s | val loss |");
    for t in &tasks {
        md += &format!(" {t} LF / progress |");
    }
    md += "\n|---|---|---|---|---|---|---|";
    md += &"---|".repeat(tasks.len());
    md += "\n";
    for r in rounds {
        let name = if r.round < 0 {
            "start".to_string()
        } else {
            r.round.to_string()
        };
        md += &format!(
            "| {name} | {} | {} ({} / {}) | {} | {:.0} | {:.0} | {} |",
            if r.round < 0 {
                "".into()
            } else {
                format!("{:.3}", r.beta)
            },
            r.frames_added,
            r.expert_frames,
            r.policy_frames,
            if r.round < 0 {
                "".into()
            } else {
                pct(Some(r.rollout_commands_done))
            },
            r.rollout_s,
            r.train_s,
            r.val_loss.map_or("".into(), |v| format!("{v:.4}"))
        );
        for t in &tasks {
            let e = r.eval.iter().find(|e| &e.task == t);
            md += &format!(
                " {} / {} |",
                pct(e.and_then(|e| e.language_following)),
                pct(e.and_then(|e| e.progress))
            );
        }
        md += "\n";
    }
    let path = out.join("dagger.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    let curve: Vec<RoundFigures> = rounds
        .iter()
        .map(|r| RoundFigures {
            round: r.round,
            language_following: r
                .eval
                .iter()
                .map(|e| (e.task.clone(), e.language_following))
                .collect(),
        })
        .collect();
    if curve.iter().any(|r| !r.language_following.is_empty()) {
        orchestrator::charts::rounds_curve(&curve, &out.join("dagger.png"))?;
    }
    Ok(())
}
