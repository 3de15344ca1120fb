//! Whole episodes by the expert: commands in the oracle's order or in a given object order, each
//! run to completion and judged by the task's predicate. Used for demonstrations and for the
//! expert's success table.

use serde::Serialize;

use super::{Expert, ExpertStatus};
use crate::error::SimError;
use crate::task::{Command, Outcome, TaskKind};
use crate::world::{World, ACTION_DIM};

/// Ticks one command may take before the expert is cut off (10 s at 20 Hz).
pub const COMMAND_TICK_LIMIT: u64 = 200;

/// Which commands the expert carries out, and in what order.
#[derive(Debug, Clone, PartialEq)]
pub enum Order {
    /// The oracle's next correct command, each time.
    Oracle,
    /// Pick and place the layout's objects in this order (indices into `layout.objects`).
    Objects(Vec<usize>),
}

#[derive(Debug, Clone, Serialize)]
pub struct CommandRecord {
    pub command: String,
    pub object: String,
    pub start_tick: u64,
    pub end_tick: u64,
    pub outcome: Outcome,
    /// Retries and failures the expert logged while carrying it out.
    pub events: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRecord {
    pub task: TaskKind,
    pub seed: u64,
    pub commands: Vec<CommandRecord>,
    pub score: f64,
    pub ticks: u64,
}

/// Runs the expert until the commands run out. `on_tick(world, command, action)` sees each
/// action before it is applied, with the world as the action's observation.
pub fn run_episode<F, E>(
    world: &mut World,
    order: &Order,
    mut on_tick: F,
) -> Result<EpisodeRecord, E>
where
    F: FnMut(&mut World, &Command, &[f32; ACTION_DIM]) -> Result<(), E>,
    E: From<SimError>,
{
    let mut expert = Expert::new(world);
    let mut records: Vec<CommandRecord> = Vec::new();
    let planned: Option<Vec<Command>> = match order {
        Order::Oracle => None,
        Order::Objects(idx) => Some(world.layout().plan_in_order(idx)),
    };
    // The oracle can ask again after a failure; bound the episode all the same.
    let max_commands = 3 * world.layout().oracle_plan().len();
    for k in 0..max_commands {
        let cmd = match &planned {
            Some(p) => match p.get(k) {
                Some(c) => c.clone(),
                None => break,
            },
            None => match world.oracle_next() {
                Some(c) => c,
                None => break,
            },
        };
        let start = world.task_state();
        let start_tick = world.tick();
        expert.set_command(cmd.clone());
        while world.tick() - start_tick < COMMAND_TICK_LIMIT {
            let Some(action) = expert.next_action(world) else {
                break;
            };
            on_tick(world, &cmd, &action)?;
            world.step(&action)?;
        }
        let mut events = expert.take_log();
        if *expert.status() == ExpertStatus::Running {
            events.push("cut off at the command's tick limit".into());
        }
        let outcome = world.outcome(&cmd, &start);
        // The oracle keeps naming commands for an object the expert cannot handle: a third
        // failed command on the same object ends the episode.
        let repeated_failure = outcome != Outcome::Done
            && records
                .iter()
                .filter(|r| r.object == cmd.object() && r.outcome != Outcome::Done)
                .count()
                >= 2;
        records.push(CommandRecord {
            command: cmd.to_string(),
            object: cmd.object().to_string(),
            start_tick,
            end_tick: world.tick(),
            outcome,
            events,
        });
        if repeated_failure && planned.is_none() {
            break;
        }
    }
    Ok(EpisodeRecord {
        task: world.task(),
        seed: world.layout().seed,
        commands: records,
        score: world.score(),
        ticks: world.tick(),
    })
}

/// The expert's success table for one task.
#[derive(Debug, Clone, Serialize)]
pub struct ExpertReport {
    pub task: TaskKind,
    pub episodes: usize,
    /// Episodes with score 1.0.
    pub task_success: f64,
    pub mean_score: f64,
    pub commands: usize,
    pub command_success: f64,
    /// Commands that needed the retry.
    pub retried: usize,
    pub failures: Vec<String>,
}

/// Runs the expert under the oracle's order on `seeds` and tabulates its success.
pub fn evaluate(task: TaskKind, seeds: std::ops::Range<u64>) -> Result<ExpertReport, SimError> {
    let mut episodes = 0;
    let (mut complete, mut score, mut commands, mut ok, mut retried) = (0, 0.0, 0, 0, 0);
    let mut failures = Vec::new();
    for seed in seeds {
        let mut world = World::new(task.name(), seed)?;
        let ep = run_episode(&mut world, &Order::Oracle, |_, _, _| Ok::<(), SimError>(()))?;
        episodes += 1;
        score += ep.score;
        if ep.score >= 1.0 {
            complete += 1;
        }
        for c in &ep.commands {
            commands += 1;
            if c.outcome == Outcome::Done {
                ok += 1;
            } else {
                failures.push(format!(
                    "seed {seed}: {} -> {:?} {:?}",
                    c.command, c.outcome, c.events
                ));
            }
            if c.events.iter().any(|e| e.contains("retrying")) {
                retried += 1;
            }
        }
    }
    Ok(ExpertReport {
        task,
        episodes,
        task_success: complete as f64 / episodes.max(1) as f64,
        mean_score: score / episodes.max(1) as f64,
        commands,
        command_success: ok as f64 / commands.max(1) as f64,
        retried,
        failures,
    })
}
