//! Reads a LeRobot v3.0 dataset for training: every column in memory (images as their PNG bytes,
//! decoded on access; video cameras decoded once at open and kept the same way), random access
//! to frames, action chunks of H future actions padded at the episode end with a validity mask,
//! and a prompt per sample from the task or the segment.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{Array, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rand::Rng;

use super::info::Info;
use super::{
    chunk_path, DatasetError, Result, ACTION_KEY, ANNOTATION_KEY, EXPERT_CHUNK_KEY,
    EXPERT_CHUNK_LENGTH_KEY, SOURCE_KEY, STATE_KEY,
};

/// How far a video frame's time may be from the time a row asks for (lerobot's `tolerance_s`).
const VIDEO_TOLERANCE_S: f64 = 1e-4;

/// Where a sample's prompt comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PromptSource {
    /// Probability of the segment annotation ("pick up the blue cup") rather than the task name
    /// ("bus the table"); the paper trains on both.
    pub annotation_prob: f64,
}

impl Default for PromptSource {
    fn default() -> Self {
        PromptSource {
            annotation_prob: 0.5,
        }
    }
}

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// (feature key, HWC RGB bytes, (height, width)) per camera, in the dataset's key order:
    /// a dataset's cameras may differ in size.
    pub images: Vec<(String, Vec<u8>, (u32, u32))>,
    pub state: Vec<f32>,
    /// H actions from this frame on (in a relabelled dataset, the expert's chunk from this
    /// frame's state); past the episode's or the chunk's end, copies of its last action.
    pub actions: Vec<Vec<f32>>,
    /// Which of the H actions are real.
    pub action_mask: Vec<bool>,
    pub prompt: String,
    pub task: String,
    pub annotation: String,
    pub episode_index: usize,
    pub frame_index: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    pub episode_index: usize,
    pub tasks: Vec<String>,
    pub length: usize,
    pub from: usize,
    pub to: usize,
}

pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: Info,
    pub tasks: Vec<String>,
    pub episodes: Vec<EpisodeMeta>,
    image_keys: Vec<String>,
    images: Vec<Vec<Vec<u8>>>,
    state: Vec<f32>,
    action: Vec<f32>,
    state_dim: usize,
    action_dim: usize,
    episode_index: Vec<usize>,
    frame_index: Vec<usize>,
    task_index: Vec<usize>,
    timestamp: Vec<f32>,
    annotation: Vec<String>,
    /// Relabelled datasets: actions per expert chunk (0: a demonstration dataset), the chunks
    /// flattened, their lengths, and who moved the arm at each frame.
    expert_horizon: usize,
    expert_chunk: Vec<f32>,
    expert_chunk_length: Vec<usize>,
    source: Vec<String>,
    /// Raw `meta/stats.json`.
    pub stats: serde_json::Value,
}

impl std::fmt::Debug for LeRobotDataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LeRobotDataset")
            .field("root", &self.root)
            .field("episodes", &self.episodes.len())
            .field("frames", &self.len())
            .finish()
    }
}

impl LeRobotDataset {
    pub fn open(root: &Path) -> Result<LeRobotDataset> {
        let info = Info::read(root)?;
        let info_path = root.join("meta/info.json");
        let state_dim = info.vector_len(STATE_KEY).ok_or_else(|| {
            DatasetError::field(&info_path, STATE_KEY, "missing or not a float32 vector")
        })?;
        let action_dim = info.vector_len(ACTION_KEY).ok_or_else(|| {
            DatasetError::field(&info_path, ACTION_KEY, "missing or not a float32 vector")
        })?;
        let image_keys = info.image_keys();
        let video_keys: Vec<String> = image_keys
            .iter()
            .filter(|k| info.features[*k].dtype == "video")
            .cloned()
            .collect();
        if !video_keys.is_empty() && info.video_path.is_none() {
            return Err(DatasetError::field(
                &info_path,
                "video_path",
                format!("missing, but {} is a video feature", video_keys[0]),
            ));
        }

        let expert_horizon = match info.vector_len(EXPERT_CHUNK_KEY) {
            None => 0,
            Some(n) if n > 0 && n % action_dim == 0 => n / action_dim,
            Some(n) => {
                return Err(DatasetError::field(
                    &info_path,
                    EXPERT_CHUNK_KEY,
                    format!("{n} values is not a whole number of {action_dim}-dim actions"),
                ))
            }
        };
        let tasks = read_tasks(&root.join("meta/tasks.parquet"))?;
        let episodes = read_episodes(root)?;

        let mut ds = LeRobotDataset {
            root: root.to_path_buf(),
            images: vec![Vec::new(); image_keys.len()],
            image_keys,
            state: Vec::new(),
            action: Vec::new(),
            state_dim,
            action_dim,
            episode_index: Vec::new(),
            frame_index: Vec::new(),
            task_index: Vec::new(),
            timestamp: Vec::new(),
            annotation: Vec::new(),
            expert_horizon,
            expert_chunk: Vec::new(),
            expert_chunk_length: Vec::new(),
            source: Vec::new(),
            stats: serde_json::Value::Null,
            tasks,
            episodes,
            info,
        };
        let mut files: Vec<(usize, usize)> = Vec::new();
        for e in read_episode_files(root)? {
            if !files.contains(&e) {
                files.push(e);
            }
        }
        for (chunk, file) in files {
            let path = root.join(chunk_path(&ds.info.data_path, chunk, file));
            for batch in read_batches(&path)? {
                ds.append(&path, &batch)?;
            }
        }
        ds.validate()?;
        for key in &video_keys {
            ds.decode_videos(key)?;
        }
        let stats_path = root.join("meta/stats.json");
        let text =
            std::fs::read_to_string(&stats_path).map_err(|e| DatasetError::io(&stats_path, e))?;
        ds.stats = serde_json::from_str(&text).map_err(|e| DatasetError::Json {
            path: stats_path,
            message: e.to_string(),
        })?;
        Ok(ds)
    }

    /// Fills a video feature's frames: each episode's rows at `from_timestamp + timestamp` in
    /// its file, the nearest decoded frame within lerobot's tolerance (1e-4 s), kept as PNG like
    /// an image feature's. Each file is decoded once, streaming.
    fn decode_videos(&mut self, key: &str) -> Result<()> {
        let c = self
            .image_keys
            .iter()
            .position(|k| k == key)
            .expect("a video key is an image key");
        let template = self.info.video_path.clone().expect("checked at open");
        let n = self.len();
        self.images[c] = vec![Vec::new(); n];
        // (chunk, file) -> the rows it holds, with the time each is at in the file.
        let mut files: BTreeMap<(usize, usize), Vec<(f64, usize)>> = BTreeMap::new();
        for (ep, chunk, file, from_ts) in read_episode_videos(&self.root, key)? {
            let Some(e) = self.episodes.iter().find(|e| e.episode_index == ep) else {
                continue;
            };
            let rows = files.entry((chunk, file)).or_default();
            for i in e.from..e.to {
                rows.push((from_ts + self.timestamp[i] as f64, i));
            }
        }
        for ((chunk, file), mut rows) in files {
            let path = self
                .root
                .join(super::video_path(&template, key, chunk, file));
            rows.sort_by(|a, b| a.0.total_cmp(&b.0));
            let mut next = 0;
            let images = &mut self.images[c];
            let mut decode_err = None;
            crate::video::decode_each(&path, |frame| {
                // Rows before this frame that it is not close to were missed by every frame.
                while next < rows.len() && rows[next].0 < frame.seconds - VIDEO_TOLERANCE_S {
                    next += 1;
                }
                let mut k = next;
                while k < rows.len() && (rows[k].0 - frame.seconds).abs() <= VIDEO_TOLERANCE_S {
                    k += 1;
                }
                if k > next {
                    match super::encode_png(&frame.rgb, frame.width, frame.height) {
                        Ok(png) => {
                            for row in &rows[next..k] {
                                images[row.1] = png.clone();
                            }
                        }
                        Err(e) => decode_err = Some(e),
                    }
                    next = k;
                }
                Ok(())
            })
            .map_err(|e| DatasetError::Invalid(e.to_string()))?;
            if let Some(e) = decode_err {
                return Err(e);
            }
            if let Some(&(t, i)) = rows.iter().find(|(_, i)| images[*i].is_empty()) {
                return Err(DatasetError::Invalid(format!(
                    "{}: no frame within {VIDEO_TOLERANCE_S} s of {t:.4} s (frame {i}, {key})",
                    path.display()
                )));
            }
        }
        if let Some(i) = self.images[c].iter().position(|png| png.is_empty()) {
            return Err(DatasetError::Invalid(format!(
                "frame {i} (episode {}) has no video file for {key} in meta/episodes",
                self.episode_index[i]
            )));
        }
        Ok(())
    }

    fn append(&mut self, path: &Path, b: &RecordBatch) -> Result<()> {
        for (c, key) in self.image_keys.clone().iter().enumerate() {
            if self.info.features[key].dtype == "video" {
                continue;
            }
            let col = column(path, b, key)?;
            let s = col.as_struct_opt().ok_or_else(|| {
                DatasetError::field(path, key, "expected a struct of {bytes, path}")
            })?;
            let bytes = s
                .column_by_name("bytes")
                .and_then(|a| a.as_binary_opt::<i32>())
                .ok_or_else(|| DatasetError::field(path, key, "no binary `bytes` field"))?;
            for i in 0..bytes.len() {
                if bytes.is_null(i) {
                    return Err(DatasetError::field(
                        path,
                        key,
                        format!("row {i} has no image bytes"),
                    ));
                }
                self.images[c].push(bytes.value(i).to_vec());
            }
        }
        for (key, dim, out) in [
            (STATE_KEY, self.state_dim, &mut self.state),
            (ACTION_KEY, self.action_dim, &mut self.action),
        ] {
            out.extend_from_slice(float_list(path, b, key, dim)?);
        }
        for (key, out) in [
            ("episode_index", &mut self.episode_index),
            ("frame_index", &mut self.frame_index),
            ("task_index", &mut self.task_index),
        ] {
            let col = column(path, b, key)?;
            let v = col
                .as_primitive_opt::<Int64Type>()
                .ok_or_else(|| DatasetError::field(path, key, "expected int64"))?;
            out.extend(v.values().iter().map(|&x| x.max(0) as usize));
        }
        let ts = column(path, b, "timestamp")?;
        let ts = ts
            .as_primitive_opt::<Float32Type>()
            .ok_or_else(|| DatasetError::field(path, "timestamp", "expected float32"))?;
        self.timestamp.extend_from_slice(ts.values());
        match b.column_by_name(ANNOTATION_KEY) {
            Some(col) => {
                let s = col
                    .as_string_opt::<i32>()
                    .ok_or_else(|| DatasetError::field(path, ANNOTATION_KEY, "expected strings"))?;
                self.annotation
                    .extend((0..s.len()).map(|i| s.value(i).to_string()));
            }
            // A foreign dataset without segment labels: its task stands in for the annotation.
            None => self
                .annotation
                .extend(std::iter::repeat_n(String::new(), b.num_rows())),
        }
        if self.expert_horizon > 0 {
            let dims = self.expert_horizon * self.action_dim;
            self.expert_chunk
                .extend_from_slice(float_list(path, b, EXPERT_CHUNK_KEY, dims)?);
            let lengths = int_col(path, b, EXPERT_CHUNK_LENGTH_KEY)?;
            if let Some(&l) = lengths.iter().find(|&&l| l == 0 || l > self.expert_horizon) {
                return Err(DatasetError::field(
                    path,
                    EXPERT_CHUNK_LENGTH_KEY,
                    format!(
                        "a chunk of length {l}, expected 1 to {}",
                        self.expert_horizon
                    ),
                ));
            }
            self.expert_chunk_length.extend(lengths);
            let col = column(path, b, SOURCE_KEY)?;
            let s = col
                .as_string_opt::<i32>()
                .ok_or_else(|| DatasetError::field(path, SOURCE_KEY, "expected strings"))?;
            self.source
                .extend((0..s.len()).map(|i| s.value(i).to_string()));
        }
        Ok(())
    }

    fn validate(&self) -> Result<()> {
        let n = self.episode_index.len();
        let info_path = self.root.join("meta/info.json");
        if n != self.info.total_frames {
            return Err(DatasetError::field(
                &info_path,
                "total_frames",
                format!(
                    "says {}, the data files hold {n} rows",
                    self.info.total_frames
                ),
            ));
        }
        for e in &self.episodes {
            if e.to > n || e.from > e.to || e.to - e.from != e.length {
                return Err(DatasetError::Invalid(format!(
                    "episode {} spans rows {}..{} (length {}), but the data has {n} rows",
                    e.episode_index, e.from, e.to, e.length
                )));
            }
            if self.episode_index[e.from..e.to]
                .iter()
                .any(|&x| x != e.episode_index)
            {
                return Err(DatasetError::Invalid(format!(
                    "rows {}..{} do not all belong to episode {}",
                    e.from, e.to, e.episode_index
                )));
            }
        }
        let listed: std::collections::HashSet<_> =
            self.episodes.iter().map(|e| e.episode_index).collect();
        if let Some(row) = self.episode_index.iter().position(|e| !listed.contains(e)) {
            return Err(DatasetError::Invalid(format!(
                "row {row} belongs to episode {}, which meta/episodes does not list",
                self.episode_index[row]
            )));
        }
        if let Some(&t) = self.task_index.iter().find(|&&t| t >= self.tasks.len()) {
            return Err(DatasetError::Invalid(format!(
                "a frame has task_index {t}, but meta/tasks.parquet lists {} tasks",
                self.tasks.len()
            )));
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.episode_index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn image_keys(&self) -> &[String] {
        &self.image_keys
    }

    /// Whether the frames carry segment annotations (lerobot's own datasets have no such
    /// column: their task stands in for it).
    pub fn has_annotations(&self) -> bool {
        self.info.features.contains_key(ANNOTATION_KEY)
    }

    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    pub fn state(&self, i: usize) -> &[f32] {
        &self.state[i * self.state_dim..(i + 1) * self.state_dim]
    }

    pub fn action(&self, i: usize) -> &[f32] {
        &self.action[i * self.action_dim..(i + 1) * self.action_dim]
    }

    pub fn annotation(&self, i: usize) -> &str {
        &self.annotation[i]
    }

    pub fn task(&self, i: usize) -> &str {
        &self.tasks[self.task_index[i]]
    }

    pub fn episode_of(&self, i: usize) -> &EpisodeMeta {
        let e = self.episode_index[i];
        self.episodes
            .iter()
            .find(|m| m.episode_index == e)
            .expect("validated: every row's episode is listed")
    }

    /// The `k`-th action of frame `i`'s chunk, and whether it is real: the expert chunk's in a
    /// relabelled dataset, otherwise the episode's action `k` frames on; past either's end, its
    /// last action (not real).
    pub fn chunk_action(&self, i: usize, k: usize) -> (&[f32], bool) {
        if self.expert_horizon > 0 {
            let n = self.expert_chunk_length[i];
            let a = self.action_dim;
            let at = (i * self.expert_horizon + k.min(n - 1)) * a;
            return (&self.expert_chunk[at..at + a], k < n);
        }
        let last = self.episode_of(i).to - 1;
        (self.action((i + k).min(last)), i + k <= last)
    }

    /// A relabelled frame's expert chunk, its real actions only.
    pub fn expert_chunk(&self, i: usize) -> Option<Vec<&[f32]>> {
        if self.expert_horizon == 0 {
            return None;
        }
        let a = self.action_dim;
        let row =
            &self.expert_chunk[i * self.expert_horizon * a..(i + 1) * self.expert_horizon * a];
        Some(row.chunks(a).take(self.expert_chunk_length[i]).collect())
    }

    /// Who moved the arm at frame `i` of a relabelled dataset (`expert` or `policy`).
    pub fn source(&self, i: usize) -> Option<&str> {
        self.source.get(i).map(|s| s.as_str())
    }

    pub fn timestamp(&self, i: usize) -> f32 {
        self.timestamp[i]
    }

    /// Decodes camera `c` at frame `i` to HWC RGB, with (height, width).
    pub fn image(&self, c: usize, i: usize) -> Result<(Vec<u8>, (u32, u32))> {
        decode_png(&self.images[c][i])
            .map_err(|m| DatasetError::Invalid(format!("frame {i}, {}: {m}", self.image_keys[c])))
    }

    /// Frame `i` with an action chunk of `horizon` and a prompt drawn by `source`.
    pub fn sample<R: Rng>(
        &self,
        i: usize,
        horizon: usize,
        source: PromptSource,
        rng: &mut R,
    ) -> Result<Sample> {
        if i >= self.len() {
            return Err(DatasetError::Invalid(format!(
                "frame {i} is out of range: the dataset has {} frames",
                self.len()
            )));
        }
        let ep = self.episode_of(i);
        let (actions, mask) = (0..horizon)
            .map(|k| {
                let (a, real) = self.chunk_action(i, k);
                (a.to_vec(), real)
            })
            .unzip();
        let mut images = Vec::with_capacity(self.image_keys.len());
        for (c, key) in self.image_keys.iter().enumerate() {
            let (rgb, size) = self.image(c, i)?;
            images.push((key.clone(), rgb, size));
        }
        let annotation = self.annotation(i).to_string();
        let task = self.task(i).to_string();
        let use_annotation =
            !annotation.is_empty() && rng.gen_bool(source.annotation_prob.clamp(0.0, 1.0));
        Ok(Sample {
            images,
            state: self.state(i).to_vec(),
            actions,
            action_mask: mask,
            prompt: if use_annotation {
                annotation.clone()
            } else {
                task.clone()
            },
            task,
            annotation,
            episode_index: ep.episode_index,
            frame_index: self.frame_index[i],
        })
    }

    /// Distinct annotations with their frame counts (frames without one are not counted).
    pub fn annotation_counts(&self) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for a in self.annotation.iter().filter(|a| !a.is_empty()) {
            *m.entry(a.clone()).or_insert(0) += 1;
        }
        m
    }
}

fn column<'a>(path: &Path, b: &'a RecordBatch, key: &str) -> Result<&'a dyn Array> {
    b.column_by_name(key)
        .map(|c| c.as_ref())
        .ok_or_else(|| DatasetError::field(path, key, "column missing"))
}

/// A column of fixed-size float32 lists of `dim` values, as one flat slice.
fn float_list<'a>(path: &Path, b: &'a RecordBatch, key: &str, dim: usize) -> Result<&'a [f32]> {
    let col = column(path, b, key)?;
    let list = col.as_fixed_size_list_opt().ok_or_else(|| {
        DatasetError::field(
            path,
            key,
            format!("expected a fixed-size list of {dim} float32"),
        )
    })?;
    if list.value_length() as usize != dim {
        return Err(DatasetError::field(
            path,
            key,
            format!(
                "rows have {} values, info.json says {dim}",
                list.value_length()
            ),
        ));
    }
    let values = list
        .values()
        .as_primitive_opt::<Float32Type>()
        .ok_or_else(|| DatasetError::field(path, key, "values are not float32"))?;
    Ok(&values.values()[..list.len() * dim])
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    let f = File::open(path).map_err(|e| DatasetError::io(path, e))?;
    // parquet 60 panics on some corrupt footers (a negative column chunk offset, found by
    // `tests/fuzz.rs`) instead of returning an error; a corrupt file must be named, not abort
    // training or `dataset info`.
    std::panic::catch_unwind(move || {
        let reader = ParquetRecordBatchReaderBuilder::try_new(f)
            .map_err(|e| DatasetError::parquet(path, e))?
            .build()
            .map_err(|e| DatasetError::parquet(path, e))?;
        reader
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| DatasetError::parquet(path, e))
    })
    .unwrap_or_else(|p| {
        let why = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "the parquet reader panicked".into());
        Err(DatasetError::Parquet {
            path: path.to_path_buf(),
            message: format!("corrupt file: {why}"),
        })
    })
}

fn read_tasks(path: &Path) -> Result<Vec<String>> {
    let mut tasks: Vec<(usize, String)> = Vec::new();
    for b in read_batches(path)? {
        let idx = column(path, &b, "task_index")?
            .as_primitive_opt::<Int64Type>()
            .ok_or_else(|| DatasetError::field(path, "task_index", "expected int64"))?
            .clone();
        let names = column(path, &b, "task")?;
        let names = names
            .as_string_opt::<i32>()
            .ok_or_else(|| DatasetError::field(path, "task", "expected strings"))?;
        for i in 0..b.num_rows() {
            tasks.push((idx.value(i).max(0) as usize, names.value(i).to_string()));
        }
    }
    tasks.sort();
    for (k, (i, _)) in tasks.iter().enumerate() {
        if *i != k {
            return Err(DatasetError::field(
                path,
                "task_index",
                "task indices are not 0..n",
            ));
        }
    }
    Ok(tasks.into_iter().map(|(_, t)| t).collect())
}

fn episode_files(root: &Path) -> Result<Vec<PathBuf>> {
    let dir = root.join("meta/episodes");
    let mut files = Vec::new();
    let chunks = std::fs::read_dir(&dir).map_err(|e| DatasetError::io(&dir, e))?;
    for chunk in chunks {
        let chunk = chunk.map_err(|e| DatasetError::io(&dir, e))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(|e| DatasetError::io(&chunk, e))? {
            let f = f.map_err(|e| DatasetError::io(&chunk, e))?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                files.push(f);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DatasetError::Missing {
            path: dir.join("chunk-000/file-000.parquet"),
        });
    }
    Ok(files)
}

fn int_col(path: &Path, b: &RecordBatch, key: &str) -> Result<Vec<usize>> {
    Ok(column(path, b, key)?
        .as_primitive_opt::<Int64Type>()
        .ok_or_else(|| DatasetError::field(path, key, "expected int64"))?
        .values()
        .iter()
        .map(|&v| v.max(0) as usize)
        .collect())
}

fn read_episodes(root: &Path) -> Result<Vec<EpisodeMeta>> {
    let mut out = Vec::new();
    for path in episode_files(root)? {
        for b in read_batches(&path)? {
            let idx = int_col(&path, &b, "episode_index")?;
            let len = int_col(&path, &b, "length")?;
            let from = int_col(&path, &b, "dataset_from_index")?;
            let to = int_col(&path, &b, "dataset_to_index")?;
            let tasks = column(&path, &b, "tasks")?
                .as_list_opt::<i32>()
                .ok_or_else(|| DatasetError::field(&path, "tasks", "expected a list of strings"))?
                .clone();
            for i in 0..b.num_rows() {
                let t = tasks.value(i);
                let t = t
                    .as_string_opt::<i32>()
                    .ok_or_else(|| DatasetError::field(&path, "tasks", "expected strings"))?;
                out.push(EpisodeMeta {
                    episode_index: idx[i],
                    tasks: (0..t.len()).map(|k| t.value(k).to_string()).collect(),
                    length: len[i],
                    from: from[i],
                    to: to[i],
                });
            }
        }
    }
    out.sort_by_key(|e| e.episode_index);
    Ok(out)
}

/// Each episode's file for video feature `key` and where in it the episode starts:
/// (episode, chunk, file, from_timestamp).
fn read_episode_videos(root: &Path, key: &str) -> Result<Vec<(usize, usize, usize, f64)>> {
    let mut out = Vec::new();
    for path in episode_files(root)? {
        for b in read_batches(&path)? {
            let ep = int_col(&path, &b, "episode_index")?;
            let chunk = int_col(&path, &b, &format!("videos/{key}/chunk_index"))?;
            let file = int_col(&path, &b, &format!("videos/{key}/file_index"))?;
            let name = format!("videos/{key}/from_timestamp");
            let col = column(&path, &b, &name)?;
            let from: Vec<f64> = if let Some(a) = col.as_primitive_opt::<Float64Type>() {
                a.values().to_vec()
            } else if let Some(a) = col.as_primitive_opt::<Float32Type>() {
                a.values().iter().map(|&x| x as f64).collect()
            } else {
                return Err(DatasetError::field(
                    &path,
                    &name,
                    "expected float64 seconds",
                ));
            };
            for i in 0..b.num_rows() {
                out.push((ep[i], chunk[i], file[i], from[i]));
            }
        }
    }
    Ok(out)
}

fn read_episode_files(root: &Path) -> Result<Vec<(usize, usize)>> {
    let mut out = Vec::new();
    for path in episode_files(root)? {
        for b in read_batches(&path)? {
            let c = int_col(&path, &b, "data/chunk_index")?;
            let f = int_col(&path, &b, "data/file_index")?;
            out.extend(c.into_iter().zip(f));
        }
    }
    Ok(out)
}

/// An 8-bit RGB, RGBA or grey PNG as HWC RGB bytes with (height, width).
pub fn decode_png(bytes: &[u8]) -> std::result::Result<(Vec<u8>, (u32, u32)), String> {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder
        .read_info()
        .map_err(|e| format!("not a PNG image ({e})"))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("corrupt PNG ({e})"))?;
    buf.truncate(info.buffer_size());
    let (w, h) = (info.width, info.height);
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|&g| [g, g, g]).collect(),
        other => return Err(format!("unsupported PNG colour type {other:?}")),
    };
    if info.bit_depth != png::BitDepth::Eight {
        return Err(format!("unsupported PNG bit depth {:?}", info.bit_depth));
    }
    Ok((rgb, (h, w)))
}
