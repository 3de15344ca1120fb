//! `pi0 worker`: takes episodes from a shared PostgreSQL queue (`pi0 serve --database`,
//! `pi0 eval --database`) and runs them, as many at once as it has slots, beside any other
//! workers on the same queue, on this machine or others.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use orchestrator::policies::PolicySpec;
use orchestrator::server::{self, Manager, ManagerConfig};
use orchestrator::store::Store;
use tokio::sync::watch;

#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// The shared store and queue: `postgres://USER[:PASSWORD]@HOST[:PORT]/DB`.
    #[arg(long, env = "PI0_DATABASE_URL", hide_env_values = true)]
    database: String,
    /// Folder for the camera frames and videos of the episodes this worker runs.
    #[arg(long, default_value = "data/worker")]
    data_dir: PathBuf,
    /// Episodes run at once (default: the CPU count).
    #[arg(long)]
    slots: Option<usize>,
    /// Ticks between saved camera frames (0: none, and no episode video).
    #[arg(long, default_value_t = 16)]
    frame_every: u64,
    /// Seconds without a heartbeat after which another worker counts as dead and its episodes
    /// go back to the queue.
    #[arg(long, default_value_t = server::DEAD_AFTER_S)]
    dead_after: f64,
}

/// `--dead-after`, checked: it must leave room for a few missed heartbeats.
pub fn dead_after(s: f64) -> anyhow::Result<f64> {
    let beat = server::manager::HEARTBEAT.as_secs_f64();
    if !(s.is_finite() && s >= 2.0 * beat) {
        anyhow::bail!(
            "--dead-after must be at least {} seconds (two heartbeats), not {s}",
            2.0 * beat
        );
    }
    Ok(s)
}

pub fn run(a: WorkerArgs) -> anyhow::Result<ExitCode> {
    let slots = a
        .slots
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    if slots == 0 {
        anyhow::bail!("--slots must be at least 1");
    }
    let dead_after = dead_after(a.dead_after)?;
    let rt = tokio::runtime::Runtime::new()?;
    let worked = rt.block_on(async move {
        let store = Store::connect(&a.database, &a.data_dir).await?;
        let manager = Manager::new(
            store,
            ManagerConfig {
                max_running: slots,
                max_queued: 0,
                // The queue names every episode's policy and planner; the servers that queued
                // them checked those against their own allow-lists.
                default_policy: PolicySpec::Expert,
                default_planner: None,
                frame_every: a.frame_every,
                allowed_policies: Vec::new(),
                allowed_planners: Vec::new(),
            },
        );
        println!(
            "pi0 worker {} on {} with {slots} slot(s)",
            manager.store.owner(),
            manager.store.name()
        );
        let (quit, quit_rx) = watch::channel(false);
        let work = tokio::spawn(manager.clone().work(slots, dead_after, quit_rx));
        super::serve::shutdown_signal().await;
        let _ = quit.send(true);
        use std::io::Write;
        let _ = writeln!(
            std::io::stdout(),
            "finishing the running episodes (signal again to hand them back to the queue)"
        );
        tokio::select! {
            done = work => done??,
            _ = super::serve::shutdown_signal() => {
                let ids = manager.store.release().await?;
                let _ = writeln!(std::io::stdout(), "handed back to the queue: {}", ids.join(", "));
                manager.store.detach().await?;
            }
        }
        anyhow::Ok(())
    });
    // Episode threads handed back are abandoned with the process.
    rt.shutdown_timeout(std::time::Duration::from_secs(1));
    worked?;
    Ok(ExitCode::SUCCESS)
}
