//! `pi0 mixture`: the VLM pre-training mixture (issue 28) from the simulator. Random layouts of
//! the tasks, run by the scripted expert in the house order or a random one, a frame every few
//! ticks (approaches, grasps, carries, places, the start and the end) and one at every command
//! switch (the planner's decision points), each with its facts (`meta/vlm_facts.jsonl`, the
//! commands issued so far among them): a LeRobot dataset of the frames that `pi0 pretrain-vlm`
//! and `pi0 train-planner --mixture` read.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use low_level::lerobot::dataset::{DatasetWriter, Frame};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use sim::expert::{run_episode, Order};
use sim::{TaskKind, World};

#[derive(Debug, Args)]
pub struct MixtureArgs {
    /// Tasks, comma-separated; episodes go round them.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "bussing,table_setting,grocery_bagging"
    )]
    tasks: Vec<String>,
    /// Episodes (layouts) in all.
    #[arg(long, default_value_t = 60)]
    episodes: usize,
    /// First layout seed; each episode takes the next one. Keep training and held-out ranges
    /// apart (and apart from the seeds evaluations use, 1000 and up).
    #[arg(long, default_value_t = 100_000)]
    seed: u64,
    /// Camera image width and height.
    #[arg(long, default_value_t = 96)]
    image_size: u32,
    /// The cameras to record and label, by name: `base_0_rgb`, `wrist_0_rgb`, `base_1_rgb` (the
    /// table view).
    #[arg(long, value_delimiter = ',', default_value = orchestrator::recording::DEFAULT_CAMERAS)]
    cameras: Vec<String>,
    /// A frame every this many control ticks on average (the phase is drawn per frame).
    #[arg(long, default_value_t = 20)]
    every: u64,
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: MixtureArgs) -> anyhow::Result<ExitCode> {
    let tasks: Vec<TaskKind> = a
        .tasks
        .iter()
        .map(|t| t.parse())
        .collect::<Result<_, _>>()?;
    anyhow::ensure!(!tasks.is_empty(), "--tasks names no task");
    anyhow::ensure!(a.every >= 1, "--every must be at least 1");
    let cameras = orchestrator::recording::cameras(&a.cameras)?;
    let spec = orchestrator::recording::dataset_spec(a.image_size, 0, &cameras);
    let mut writer = DatasetWriter::create(&a.out, spec)?;
    let facts_path = a.out.join(planner::vlm::mixture::FACTS);
    if let Some(meta) = facts_path.parent() {
        std::fs::create_dir_all(meta).with_context(|| format!("creating {}", meta.display()))?;
    }
    let mut facts = std::io::BufWriter::new(
        std::fs::File::create(&facts_path)
            .with_context(|| format!("creating {}", facts_path.display()))?,
    );
    let bar = super::collect::episodes_bar(a.episodes);
    let start = std::time::Instant::now();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let view = View {
        cameras,
        size: a.image_size,
    };
    for e in 0..a.episodes {
        let task = tasks[e % tasks.len()];
        let seed = a.seed + e as u64;
        let mut world = World::new(task.name(), seed)?;
        // Half the episodes in the house order, half in a random one: what is left, and so
        // the next command, is then a question about the images, not the history.
        let order = if rng.gen_bool(0.5) {
            Order::Oracle
        } else {
            let mut idx: Vec<usize> = (0..world.layout().objects.len()).collect();
            idx.shuffle(&mut rng);
            Order::Objects(idx)
        };
        // The commands issued so far; each switch is a decision point, recorded as the planner
        // meets it: the command just ended last, the next not issued.
        let mut issued: Vec<Given> = Vec::new();
        let mut due = rng.gen_range(0..a.every);
        run_episode(
            &mut world,
            &order,
            |w, command, action| -> anyhow::Result<()> {
                let cmd = command.to_string();
                if issued.last().map(|c| c.text.as_str()) != Some(cmd.as_str()) {
                    if let Some(last) = issued.last_mut() {
                        last.end(w);
                    }
                    let before = issued_at(&issued, w.tick());
                    record(
                        &mut writer,
                        &mut facts,
                        w,
                        &view,
                        &before,
                        true,
                        cmd.clone(),
                        action,
                    )?;
                    issued.push(Given {
                        text: cmd.clone(),
                        command: command.clone(),
                        tick: w.tick(),
                        state: w.task_state(),
                        finished: false,
                    });
                }
                if w.tick() == due {
                    let now = issued_at(&issued, w.tick());
                    record(&mut writer, &mut facts, w, &view, &now, false, cmd, action)?;
                    due += rng.gen_range(1..=2 * a.every - 1);
                }
                Ok(())
            },
        )?;
        // The end of the episode: everything put away (or not), and the last command done.
        let hold = world.commanded();
        if let Some(last) = issued.last_mut() {
            last.end(&world);
        }
        let all = issued_at(&issued, world.tick());
        let cmd = issued.last().map(|c| c.text.clone()).unwrap_or_default();
        record(
            &mut writer,
            &mut facts,
            &mut world,
            &view,
            &all,
            true,
            cmd,
            &hold,
        )?;
        writer.save_episode(task.prompt())?;
        bar.inc(1);
        bar.set_message(format!("{} frames", writer.frames_written()));
    }
    bar.finish();
    facts.flush()?;
    drop(facts);
    let frames = writer.frames_written();
    writer.finish()?;
    low_level::lerobot::dataset::checksums::write(&a.out)?;
    println!(
        "wrote {frames} frames of {} episodes with their facts to {} in {:.1} s",
        a.episodes,
        a.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// A command the expert was given, from its first tick.
struct Given {
    text: String,
    command: sim::Command,
    tick: u64,
    /// The task's state when it was given, which its outcome is judged against.
    state: sim::TaskState,
    /// It ended with its predicate done (the expert gives up on some, and times out on others).
    finished: bool,
}

impl Given {
    fn end(&mut self, w: &World) {
        self.finished = w.outcome(&self.command, &self.state) == sim::Outcome::Done;
    }
}

/// The issued commands with how long each ran up to `tick`, and whether each ended done (the
/// one in force: not yet).
fn issued_at(issued: &[Given], tick: u64) -> Vec<planner::Issued> {
    issued
        .iter()
        .enumerate()
        .map(|(k, c)| {
            let end = issued.get(k + 1).map_or(tick, |n| n.tick);
            planner::Issued {
                text: c.text.clone(),
                seconds: end.saturating_sub(c.tick) as f64 / sim::CONTROL_HZ,
                finished: c.finished,
            }
        })
        .collect()
}

/// What each frame is rendered from.
struct View {
    cameras: Vec<String>,
    size: u32,
}

/// One frame: the observation into the dataset, its facts as the next line of the facts file.
#[allow(clippy::too_many_arguments)]
fn record(
    writer: &mut DatasetWriter,
    facts: &mut impl Write,
    w: &mut World,
    view: &View,
    issued: &[planner::Issued],
    decision: bool,
    command: String,
    action: &[f32],
) -> anyhow::Result<()> {
    let frame = writer.frames_written() + writer.pending_frames();
    let (cameras, size) = (&view.cameras, view.size);
    let f = orchestrator::mixture::frame_facts(w, cameras, frame, size, issued, decision)?;
    let obs = w.observe_cameras(cameras, size, size)?;
    writer.add_frame(Frame {
        images: obs.images.into_iter().map(|(_, i)| i.data).collect(),
        state: obs.state.to_vec(),
        action: action.to_vec(),
        annotation: command,
        relabel: None,
    })?;
    serde_json::to_writer(&mut *facts, &f)?;
    facts.write_all(b"\n")?;
    Ok(())
}
