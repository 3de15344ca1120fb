//! `pi0 collect`: scripted-expert demonstrations written as a LeRobot v3.0 dataset, each frame
//! labelled with the segment command being carried out.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use low_level::lerobot::dataset::{DatasetWriter, Frame};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use sim::expert::{run_episode, Order};
use sim::World;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OrderArg {
    /// The oracle's next correct command each time.
    Oracle,
    /// A random object order per episode (commands in any order teach language following).
    Random,
}

#[derive(Debug, Args)]
pub struct CollectArgs {
    #[arg(long)]
    task: String,
    /// Successful episodes to collect.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// First layout seed; each episode takes the next one.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera image width and height.
    #[arg(long, default_value_t = 96)]
    image_size: u32,
    /// The cameras to record, by name: `base_0_rgb`, `wrist_0_rgb`, `base_1_rgb` (the table
    /// view).
    #[arg(long, value_delimiter = ',', default_value = orchestrator::recording::DEFAULT_CAMERAS)]
    cameras: Vec<String>,
    #[arg(long, value_enum, default_value_t = OrderArg::Oracle)]
    order: OrderArg,
    /// Keep episodes where a command failed after the expert's retry.
    #[arg(long)]
    keep_failed: bool,
    /// Store the cameras as MP4 (lerobot's video features), `av1` (lerobot's default; 64 px
    /// and up) or `h264`, instead of PNG images in the parquet.
    #[arg(long)]
    video: Option<low_level::video::Codec>,
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: CollectArgs) -> anyhow::Result<ExitCode> {
    let task: sim::TaskKind = a.task.parse()?;
    let cameras = orchestrator::recording::cameras(&a.cameras)?;
    let mut spec = orchestrator::recording::dataset_spec(a.image_size, 0, &cameras);
    spec.video = a.video;
    let mut writer = DatasetWriter::create(&a.out, spec)?;
    let bar = episodes_bar(a.episodes);
    let start = std::time::Instant::now();
    let mut seeds = Vec::new();
    let mut skipped = Vec::new();
    let mut seed = a.seed;
    let mut order_rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    while seeds.len() < a.episodes {
        let mut world = World::new(task.name(), seed)?;
        let order = match a.order {
            OrderArg::Oracle => Order::Oracle,
            OrderArg::Random => {
                let mut idx: Vec<usize> = (0..world.layout().objects.len()).collect();
                idx.shuffle(&mut order_rng);
                Order::Objects(idx)
            }
        };
        let size = a.image_size;
        let ep = run_episode(&mut world, &order, |w, cmd, action| -> anyhow::Result<()> {
            let obs = w.observe_cameras(&cameras, size, size)?;
            writer.add_frame(Frame {
                images: obs.images.into_iter().map(|(_, i)| i.data).collect(),
                state: obs.state.to_vec(),
                action: action.to_vec(),
                annotation: cmd.to_string(),
                relabel: None,
            })?;
            Ok(())
        })?;
        let ok = ep.commands.iter().all(|c| c.outcome == sim::Outcome::Done);
        if ok || a.keep_failed {
            writer.save_episode(task.prompt())?;
            seeds.push(seed);
            bar.inc(1);
        } else {
            writer.discard_episode();
            skipped.push(seed);
        }
        let secs = start.elapsed().as_secs_f64();
        bar.set_message(format!(
            "{} frames, {:.0} frames/s, {} skipped",
            writer.frames_written(),
            writer.frames_written() as f64 / secs,
            skipped.len()
        ));
        seed += 1;
    }
    bar.finish();
    let frames = writer.frames_written();
    let info = writer.finish()?;
    let secs = start.elapsed().as_secs_f64();
    let manifest = serde_json::json!({
        "task": task.name(), "order": format!("{:?}", a.order).to_lowercase(),
        "image_size": a.image_size, "seeds": seeds, "skipped_seeds": skipped,
        "seconds": secs,
    });
    let path = a.out.join("meta/pi0_collect.json");
    std::fs::write(&path, serde_json::to_string_pretty(&manifest)?)
        .with_context(|| format!("writing {}", path.display()))?;
    low_level::lerobot::dataset::checksums::write(&a.out)?;
    let bytes = dir_size(&a.out);
    println!(
        "wrote {} episodes, {frames} frames ({:.1} MB) to {} in {:.1} s ({:.0} frames/s); skipped seeds {:?}",
        info.total_episodes,
        bytes as f64 / 1e6,
        a.out.display(),
        secs,
        frames as f64 / secs,
        skipped
    );
    Ok(ExitCode::SUCCESS)
}

/// A bar over episodes, for the commands that write them.
pub(super) fn episodes_bar(episodes: usize) -> ProgressBar {
    let bar = ProgressBar::new(episodes as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} episodes  {msg}  [{elapsed_precise} < {eta}]",
        )
        .expect("valid template"),
    );
    bar
}

pub(super) fn dir_size(dir: &std::path::Path) -> u64 {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return 0;
    };
    rd.filter_map(|e| e.ok())
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => dir_size(&e.path()),
            Ok(m) => m.len(),
            Err(_) => 0,
        })
        .sum()
}
