//! `pi0 serve`: the HTTP API and web page over the episode store.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use orchestrator::planners::PlannerSpec;
use orchestrator::policies::PolicySpec;
use orchestrator::server::{self, ServerConfig};

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on. Loopback by default; another address exposes the robot to the
    /// network, so pair it with --token.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// Folder of the episode store (pi0.sqlite and frames/; with --database, frames/ only).
    #[arg(long, default_value = "data/server")]
    pub data_dir: PathBuf,
    /// A PostgreSQL store and queue shared with other servers and `pi0 worker`s
    /// (`postgres://USER[:PASSWORD]@HOST[:PORT]/DB`), instead of the embedded SQLite one. Its
    /// episodes run on whichever attached process is free, this one's --max-running runners
    /// among them (0: none here).
    #[arg(long, env = "PI0_DATABASE_URL", hide_env_values = true)]
    pub database: Option<String>,
    /// With --database: seconds without a heartbeat after which a worker counts as dead and
    /// its episodes go back to the queue.
    #[arg(long, default_value_t = server::DEAD_AFTER_S)]
    pub dead_after: f64,
    /// Episodes simulated at once.
    #[arg(long, default_value_t = 2)]
    pub max_running: usize,
    /// Episodes accepted beyond those running before new ones get 429.
    #[arg(long, default_value_t = 16)]
    pub max_queued: usize,
    /// Bearer token required on every mutating route (also from PI0_API_TOKEN).
    #[arg(long, env = "PI0_API_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// With --token, every /v1 read (episodes, events, camera frames) wants it too.
    #[arg(long, requires = "token")]
    pub token_reads: bool,
    /// Connections served at once; lowered to what the descriptor limit leaves.
    #[arg(long, default_value_t = 512)]
    pub max_connections: usize,
    /// Seconds a client has to send a request's headers (and to start the next request on a
    /// kept-alive connection) before it is disconnected.
    #[arg(long, default_value_t = 10.0)]
    pub header_timeout: f64,
    /// Low-level policy for requests that name none: `expert` or `pi0:CHECKPOINT_DIR`.
    #[arg(long, default_value = "expert")]
    pub policy: String,
    /// Planner of `hl` requests that name none: `vlm:DIR`, `openai:URL[#MODEL]` or `oracle`
    /// [default: vlm:checkpoints/planner]
    #[arg(long)]
    pub planner: Option<String>,
    /// Another policy a request may name (repeatable). Requests may always name `expert` and
    /// --policy; any other spec is refused, since it reads a folder or connects to a server with
    /// PI0_POLICY_API_KEY.
    #[arg(long = "allow-policy", value_name = "SPEC")]
    pub allow_policy: Vec<String>,
    /// Another planner a request may name (repeatable), besides `oracle` and --planner.
    #[arg(long = "allow-planner", value_name = "SPEC")]
    pub allow_planner: Vec<String>,
    /// Ticks between saved camera frames (0: none).
    #[arg(long, default_value_t = 16)]
    pub frame_every: u64,
}

impl ServeArgs {
    pub fn config(&self) -> anyhow::Result<ServerConfig> {
        let policy = |flag: &str, spec: &str| -> anyhow::Result<PolicySpec> {
            spec.parse().map_err(|e| anyhow::anyhow!("{flag}: {e}"))
        };
        let planner_spec = |flag: &str, spec: &str| -> anyhow::Result<PlannerSpec> {
            spec.parse().map_err(|e| anyhow::anyhow!("{flag}: {e}"))
        };
        let default_policy = policy("--policy", &self.policy)?;
        let allowed_policies = self
            .allow_policy
            .iter()
            .map(|p| policy("--allow-policy", p))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let allowed_planners = self
            .allow_planner
            .iter()
            .map(|p| planner_spec("--allow-planner", p))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let default_planner = match &self.planner {
            Some(p) => Some(planner_spec("--planner", p)?),
            None => match orchestrator::planners::DEFAULT_PLANNER.parse::<PlannerSpec>() {
                Ok(p) => Some(p),
                Err(e) => {
                    tracing::warn!(
                        "the default planner is not here ({e}): hl requests must name one (run \
                         from the project root, or pass --planner)"
                    );
                    None
                }
            },
        };
        if self.max_running == 0 && self.database.is_none() {
            anyhow::bail!(
                "--max-running must be at least 1 (0 is for a server in front of a --database \
                 queue that workers run)"
            );
        }
        let mut cfg = ServerConfig::new(self.data_dir.clone());
        cfg.database = self.database.clone();
        cfg.dead_after_s = super::worker::dead_after(self.dead_after)?;
        cfg.addr = self.addr;
        cfg.token = super::secret("--token/PI0_API_TOKEN", self.token.clone())?;
        cfg.token_reads = self.token_reads;
        if self.max_connections == 0 {
            anyhow::bail!("--max-connections must be at least 1");
        }
        cfg.limits.max_connections = self.max_connections;
        if !(self.header_timeout.is_finite() && self.header_timeout > 0.0) {
            anyhow::bail!(
                "--header-timeout must be a positive number of seconds, not {}",
                self.header_timeout
            );
        }
        cfg.limits.header_read = std::time::Duration::from_secs_f64(self.header_timeout);
        cfg.manager.max_running = self.max_running;
        cfg.manager.max_queued = self.max_queued;
        cfg.manager.default_policy = default_policy;
        cfg.manager.default_planner = default_planner;
        cfg.manager.allowed_policies = allowed_policies;
        cfg.manager.allowed_planners = allowed_planners;
        cfg.manager.frame_every = self.frame_every;
        Ok(cfg)
    }
}

pub fn run(a: ServeArgs) -> anyhow::Result<ExitCode> {
    let cfg = a.config()?;
    let rt = tokio::runtime::Runtime::new()?;
    let served = rt.block_on(async move {
        let running = server::start(cfg.clone()).await?;
        if !running.addr.ip().is_loopback() && cfg.token.is_none() {
            tracing::warn!(
                "listening on {} with no token: anyone who reaches it can move the robot",
                running.addr
            );
        }
        println!(
            "pi0 server on http://{} (store {})",
            running.addr,
            running.manager.store.name()
        );
        shutdown_signal().await;
        // Not println: a closed stdout (a supervisor gone, a pipe read once) must not turn the
        // shutdown into a panic.
        use std::io::Write;
        let _ = writeln!(std::io::stdout(), "shutting down: stopping live episodes");
        running.shutdown().await
    });
    // An episode thread still blocked in a planner or policy call was stored as interrupted;
    // the process need not wait for the call to time out.
    rt.shutdown_timeout(std::time::Duration::from_secs(1));
    served?;
    Ok(ExitCode::SUCCESS)
}

pub(super) async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(mut term) => tokio::select! { _ = ctrl_c => {}, _ = term.recv() => {} },
        Err(e) => {
            tracing::warn!("no SIGTERM handler ({e}); stop with Ctrl-C");
            let _ = ctrl_c.await;
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}
