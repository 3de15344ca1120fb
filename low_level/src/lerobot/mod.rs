//! lerobot's formats: `PI0Policy` checkpoint folders (weights, `config.json`, the processor
//! files with their norm stats), the translation of lerobot's config into [`crate::Pi0Config`],
//! and LeRobotDataset v3.0 datasets.

pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod processor;
