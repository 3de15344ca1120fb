//! π0, the model of the paper: PaliGemma (a SigLIP vision tower and its projector, a Gemma
//! backbone) and an action expert that shares its attention, the blockwise-causal mask, the
//! suffix embedding of state, actions and flow time, and flow matching (the loss and the
//! KV-cached Euler sampler). Each file reads like the paper's section it implements; how a
//! loaded model runs fast on a CPU is `crate::exec`'s business, not this folder's.

pub mod config;
pub mod embed;
pub mod flow;
pub mod gemma;
pub mod mask;
pub mod nn;
mod pi0;
pub mod siglip;
pub mod weights;

pub use pi0::*;
