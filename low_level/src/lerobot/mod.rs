//! lerobot's formats: `PI0Policy` checkpoint folders (weights, `config.json`, the processor
//! files with their norm stats), the translation of lerobot's config into [`crate::Pi0Config`],
//! LeRobotDataset v3.0 datasets, and the way back: a policy written as a `PI0Policy` folder.

pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod export;
pub mod processor;
