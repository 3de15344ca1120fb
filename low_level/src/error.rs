//! The crate's error type: every variant names the file, key, field or shape that was wrong.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("tensor op failed: {0}")]
    Candle(#[from] candle_core::Error),

    #[error("cannot read or write {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("invalid JSON in {path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    #[error("invalid safetensors file {path}: {message}")]
    Safetensors { path: PathBuf, message: String },

    #[error("weight `{key}` is missing from {path} (also looked for: {also_tried})")]
    MissingKey {
        key: String,
        path: PathBuf,
        also_tried: String,
    },

    #[error("weight `{key}` in {path} has shape {got:?}, but the config needs {expected:?}")]
    ShapeMismatch {
        key: String,
        path: PathBuf,
        expected: Vec<usize>,
        got: Vec<usize>,
    },

    #[error("weight `{key}` in {path} has dtype {dtype}; only F32, BF16 and F16 are supported")]
    UnsupportedDtype {
        key: String,
        path: PathBuf,
        dtype: String,
    },

    #[error("invalid config: {0}")]
    Config(String),

    #[error("invalid input: {0}")]
    Input(String),

    #[error("tokenizer error ({path}): {message}")]
    Tokenizer { path: PathBuf, message: String },

    #[error("reference check: {0}")]
    Reference(String),

    #[error("numerical failure: {0}")]
    Numerical(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn json(path: impl Into<PathBuf>, source: serde_json::Error) -> Self {
        Error::Json {
            path: path.into(),
            source,
        }
    }
}
