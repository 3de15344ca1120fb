//! The π0 low-level policy (knows no MuJoCo). One folder per concern, arrows one way:
//!
//! ```text
//! cpu         the CPU kernels: fused ops, packed and tile matmuls, attention, parallel stages
//!  ↑
//! model       the paper's model: config, weights, nn, SigLIP, Gemma, suffix, mask, flow matching
//!  ↑
//! exec        how a loaded model runs fast: the inference plan and the fused Gemma stack
//!
//! transforms  normalization, image preprocessing, tokenization (openpi's transforms)
//! lerobot     lerobot's checkpoint folders, processors and v3.0 datasets   (model, transforms)
//! policy      model + transforms + norm stats: observations in, chunks out (exec, lerobot)
//! serving     openpi's websocket protocol                                  (policy)
//! train       π0's training loop                                           (model, lerobot)
//! tools       the policy benchmark, the golden check, open-loop error      (all of the above)
//! ```
//!
//! `docs/architecture.md` has the whole house.

pub mod compare;
pub mod cpu;
pub mod device;
pub mod error;
pub mod exec;
pub mod lerobot;
pub mod model;
pub mod policy;
pub mod serving;
pub mod tools;
pub mod train;
pub mod transforms;
pub mod video;

pub use error::{Error, Result};
pub use model::config::{GemmaConfig, Pi0Config, VisionConfig, WeightDtype};
pub use model::{ModelInputs, Pi0Model};
pub use policy::{ActionChunk, ChunkPolicy, Observation, Policy, SeededPolicy};
pub use transforms::normalize::{NormMode, NormStats};
pub use transforms::preprocess::Image;
