//! MP4 video through FFmpeg's libraries (Debian's libavcodec/libavformat, by `ffmpeg-next`):
//! RGB frames in, an H.264 or AV1 file out, and back. What lerobot's video datasets hold (its
//! default codec is AV1 in yuv420p, one frame per `1 / fps` seconds) and what a person watches.

use std::path::{Path, PathBuf};
use std::sync::Once;

use ffmpeg_next as ff;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{path}: {message}")]
    Ffmpeg { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
}

pub type Result<T> = std::result::Result<T, VideoError>;

fn init() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Failing here leaves every later call to report its own error.
        let _ = ff::init();
        ff::util::log::set_level(ff::util::log::Level::Error);
    });
}

/// The smallest side SVT-AV1 encodes.
pub const AV1_MIN_SIDE: u32 = 64;

/// The encoder a video is written with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Codec {
    /// libx264: plays in every browser; for episodes people watch.
    H264,
    /// libsvtav1: lerobot's default for datasets.
    Av1,
}

impl Codec {
    fn encoder_name(self) -> &'static str {
        match self {
            Codec::H264 => "libx264",
            Codec::Av1 => "libsvtav1",
        }
    }

    /// lerobot's `info.json` name of the codec.
    pub fn name(self) -> &'static str {
        match self {
            Codec::H264 => "h264",
            Codec::Av1 => "av1",
        }
    }
}

impl std::str::FromStr for Codec {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Codec, String> {
        match s {
            "h264" => Ok(Codec::H264),
            "av1" => Ok(Codec::Av1),
            other => Err(format!("unknown video codec {other:?}: h264 or av1")),
        }
    }
}

/// One decoded frame: its presentation time and its RGB pixels (HWC, `width * height * 3`).
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedFrame {
    pub seconds: f64,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// A video being written frame by frame at a constant rate.
pub struct VideoWriter {
    path: PathBuf,
    output: ff::format::context::Output,
    encoder: ff::encoder::Video,
    scaler: ff::software::scaling::Context,
    rgb: ff::frame::Video,
    time_base: ff::Rational,
    width: u32,
    height: u32,
    frames: i64,
    /// Ticks of `time_base` a frame lasts.
    duration: i64,
    /// The next frame's time when it is pushed without one.
    next_pts: i64,
}

// SAFETY: a writer owns its FFmpeg muxer, encoder, scaler and frame exclusively, and every use
// goes through `&mut self`. FFmpeg's contexts have no thread affinity; they only must not be
// used from two threads at once, which that exclusivity rules out. So a writer can move to the
// thread an episode runs on.
unsafe impl Send for VideoWriter {}

impl VideoWriter {
    /// Opens `path` for `width` x `height` RGB frames at `fps`; both sides must be even
    /// (yuv420p halves them).
    pub fn create(path: &Path, width: u32, height: u32, fps: u32, codec: Codec) -> Result<Self> {
        VideoWriter::with_clock(path, width, height, fps, 1, codec)
    }

    /// As [`VideoWriter::create`], on a clock of `ticks_per_second` with a frame every
    /// `ticks_per_frame` ticks at the most: frames are then placed by [`VideoWriter::push_at`]
    /// at the tick they were taken, so a video of an episode keeps the episode's time whatever
    /// its frame rate.
    pub fn with_clock(
        path: &Path,
        width: u32,
        height: u32,
        ticks_per_second: u32,
        ticks_per_frame: u32,
        codec: Codec,
    ) -> Result<Self> {
        let fps = ticks_per_second;
        init();
        let fail = |message: String| VideoError::Ffmpeg {
            path: path.to_path_buf(),
            message,
        };
        if width == 0
            || height == 0
            || width % 2 == 1
            || height % 2 == 1
            || fps == 0
            || ticks_per_frame == 0
        {
            return Err(VideoError::Input {
                path: path.to_path_buf(),
                message: format!(
                    "a {width}x{height} video at {fps} fps: sides must be even and non-zero, fps positive"
                ),
            });
        }
        if codec == Codec::Av1 && (width < AV1_MIN_SIDE || height < AV1_MIN_SIDE) {
            return Err(VideoError::Input {
                path: path.to_path_buf(),
                message: format!(
                    "SVT-AV1 encodes {AV1_MIN_SIDE}x{AV1_MIN_SIDE} and larger, not {width}x{height}; use h264 for smaller images"
                ),
            });
        }
        let mut output = ff::format::output(path).map_err(|e| fail(format!("opening: {e}")))?;
        let codec_impl = ff::encoder::find_by_name(codec.encoder_name()).ok_or_else(|| {
            fail(format!(
                "this FFmpeg has no {} encoder (install Debian's libavcodec-dev: scripts/setup.sh)",
                codec.encoder_name()
            ))
        })?;
        let global_header = output
            .format()
            .flags()
            .contains(ff::format::Flags::GLOBAL_HEADER);
        let time_base = ff::Rational(1, fps as i32);
        let mut enc = ff::codec::context::Context::new_with_codec(codec_impl)
            .encoder()
            .video()
            .map_err(|e| fail(e.to_string()))?;
        enc.set_width(width);
        enc.set_height(height);
        enc.set_format(ff::format::Pixel::YUV420P);
        enc.set_time_base(time_base);
        enc.set_frame_rate(Some(ff::Rational(fps as i32, ticks_per_frame as i32)));
        if global_header {
            enc.set_flags(ff::codec::Flags::GLOBAL_HEADER);
        }
        let mut opts = ff::Dictionary::new();
        match codec {
            Codec::H264 => {
                opts.set("preset", "veryfast");
                opts.set("crf", "23");
            }
            // lerobot's settings: crf 30, a keyframe every 2 frames, for frame-exact seeking.
            Codec::Av1 => {
                opts.set("crf", "30");
                opts.set("g", "2");
                opts.set("preset", "8");
            }
        }
        let encoder = enc
            .open_with(opts)
            .map_err(|e| fail(format!("opening the {} encoder: {e}", codec.encoder_name())))?;
        {
            let mut stream = output
                .add_stream(codec_impl)
                .map_err(|e| fail(e.to_string()))?;
            stream.set_parameters(&encoder);
            stream.set_time_base(time_base);
        }
        output
            .write_header()
            .map_err(|e| fail(format!("writing the header: {e}")))?;
        let scaler = ff::software::scaling::Context::get(
            ff::format::Pixel::RGB24,
            width,
            height,
            ff::format::Pixel::YUV420P,
            width,
            height,
            ff::software::scaling::Flags::BILINEAR,
        )
        .map_err(|e| fail(e.to_string()))?;
        Ok(VideoWriter {
            path: path.to_path_buf(),
            output,
            encoder,
            scaler,
            rgb: ff::frame::Video::new(ff::format::Pixel::RGB24, width, height),
            time_base,
            width,
            height,
            frames: 0,
            duration: ticks_per_frame as i64,
            next_pts: 0,
        })
    }

    fn fail(&self, message: String) -> VideoError {
        VideoError::Ffmpeg {
            path: self.path.clone(),
            message,
        }
    }

    /// Appends one HWC RGB frame of the video's size, a frame's duration after the last.
    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        self.push_at(rgb, self.next_pts)
    }

    /// Appends a frame shown from `pts` (in the clock's ticks; later than the last frame's).
    pub fn push_at(&mut self, rgb: &[u8], pts: i64) -> Result<()> {
        if pts < self.next_pts {
            return Err(VideoError::Input {
                path: self.path.clone(),
                message: format!(
                    "frame {} at tick {pts}, before the last frame ended (tick {})",
                    self.frames, self.next_pts
                ),
            });
        }
        let (w, h) = (self.width as usize, self.height as usize);
        if rgb.len() != w * h * 3 {
            return Err(VideoError::Input {
                path: self.path.clone(),
                message: format!(
                    "frame {} has {} bytes; a {w}x{h} RGB frame has {}",
                    self.frames,
                    rgb.len(),
                    w * h * 3
                ),
            });
        }
        let stride = self.rgb.stride(0);
        let plane = self.rgb.data_mut(0);
        for (y, row) in rgb.chunks_exact(w * 3).enumerate() {
            plane[y * stride..y * stride + w * 3].copy_from_slice(row);
        }
        let mut yuv = ff::frame::Video::empty();
        self.scaler
            .run(&self.rgb, &mut yuv)
            .map_err(|e| self.fail(e.to_string()))?;
        yuv.set_pts(Some(pts));
        self.next_pts = pts + self.duration;
        self.frames += 1;
        self.encoder
            .send_frame(&yuv)
            .map_err(|e| self.fail(format!("encoding: {e}")))?;
        self.drain()
    }

    fn drain(&mut self) -> Result<()> {
        let out_tb = self
            .output
            .stream(0)
            .map(|s| s.time_base())
            .unwrap_or(self.time_base);
        let mut packet = ff::Packet::empty();
        while self.encoder.receive_packet(&mut packet).is_ok() {
            packet.set_stream(0);
            // Without a duration the MP4 muxer's edit list ends where the last frame starts,
            // and players drop that frame.
            packet.set_duration(self.duration);
            packet.rescale_ts(self.time_base, out_tb);
            packet
                .write_interleaved(&mut self.output)
                .map_err(|e| VideoError::Ffmpeg {
                    path: self.path.clone(),
                    message: format!("writing: {e}"),
                })?;
        }
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> i64 {
        self.frames
    }

    /// Flushes the encoder and writes the file's index.
    pub fn finish(mut self) -> Result<()> {
        self.encoder
            .send_eof()
            .map_err(|e| self.fail(format!("flushing: {e}")))?;
        self.drain()?;
        self.output
            .write_trailer()
            .map_err(|e| self.fail(format!("writing the trailer: {e}")))
    }
}

/// Every frame of a video's first video stream, in presentation order, as RGB at the video's
/// own size; returns (width, height) beside them.
pub fn decode(path: &Path) -> Result<(Vec<DecodedFrame>, (u32, u32))> {
    let mut frames = Vec::new();
    let size = decode_each(path, |f| {
        frames.push(f);
        Ok(())
    })?;
    frames.sort_by(|a, b| a.seconds.total_cmp(&b.seconds));
    Ok((frames, size))
}

/// Decodes a video's first video stream frame by frame, handing each to `take` as it comes
/// (in decoding order, which for these files is presentation order), so that a long file never
/// sits in memory whole; returns the frames' (width, height).
pub fn decode_each(
    path: &Path,
    mut take: impl FnMut(DecodedFrame) -> Result<()>,
) -> Result<(u32, u32)> {
    init();
    let fail = |message: String| VideoError::Ffmpeg {
        path: path.to_path_buf(),
        message,
    };
    let mut input = ff::format::input(path).map_err(|e| fail(format!("opening: {e}")))?;
    let stream = input
        .streams()
        .best(ff::media::Type::Video)
        .ok_or_else(|| fail("no video stream".into()))?;
    let index = stream.index();
    let time_base = f64::from(stream.time_base());
    let start = stream.start_time();
    let mut decoder = ff::codec::context::Context::from_parameters(stream.parameters())
        .and_then(|c| c.decoder().video())
        .map_err(|e| fail(format!("no decoder for this stream: {e}")))?;
    let (w, h) = (decoder.width(), decoder.height());
    let mut scaler = ff::software::scaling::Context::get(
        decoder.format(),
        w,
        h,
        ff::format::Pixel::RGB24,
        w,
        h,
        ff::software::scaling::Flags::BILINEAR,
    )
    .map_err(|e| fail(e.to_string()))?;
    let mut receive = |decoder: &mut ff::decoder::Video| -> Result<()> {
        let mut frame = ff::frame::Video::empty();
        while decoder.receive_frame(&mut frame).is_ok() {
            let mut rgb = ff::frame::Video::empty();
            scaler
                .run(&frame, &mut rgb)
                .map_err(|e| fail(e.to_string()))?;
            let stride = rgb.stride(0);
            let plane = rgb.data(0);
            let mut pixels = Vec::with_capacity((w * h * 3) as usize);
            for y in 0..h as usize {
                pixels.extend_from_slice(&plane[y * stride..y * stride + w as usize * 3]);
            }
            // Times as lerobot reads them: from the stream's start.
            let pts = frame.timestamp().unwrap_or(0) - start.max(0);
            take(DecodedFrame {
                seconds: pts as f64 * time_base,
                width: w,
                height: h,
                rgb: pixels,
            })?;
        }
        Ok(())
    };
    for (s, packet) in input.packets() {
        if s.index() == index {
            decoder
                .send_packet(&packet)
                .map_err(|e| fail(format!("decoding: {e}")))?;
            receive(&mut decoder)?;
        }
    }
    decoder
        .send_eof()
        .map_err(|e| fail(format!("flushing: {e}")))?;
    receive(&mut decoder)?;
    Ok((w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(k: usize, w: usize, h: usize) -> Vec<u8> {
        (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [(x * 4 + k * 10) as u8, (y * 4) as u8, 128]
            })
            .collect()
    }

    #[test]
    fn frames_written_come_back_at_their_times_and_close_to_their_pixels() {
        let dir = tempfile::tempdir().unwrap();
        for codec in [Codec::H264, Codec::Av1] {
            let path = dir.path().join(format!("v-{}.mp4", codec.name()));
            let (w, h) = (64, 64);
            let mut v = VideoWriter::create(&path, w, h, 20, codec).unwrap();
            for k in 0..12 {
                v.push(&pattern(k, w as usize, h as usize)).unwrap();
            }
            assert_eq!(v.frames(), 12);
            v.finish().unwrap();
            let (frames, size) = decode(&path).unwrap();
            assert_eq!(size, (w, h));
            assert_eq!(frames.len(), 12, "{codec:?}");
            for (k, f) in frames.iter().enumerate() {
                assert!(
                    (f.seconds - k as f64 / 20.0).abs() < 1e-6,
                    "{codec:?} {k}: {}",
                    f.seconds
                );
                let want = pattern(k, w as usize, h as usize);
                let err = f
                    .rgb
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (*a as f64 - *b as f64).abs())
                    .sum::<f64>()
                    / want.len() as f64;
                assert!(err < 6.0, "{codec:?} frame {k}: mean error {err}");
            }
        }
    }

    #[test]
    fn frames_placed_on_a_clock_keep_their_times() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("clock.mp4");
        let mut v = VideoWriter::with_clock(&path, 64, 64, 20, 16, Codec::H264).unwrap();
        for tick in [0, 16, 32, 80] {
            v.push_at(&pattern(tick as usize, 64, 64), tick).unwrap();
        }
        let e = v.push_at(&pattern(0, 64, 64), 90).unwrap_err();
        assert!(e.to_string().contains("before the last frame ended"), "{e}");
        v.finish().unwrap();
        let (frames, _) = decode(&path).unwrap();
        let times: Vec<f64> = frames.iter().map(|f| f.seconds).collect();
        assert_eq!(times, vec![0.0, 0.8, 1.6, 4.0]);
    }

    #[test]
    fn bad_sizes_and_frames_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("odd.mp4");
        let e = VideoWriter::create(&path, 63, 48, 20, Codec::H264)
            .err()
            .unwrap();
        assert!(e.to_string().contains("sides must be even"), "{e}");
        let mut v = VideoWriter::create(&path, 64, 48, 20, Codec::H264).unwrap();
        let e = VideoWriter::create(&path, 32, 32, 20, Codec::Av1)
            .err()
            .unwrap();
        assert!(e.to_string().contains("use h264"), "{e}");
        let e = v.push(&[0; 10]).unwrap_err();
        assert!(e.to_string().contains("a 64x48 RGB frame has 9216"), "{e}");
        let e = decode(&dir.path().join("missing.mp4")).unwrap_err();
        assert!(e.to_string().contains("missing.mp4"), "{e}");
    }
}
