//! The research figures: valid PNGs of the expected size, with their text
//! really drawn (a different title changes the title's pixels; without a
//! font nothing would), and nothing written on a bad call.
#![cfg(feature = "figures")]

mod common;

use std::path::Path;

use rlcnn::research::metrics::Confusion;
use rlcnn::research::plot::{confusion_png, windows_png, SignalAxes};

/// Width, height and RGB pixels of a PNG file.
fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn non_white(pixels: &[u8]) -> usize {
    pixels
        .chunks_exact(3)
        .filter(|p| p != &[255, 255, 255])
        .count()
}

fn confusion() -> Confusion {
    let mut c = Confusion::new(8);
    for truth in 0..8 {
        for _ in 0..10 {
            c.add(truth, truth);
        }
        c.add(truth, (truth + 1) % 8);
    }
    c
}

#[test]
fn a_confusion_matrix_is_a_png_with_its_title_drawn() {
    let dir = tempfile::tempdir().unwrap();
    let labels: Vec<String> = (1..=8).map(|i| format!("R{i}")).collect();
    let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
    confusion_png(
        &a,
        &confusion(),
        &labels,
        "RL-CNN on case 1: accuracy 90.91 %",
    )
    .unwrap();
    confusion_png(
        &b,
        &confusion(),
        &labels,
        "DCNN on case 2: accuracy 12.34 %",
    )
    .unwrap();
    let (w, h, pa) = decode(&a);
    let (w2, h2, pb) = decode(&b);
    assert_eq!((w, h), (w2, h2));
    assert!(w >= 420 && h >= 420, "{w}×{h}");
    // Cells are shaded blue: a diagonal share of 10/11 is dark.
    assert!(pa
        .chunks_exact(3)
        .any(|p| p[2] == 255 && p[0] < 40 && p[1] < 40));
    // The title band (top 40 rows) differs between the two titles, and has ink.
    let band = (w * 40 * 3) as usize;
    assert!(non_white(&pa[..band]) > 100, "the title has no ink");
    assert_ne!(pa[..band], pb[..band], "the title text is not drawn");
    // Below the title the figures are the same matrix.
    assert_eq!(pa[band * 2..], pb[band * 2..]);
}

#[test]
fn a_bad_call_writes_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.png");
    let err = confusion_png(&path, &confusion(), &["U".into(), "L".into()], "t").unwrap_err();
    assert!(err.to_string().contains("2 labels for a 8-class"), "{err}");
    assert!(!path.exists());
}

#[test]
fn signal_panels_are_a_png_per_window_grid() {
    let dir = tempfile::tempdir().unwrap();
    let windows = common::random_windows(3, 7);
    let panels: Vec<(String, &rlcnn::Window)> = windows
        .iter()
        .enumerate()
        .map(|(i, w)| (format!("window {i}"), w))
        .collect();
    let path = dir.path().join("w.png");
    windows_png(&path, &panels, 2, SignalAxes::SYNTHETIC).unwrap();
    let (w, h, pixels) = decode(&path);
    // Two columns, two rows of panels.
    assert_eq!((w, h), (2 * 480, 2 * 420));
    // Every axis colour is drawn (ax's blue, gz's brown).
    let has = |rgb: [u8; 3]| pixels.chunks_exact(3).any(|p| p == rgb);
    assert!(has([31, 119, 180]) && has([140, 86, 75]));
    // The fourth cell of the grid is empty.
    let (x0, y0) = (480usize, 420usize);
    let empty = (y0..h as usize)
        .flat_map(|y| (x0..w as usize).map(move |x| (y * w as usize + x) * 3))
        .all(|i| pixels[i..i + 3] == [255, 255, 255]);
    assert!(empty);
}
