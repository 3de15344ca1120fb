//! `meta/info.json`: the dataset's schema and file layout, as LeRobot v3.0 writes it.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{DatasetError, Result, CODEBASE_VERSION};

/// One feature: its dtype ("float32", "int64", "image", "string"), shape and axis names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub names: Option<serde_json::Value>,
    /// A video feature's encoding (`video.codec`, `video.fps`, ...), as lerobot records it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    pub chunks_size: usize,
    pub data_files_size_in_mb: usize,
    pub video_files_size_in_mb: usize,
    pub fps: u32,
    pub splits: BTreeMap<String, String>,
    pub data_path: String,
    pub video_path: Option<String>,
    pub features: BTreeMap<String, Feature>,
}

impl Info {
    pub fn read(dir: &Path) -> Result<Info> {
        let path = dir.join("meta/info.json");
        let text = std::fs::read_to_string(&path).map_err(|e| DatasetError::io(&path, e))?;
        let info: Info = serde_json::from_str(&text).map_err(|e| DatasetError::Json {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if info.codebase_version != CODEBASE_VERSION {
            return Err(DatasetError::field(
                &path,
                "codebase_version",
                format!(
                    "is {:?}; this reader reads LeRobot {CODEBASE_VERSION} datasets",
                    info.codebase_version
                ),
            ));
        }
        Ok(info)
    }

    /// Camera feature keys, in sorted order.
    pub fn image_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == "image" || f.dtype == "video")
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// The length of a 1-D float feature.
    pub fn vector_len(&self, key: &str) -> Option<usize> {
        self.features
            .get(key)
            .filter(|f| f.dtype == "float32" && f.shape.len() == 1)
            .map(|f| f.shape[0])
    }
}
