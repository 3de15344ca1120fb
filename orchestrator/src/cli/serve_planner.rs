//! `pi0 serve-planner`: the in-house VLM planner behind OpenAI's chat-completions shape.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use planner::vlm::VlmPlanner;

#[derive(Debug, Args)]
pub struct ServePlannerArgs {
    /// The planner checkpoint folder.
    #[arg(long, default_value = "checkpoints/planner")]
    checkpoint: PathBuf,
    /// Address to listen on; loopback by default, anything else is an explicit choice.
    #[arg(long, default_value = "127.0.0.1:8090")]
    addr: SocketAddr,
    /// The model name `/v1/models` lists and replies carry.
    #[arg(long, default_value = "pi0-planner")]
    model: String,
    /// Clients must send `Authorization: Bearer <key>` (also from PI0_PLANNER_API_KEY).
    #[arg(long, env = "PI0_PLANNER_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
}

pub fn run(a: ServePlannerArgs) -> anyhow::Result<ExitCode> {
    let key = super::secret("--api-key/PI0_PLANNER_API_KEY", a.api_key)?;
    let planner = VlmPlanner::load(&a.checkpoint)
        .and_then(|p| p.with_grammar(&orchestrator::planners::grammar()))
        .with_context(|| format!("loading {}", a.checkpoint.display()))?;
    if !a.addr.ip().is_loopback() && key.is_none() {
        tracing::warn!("serving on {} with no API key", a.addr);
    }
    // The size the planner was trained at: a client sending it keeps the images as trained.
    let size = planner.config().image_size;
    let router = planner::server::router(planner, &a.model, key);
    let rt = tokio::runtime::Runtime::new()?;
    let model = a.model.clone();
    rt.block_on(planner::server::serve(a.addr, router, |addr| {
        println!(
            "pi0 planner on http://{addr}/v1 (model {model}; use --planner \
             'openai:http://{addr}/v1#{model}@{size}')"
        );
    }))?;
    Ok(ExitCode::SUCCESS)
}
