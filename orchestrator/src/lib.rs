//! The orchestrator: the episode loop that glues the simulator, the command sources and the
//! low-level policies, and (in `main.rs`'s `cli/`) everything a user touches.

pub mod client;
pub mod episode;
pub mod eval;
mod eval_chart;
pub mod policies;
pub mod server;
pub mod store;
