//! Writes a LeRobot v3.0 dataset episode by episode: frames are buffered per episode, each saved
//! episode becomes a record batch of the current data file (a new file past the size limit), and
//! `finish` writes the meta files. Nothing is written over an existing dataset.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{BinaryBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray, RecordBatch,
    StringArray, StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;

use super::info::{Feature, Info};
use super::stats::{FeatureStats, RunningStats, STAT_KEYS};
use super::{
    chunk_path, video_path, DatasetError, Result, ACTION_KEY, ANNOTATION_KEY, CODEBASE_VERSION,
    EXPERT_CHUNK_KEY, EXPERT_CHUNK_LENGTH_KEY, IMAGE_PREFIX, SOURCE_KEY, STATE_KEY,
};
use crate::video::{Codec, VideoWriter, AV1_MIN_SIDE};

const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const EPISODES_PATH: &str = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
const CHUNKS_SIZE: usize = 1000;
const DATA_FILE_MB: usize = 100;

/// The shape of a dataset: robot, rate, cameras and vector names.
#[derive(Debug, Clone)]
pub struct DatasetSpec {
    pub robot_type: String,
    pub fps: u32,
    /// Camera names without the `observation.images.` prefix.
    pub cameras: Vec<String>,
    /// Image height and width (all cameras alike).
    pub image_size: (u32, u32),
    pub state_names: Vec<String>,
    pub action_names: Vec<String>,
    /// Relabelled datasets (DAgger's): the length of the expert chunk every frame carries, 0 for
    /// demonstrations, whose chunk is the actions that follow.
    pub expert_horizon: usize,
    /// Cameras as MP4 files under `videos/` (lerobot's `dtype: video`, one file per episode and
    /// camera) instead of PNG images in the parquet.
    pub video: Option<Codec>,
}

/// One time step: an RGB image (HWC, row-major) per camera in the spec's order, the state, the
/// action taken, and the segment command being carried out.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub images: Vec<Vec<u8>>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    pub annotation: String,
    /// Required where the spec has an `expert_horizon`, absent otherwise.
    pub relabel: Option<Relabel>,
}

/// Who moved the arm at a frame of a relabelled episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Expert,
    Policy,
}

impl Source {
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Expert => "expert",
            Source::Policy => "policy",
        }
    }
}

/// A DAgger frame's label: the chunk the expert would execute from this frame's state (at most
/// `expert_horizon` actions, fewer where its plan waits on an outcome), and who moved the arm.
/// The frame's `action` is the chunk's first action.
#[derive(Debug, Clone, PartialEq)]
pub struct Relabel {
    pub source: Source,
    pub expert_chunk: Vec<Vec<f32>>,
}

struct EpisodeRow {
    index: usize,
    task: String,
    length: usize,
    chunk: usize,
    file: usize,
    from: usize,
    to: usize,
    /// The episode's statistics per feature, in `meta/stats.json`'s order.
    stats: Vec<(String, FeatureStats)>,
    /// Video datasets: each camera's file (chunk, file) and the episode's span in it, seconds.
    videos: Vec<(usize, usize, f64, f64)>,
}

pub struct DatasetWriter {
    dir: PathBuf,
    spec: DatasetSpec,
    schema: Arc<Schema>,
    /// Frames of the episode under way (images already PNG-encoded).
    pending: Vec<(Vec<Vec<u8>>, Frame)>,
    writer: Option<(ArrowWriter<File>, PathBuf)>,
    file_index: usize,
    total_frames: usize,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRow>,
    image_stats: Vec<RunningStats>,
    state_stats: RunningStats,
    action_stats: RunningStats,
    scalar_stats: BTreeMap<&'static str, RunningStats>,
}

impl DatasetWriter {
    /// Starts a dataset in `dir`, which must not hold one already.
    pub fn create(dir: &Path, spec: DatasetSpec) -> Result<DatasetWriter> {
        let info_path = dir.join("meta/info.json");
        if info_path.exists() {
            return Err(DatasetError::Invalid(format!(
                "{} already holds a dataset; choose another --out or remove it first",
                dir.display()
            )));
        }
        if spec.cameras.is_empty() || spec.state_names.is_empty() || spec.action_names.is_empty() {
            return Err(DatasetError::Invalid(
                "a dataset needs at least one camera, one state and one action dimension".into(),
            ));
        }
        if spec.video == Some(Codec::Av1) {
            let (h, w) = spec.image_size;
            if h.min(w) < AV1_MIN_SIDE {
                return Err(DatasetError::Invalid(format!(
                    "AV1 video needs images of at least {AV1_MIN_SIDE}x{AV1_MIN_SIDE}, not {h}x{w}: use h264"
                )));
            }
        }
        std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
        let schema = Arc::new(data_schema(&spec));
        Ok(DatasetWriter {
            dir: dir.to_path_buf(),
            image_stats: spec.cameras.iter().map(|_| RunningStats::image()).collect(),
            state_stats: RunningStats::vector(spec.state_names.len()),
            action_stats: RunningStats::vector(spec.action_names.len()),
            scalar_stats: SCALAR_FEATURES
                .into_iter()
                .map(|k| (k, RunningStats::vector(1)))
                .collect(),
            spec,
            schema,
            pending: Vec::new(),
            writer: None,
            file_index: 0,
            total_frames: 0,
            tasks: Vec::new(),
            episodes: Vec::new(),
        })
    }

    /// Frames added to the episode being written, not yet saved.
    pub fn pending_frames(&self) -> usize {
        self.pending.len()
    }

    pub fn frames_written(&self) -> usize {
        self.total_frames
    }

    /// Adds a frame to the current episode, checking it against the spec.
    pub fn add_frame(&mut self, frame: Frame) -> Result<()> {
        let (h, w) = self.spec.image_size;
        if frame.images.len() != self.spec.cameras.len() {
            return Err(DatasetError::Invalid(format!(
                "frame has {} images, the dataset has {} cameras ({})",
                frame.images.len(),
                self.spec.cameras.len(),
                self.spec.cameras.join(", ")
            )));
        }
        for (img, cam) in frame.images.iter().zip(&self.spec.cameras) {
            if img.len() != (h * w * 3) as usize {
                return Err(DatasetError::Invalid(format!(
                    "image of camera {cam} has {} bytes, expected {h}x{w}x3 = {}",
                    img.len(),
                    h * w * 3
                )));
            }
        }
        for (key, v, n) in [
            (STATE_KEY, &frame.state, self.spec.state_names.len()),
            (ACTION_KEY, &frame.action, self.spec.action_names.len()),
        ] {
            if v.len() != n {
                return Err(DatasetError::Invalid(format!(
                    "{key} has {} values, expected {n}",
                    v.len()
                )));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(DatasetError::Invalid(format!(
                    "{key} holds a non-finite value"
                )));
            }
        }
        self.check_relabel(&frame)?;
        // A video dataset encodes its cameras per episode, at save_episode.
        let pngs = match self.spec.video {
            Some(_) => Vec::new(),
            None => frame
                .images
                .iter()
                .map(|rgb| encode_png(rgb, w, h))
                .collect::<Result<Vec<_>>>()?,
        };
        self.pending.push((pngs, frame));
        Ok(())
    }

    fn check_relabel(&self, frame: &Frame) -> Result<()> {
        let horizon = self.spec.expert_horizon;
        match (&frame.relabel, horizon) {
            (None, 0) => Ok(()),
            (Some(_), 0) => Err(DatasetError::Invalid(
                "frame carries an expert chunk, but the dataset's spec has no expert_horizon".into(),
            )),
            (None, _) => Err(DatasetError::Invalid(format!(
                "this dataset is relabelled (expert_horizon {horizon}): every frame needs its expert chunk"
            ))),
            (Some(r), _) => {
                if r.expert_chunk.is_empty() || r.expert_chunk.len() > horizon {
                    return Err(DatasetError::Invalid(format!(
                        "expert chunk of {} actions, expected 1 to {horizon}",
                        r.expert_chunk.len()
                    )));
                }
                let dims = self.spec.action_names.len();
                if r
                    .expert_chunk
                    .iter()
                    .any(|a| a.len() != dims || a.iter().any(|x| !x.is_finite()))
                {
                    return Err(DatasetError::Invalid(format!(
                        "expert chunk actions must have {dims} finite values"
                    )));
                }
                Ok(())
            }
        }
    }

    /// Drops the frames of the episode under way (a failed demonstration).
    pub fn discard_episode(&mut self) {
        self.pending.clear();
    }

    /// Writes the buffered frames as one episode of `task`.
    pub fn save_episode(&mut self, task: &str) -> Result<()> {
        if self.pending.is_empty() {
            return Err(DatasetError::Invalid(
                "cannot save an episode with no frames".into(),
            ));
        }
        let task_index = match self.tasks.iter().position(|t| t == task) {
            Some(i) => i,
            None => {
                self.tasks.push(task.to_string());
                self.tasks.len() - 1
            }
        };
        let frames = std::mem::take(&mut self.pending);
        let n = frames.len();
        let episode_index = self.episodes.len();
        let from = self.total_frames;
        let batch = self.batch(&frames, episode_index, task_index, from)?;
        let (chunk, file) = self.ensure_writer()?;
        let (writer, path) = self.writer.as_mut().expect("ensure_writer opened one");
        writer
            .write(&batch)
            .map_err(|e| DatasetError::parquet(path, e))?;
        writer.flush().map_err(|e| DatasetError::parquet(path, e))?;

        let videos = match self.spec.video {
            Some(codec) => self.write_videos(&frames, episode_index, codec)?,
            None => Vec::new(),
        };
        let mut images: Vec<RunningStats> = self
            .spec
            .cameras
            .iter()
            .map(|_| RunningStats::image())
            .collect();
        let mut state = RunningStats::vector(self.spec.state_names.len());
        let mut action = RunningStats::vector(self.spec.action_names.len());
        let mut scalars: BTreeMap<&'static str, RunningStats> = SCALAR_FEATURES
            .into_iter()
            .map(|k| (k, RunningStats::vector(1)))
            .collect();
        let fps = self.spec.fps as f32;
        for (k, (_, f)) in frames.iter().enumerate() {
            state.push_vector(&f.state);
            action.push_vector(&f.action);
            for (c, img) in f.images.iter().enumerate() {
                images[c].push_image(img);
            }
            for (key, v) in [
                ("timestamp", k as f32 / fps),
                ("frame_index", k as f32),
                ("episode_index", episode_index as f32),
                ("index", (from + k) as f32),
                ("task_index", task_index as f32),
            ] {
                if let Some(s) = scalars.get_mut(key) {
                    s.push_vector(&[v]);
                }
            }
        }
        let mut stats = Vec::new();
        for (c, (cam, s)) in self.spec.cameras.iter().zip(&images).enumerate() {
            self.image_stats[c].merge(s);
            stats.push((format!("{IMAGE_PREFIX}{cam}"), s.finish()));
        }
        self.state_stats.merge(&state);
        self.action_stats.merge(&action);
        stats.push((STATE_KEY.to_string(), state.finish()));
        stats.push((ACTION_KEY.to_string(), action.finish()));
        for (key, s) in &scalars {
            self.scalar_stats
                .get_mut(key)
                .expect("the same scalar features")
                .merge(s);
            stats.push((key.to_string(), s.finish()));
        }
        self.episodes.push(EpisodeRow {
            index: episode_index,
            task: task.to_string(),
            length: n,
            chunk,
            file,
            from,
            to: from + n,
            stats,
            videos,
        });
        self.total_frames += n;
        Ok(())
    }

    /// One MP4 per camera for this episode; returns each one's (chunk, file, from, to seconds).
    fn write_videos(
        &self,
        frames: &[(Vec<Vec<u8>>, Frame)],
        episode_index: usize,
        codec: Codec,
    ) -> Result<Vec<(usize, usize, f64, f64)>> {
        let (h, w) = self.spec.image_size;
        let (chunk, file) = (episode_index / CHUNKS_SIZE, episode_index % CHUNKS_SIZE);
        let mut out = Vec::new();
        for (c, cam) in self.spec.cameras.iter().enumerate() {
            let path = self.dir.join(video_path(
                VIDEO_PATH,
                &format!("{IMAGE_PREFIX}{cam}"),
                chunk,
                file,
            ));
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
            }
            let video = |e: crate::video::VideoError| DatasetError::Invalid(e.to_string());
            let mut v = VideoWriter::create(&path, w, h, self.spec.fps, codec).map_err(video)?;
            for (_, f) in frames {
                v.push(&f.images[c]).map_err(video)?;
            }
            v.finish().map_err(video)?;
            out.push((chunk, file, 0.0, frames.len() as f64 / self.spec.fps as f64));
        }
        Ok(out)
    }

    /// Opens the data file to append to, rolling over past the size limit.
    fn ensure_writer(&mut self) -> Result<(usize, usize)> {
        if let Some((w, _)) = &self.writer {
            if w.bytes_written() > DATA_FILE_MB * 1024 * 1024 {
                self.close_writer()?;
                self.file_index += 1;
            }
        }
        let (chunk, file) = (self.file_index / CHUNKS_SIZE, self.file_index % CHUNKS_SIZE);
        if self.writer.is_none() {
            let path = self.dir.join(chunk_path(DATA_PATH, chunk, file));
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
            }
            let f = File::create(&path).map_err(|e| DatasetError::io(&path, e))?;
            let props = WriterProperties::builder()
                .set_compression(Compression::SNAPPY)
                .build();
            let w = ArrowWriter::try_new(f, self.schema.clone(), Some(props))
                .map_err(|e| DatasetError::parquet(&path, e))?;
            self.writer = Some((w, path));
        }
        Ok((chunk, file))
    }

    fn close_writer(&mut self) -> Result<()> {
        if let Some((w, path)) = self.writer.take() {
            w.close().map_err(|e| DatasetError::parquet(&path, e))?;
        }
        Ok(())
    }

    fn batch(
        &self,
        frames: &[(Vec<Vec<u8>>, Frame)],
        episode_index: usize,
        task_index: usize,
        from: usize,
    ) -> Result<RecordBatch> {
        let n = frames.len();
        let mut cols: Vec<ArrayRef> = Vec::new();
        let parquet_cameras = match self.spec.video {
            Some(_) => 0,
            None => self.spec.cameras.len(),
        };
        for c in 0..parquet_cameras {
            let mut bytes = BinaryBuilder::new();
            let mut paths = StringBuilder::new();
            for (pngs, _) in frames {
                bytes.append_value(&pngs[c]);
                paths.append_null();
            }
            cols.push(Arc::new(StructArray::new(
                image_fields(),
                vec![Arc::new(bytes.finish()), Arc::new(paths.finish())],
                None,
            )));
        }
        let fixed = |get: &dyn Fn(&Frame) -> &Vec<f32>, dims: usize| -> ArrayRef {
            let values: Vec<f32> = frames
                .iter()
                .flat_map(|(_, f)| get(f).iter().copied())
                .collect();
            Arc::new(FixedSizeListArray::new(
                Arc::new(Field::new("item", DataType::Float32, true)),
                dims as i32,
                Arc::new(Float32Array::from(values)),
                None,
            ))
        };
        cols.push(fixed(&|f| &f.state, self.spec.state_names.len()));
        cols.push(fixed(&|f| &f.action, self.spec.action_names.len()));
        let fps = self.spec.fps as f32;
        cols.push(Arc::new(Float32Array::from(
            (0..n).map(|k| k as f32 / fps).collect::<Vec<_>>(),
        )));
        cols.push(Arc::new(Int64Array::from(
            (0..n as i64).collect::<Vec<_>>(),
        )));
        cols.push(Arc::new(Int64Array::from(vec![episode_index as i64; n])));
        cols.push(Arc::new(Int64Array::from(
            (from as i64..(from + n) as i64).collect::<Vec<_>>(),
        )));
        cols.push(Arc::new(Int64Array::from(vec![task_index as i64; n])));
        cols.push(Arc::new(StringArray::from(
            frames
                .iter()
                .map(|(_, f)| f.annotation.as_str())
                .collect::<Vec<_>>(),
        )));
        let horizon = self.spec.expert_horizon;
        if horizon > 0 {
            let dims = self.spec.action_names.len();
            let relabels: Vec<&Relabel> = frames
                .iter()
                .filter_map(|(_, f)| f.relabel.as_ref())
                .collect();
            let mut values = Vec::with_capacity(n * horizon * dims);
            for r in &relabels {
                // Padded with the last action; the length column says where the plan ends.
                let last = r.expert_chunk.last().expect("checked non-empty");
                for k in 0..horizon {
                    values.extend_from_slice(r.expert_chunk.get(k).unwrap_or(last));
                }
            }
            cols.push(Arc::new(FixedSizeListArray::new(
                Arc::new(Field::new("item", DataType::Float32, true)),
                (horizon * dims) as i32,
                Arc::new(Float32Array::from(values)),
                None,
            )));
            cols.push(Arc::new(Int64Array::from(
                relabels
                    .iter()
                    .map(|r| r.expert_chunk.len() as i64)
                    .collect::<Vec<_>>(),
            )));
            cols.push(Arc::new(StringArray::from(
                relabels
                    .iter()
                    .map(|r| r.source.as_str())
                    .collect::<Vec<_>>(),
            )));
        }
        RecordBatch::try_new(self.schema.clone(), cols)
            .map_err(|e| DatasetError::Invalid(format!("building a record batch: {e}")))
    }

    /// Closes the data file and writes the meta files, the checksum manifest last; returns the
    /// final info.json. A meta file added afterwards needs [`super::checksums::write`] again.
    pub fn finish(mut self) -> Result<Info> {
        if !self.pending.is_empty() {
            return Err(DatasetError::Invalid(format!(
                "{} frames were added but never saved as an episode",
                self.pending.len()
            )));
        }
        self.close_writer()?;
        let meta = self.dir.join("meta");
        std::fs::create_dir_all(&meta).map_err(|e| DatasetError::io(&meta, e))?;
        self.write_tasks()?;
        self.write_episodes()?;
        self.write_stats()?;
        let info = self.info();
        let path = meta.join("info.json");
        let text = serde_json::to_string_pretty(&info).expect("info serializes");
        std::fs::write(&path, text).map_err(|e| DatasetError::io(&path, e))?;
        super::checksums::write(&self.dir)?;
        Ok(info)
    }

    fn info(&self) -> Info {
        let (h, w) = self.spec.image_size;
        let mut features = BTreeMap::new();
        for cam in &self.spec.cameras {
            let (dtype, info) = match self.spec.video {
                None => ("image", None),
                // lerobot's video feature info.
                Some(codec) => (
                    "video",
                    Some(json!({
                        "video.height": h,
                        "video.width": w,
                        "video.codec": codec.name(),
                        "video.pix_fmt": "yuv420p",
                        "video.is_depth_map": false,
                        "video.fps": self.spec.fps,
                        "video.channels": 3,
                        "has_audio": false
                    })),
                ),
            };
            features.insert(
                format!("{IMAGE_PREFIX}{cam}"),
                Feature {
                    dtype: dtype.into(),
                    shape: vec![h as usize, w as usize, 3],
                    names: Some(json!(["height", "width", "channels"])),
                    info,
                },
            );
        }
        features.insert(
            STATE_KEY.into(),
            Feature {
                dtype: "float32".into(),
                shape: vec![self.spec.state_names.len()],
                names: Some(json!(self.spec.state_names)),
                info: None,
            },
        );
        features.insert(
            ACTION_KEY.into(),
            Feature {
                dtype: "float32".into(),
                shape: vec![self.spec.action_names.len()],
                names: Some(json!(self.spec.action_names)),
                info: None,
            },
        );
        for (k, dtype) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
            (ANNOTATION_KEY, "string"),
        ] {
            features.insert(
                k.into(),
                Feature {
                    dtype: dtype.into(),
                    shape: vec![1],
                    names: None,
                    info: None,
                },
            );
        }
        if self.spec.expert_horizon > 0 {
            let h = self.spec.expert_horizon;
            let a = self.spec.action_names.len();
            features.insert(
                EXPERT_CHUNK_KEY.into(),
                Feature {
                    dtype: "float32".into(),
                    shape: vec![h * a],
                    names: None,
                    info: None,
                },
            );
            for (k, dtype) in [(EXPERT_CHUNK_LENGTH_KEY, "int64"), (SOURCE_KEY, "string")] {
                features.insert(
                    k.into(),
                    Feature {
                        dtype: dtype.into(),
                        shape: vec![1],
                        names: None,
                        info: None,
                    },
                );
            }
        }
        Info {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: Some(self.spec.robot_type.clone()),
            total_episodes: self.episodes.len(),
            total_frames: self.total_frames,
            total_tasks: self.tasks.len(),
            chunks_size: CHUNKS_SIZE,
            data_files_size_in_mb: DATA_FILE_MB,
            video_files_size_in_mb: 500,
            fps: self.spec.fps,
            splits: BTreeMap::from([("train".to_string(), format!("0:{}", self.episodes.len()))]),
            data_path: DATA_PATH.into(),
            video_path: Some(VIDEO_PATH.into()),
            features,
        }
    }

    /// `meta/tasks.parquet`, with pandas metadata so that pandas reads the task as the index,
    /// as lerobot expects.
    fn write_tasks(&self) -> Result<()> {
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "pi0", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.3"
        });
        let schema = Schema::new(vec![
            Field::new("task_index", DataType::Int64, false),
            Field::new("task", DataType::Utf8, false),
        ])
        .with_metadata(std::collections::HashMap::from([(
            "pandas".to_string(),
            pandas.to_string(),
        )]));
        let batch = RecordBatch::try_new(
            Arc::new(schema),
            vec![
                Arc::new(Int64Array::from(
                    (0..self.tasks.len() as i64).collect::<Vec<_>>(),
                )),
                Arc::new(StringArray::from(self.tasks.clone())),
            ],
        )
        .map_err(|e| DatasetError::Invalid(e.to_string()))?;
        write_parquet(&self.dir.join("meta/tasks.parquet"), &batch)
    }

    fn write_episodes(&self) -> Result<()> {
        let eps = &self.episodes;
        let i64col = |f: &dyn Fn(&EpisodeRow) -> usize| -> ArrayRef {
            Arc::new(Int64Array::from(
                eps.iter().map(|e| f(e) as i64).collect::<Vec<_>>(),
            ))
        };
        let mut fields = vec![
            Field::new("episode_index", DataType::Int64, false),
            Field::new(
                "tasks",
                DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
                false,
            ),
            Field::new("length", DataType::Int64, false),
            Field::new("data/chunk_index", DataType::Int64, false),
            Field::new("data/file_index", DataType::Int64, false),
            Field::new("dataset_from_index", DataType::Int64, false),
            Field::new("dataset_to_index", DataType::Int64, false),
            Field::new("meta/episodes/chunk_index", DataType::Int64, false),
            Field::new("meta/episodes/file_index", DataType::Int64, false),
        ];
        let tasks = {
            let values = StringArray::from(eps.iter().map(|e| e.task.as_str()).collect::<Vec<_>>());
            ListArray::new(
                Arc::new(Field::new("item", DataType::Utf8, true)),
                OffsetBuffer::from_lengths(vec![1; eps.len()]),
                Arc::new(values),
                None,
            )
        };
        let mut cols: Vec<ArrayRef> = vec![
            i64col(&|e| e.index),
            Arc::new(tasks),
            i64col(&|e| e.length),
            i64col(&|e| e.chunk),
            i64col(&|e| e.file),
            i64col(&|e| e.from),
            i64col(&|e| e.to),
            i64col(&|_| 0),
            i64col(&|_| 0),
        ];
        if self.spec.video.is_some() {
            for (c, cam) in self.spec.cameras.iter().enumerate() {
                let key = format!("videos/{IMAGE_PREFIX}{cam}");
                fields.push(Field::new(
                    format!("{key}/chunk_index"),
                    DataType::Int64,
                    false,
                ));
                cols.push(i64col(&|e| e.videos[c].0));
                fields.push(Field::new(
                    format!("{key}/file_index"),
                    DataType::Int64,
                    false,
                ));
                cols.push(i64col(&|e| e.videos[c].1));
                for (name, get) in [
                    (
                        "from_timestamp",
                        (|v| v.2) as fn(&(usize, usize, f64, f64)) -> f64,
                    ),
                    ("to_timestamp", |v| v.3),
                ] {
                    fields.push(Field::new(
                        format!("{key}/{name}"),
                        DataType::Float64,
                        false,
                    ));
                    cols.push(Arc::new(Float64Array::from(
                        eps.iter().map(|e| get(&e.videos[c])).collect::<Vec<_>>(),
                    )));
                }
            }
        }
        // Per-episode stats of every numeric feature, as lerobot writes them: one
        // `stats/{feature}/{stat}` column each, lists nested as the statistic is.
        if let Some(first) = eps.first() {
            for (f, (key, _)) in first.stats.iter().enumerate() {
                for stat in STAT_KEYS {
                    let rows: Vec<&serde_json::Value> = eps
                        .iter()
                        .map(|e| e.stats[f].1.get(stat).expect("a known statistic"))
                        .collect();
                    let col = stat_column(&rows, stat == "count")
                        .map_err(|m| DatasetError::Invalid(format!("stats/{key}/{stat}: {m}")))?;
                    fields.push(Field::new(
                        format!("stats/{key}/{stat}"),
                        col.data_type().clone(),
                        false,
                    ));
                    cols.push(col);
                }
            }
        }
        let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
            .map_err(|e| DatasetError::Invalid(e.to_string()))?;
        write_parquet(&self.dir.join(chunk_path(EPISODES_PATH, 0, 0)), &batch)
    }

    fn write_stats(&self) -> Result<()> {
        let mut stats = serde_json::Map::new();
        for (cam, s) in self.spec.cameras.iter().zip(&self.image_stats) {
            stats.insert(format!("{IMAGE_PREFIX}{cam}"), json!(s.finish()));
        }
        stats.insert(STATE_KEY.into(), json!(self.state_stats.finish()));
        stats.insert(ACTION_KEY.into(), json!(self.action_stats.finish()));
        for (k, s) in &self.scalar_stats {
            stats.insert((*k).into(), json!(s.finish()));
        }
        let path = self.dir.join("meta/stats.json");
        let text = serde_json::to_string_pretty(&stats).expect("stats serialize");
        std::fs::write(&path, text).map_err(|e| DatasetError::io(&path, e))
    }
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn data_schema(spec: &DatasetSpec) -> Schema {
    let parquet_cameras = if spec.video.is_some() {
        &[][..]
    } else {
        &spec.cameras[..]
    };
    let mut fields: Vec<Field> = parquet_cameras
        .iter()
        .map(|c| {
            Field::new(
                format!("{IMAGE_PREFIX}{c}"),
                DataType::Struct(image_fields()),
                true,
            )
        })
        .collect();
    let list = |n: usize| {
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float32, true)),
            n as i32,
        )
    };
    fields.push(Field::new(STATE_KEY, list(spec.state_names.len()), false));
    fields.push(Field::new(ACTION_KEY, list(spec.action_names.len()), false));
    fields.push(Field::new("timestamp", DataType::Float32, false));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        fields.push(Field::new(k, DataType::Int64, false));
    }
    fields.push(Field::new(ANNOTATION_KEY, DataType::Utf8, false));
    if spec.expert_horizon > 0 {
        let dims = spec.expert_horizon * spec.action_names.len();
        fields.push(Field::new(EXPERT_CHUNK_KEY, list(dims), false));
        fields.push(Field::new(EXPERT_CHUNK_LENGTH_KEY, DataType::Int64, false));
        fields.push(Field::new(SOURCE_KEY, DataType::Utf8, false));
    }
    Schema::new(fields)
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
    }
    let f = File::create(path).map_err(|e| DatasetError::io(path, e))?;
    let mut w = ArrowWriter::try_new(f, batch.schema(), None)
        .map_err(|e| DatasetError::parquet(path, e))?;
    w.write(batch).map_err(|e| DatasetError::parquet(path, e))?;
    w.close().map_err(|e| DatasetError::parquet(path, e))?;
    Ok(())
}

/// An 8-bit RGB PNG of HWC bytes.
pub fn encode_png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc
            .write_header()
            .map_err(|e| DatasetError::Invalid(format!("PNG encoding: {e}")))?;
        w.write_image_data(rgb)
            .map_err(|e| DatasetError::Invalid(format!("PNG encoding: {e}")))?;
    }
    Ok(out)
}

/// The numeric features whose statistics are kept besides the cameras, the state and the action.
const SCALAR_FEATURES: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// One statistic across episodes as an arrow column: a list per episode, nested as deep as the
/// statistic's JSON array (vectors `[D]`, images `[3, 1, 1]`), of doubles, or of integers for
/// `count`.
fn stat_column(
    rows: &[&serde_json::Value],
    integer: bool,
) -> std::result::Result<ArrayRef, String> {
    let lists: Vec<&Vec<serde_json::Value>> = rows
        .iter()
        .map(|v| v.as_array().ok_or_else(|| format!("{v} is not a list")))
        .collect::<std::result::Result<_, _>>()?;
    let children: Vec<&serde_json::Value> = lists.iter().flat_map(|l| l.iter()).collect();
    let values: ArrayRef = if children.iter().all(|c| c.is_array()) && !children.is_empty() {
        stat_column(&children, integer)?
    } else if integer {
        let v: Option<Vec<i64>> = children.iter().map(|c| c.as_i64()).collect();
        Arc::new(Int64Array::from(v.ok_or("a count is not an integer")?))
    } else {
        let v: Option<Vec<f64>> = children.iter().map(|c| c.as_f64()).collect();
        Arc::new(Float64Array::from(v.ok_or("a statistic is not a number")?))
    };
    let item = Arc::new(Field::new("item", values.data_type().clone(), true));
    Ok(Arc::new(ListArray::new(
        item,
        OffsetBuffer::from_lengths(lists.iter().map(|l| l.len())),
        values,
        None,
    )))
}
