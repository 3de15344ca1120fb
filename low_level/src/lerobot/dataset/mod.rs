//! Demonstration datasets in the LeRobotDataset v3.0 layout, the format the robot-learning
//! ecosystem already reads:
//!
//! ```text
//! meta/info.json                                  codebase_version, fps, features, path templates, splits
//! meta/stats.json                                 mean, std, min, max, count, q01, q99 per feature
//! meta/tasks.parquet                              task string (pandas index) -> task_index
//! meta/episodes/chunk-000/file-000.parquet        one row per episode: tasks, length, data file, row range
//! data/chunk-000/file-000.parquet                 one row per frame; camera images as PNG bytes
//! meta/checksums.sha256                           sha256 of every other file (`sha256sum -c`)
//! ```
//!
//! Besides lerobot's standard columns every frame carries `annotation`: the segment command
//! ("pick up the blue cup") the demonstrator was carrying out, so that training can prompt with
//! either the task name or the segment, as the paper's data does.
//!
//! Relabelled datasets (`pi0 dagger`'s) add three: `expert_chunk`, the chunk the scripted expert
//! would execute from the frame's state (flattened, padded with its last action),
//! `expert_chunk_length`, and `source`, who moved the arm (`expert` or `policy`). Training reads
//! a frame's chunk from them instead of from the actions that follow, which the policy chose.

pub mod checksums;
mod info;
mod reader;
mod stats;
mod writer;

use std::path::{Path, PathBuf};

pub use info::{Feature, Info};
pub use reader::{decode_png, EpisodeMeta, LeRobotDataset, PromptSource, Sample};
pub use stats::{FeatureStats, RunningStats, QUANTILES, STAT_KEYS};
pub use writer::{encode_png, DatasetSpec, DatasetWriter, Frame, Relabel, Source};

pub const CODEBASE_VERSION: &str = "v3.0";
pub const STATE_KEY: &str = "observation.state";
pub const ACTION_KEY: &str = "action";
pub const ANNOTATION_KEY: &str = "annotation";
pub const IMAGE_PREFIX: &str = "observation.images.";
pub const EXPERT_CHUNK_KEY: &str = "expert_chunk";
pub const EXPERT_CHUNK_LENGTH_KEY: &str = "expert_chunk_length";
pub const SOURCE_KEY: &str = "source";

/// What can be wrong with a dataset on disk; each names the file and, where there is one, the field.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a readable parquet file ({message})")]
    Parquet { path: PathBuf, message: String },
    #[error("{path}: invalid JSON ({message})")]
    Json { path: PathBuf, message: String },
    #[error("{path}: field `{field}`: {message}")]
    Field {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{path} is missing: is this a LeRobot v3.0 dataset folder?")]
    Missing { path: PathBuf },
    #[error("{0}")]
    Invalid(String),
}

impl DatasetError {
    pub(crate) fn field(path: &Path, field: &str, message: impl Into<String>) -> Self {
        DatasetError::Field {
            path: path.to_path_buf(),
            field: field.to_string(),
            message: message.into(),
        }
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            return DatasetError::Missing {
                path: path.to_path_buf(),
            };
        }
        DatasetError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn parquet(path: &Path, e: impl std::fmt::Display) -> Self {
        DatasetError::Parquet {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    }
}

pub type Result<T> = std::result::Result<T, DatasetError>;

/// `data/chunk-000/file-000.parquet` style paths, from info.json's templates.
/// A video file's path from `info.json`'s `video_path` template.
pub(crate) fn video_path(template: &str, key: &str, chunk: usize, file: usize) -> String {
    chunk_path(&template.replace("{video_key}", key), chunk, file)
}

pub(crate) fn chunk_path(template: &str, chunk: usize, file: usize) -> String {
    template
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
}
