//! `pi0 serve-policy`: a π0 checkpoint served over openpi's websocket protocol.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use low_level::serving::{self, Robot, ServeConfig};

#[derive(Debug, Args)]
pub struct ServePolicyArgs {
    /// Checkpoint folder (lerobot's `model.safetensors` + `config.json`, or the project's own).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on; loopback by default, anything else is an explicit choice.
    #[arg(long, default_value = "127.0.0.1:8000")]
    addr: SocketAddr,
    /// Clients must send `Authorization: Api-Key <key>` (also from PI0_POLICY_API_KEY).
    #[arg(long, env = "PI0_POLICY_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Observation layout: libero, aloha or native; detected per request when absent.
    #[arg(long)]
    robot: Option<String>,
    /// Inferences run at once.
    #[arg(long, default_value_t = 1)]
    parallel: usize,
}

pub fn run(a: ServePolicyArgs) -> anyhow::Result<ExitCode> {
    let api_key = super::secret("--api-key/PI0_POLICY_API_KEY", a.api_key)?;
    let robot = a
        .robot
        .as_deref()
        .map(str::parse::<Robot>)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--robot: {e}"))?;
    let policy = low_level::Policy::load(&a.checkpoint, &low_level::device::default())
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    let cfg = ServeConfig {
        addr: a.addr,
        api_key,
        robot,
        parallel: a.parallel,
    };
    if !cfg.addr.ip().is_loopback() && cfg.api_key.is_none() {
        tracing::warn!("serving on {} with no API key", cfg.addr);
    }
    let meta = serving::metadata(&policy, robot);
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(serving::serve(Arc::new(policy), cfg, |addr| {
        println!("pi0 policy server on ws://{addr} ({})", meta);
    }))?;
    Ok(ExitCode::SUCCESS)
}
