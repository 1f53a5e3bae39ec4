//! PNG figures for the data set and the evaluation (`--features train`):
//! one window per region, and confusion matrices. Drawn on an RGB raster with
//! a built-in 5×7 font, so no font file or plotting stack is needed.

use std::path::Path;

use crate::core::model::AXES;
use crate::core::window::Window;
use crate::error::{Error, Result};
use crate::research::metrics::Confusion;

type Rgb = [u8; 3];

const WHITE: Rgb = [255, 255, 255];
const BLACK: Rgb = [0, 0, 0];
const GREY: Rgb = [200, 200, 200];
/// ax, ay, az, gx, gy, gz.
const AXIS_COLOURS: [Rgb; AXES] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

/// 5×7 glyphs, one row per byte (low 5 bits, MSB left).
fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [30, 1, 1, 14, 1, 1, 30],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'a' => [0, 0, 14, 1, 15, 17, 15],
        'g' => [0, 0, 15, 17, 15, 1, 14],
        'x' => [0, 0, 17, 10, 4, 10, 17],
        'y' => [0, 0, 17, 17, 15, 1, 14],
        'z' => [0, 0, 31, 2, 4, 8, 31],
        't' => [8, 8, 28, 8, 8, 9, 6],
        'p' => [0, 0, 30, 17, 30, 16, 16],
        'r' => [0, 0, 22, 25, 16, 16, 16],
        'e' => [0, 0, 14, 17, 31, 16, 14],
        'u' => [0, 0, 17, 17, 17, 19, 13],
        'h' => [16, 16, 22, 25, 17, 17, 17],
        'd' => [1, 1, 13, 19, 17, 17, 15],
        'i' => [4, 0, 12, 4, 4, 4, 14],
        'c' => [0, 0, 14, 16, 16, 17, 14],
        's' => [0, 0, 15, 16, 14, 1, 30],
        'n' => [0, 0, 22, 25, 17, 17, 17],
        'm' => [0, 0, 26, 21, 21, 17, 17],
        'o' => [0, 0, 14, 17, 17, 17, 14],
        'l' => [12, 4, 4, 4, 4, 4, 14],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '/' => [0, 1, 2, 4, 8, 16, 0],
        _ => [0; 7],
    }
}

struct Canvas {
    width: usize,
    height: usize,
    pixels: Vec<Rgb>,
}

impl Canvas {
    fn new(width: usize, height: usize) -> Self {
        Canvas {
            width,
            height,
            pixels: vec![WHITE; width * height],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            self.pixels[y as usize * self.width + x as usize] = c;
        }
    }

    fn fill(&mut self, x0: usize, y0: usize, w: usize, h: usize, c: Rgb) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.set(x as i64, y as i64, c);
            }
        }
    }

    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = ((x1 - x0).signum(), (y1 - y0).signum());
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text at `scale` pixels per font pixel, top-left at (x, y).
    fn text(&mut self, x: usize, y: usize, s: &str, scale: usize, c: Rgb) {
        for (i, ch) in s.chars().enumerate() {
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..5 {
                    if bits & (16 >> col) != 0 {
                        self.fill(x + (i * 6 + col) * scale, y + row * scale, scale, scale, c);
                    }
                }
            }
        }
    }

    fn save(&self, path: &Path) -> Result<()> {
        let io = |e: std::io::Error| Error::Io {
            path: path.to_path_buf(),
            source: e,
        };
        let png_err =
            |e: png::EncodingError| Error::InvalidArgument(format!("{}: {e}", path.display()));
        let file = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
        let mut encoder = png::Encoder::new(file, self.width as u32, self.height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(png_err)?;
        let data: Vec<u8> = self.pixels.iter().flatten().copied().collect();
        writer.write_image_data(&data).map_err(png_err)?;
        writer.finish().map_err(png_err)
    }
}

/// One panel per window (titled), every axis min-max scaled within the
/// panel so all six shapes show; a legend of the axis colours at the bottom.
pub fn windows_png(path: &Path, panels: &[(String, &Window)], columns: usize) -> Result<()> {
    let (pw, ph, margin) = (400usize, 220usize, 30usize);
    let rows = panels.len().div_ceil(columns.max(1));
    let mut canvas = Canvas::new(
        columns * (pw + margin) + margin,
        rows * (ph + margin) + 2 * margin + 20,
    );
    for (k, (title, window)) in panels.iter().enumerate() {
        let (x0, y0) = (
            margin + (k % columns) * (pw + margin),
            margin + (k / columns) * (ph + margin),
        );
        canvas.fill(x0, y0, pw, ph, [248, 248, 248]);
        for x in [x0, x0 + pw - 1] {
            canvas.line(
                (x as i64, y0 as i64),
                (x as i64, (y0 + ph - 1) as i64),
                GREY,
            );
        }
        // The onset: 30 samples in.
        let onset_x = x0 + 30 * pw / 400;
        canvas.line(
            (onset_x as i64, y0 as i64),
            (onset_x as i64, (y0 + ph) as i64),
            GREY,
        );
        for (axis, colour) in AXIS_COLOURS.iter().enumerate() {
            let values: Vec<f32> = (0..400).map(|s| window.value(s, axis)).collect();
            let (lo, hi) = values
                .iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            let span = (hi - lo).max(1e-9);
            let point = |s: usize| {
                let x = x0 + s * (pw - 1) / 399;
                let y = y0 + 4 + ((hi - values[s]) / span * (ph as f32 - 9.0)) as usize;
                (x as i64, y as i64)
            };
            for s in 1..400 {
                canvas.line(point(s - 1), point(s), *colour);
            }
        }
        canvas.text(x0 + 6, y0 + 6, title, 2, BLACK);
    }
    let legend_y = rows * (ph + margin) + margin;
    for (axis, name) in ["ax", "ay", "az", "gx", "gy", "gz"].iter().enumerate() {
        let x = margin + axis * 90;
        canvas.fill(x, legend_y + 4, 20, 6, AXIS_COLOURS[axis]);
        canvas.text(x + 26, legend_y, name, 2, BLACK);
    }
    canvas.save(path)
}

/// A confusion matrix as a heat map with counts, rows = truth.
pub fn confusion_png(path: &Path, confusion: &Confusion, labels: &[String]) -> Result<()> {
    let n = confusion.classes();
    let (cell, left, top) = (64usize, 60usize, 40usize);
    let mut canvas = Canvas::new(left + n * cell + 20, top + n * cell + 20);
    for (i, row) in confusion.counts.iter().enumerate() {
        let row_total: u64 = row.iter().sum::<u64>().max(1);
        for (j, &count) in row.iter().enumerate() {
            let share = count as f64 / row_total as f64;
            let shade = (255.0 * (1.0 - share)) as u8;
            let (x, y) = (left + j * cell, top + i * cell);
            canvas.fill(x, y, cell - 1, cell - 1, [shade, shade, 255]);
            let text = count.to_string();
            let colour = if share > 0.5 { WHITE } else { BLACK };
            canvas.text(
                x + (cell - text.len() * 12) / 2,
                y + cell / 2 - 7,
                &text,
                2,
                colour,
            );
        }
        canvas.text(8, top + i * cell + cell / 2 - 7, &labels[i], 2, BLACK);
        canvas.text(left + i * cell + cell / 2 - 12, 12, &labels[i], 2, BLACK);
    }
    canvas.save(path)
}
