//! The orchestrator: the episode loop that glues the simulator, the command sources and the
//! low-level policies, and (in `main.rs`'s `cli/`) everything a user touches.

pub mod charts;
pub mod client;
pub mod dagger;
pub mod episode;
pub mod episode_video;
pub mod eval;
pub mod mixture;
pub mod models;
pub mod planners;
pub mod policies;
pub mod recording;
pub mod segment;
pub mod server;
pub mod store;
