//! Language-following evaluations, as the paper's experiment: every (task, condition) pair over
//! the same seeded layouts, the task progress (mean score) and the language-following accuracy
//! (commands whose outcome matched their object and destination / commands with a predicate) per
//! episode, then means with 95% intervals over episodes. Automated runs: under `human` the oracle
//! plays the expert human; under `hl` the planner decides, and by default a VLM judges from the
//! cameras when a command is finished (`progress`), its verdicts counted against the predicates.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;
use sim::TaskKind;

use crate::episode::{self, Condition, EndReason, EpisodeConfig, EpisodeReport};
use crate::models::Models;
use crate::planners::{PlannerSpec, ProgressSpec};
use crate::policies::PolicySpec;
use crate::segment::SegmentCounts;

#[derive(Debug, Clone, Serialize)]
pub struct EvalSpec {
    pub tasks: Vec<TaskKind>,
    pub conditions: Vec<Condition>,
    /// Episodes per (task, condition); episode i uses layout seed `seed + i` under every
    /// condition, so conditions are compared on the same scenes.
    pub episodes: usize,
    pub seed: u64,
    pub policy: String,
    /// The `hl` condition's planner spec (`crate::planners`).
    pub planner: String,
    /// The progress judge (`crate::planners::ProgressSpec`) for every condition; `None`: each
    /// condition's default (`ProgressSpec::default_for`).
    pub progress: Option<String>,
    pub max_steps: u64,
    /// Actions executed from each chunk before the policy is asked again.
    pub n_exec: usize,
    /// Episodes simulated at once.
    pub jobs: usize,
}

/// One episode of the evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub task: String,
    pub condition: Condition,
    pub seed: u64,
    pub score: Option<f64>,
    pub language_following: Option<f64>,
    pub commands: usize,
    /// Who gave its first command.
    #[serde(skip)]
    pub source: Option<String>,
    /// What its commanded segments did (of a failed episode, those before the failure).
    pub segments: SegmentCounts,
    pub end: Option<EndReason>,
    pub ticks: u64,
    pub wall_s: f64,
    pub error: Option<String>,
    pub progress: episode::ProgressCounts,
    /// The cameras at the episode's last kept frame (for the failures' contact sheet), and the
    /// command then in force.
    #[serde(skip)]
    pub last_frame: Option<LastFrame>,
}

/// What an episode looked like at its end.
#[derive(Debug, Clone)]
pub struct LastFrame {
    pub tick: u64,
    pub obs: sim::Observation,
    pub command: Option<String>,
}

/// Keeps an episode's latest frame, one every [`LAST_FRAME_EVERY`] ticks.
#[derive(Default)]
struct KeepLast {
    frame: Option<LastFrame>,
    command: Option<String>,
}

/// Ticks between the frames an evaluation keeps of each episode (one second).
const LAST_FRAME_EVERY: u64 = 20;

/// [`KeepLast`] lent to an episode.
struct Keeping<'a>(&'a mut KeepLast);

impl episode::EpisodeObserver for Keeping<'_> {
    fn event(&mut self, ev: &episode::Event) {
        if let episode::Event::Command { text, .. } = ev {
            self.0.command = Some(text.clone());
        }
    }
    fn frame_every(&self) -> u64 {
        LAST_FRAME_EVERY
    }
    fn frame(&mut self, tick: u64, obs: &sim::Observation) {
        self.0.frame = Some(LastFrame {
            tick,
            obs: obs.clone(),
            command: self.0.command.clone(),
        });
    }
}

/// A mean over episodes with its 95% interval (Student t; clipped to [0, 1]).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Stat {
    pub n: usize,
    pub mean: f64,
    pub std: f64,
    pub ci95: [f64; 2],
}

impl Stat {
    pub fn of(xs: &[f64]) -> Option<Stat> {
        let n = xs.len();
        if n == 0 {
            return None;
        }
        let mean = xs.iter().sum::<f64>() / n as f64;
        let std = if n > 1 {
            (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        let half = if n > 1 {
            t975(n - 1) * std / (n as f64).sqrt()
        } else {
            0.0
        };
        Some(Stat {
            n,
            mean,
            std,
            ci95: [(mean - half).max(0.0), (mean + half).min(1.0)],
        })
    }
}

/// The 97.5% quantile of Student's t with `df` degrees of freedom.
fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        1..=30 => T[df - 1],
        31..=60 => 2.000,
        61..=120 => 1.980,
        _ => 1.960,
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub task: String,
    pub condition: Condition,
    pub episodes: usize,
    pub failed: usize,
    pub completed: usize,
    /// Task progress: the episode's final score.
    pub progress: Option<Stat>,
    /// `None` under `flat`, which issues no step commands to judge.
    pub language_following: Option<Stat>,
    /// What the commanded segments of every episode did, summed.
    pub segments: SegmentCounts,
    /// Who judged commands finished, and how often the predicates disagreed, summed.
    pub judged: episode::ProgressCounts,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalResults {
    pub spec: EvalSpec,
    /// Who gave the `human` and `hl` commands, as recorded in the episodes.
    pub sources: Vec<(Condition, String)>,
    pub cells: Vec<Cell>,
    pub episodes: Vec<EpisodeResult>,
    pub wall_s: f64,
}

/// Runs every episode of the spec, `jobs` at a time; `tick` is called after each episode with
/// (episodes done, total).
pub fn run(spec: &EvalSpec, tick: impl Fn(usize, usize) + Sync) -> anyhow::Result<EvalResults> {
    let policy: PolicySpec = spec
        .policy
        .parse()
        .map_err(|e| anyhow::anyhow!("--policy: {e}"))?;
    let planner: PlannerSpec = if spec.conditions.contains(&Condition::Hl) {
        spec.planner
            .parse()
            .map_err(|e| anyhow::anyhow!("--planner: {e}"))?
    } else {
        PlannerSpec::Oracle
    };
    // Every episode shares the checkpoints loaded here. Built once before any episode, so a
    // policy or planner that cannot load fails the command up front rather than after hours of
    // episodes whose results would then be lost.
    let models = Models::new();
    drop(policy.low_level(&models, 0)?);
    let sources = spec
        .conditions
        .iter()
        .map(|&c| Ok((c, c.source(None, &planner, &models)?.name().to_string())))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let given: Option<ProgressSpec> = spec
        .progress
        .as_deref()
        .map(|p| p.parse().map_err(|e| anyhow::anyhow!("--progress: {e}")))
        .transpose()?;
    let judges: Vec<(Condition, episode::Progress)> = spec
        .conditions
        .iter()
        .map(|&c| {
            let p = given
                .clone()
                .unwrap_or_else(|| ProgressSpec::default_for(c, &planner));
            Ok((c, p.progress(&planner, &models)?))
        })
        .collect::<anyhow::Result<_>>()?;
    let started = Instant::now();
    let work = configs(spec);
    let total = work.len();
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<EpisodeResult>>> = Mutex::new(vec![None; total]);
    std::thread::scope(|s| {
        for _ in 0..spec.jobs.clamp(1, total.max(1)) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(cfg) = work.get(i) else {
                    break;
                };
                let judge = judges
                    .iter()
                    .find(|(c, _)| *c == cfg.condition)
                    .map(|(_, j)| j.clone())
                    .unwrap_or_default();
                let r = one(cfg.clone(), &policy, &planner, judge, &models);
                results.lock().unwrap_or_else(|p| p.into_inner())[i] = Some(r);
                tick(done.fetch_add(1, Ordering::Relaxed) + 1, total);
            });
        }
    });
    let episodes: Vec<EpisodeResult> = results
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .into_iter()
        .flatten()
        .collect();
    let cells = cells(spec, &episodes, |condition| {
        judges
            .iter()
            .find(|(c, _)| *c == condition)
            .map_or_else(String::new, |(_, j)| j.name())
    });
    Ok(EvalResults {
        spec: spec.clone(),
        sources,
        cells,
        episodes,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Each (task, condition)'s means and counts over its episodes; `judge` names the condition's
/// progress judge.
fn cells(
    spec: &EvalSpec,
    episodes: &[EpisodeResult],
    judge: impl Fn(Condition) -> String,
) -> Vec<Cell> {
    let mut cells = Vec::new();
    for &task in &spec.tasks {
        for &condition in &spec.conditions {
            let mine: Vec<&EpisodeResult> = episodes
                .iter()
                .filter(|e| e.task == task.name() && e.condition == condition)
                .collect();
            let scores: Vec<f64> = mine.iter().filter_map(|e| e.score).collect();
            let lf: Vec<f64> = mine.iter().filter_map(|e| e.language_following).collect();
            cells.push(Cell {
                task: task.name().to_string(),
                condition,
                episodes: mine.len(),
                failed: mine.iter().filter(|e| e.error.is_some()).count(),
                completed: mine
                    .iter()
                    .filter(|e| e.end == Some(EndReason::Completed))
                    .count(),
                progress: Stat::of(&scores),
                language_following: Stat::of(&lf),
                segments: mine.iter().fold(SegmentCounts::default(), |mut s, e| {
                    s.merge(&e.segments);
                    s
                }),
                judged: mine.iter().fold(
                    episode::ProgressCounts {
                        judge: judge(condition),
                        ..Default::default()
                    },
                    |mut p, e| {
                        p.checks += e.progress.checks;
                        p.early += e.progress.early;
                        p.late += e.progress.late;
                        p
                    },
                ),
            });
        }
    }
    cells
}

/// The episodes of the spec, one per (task, condition, seed), as [`run`] simulates them.
fn configs(spec: &EvalSpec) -> Vec<EpisodeConfig> {
    let mut all = Vec::new();
    for &task in &spec.tasks {
        for &condition in &spec.conditions {
            for i in 0..spec.episodes {
                let mut cfg = EpisodeConfig::new(task.name(), condition, spec.seed + i as u64);
                cfg.max_steps = spec.max_steps;
                cfg.n_exec = spec.n_exec;
                all.push(cfg);
            }
        }
    }
    all
}

/// What an evaluation reads back from a stored report.
#[derive(serde::Deserialize)]
struct StoredReport {
    score: f64,
    language_following: Option<f64>,
    commands: Vec<StoredCommand>,
    segments: SegmentCounts,
    end: EndReason,
    ticks: u64,
    wall_s: f64,
    progress: episode::ProgressCounts,
}

#[derive(serde::Deserialize)]
struct StoredCommand {
    source: String,
}

/// Runs the spec on a shared store's workers instead of here: every episode is queued, and the
/// results are read back from the store as they end. `tick` is called with (episodes done,
/// total) and the number of workers attached.
pub async fn run_queued(
    spec: &EvalSpec,
    store: &crate::store::Store,
    tick: impl Fn(usize, usize, usize),
) -> anyhow::Result<EvalResults> {
    let policy: PolicySpec = spec
        .policy
        .parse()
        .map_err(|e| anyhow::anyhow!("--policy: {e}"))?;
    let planner: Option<PlannerSpec> = spec
        .conditions
        .contains(&Condition::Hl)
        .then(|| spec.planner.parse())
        .transpose()
        .map_err(|e| anyhow::anyhow!("--planner: {e}"))?;
    let given: Option<ProgressSpec> = spec
        .progress
        .as_deref()
        .map(|p| p.parse().map_err(|e| anyhow::anyhow!("--progress: {e}")))
        .transpose()?;
    let judge = |c: Condition| {
        given.clone().unwrap_or_else(|| {
            ProgressSpec::default_for(c, planner.as_ref().unwrap_or(&PlannerSpec::Oracle))
        })
    };
    let started = Instant::now();
    let configs = configs(spec);
    let mut ids = Vec::with_capacity(configs.len());
    for cfg in &configs {
        let id = crate::server::manager::new_id();
        store
            .enqueue(
                &id,
                &crate::store::QueuedEpisode {
                    config: cfg,
                    policy: policy.to_string(),
                    planner: (cfg.condition == Condition::Hl)
                        .then(|| planner.as_ref().map(ToString::to_string))
                        .flatten(),
                    progress: Some(judge(cfg.condition).to_string()),
                    pinned_to: None,
                },
            )
            .await?;
        ids.push(id);
    }
    let total = ids.len();
    let mut results: Vec<Option<EpisodeResult>> = vec![None; total];
    let mut done = 0;
    while done < total {
        let workers = store.workers(crate::server::DEAD_AFTER_S).await?.len();
        for (i, id) in ids.iter().enumerate() {
            if results[i].is_some() {
                continue;
            }
            let row = store.episode(id).await?;
            if matches!(row.status.as_str(), "queued" | "running") {
                continue;
            }
            let report = store.report(id).await?;
            results[i] = Some(stored_result(&configs[i], &row, report)?);
            done += 1;
        }
        tick(done, total, workers);
        if done < total {
            tokio::time::sleep(std::time::Duration::from_millis(250)).await;
        }
    }
    let episodes: Vec<EpisodeResult> = results.into_iter().flatten().collect();
    let mut sources: Vec<(Condition, String)> = Vec::new();
    for &c in &spec.conditions {
        if let Some(src) = episodes
            .iter()
            .filter(|e| e.condition == c)
            .find_map(|e| e.source.clone())
        {
            sources.push((c, src));
        }
    }
    let cells = cells(spec, &episodes, |c| judge(c).to_string());
    Ok(EvalResults {
        spec: spec.clone(),
        sources,
        cells,
        episodes,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// An episode's result from its stored row and report.
fn stored_result(
    cfg: &EpisodeConfig,
    row: &crate::store::EpisodeRow,
    report: Option<serde_json::Value>,
) -> anyhow::Result<EpisodeResult> {
    let report: Option<StoredReport> = report
        .map(serde_json::from_value)
        .transpose()
        .with_context(|| format!("reading the report of episode {}", row.id))?;
    let scored = row.status == "finished";
    let error = (!scored).then(|| {
        let why = row.error.clone().unwrap_or_default();
        format!("{}: {why}", row.status)
    });
    Ok(EpisodeResult {
        task: cfg.task.clone(),
        condition: cfg.condition,
        seed: cfg.seed,
        score: report.as_ref().filter(|_| scored).map(|r| r.score),
        language_following: report
            .as_ref()
            .filter(|_| scored)
            .and_then(|r| r.language_following),
        commands: report.as_ref().map_or(0, |r| r.commands.len()),
        source: report
            .as_ref()
            .and_then(|r| r.commands.first().map(|c| c.source.clone())),
        segments: report
            .as_ref()
            .map_or_else(SegmentCounts::default, |r| r.segments.clone()),
        end: report.as_ref().map(|r| r.end.clone()),
        ticks: report.as_ref().map_or(0, |r| r.ticks),
        wall_s: report.as_ref().map_or(0.0, |r| r.wall_s),
        error,
        progress: report.map(|r| r.progress).unwrap_or_default(),
        last_frame: None,
    })
}

fn one(
    mut cfg: EpisodeConfig,
    policy: &PolicySpec,
    planner: &PlannerSpec,
    progress: episode::Progress,
    models: &Models,
) -> EpisodeResult {
    cfg.progress = progress;
    let (task, condition, seed) = (cfg.task.clone(), cfg.condition, cfg.seed);
    let stop = episode::stop_flag();
    let mut keep = KeepLast::default();
    let report: anyhow::Result<EpisodeReport> = (|| {
        let mut policy = policy.low_level(models, seed)?;
        let mut source = condition.source(None, planner, models)?;
        episode::run_observed(&cfg, &mut policy, &mut source, &stop, Keeping(&mut keep))
    })();
    let last_frame = keep.frame;
    match report {
        Ok(r) => EpisodeResult {
            task: task.clone(),
            condition,
            seed,
            score: Some(r.score),
            language_following: r.language_following,
            commands: r.commands.len(),
            source: r.commands.first().map(|c| c.source.clone()),
            segments: r.segments,
            end: Some(r.end),
            ticks: r.ticks,
            wall_s: r.wall_s,
            error: None,
            progress: r.progress,
            last_frame,
        },
        // A failed episode counts as failed, not scored; its partial report still says how far
        // it got.
        Err(e) => {
            let partial = e
                .downcast_ref::<episode::EpisodeFailed>()
                .map(|f| &f.report);
            EpisodeResult {
                task: task.clone(),
                condition,
                seed,
                score: None,
                language_following: None,
                commands: partial.map_or(0, |r| r.commands.len()),
                source: partial.and_then(|r| r.commands.first().map(|c| c.source.clone())),
                segments: partial.map_or_else(SegmentCounts::default, |r| r.segments.clone()),
                end: partial.map(|r| r.end.clone()),
                ticks: partial.map_or(0, |r| r.ticks),
                wall_s: partial.map_or(0.0, |r| r.wall_s),
                error: Some(format!("{e:#}")),
                progress: partial.map_or_else(Default::default, |r| r.progress.clone()),
                last_frame,
            }
        }
    }
}

fn pct(s: &Option<Stat>) -> String {
    match s {
        Some(s) => format!(
            "{:.0}% [{:.0}, {:.0}]",
            s.mean * 100.0,
            s.ci95[0] * 100.0,
            s.ci95[1] * 100.0
        ),
        None => "n/a".into(),
    }
}

/// The Markdown table of the results.
pub fn markdown(r: &EvalResults) -> String {
    let mut out = String::new();
    out.push_str(&format!(
        "# Language-following evaluation\n\npolicy `{}`, {} episodes per cell (layout seeds {}..{}), max {} ticks, {} actions executed per chunk, {:.0} s wall\n\n",
        r.spec.policy,
        r.spec.episodes,
        r.spec.seed,
        r.spec.seed + r.spec.episodes as u64,
        r.spec.max_steps,
        r.spec.n_exec,
        r.wall_s
    ));
    out.push_str(
        "| task | condition | task progress | language following | completed | failed |\n",
    );
    out.push_str("| --- | --- | --- | --- | --- | --- |\n");
    for c in &r.cells {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {}/{} | {} |\n",
            c.task,
            c.condition.name(),
            pct(&c.progress),
            pct(&c.language_following),
            c.completed,
            c.episodes,
            c.failed
        ));
    }
    out.push_str("\nMeans over episodes with 95% intervals (Student t). Language following: commands whose outcome matched their object and destination / commands with a predicate; `flat` issues no step commands, so it has none.\n");
    out.push_str(
        "\nWhat the commanded segments did (approached, grasped, lifted: of pick commands; placed: of place commands; dropped, timed out: of all):\n\n\
         | task | condition | segments | picks | approached | grasped any | grasped the named | lifted | dropped | placed right | placed wrong | timed out |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for c in &r.cells {
        let s = &c.segments;
        let of = |n: usize, d: usize| match d {
            0 => "n/a".to_string(),
            d => format!("{:.0}%", 100.0 * n as f64 / d as f64),
        };
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            c.task,
            c.condition.name(),
            s.segments,
            s.picks,
            of(s.approached, s.picks),
            of(s.grasped_any, s.picks),
            of(s.grasped_named, s.picks),
            of(s.lifted, s.picks),
            of(s.dropped, s.segments),
            of(s.placed_right, s.places),
            of(s.placed_wrong, s.places),
            of(s.timed_out, s.segments),
        ));
    }
    out.push_str(&format!(
        "\nApproached: the grasp point within {:.0} cm of the named object; lifted: held {:.0} cm above where the command found it; dropped: held, let go, and not done; timed out: stalled or still in force at the episode's end, not done. `flat` names no object, so it has no segments here.\n",
        crate::segment::APPROACH_M * 100.0,
        crate::segment::LIFT_M * 100.0
    ));
    out.push_str(
        "\nWho judged a command finished, and how often the task's predicates disagreed at the \
         decision points it judged (early: the judge said finished, the predicate not; late: the \
         reverse):\n\n| task | condition | judge | checks | agree | early | late |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for c in &r.cells {
        let p = &c.judged;
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            c.task,
            c.condition.name(),
            p.judge,
            p.checks,
            match p.checks {
                0 => "n/a".to_string(),
                n => format!("{:.1}%", 100.0 * (n - p.disagreements()) as f64 / n as f64),
            },
            p.early,
            p.late
        ));
    }
    out.push_str("\nCommand sources:\n");
    for (c, s) in &r.sources {
        out.push_str(&format!("- `{}`: {s}\n", c.name()));
    }
    let failures: Vec<&EpisodeResult> = r.episodes.iter().filter(|e| e.error.is_some()).collect();
    if !failures.is_empty() {
        out.push_str("\nFailed episodes:\n");
        for e in failures {
            out.push_str(&format!(
                "- {} / {} / seed {}: {}\n",
                e.task,
                e.condition.name(),
                e.seed,
                e.error.as_deref().unwrap_or("")
            ));
        }
    }
    out
}

/// Writes `results.json`, `results.md` and `results.png` into `out`.
pub fn write(r: &EvalResults, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let json = out.join("results.json");
    std::fs::write(&json, serde_json::to_string_pretty(r)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let md = out.join("results.md");
    std::fs::write(&md, markdown(r)).with_context(|| format!("writing {}", md.display()))?;
    let png = out.join("results.png");
    crate::charts::eval_bars(r, &png)?;
    let mut written = vec![json, md, png];
    for c in &r.cells {
        let failed: Vec<&EpisodeResult> = r
            .episodes
            .iter()
            .filter(|e| e.task == c.task && e.condition == c.condition)
            .filter(|e| e.end != Some(EndReason::Completed))
            // Episodes run by a queue's workers keep their frames there.
            .filter(|e| e.last_frame.is_some())
            .collect();
        if failed.is_empty() {
            continue;
        }
        let sheet = out.join(format!("failures-{}-{}.png", c.task, c.condition.name()));
        crate::charts::contact_sheet(&failed, &sheet)?;
        written.push(sheet);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_widen_with_spread_and_shrink_with_episodes() {
        let same = Stat::of(&[0.5; 10]).unwrap();
        assert_eq!(same.ci95, [0.5, 0.5]);
        let few = Stat::of(&[0.2, 0.8, 0.4, 0.6]).unwrap();
        let many = Stat::of(&[0.2, 0.8, 0.4, 0.6].repeat(5)).unwrap();
        assert!((few.mean - 0.5).abs() < 1e-12 && (many.mean - 0.5).abs() < 1e-12);
        assert!(few.ci95[1] - few.ci95[0] > many.ci95[1] - many.ci95[0]);
        // Hand-computed: sd = 0.2582, t(3) = 3.182, half-width = 0.4108.
        assert!((few.ci95[1] - 0.9108).abs() < 1e-3, "{:?}", few.ci95);
        assert!(Stat::of(&[]).is_none());
        // Clipped to the [0, 1] range of a rate.
        let edge = Stat::of(&[1.0, 1.0, 0.0]).unwrap();
        assert!(edge.ci95[0] == 0.0 && edge.ci95[1] == 1.0);
    }
}
