//! Charts as PNG: the evaluation's bar chart, in the style of the paper's language-following
//! figure (one panel for task progress and one for language-following accuracy; per task a group
//! of bars, one per condition, each with its 95% interval), and a training run's loss curve.

use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::FontStyle;

use crate::episode::Condition;
use crate::eval::{EvalResults, Stat};

/// Debian's fonts-dejavu-core, which `scripts/setup.sh` installs.
const FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";
const SIZE: (u32, u32) = (1200, 480);

fn colour(c: Condition) -> RGBColor {
    match c {
        Condition::Flat => RGBColor(0x9e, 0x9e, 0x9e),
        Condition::Human => RGBColor(0x3b, 0x6f, 0xb6),
        Condition::Hl => RGBColor(0xe0, 0x8a, 0x1e),
    }
}

pub(crate) fn register_font() -> anyhow::Result<()> {
    static ONCE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    ONCE.get_or_init(|| {
        let bytes = std::fs::read(FONT)
            .map_err(|e| format!("{FONT}: {e} (scripts/setup.sh installs fonts-dejavu-core)"))?;
        // plotters keeps fonts for the life of the process.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{FONT} is not a font plotters can read"))
    })
    .clone()
    .map_err(|e| anyhow::anyhow!(e))
}

pub fn eval_bars(r: &EvalResults, path: &Path) -> anyhow::Result<()> {
    register_font()?;
    let (w, h) = SIZE;
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let (body, legend) = root.split_vertically(h - 40);
        let panels = body.split_evenly((1, 2));
        type Pick = fn(&crate::eval::Cell) -> &Option<Stat>;
        let picks: [(&str, Pick); 2] = [
            ("Task progress", |c| &c.progress),
            ("Language following", |c| &c.language_following),
        ];
        for (area, (title, pick)) in panels.iter().zip(picks) {
            panel(area, r, title, pick)?;
        }
        let style = TextStyle::from(("sans-serif", 16).into_font()).color(&BLACK);
        let mut x = 40;
        for &c in &r.spec.conditions {
            legend
                .draw(&Rectangle::new([(x, 12), (x + 18, 28)], colour(c).filled()))
                .map_err(plot_err)?;
            let label = r
                .sources
                .iter()
                .find(|(k, _)| *k == c)
                .filter(|(_, s)| s != c.name())
                .map_or(c.name().to_string(), |(_, s)| format!("{}: {s}", c.name()));
            legend
                .draw(&Text::new(label.clone(), (x + 24, 12), style.clone()))
                .map_err(plot_err)?;
            x += 34 + 9 * label.chars().count() as i32;
        }
        root.present().map_err(plot_err)?;
    }
    write_png(&rgb, SIZE, path)
}

fn write_png(rgb: &[u8], (w, h): (u32, u32), path: &Path) -> anyhow::Result<()> {
    let mut png_bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut png_bytes, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header()?;
        writer.write_image_data(rgb)?;
    }
    std::fs::write(path, png_bytes).with_context(|| format!("writing {}", path.display()))
}

/// One run's `metrics.jsonl`: the training loss, the held-out loss and the learning rate
/// against the step.
#[derive(Debug, Default)]
struct Metrics {
    train: Vec<(f64, f64)>,
    val: Vec<(f64, f64)>,
    lr: Vec<(f64, f64)>,
}

impl Metrics {
    fn read(path: &Path) -> anyhow::Result<Metrics> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut m = Metrics::default();
        for (n, line) in text.lines().enumerate() {
            let v: serde_json::Value = serde_json::from_str(line)
                .with_context(|| format!("{} line {}", path.display(), n + 1))?;
            let step = v["step"].as_f64().unwrap_or(0.0);
            let positive = |key: &str| v[key].as_f64().filter(|x| x.is_finite() && *x > 0.0);
            if let Some(l) = positive("loss") {
                m.train.push((step, l));
            }
            if let Some(l) = positive("val_loss") {
                m.val.push((step, l));
            }
            if let Some(l) = v["lr"].as_f64().filter(|x| x.is_finite()) {
                m.lr.push((step, l));
            }
        }
        anyhow::ensure!(!m.train.is_empty(), "{} has no loss values", path.display());
        Ok(m)
    }
}

/// The training loss's running mean over `window` steps: the trend the raw, noisy flow-matching
/// loss hides.
fn running_mean(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let mut sum = 0.0;
    let mut out = Vec::with_capacity(points.len());
    for (i, &(x, y)) in points.iter().enumerate() {
        sum += y;
        if i >= window {
            sum -= points[i - window].1;
        }
        out.push((x, sum / (i + 1).min(window) as f64));
    }
    out
}

/// A number as a reader writes it: at most three significant figures, no float noise.
pub fn tick_label(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if !(1e-2..1e5).contains(&a) {
        let e = a.log10().floor();
        let m = (v / 10f64.powf(e) * 100.0).round() / 100.0;
        return format!("{m}e{e}");
    }
    let decimals = (2.0 - a.log10().floor()).max(0.0) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Ticks at 1, 2 and 5 of each decade within `[lo, hi]` (every digit where that is too few).
pub fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let decades = lo.log10().floor() as i32..=hi.log10().ceil() as i32;
    let within = |mantissas: &[f64]| -> Vec<f64> {
        decades
            .clone()
            // Divided by a power of ten rather than multiplied by its inverse, so that a tick is
            // the float nearest 0.7, not 0.7000000000000001.
            .flat_map(|e| {
                mantissas.iter().map(move |m| {
                    if e >= 0 {
                        m * 10f64.powi(e)
                    } else {
                        m / 10f64.powi(-e)
                    }
                })
            })
            .filter(|v| (lo..=hi).contains(v))
            .collect()
    };
    let ticks = within(&[1.0, 2.0, 5.0]);
    if ticks.len() >= 3 {
        ticks
    } else {
        within(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0])
    }
}

/// The loss series and their legend, on either loss axis.
fn draw_losses<'a, 'b: 'a, Y>(
    chart: &mut ChartContext<
        'a,
        BitMapBackend<'b>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, Y>,
    >,
    m: &Metrics,
    smooth: &[(f64, f64)],
    window: usize,
) -> anyhow::Result<()>
where
    Y: plotters::coord::ranged1d::Ranged<ValueType = f64>,
{
    let raw = RGBColor(170, 190, 225);
    chart
        .draw_series(LineSeries::new(m.train.clone(), raw.stroke_width(1)))
        .map_err(plot_err)?
        .label("train (each step)")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], raw));
    let mean = colour(Condition::Human);
    chart
        .draw_series(LineSeries::new(smooth.to_vec(), mean.stroke_width(2)))
        .map_err(plot_err)?
        .label(format!("train (mean of {window} steps)"))
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], mean));
    if !m.val.is_empty() {
        let held = colour(Condition::Hl);
        chart
            .draw_series(LineSeries::new(m.val.clone(), held.stroke_width(2)))
            .map_err(plot_err)?
            .label("held-out")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], held));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE)
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

/// Training and held-out loss over steps, and the learning rate beneath, from a run's
/// `metrics.jsonl`. The loss axis is logarithmic where the losses span a decade or more.
pub fn loss_curve(metrics: &Path, path: &Path) -> anyhow::Result<()> {
    register_font()?;
    let m = Metrics::read(metrics)?;
    // The run folder and its parent (`runs/planner-look`), however the path was given.
    let run = metrics
        .parent()
        .map(|p| {
            let names: Vec<_> = p
                .components()
                .filter(|c| matches!(c, std::path::Component::Normal(_)))
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            names[names.len().saturating_sub(2)..].join("/")
        })
        .unwrap_or_default();
    let size = (900u32, 620u32);
    let mut rgb = vec![255u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let (top, bottom) = root.split_vertically(440);
        let last = m.train.last().map_or(1.0, |p| p.0).max(1.0);
        let window = (m.train.len() / 40).clamp(1, 200);
        let smooth = running_mean(&m.train, window);
        let all = m.train.iter().chain(&m.val).map(|p| p.1);
        let lo = all.clone().fold(f64::INFINITY, f64::min);
        let hi = all.fold(0.0, f64::max);
        let caption = format!("Training loss: {run}");
        let step_label = |x: &f64| format!("{x:.0}");
        // Two branches, not one: the log and linear axes are different plotters types, and
        // configure_mesh needs the concrete one; what they share is in draw_losses.
        if hi / lo >= 10.0 {
            let (lo, hi) = (lo * 0.9, hi * 1.1);
            let mut chart = ChartBuilder::on(&top)
                .caption(&caption, ("sans-serif", 18))
                .margin(14)
                .x_label_area_size(30)
                .y_label_area_size(64)
                .build_cartesian_2d(
                    0f64..last,
                    (lo..hi).log_scale().with_key_points(log_ticks(lo, hi)),
                )
                .map_err(plot_err)?;
            chart
                .configure_mesh()
                .y_desc("loss (log scale)")
                .x_label_formatter(&step_label)
                .y_label_formatter(&|y| tick_label(*y))
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(plot_err)?;
            draw_losses(&mut chart, &m, &smooth, window)?;
        } else {
            let pad = (hi - lo).max(hi * 0.05) * 0.1;
            let mut chart = ChartBuilder::on(&top)
                .caption(&caption, ("sans-serif", 18))
                .margin(14)
                .x_label_area_size(30)
                .y_label_area_size(64)
                .build_cartesian_2d(0f64..last, (lo - pad).max(0.0)..hi + pad)
                .map_err(plot_err)?;
            chart
                .configure_mesh()
                .y_desc("loss")
                .x_label_formatter(&step_label)
                .y_label_formatter(&|y| tick_label(*y))
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(plot_err)?;
            draw_losses(&mut chart, &m, &smooth, window)?;
        }
        let lr_hi = m.lr.iter().map(|p| p.1).fold(0.0, f64::max);
        let mut chart = ChartBuilder::on(&bottom)
            .margin(14)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(0f64..last, 0f64..(lr_hi * 1.1).max(1e-12))
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("learning rate")
            .y_labels(4)
            .x_label_formatter(&step_label)
            .y_label_formatter(&|y| tick_label(*y))
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(plot_err)?;
        chart
            .draw_series(LineSeries::new(m.lr.clone(), BLACK.stroke_width(2)))
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    write_png(&rgb, size, path)
}

/// The most episodes a contact sheet shows.
const SHEET_TILES: usize = 24;

/// One cell's failed episodes, each as its cameras at its last kept frame with the layout seed,
/// the score, how it ended and the command then in force.
pub fn contact_sheet(failed: &[&crate::eval::EpisodeResult], path: &Path) -> anyhow::Result<()> {
    register_font()?;
    let shown: Vec<_> = failed
        .iter()
        .filter_map(|e| e.last_frame.as_ref().map(|f| (*e, f)))
        .take(SHEET_TILES)
        .collect();
    anyhow::ensure!(
        !shown.is_empty(),
        "{}: none of {} failed episodes kept a frame",
        path.display(),
        failed.len()
    );
    // Each camera at 144 px, the two side by side over three caption lines.
    let (cam, caption) = (144u32, 52u32);
    let (tile_w, tile_h) = (2 * cam + 8, cam + caption + 8);
    let cols = shown.len().min(4) as u32;
    let rows = (shown.len() as u32).div_ceil(cols);
    let size = (cols * tile_w, rows * tile_h + 30);
    let mut rgb = vec![255u8; (size.0 * size.1 * 3) as usize];
    for (k, (_, f)) in shown.iter().enumerate() {
        let (x0, y0) = (
            (k as u32 % cols) * tile_w + 4,
            (k as u32 / cols) * tile_h + 34,
        );
        for (c, (_, img)) in f.obs.images.iter().take(2).enumerate() {
            // Nearest-neighbour to the tile's size.
            for y in 0..cam {
                for x in 0..cam {
                    let sx = (x * img.width / cam).min(img.width - 1);
                    let sy = (y * img.height / cam).min(img.height - 1);
                    let s = ((sy * img.width + sx) * 3) as usize;
                    let d = (((y0 + y) * size.0 + x0 + c as u32 * cam + x) * 3) as usize;
                    rgb[d..d + 3].copy_from_slice(&img.data[s..s + 3]);
                }
            }
        }
    }
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        let first = shown[0].0;
        let title = format!(
            "{} under {}: {} episodes not completed{}",
            first.task,
            first.condition.name(),
            failed.len(),
            if failed.len() > shown.len() {
                format!(" (the first {})", shown.len())
            } else {
                String::new()
            }
        );
        root.draw(&Text::new(title, (6, 6), ("sans-serif", 16).into_font()))
            .map_err(plot_err)?;
        for (k, (e, f)) in shown.iter().enumerate() {
            let (x0, y0) = (
                (k as u32 % cols) * tile_w + 4,
                (k as u32 / cols) * tile_h + 34 + cam + 2,
            );
            let score = e
                .score
                .map_or("failed".to_string(), |s| format!("score {s:.2}"));
            let end = e
                .end
                .as_ref()
                .map_or("error".to_string(), |r| format!("{r:?}"));
            let lines = [
                format!(
                    "seed {} · {score} · {end} · frame at {:.0} s",
                    e.seed,
                    f.tick as f64 / sim::CONTROL_HZ
                ),
                f.command.clone().unwrap_or_else(|| "(no command)".into()),
                e.error.clone().unwrap_or_default(),
            ];
            for (i, line) in lines.iter().enumerate() {
                let mut line = line.clone();
                // A tile's width of text.
                if line.chars().count() > 44 {
                    line = line.chars().take(43).collect::<String>() + "…";
                }
                root.draw(&Text::new(
                    line,
                    (x0 as i32, (y0 + 16 * i as u32) as i32),
                    ("sans-serif", 12).into_font(),
                ))
                .map_err(plot_err)?;
            }
        }
        root.present().map_err(plot_err)?;
    }
    write_png(&rgb, size, path)
}

/// The most command bars a timeline draws.
const TIMELINE_ROWS: usize = 80;

/// An episode's commands along time: one bar per command from its start to its end, green where
/// its outcome was right, red where wrong, grey where no predicate judged it.
pub fn timeline(report: &crate::episode::EpisodeReport, path: &Path) -> anyhow::Result<()> {
    register_font()?;
    // A command issued again and again (a source re-deciding every tick) is one bar.
    // (the first, the last, how many)
    let mut rows: Vec<(
        &crate::episode::CommandLog,
        &crate::episode::CommandLog,
        usize,
    )> = Vec::new();
    for c in &report.commands {
        match rows.last_mut() {
            Some((_, last, times))
                if last.text == c.text
                    && last.source == c.source
                    && last.end_tick == c.start_tick =>
            {
                *last = c;
                *times += 1;
            }
            _ => rows.push((c, c, 1)),
        }
    }
    let left_out = rows.len().saturating_sub(TIMELINE_ROWS);
    rows.truncate(TIMELINE_ROWS);
    let n = rows.len().max(1);
    let size = (900u32, (90 + 26 * n as u32).max(160));
    let mut rgb = vec![255u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let end = (report.ticks as f64 / sim::CONTROL_HZ).max(1.0);
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!(
                    "{} ({}): score {:.2}, {:?}{}",
                    report.prompt,
                    report.config.condition.name(),
                    report.score,
                    report.end,
                    if left_out > 0 {
                        format!(" (the first {TIMELINE_ROWS} commands; {left_out} more)")
                    } else {
                        String::new()
                    }
                ),
                ("sans-serif", 16),
            )
            .margin(12)
            .x_label_area_size(32)
            .build_cartesian_2d(0f64..end, 0f64..n as f64)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .disable_y_axis()
            .x_desc("seconds")
            .x_label_formatter(&|x| tick_label(*x))
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(plot_err)?;
        for (i, &(c, last, times)) in rows.iter().enumerate() {
            let (what, ok) = crate::episode_video::outcome_text(last);
            let times = if times > 1 {
                format!(", issued {times} times")
            } else {
                String::new()
            };
            let colour = match (&last.outcome, ok) {
                (None, _) => RGBColor(170, 170, 170),
                (Some(_), true) => RGBColor(110, 190, 110),
                (Some(_), false) => RGBColor(225, 110, 100),
            };
            let (x0, x1) = (
                c.start_tick as f64 / sim::CONTROL_HZ,
                (last.end_tick as f64 / sim::CONTROL_HZ)
                    .max(c.start_tick as f64 / sim::CONTROL_HZ + 0.05),
            );
            let y = (n - 1 - i) as f64;
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0, y + 0.12), (x1, y + 0.88)],
                    colour.filled(),
                )))
                .map_err(plot_err)?;
            // After the bar while it fits, before it otherwise, inside a bar that spans both.
            let (at, anchor) = if x1 < end * 0.55 {
                (x1 + end * 0.005, HPos::Left)
            } else if x0 > end * 0.45 {
                (x0 - end * 0.005, HPos::Right)
            } else {
                (x0 + end * 0.005, HPos::Left)
            };
            let style = ("sans-serif", 13)
                .into_font()
                .into_text_style(&root)
                .pos(Pos::new(anchor, VPos::Center));
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("{}: {} ({what}{times})", c.source, c.text),
                    (at, y + 0.5),
                    style,
                )))
                .map_err(plot_err)?;
        }
        root.present().map_err(plot_err)?;
    }
    write_png(&rgb, size, path)
}

/// One DAgger round's held-out language following per task (round -1: the starting policy).
pub struct RoundFigures {
    pub round: i64,
    pub language_following: Vec<(String, Option<f64>)>,
}

/// Held-out language following per task across DAgger rounds.
pub fn rounds_curve(rounds: &[RoundFigures], path: &Path) -> anyhow::Result<()> {
    register_font()?;
    let mut tasks: Vec<String> = Vec::new();
    for r in rounds {
        for (t, _) in &r.language_following {
            if !tasks.contains(t) {
                tasks.push(t.clone());
            }
        }
    }
    let first = rounds.iter().map(|r| r.round).min().unwrap_or(0) as f64;
    let last = rounds.iter().map(|r| r.round).max().unwrap_or(0) as f64;
    let size = (900u32, 480u32);
    let palette = [
        RGBColor(0x3b, 0x6f, 0xb6),
        RGBColor(0xe0, 0x8a, 0x1e),
        RGBColor(0x4c, 0xa0, 0x4a),
        RGBColor(0x9e, 0x3a, 0x8c),
    ];
    let mut rgb = vec![255u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                "Held-out language following (human) across DAgger rounds",
                ("sans-serif", 20),
            )
            .margin(14)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d((first - 0.3)..(last + 0.3).max(first + 0.7), 0f64..1.05f64)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("round (-1: the starting checkpoint)")
            .x_labels(((last - first) as usize + 1).max(2))
            .x_label_formatter(&|x| format!("{:.0}", x))
            .y_labels(6)
            .y_label_formatter(&|y| format!("{:.0}%", y * 100.0))
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(plot_err)?;
        for (k, task) in tasks.iter().enumerate() {
            let c = palette[k % palette.len()];
            let points: Vec<(f64, f64)> = rounds
                .iter()
                .filter_map(|r| {
                    let v = r.language_following.iter().find(|e| &e.0 == task)?.1?;
                    Some((r.round as f64, v))
                })
                .collect();
            chart
                .draw_series(LineSeries::new(points.clone(), c.stroke_width(2)))
                .map_err(plot_err)?
                .label(task.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
            chart
                .draw_series(points.into_iter().map(|p| Circle::new(p, 4, c.filled())))
                .map_err(plot_err)?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE)
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    write_png(&rgb, size, path)
}

fn panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    r: &EvalResults,
    title: &str,
    pick: fn(&crate::eval::Cell) -> &Option<Stat>,
) -> anyhow::Result<()> {
    let tasks: Vec<String> = r.spec.tasks.iter().map(|t| t.name().to_string()).collect();
    let n_tasks = tasks.len().max(1) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(48)
        .build_cartesian_2d(-0.5f64..(n_tasks - 0.5), 0f64..1.05f64)
        .map_err(plot_err)?;
    let names = tasks.clone();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(tasks.len().max(1))
        .x_label_formatter(&move |x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_labels(6)
        .y_label_formatter(&|y| format!("{:.0}%", y * 100.0))
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(plot_err)?;
    let k = r.spec.conditions.len().max(1) as f64;
    let group = 0.8;
    let bar = group / k;
    for (ti, task) in tasks.iter().enumerate() {
        for (ci, &cond) in r.spec.conditions.iter().enumerate() {
            let Some(cell) = r
                .cells
                .iter()
                .find(|c| &c.task == task && c.condition == cond)
            else {
                continue;
            };
            let x0 = ti as f64 - group / 2.0 + ci as f64 * bar;
            let x1 = x0 + bar * 0.9;
            let mid = (x0 + x1) / 2.0;
            match pick(cell) {
                Some(s) => {
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [(x0, 0.0), (x1, s.mean)],
                            colour(cond).filled(),
                        )))
                        .map_err(plot_err)?;
                    let whisker = BLACK.stroke_width(2);
                    let cap = bar * 0.2;
                    chart
                        .draw_series([
                            PathElement::new(vec![(mid, s.ci95[0]), (mid, s.ci95[1])], whisker),
                            PathElement::new(
                                vec![(mid - cap, s.ci95[0]), (mid + cap, s.ci95[0])],
                                whisker,
                            ),
                            PathElement::new(
                                vec![(mid - cap, s.ci95[1]), (mid + cap, s.ci95[1])],
                                whisker,
                            ),
                        ])
                        .map_err(plot_err)?;
                }
                None => {
                    chart
                        .draw_series(std::iter::once(Text::new(
                            "n/a",
                            (x0, 0.04),
                            ("sans-serif", 13).into_font().color(&colour(cond)),
                        )))
                        .map_err(plot_err)?;
                }
            }
        }
    }
    Ok(())
}

fn plot_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing the chart: {e:?}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_read_as_numbers_and_log_ticks_fall_on_round_values() {
        let labels: Vec<String> = [1.0, 0.5, 0.2, 0.05, 1200.0, 5e-4, 2.5e-5, 0.125, 0.0]
            .iter()
            .map(|v| tick_label(*v))
            .collect();
        assert_eq!(
            labels,
            ["1", "0.5", "0.2", "0.05", "1200", "5e-4", "2.5e-5", "0.125", "0"]
        );
        assert_eq!(log_ticks(0.04, 1.3), vec![0.05, 0.1, 0.2, 0.5, 1.0]);
        // Less than a decade: every digit, so that the axis still has several labels.
        assert_eq!(log_ticks(0.65, 1.3), vec![0.7, 0.8, 0.9, 1.0]);
    }

    #[test]
    fn the_loss_chart_reads_a_runs_metrics_and_has_a_learning_rate_panel() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("runs/tiny");
        std::fs::create_dir_all(&run).unwrap();
        let mut lines = String::new();
        for step in 1..=300 {
            let loss = 3.0 * (-(step as f64) / 60.0).exp() + 0.01;
            let lr = 1e-4 * (step as f64 / 30.0).min(1.0);
            lines += &format!("{{\"step\":{step},\"loss\":{loss},\"lr\":{lr}}}\n");
            if step % 50 == 0 {
                lines += &format!("{{\"step\":{step},\"val_loss\":{}}}\n", loss * 1.2);
            }
        }
        std::fs::write(run.join("metrics.jsonl"), lines).unwrap();
        let png = run.join("loss.png");
        loss_curve(&run.join("metrics.jsonl"), &png).unwrap();
        let decoder = png::Decoder::new(std::fs::File::open(&png).unwrap());
        let info = decoder.read_info().unwrap().info().clone();
        assert_eq!((info.width, info.height), (900, 620));

        std::fs::write(run.join("metrics.jsonl"), "{\"step\":1,\"lr\":1e-4}\n").unwrap();
        let err = loss_curve(&run.join("metrics.jsonl"), &png).unwrap_err();
        assert!(err.to_string().contains("has no loss values"), "{err}");
    }
}
