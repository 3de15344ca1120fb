//! `episode.mp4`: what the robot's cameras saw during an episode, side by side at the policy's
//! own resolution (scaled up by whole pixels), with the command in force and who gave it along
//! the bottom, and each command's outcome shown for two seconds after it ends.

use std::path::{Path, PathBuf};

use anyhow::Context;
use low_level::video::{Codec, VideoWriter};
use plotters::prelude::*;
use sim::Observation;

use crate::episode::{CommandLog, EpisodeObserver, Event};

/// Height of the caption band under the cameras.
const BAND: u32 = 56;
/// How long an ended command's outcome stays on screen.
const OUTCOME_SECONDS: f64 = 2.0;
/// The smallest side a camera is shown at; smaller images are scaled up by a whole factor.
const MIN_PANEL: u32 = 240;

/// A command's outcome as the caption says it, and whether it is a success.
pub fn outcome_text(c: &CommandLog) -> (String, bool) {
    use sim::task::Outcome;
    match &c.outcome {
        Some(Outcome::Done) => ("done".into(), true),
        Some(Outcome::WrongObject { moved }) => (format!("wrong object ({moved})"), false),
        Some(Outcome::WrongDestination { at }) => (format!("wrong place ({at})"), false),
        Some(Outcome::NotDone) => (format!("not done ({})", c.ended_by), false),
        None => (format!("ended ({})", c.ended_by), true),
    }
}

/// The video of one episode, written as its frames arrive.
pub struct EpisodeVideo {
    path: PathBuf,
    every: u64,
    writer: Option<VideoWriter>,
    /// The last composed frame, held on screen at the end.
    last: Option<Vec<u8>>,
    size: (u32, u32),
    /// The cameras' height in the frame (the caption band starts there).
    panel: u32,
    last_tick: u64,
    command: Option<(String, String)>,
    /// (text, success, tick it ended).
    outcome: Option<(String, bool, u64)>,
    finished: Option<String>,
    /// The first error: a video that cannot be written must not end the episode.
    error: Option<String>,
}

impl EpisodeVideo {
    /// A video at `path` with a frame every `every` control ticks.
    pub fn new(path: &Path, every: u64) -> EpisodeVideo {
        EpisodeVideo {
            path: path.to_path_buf(),
            every: every.max(1),
            writer: None,
            last: None,
            size: (0, 0),
            panel: 0,
            last_tick: 0,
            command: None,
            outcome: None,
            finished: None,
            error: None,
        }
    }

    /// Ticks between frames, 0 once the video has failed.
    pub fn every(&self) -> u64 {
        if self.error.is_some() {
            0
        } else {
            self.every
        }
    }

    /// Watches the episode beside `inner`, which sees every event.
    pub fn beside<F: FnMut(&Event)>(&mut self, inner: F) -> Filmed<'_, F> {
        Filmed { video: self, inner }
    }

    /// Follows the episode's commands and its end for the caption.
    pub fn event(&mut self, ev: &Event) {
        match ev {
            Event::Command { text, source, .. } => {
                self.command = Some((source.clone(), text.clone()))
            }
            Event::CommandEnded { tick, command } => {
                let (what, ok) = outcome_text(command);
                self.outcome = Some((format!("{}: {what}", command.text), ok, *tick));
                self.command = None;
            }
            Event::Finished { score, end, .. } => {
                self.finished = Some(format!("finished: {end:?}, score {score:.2}"));
            }
            _ => {}
        }
    }

    /// Adds the cameras of `tick`; a failure is kept for [`EpisodeVideo::finish`] to report
    /// and stops the video, never the episode.
    pub fn frame(&mut self, tick: u64, obs: &Observation) {
        if self.error.is_some() {
            return;
        }
        if let Err(e) = self.add(tick, obs) {
            tracing::warn!("episode video {}: {e:#}", self.path.display());
            self.error = Some(format!("{e:#}"));
        }
    }

    fn add(&mut self, tick: u64, obs: &Observation) -> anyhow::Result<()> {
        let frame = self.compose(tick, obs)?;
        if self.writer.is_none() {
            let (w, h) = self.size;
            if let Some(dir) = self.path.parent() {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            // The control clock: each frame at the tick it was taken.
            self.writer = Some(VideoWriter::with_clock(
                &self.path,
                w,
                h,
                sim::CONTROL_HZ as u32,
                self.every as u32,
                Codec::H264,
            )?);
        }
        self.writer
            .as_mut()
            .expect("opened above")
            .push_at(&frame, tick as i64)?;
        self.last = Some(frame);
        self.last_tick = tick;
        Ok(())
    }

    /// Both cameras side by side over the caption band.
    fn compose(&mut self, tick: u64, obs: &Observation) -> anyhow::Result<Vec<u8>> {
        let side = obs
            .images
            .iter()
            .map(|(_, i)| i.width.max(i.height))
            .max()
            .unwrap_or(1);
        let k = MIN_PANEL.div_ceil(side).max(1);
        let panel = side * k;
        let n = obs.images.len().max(1) as u32;
        let (w, h) = (
            (panel * n).next_multiple_of(2),
            (panel + BAND).next_multiple_of(2),
        );
        if self.size == (0, 0) {
            self.size = (w, h);
            self.panel = panel;
        } else if self.size != (w, h) {
            anyhow::bail!(
                "the cameras changed size during the episode ({:?} then {:?})",
                self.size,
                (w, h)
            );
        }
        let mut rgb = vec![24u8; (w * h * 3) as usize];
        for (c, (_, img)) in obs.images.iter().enumerate() {
            let x0 = c as u32 * panel;
            for y in 0..img.height * k {
                for x in 0..img.width * k {
                    let s = (((y / k) * img.width + x / k) * 3) as usize;
                    let d = ((y * w + x0 + x) * 3) as usize;
                    rgb[d..d + 3].copy_from_slice(&img.data[s..s + 3]);
                }
            }
        }
        self.caption(&mut rgb, (w, h), panel, tick)?;
        Ok(rgb)
    }

    fn caption(&self, rgb: &mut [u8], size: (u32, u32), top: u32, tick: u64) -> anyhow::Result<()> {
        crate::charts::register_font()?;
        let plot = |e| anyhow::anyhow!("drawing the caption: {e:?}");
        let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
        let seconds = tick as f64 / sim::CONTROL_HZ;
        let white = ("sans-serif", 17).into_font().color(&WHITE);
        let line1 = match &self.command {
            Some((source, text)) => format!("{seconds:6.1} s   {source}: {text}"),
            None => format!("{seconds:6.1} s   (no command in force)"),
        };
        root.draw(&Text::new(line1, (8, top as i32 + 6), white.clone()))
            .map_err(plot)?;
        let line2 = match (&self.finished, &self.outcome) {
            (Some(f), _) => Some((f.clone(), true)),
            (None, Some((text, ok, at)))
                if (tick.saturating_sub(*at)) as f64 / sim::CONTROL_HZ <= OUTCOME_SECONDS =>
            {
                Some((text.clone(), *ok))
            }
            _ => None,
        };
        if let Some((text, ok)) = line2 {
            let colour = if ok {
                RGBColor(120, 220, 120)
            } else {
                RGBColor(240, 110, 100)
            };
            let style = ("sans-serif", 17).into_font().color(&colour);
            root.draw(&Text::new(text, (8, top as i32 + 30), style))
                .map_err(plot)?;
        }
        root.present().map_err(plot)?;
        Ok(())
    }

    /// Holds the last frame for a second with the episode's end on it and closes the file;
    /// `None` when no frame was ever taken.
    pub fn finish(mut self) -> anyhow::Result<Option<PathBuf>> {
        if let Some(e) = self.error.take() {
            anyhow::bail!("{}: {e}", self.path.display());
        }
        let Some(mut writer) = self.writer.take() else {
            return Ok(None);
        };
        if let (Some(last), Some(_)) = (self.last.take(), &self.finished) {
            let mut frame = last;
            let (w, h) = self.size;
            let top = self.panel;
            // Clear the band and write the ending over it.
            for px in frame[(top * w * 3) as usize..].iter_mut() {
                *px = 24;
            }
            self.outcome = None;
            self.caption(&mut frame, (w, h), top, self.last_tick)
                .with_context(|| format!("{}", self.path.display()))?;
            let hold = (sim::CONTROL_HZ as u64).div_ceil(self.every);
            for k in 1..=hold {
                writer.push_at(&frame, (self.last_tick + k * self.every) as i64)?;
            }
        }
        writer.finish()?;
        Ok(Some(self.path))
    }
}

/// An episode watched by a video beside another observer.
pub struct Filmed<'a, F> {
    video: &'a mut EpisodeVideo,
    inner: F,
}

impl<F: FnMut(&Event)> EpisodeObserver for Filmed<'_, F> {
    fn event(&mut self, ev: &Event) {
        self.video.event(ev);
        (self.inner)(ev);
    }

    fn frame_every(&self) -> u64 {
        self.video.every()
    }

    fn frame(&mut self, tick: u64, obs: &Observation) {
        self.video.frame(tick, obs);
    }
}
