//! The π0 low-level policy (knows no MuJoCo): the model in candle, flow matching, checkpoints,
//! pre/post-processing and the `Policy` API.

pub mod amx;
pub mod amx_train;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod device;
pub mod embed;
pub mod error;
pub mod flow;
pub mod fused_stack;
pub mod gemma;
pub mod kernels;
pub mod mask;
pub mod model;
pub mod nn;
pub mod normalize;
pub mod open_loop;
pub mod packed;
pub mod packed_attention;
pub mod policy;
pub mod preprocess;
pub mod reference;
pub mod serving;
pub mod siglip;
pub mod stages;
pub mod tokenize;
pub mod train;

pub use config::{GemmaConfig, Pi0Config, VisionConfig, WeightDtype};
pub use error::{Error, Result};
pub use model::{ModelInputs, Pi0Model};
pub use normalize::{NormMode, NormStats};
pub use policy::{ActionChunk, ChunkPolicy, Observation, Policy};
pub use preprocess::Image;
