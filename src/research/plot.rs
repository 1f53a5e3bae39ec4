//! PNG figures for the data set and the evaluation (`--features train`),
//! drawn with plotters: signal panels (time in ms from the collision
//! onset, the onset marked, accelerometer and gyroscope each with its unit)
//! and confusion matrices ("true" × "predicted", titled with the model, case
//! and accuracy). Text uses the system's sans-serif font (fontconfig; on
//! Debian `fonts-dejavu-core`). Each file is written whole or not at all.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::core::files::PendingFile;
use crate::core::model::{AXES, AXIS_NAMES, WINDOW_SAMPLES};
use crate::core::window::Window;
use crate::error::{Error, Result};
use crate::research::metrics::Confusion;

/// ax, ay, az, gx, gy, gz.
const AXIS_COLOURS: [RGBColor; AXES] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

const FONT: &str = "sans-serif";

/// Where the samples of a window sit in time and what they measure.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SignalAxes {
    /// The recording's sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Samples before the onset: time 0 is sample `pre_trigger_samples`.
    pub pre_trigger_samples: usize,
    /// Units of axes 0–2 and 3–5, e.g. "m/s²" and "rad/s".
    pub units: [&'static str; 2],
}

impl SignalAxes {
    /// The synthetic data set's: 1 500 Hz, 30 samples before the onset,
    /// acceleration in m/s² and angular rate in rad/s.
    pub const SYNTHETIC: SignalAxes = SignalAxes {
        sample_rate_hz: crate::core::model::SAMPLE_RATE_HZ,
        pre_trigger_samples: crate::core::model::PRE_TRIGGER_SAMPLES,
        units: ["m/s²", "rad/s"],
    };

    fn time_ms(&self, sample: usize) -> f64 {
        (sample as f64 - self.pre_trigger_samples as f64) / self.sample_rate_hz * 1e3
    }
}

/// Draws into an RGB buffer of `width` × `height` and writes it as PNG.
fn draw_png(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> std::result::Result<(), String>,
) -> Result<()> {
    let figure =
        |e: String| Error::InvalidArgument(format!("{}: drawing failed: {e}", path.display()));
    let mut rgb = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| figure(e.to_string()))?;
        draw(&root).map_err(figure)?;
        root.present().map_err(|e| figure(e.to_string()))?;
    }
    let png_err =
        |e: png::EncodingError| Error::InvalidArgument(format!("{}: {e}", path.display()));
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(png_err)?;
        writer.write_image_data(&rgb).map_err(png_err)?;
        writer.finish().map_err(png_err)?;
    }
    PendingFile::create(path)?.write_all_and_commit(&bytes)
}

/// plotters' errors carry the backend's type; the figures only report them.
fn text<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// One panel per window, titled, in `columns` columns: the accelerometer
/// above the gyroscope, each axis in its own colour, time in ms from the
/// onset on x, the onset marked.
pub fn windows_png(
    path: &Path,
    panels: &[(String, &Window)],
    columns: usize,
    signal: SignalAxes,
) -> Result<()> {
    let columns = columns.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(columns).max(1);
    let (panel_w, panel_h) = (480u32, 420u32);
    let size = (columns as u32 * panel_w, rows as u32 * panel_h);
    draw_png(path, size, |root| {
        let areas = root.split_evenly((rows, columns));
        let t0 = signal.time_ms(0);
        let t1 = signal.time_ms(WINDOW_SAMPLES - 1);
        for ((title, window), area) in panels.iter().zip(areas) {
            let area = area.titled(title, (FONT, 18)).map_err(text)?;
            let halves = area.split_evenly((2, 1));
            for (sensor, half) in halves.iter().enumerate() {
                let axes = sensor * 3..sensor * 3 + 3;
                let values = || {
                    axes.clone()
                        .flat_map(|a| (0..WINDOW_SAMPLES).map(move |s| window.value(s, a)))
                };
                let lo = values().fold(f32::INFINITY, f32::min) as f64;
                let hi = values().fold(f32::NEG_INFINITY, f32::max) as f64;
                let pad = ((hi - lo) * 0.05).max(1e-6);
                let (lo, hi) = (lo - pad, hi + pad);
                let unit = signal.units[sensor];
                let mut chart = ChartBuilder::on(half)
                    .margin(6)
                    .x_label_area_size(if sensor == 1 { 34 } else { 10 })
                    .y_label_area_size(58)
                    .build_cartesian_2d(t0..t1, lo..hi)
                    .map_err(text)?;
                let mut mesh = chart.configure_mesh();
                mesh.y_desc(if sensor == 0 {
                    format!("acceleration ({unit})")
                } else {
                    format!("angular rate ({unit})")
                })
                .light_line_style(WHITE)
                .y_labels(5)
                .x_labels(7);
                if sensor == 1 {
                    mesh.x_desc("time from onset (ms)");
                } else {
                    mesh.x_label_formatter(&|_| String::new());
                }
                mesh.draw().map_err(text)?;
                for a in axes.clone() {
                    let colour = AXIS_COLOURS[a];
                    chart
                        .draw_series(LineSeries::new(
                            (0..WINDOW_SAMPLES)
                                .map(|s| (signal.time_ms(s), window.value(s, a) as f64)),
                            colour,
                        ))
                        .map_err(text)?
                        .label(AXIS_NAMES[a])
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2))
                        });
                }
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(0.0, lo), (0.0, hi)],
                        BLACK.stroke_width(1),
                    )))
                    .map_err(text)?
                    .label("onset")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK));
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperRight)
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK.mix(0.3))
                    .label_font((FONT, 12))
                    .draw()
                    .map_err(text)?;
            }
        }
        Ok(())
    })
}

/// A confusion matrix as a heat map with counts: rows the true class (first
/// at the top), columns the predicted one, shaded by each row's share,
/// under `title`.
pub fn confusion_png(
    path: &Path,
    confusion: &Confusion,
    labels: &[String],
    title: &str,
) -> Result<()> {
    let n = confusion.classes();
    if labels.len() != n {
        return Err(Error::InvalidArgument(format!(
            "{}: {} labels for a {n}-class confusion matrix",
            path.display(),
            labels.len()
        )));
    }
    let side = 140 + 70 * n as u32;
    draw_png(path, (side.max(420), side + 40), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 16))
            .margin(12)
            .x_label_area_size(48)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..n as f64, 0.0..n as f64)
            .map_err(text)?;
        // Row i (truth) is drawn from the top: y = n − 1 − i.
        let label_at = |v: f64, flip: bool| {
            let k = v.floor() as usize;
            let centre = (v - v.floor() - 0.5).abs() < 1e-6;
            match (centre, k < n) {
                (true, true) => labels[if flip { n - 1 - k } else { k }].clone(),
                _ => String::new(),
            }
        };
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("predicted")
            .y_desc("true")
            .x_labels(2 * n + 1)
            .y_labels(2 * n + 1)
            .x_label_formatter(&|v| label_at(*v, false))
            .y_label_formatter(&|v| label_at(*v, true))
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 15))
            .draw()
            .map_err(text)?;
        for (i, row) in confusion.counts.iter().enumerate() {
            let total = row.iter().sum::<u64>().max(1) as f64;
            let y = (n - 1 - i) as f64;
            for (j, &count) in row.iter().enumerate() {
                let share = count as f64 / total;
                let shade = (255.0 * (1.0 - share)) as u8;
                let x = j as f64;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x + 0.02, y + 0.02), (x + 0.98, y + 0.98)],
                        RGBColor(shade, shade, 255).filled(),
                    )))
                    .map_err(text)?;
                let colour = if share > 0.5 { WHITE } else { BLACK };
                let style = TextStyle::from((FONT, 15).into_font()).color(&colour).pos(
                    plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Center,
                        plotters::style::text_anchor::VPos::Center,
                    ),
                );
                chart
                    .draw_series(std::iter::once(Text::new(
                        count.to_string(),
                        (x + 0.5, y + 0.5),
                        style,
                    )))
                    .map_err(text)?;
            }
        }
        Ok(())
    })
}
