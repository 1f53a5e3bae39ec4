//! Writing one row per window: CSV, JSON Lines or NPY.

use std::io::{self, Seek, Write};

use crate::localizer::Scored;
use crate::pipeline::npy::NpyStreamWriter;

/// Output formats of `rlcnn score`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    /// CSV with a header.
    Csv,
    /// One JSON object per line.
    Jsonl,
    /// NPY `[N, 6]` float32, one row per window: p_upper, p_leaf_1..4, region
    /// number (1–8); NaN throughout for a rejected window. Written at the end.
    Npy,
}

/// Columns of the NPY output.
pub const NPY_COLUMNS: [&str; 6] = [
    "p_upper", "p_leaf_1", "p_leaf_2", "p_leaf_3", "p_leaf_4", "region",
];

/// CSV column names, in order.
pub const CSV_COLUMNS: [&str; 14] = [
    "index",
    "source",
    "window",
    "onset_sample",
    "onset_time_s",
    "p_upper",
    "half",
    "p_leaf_1",
    "p_leaf_2",
    "p_leaf_3",
    "p_leaf_4",
    "region",
    "p_region",
    "reason",
];

/// Where a row's window came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Provenance {
    /// The input file.
    pub source: String,
    /// Window index within that file (pre-segmented NPY) or collision index
    /// within that recording.
    pub window: usize,
    /// For recordings: the onset sample and time, seconds.
    pub onset: Option<(usize, f64)>,
}

/// Where rows go, in one format. The CSV header is written before the first
/// row, or by [`RowSink::finish`] when there was none (a run with no windows
/// still yields a well-formed file), so a run that fails before its first
/// row writes nothing to a pipe.
pub trait RowSink {
    /// Writes the row of window `index` (counted over the whole run).
    fn write_row(&mut self, index: usize, from: &Provenance, scored: &Scored) -> io::Result<()>;
    /// Writes what is held back (an NPY header or array) and flushes.
    fn finish(self: Box<Self>) -> io::Result<()>;
}

/// Rows to a stream that cannot seek (standard output): NPY rows are held in
/// memory until [`RowSink::finish`], since the header needs their count
/// (24 bytes a row).
pub fn stream_rows<W: Write + 'static>(format: OutputFormat, out: W) -> Box<dyn RowSink> {
    match format {
        OutputFormat::Npy => Box::new(BufferedNpyRows {
            out,
            values: Vec::new(),
        }),
        _ => Box::new(TextRows::new(format, out)),
    }
}

/// Rows to a file: NPY rows are streamed to it and the count patched into
/// the header at the end, so memory stays flat whatever the row count.
pub fn file_rows<W: Write + Seek + 'static>(
    format: OutputFormat,
    out: W,
) -> io::Result<Box<dyn RowSink>> {
    Ok(match format {
        OutputFormat::Npy => Box::new(StreamedNpyRows {
            npy: NpyStreamWriter::new(out, &[NPY_COLUMNS.len() as u64])?,
        }),
        _ => Box::new(TextRows::new(format, out)),
    })
}

fn csv_quote(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// The NPY row of one answer: p_upper, p_leaf_1..4, region number; NaN
/// throughout for a rejected window.
fn npy_row(scored: &Scored) -> [f32; 6] {
    match scored {
        Ok(l) => [
            l.p_upper,
            l.p_leaf[0],
            l.p_leaf[1],
            l.p_leaf[2],
            l.p_leaf[3],
            l.region.number() as f32,
        ],
        Err(_) => [f32::NAN; 6],
    }
}

/// `U`/`L` for a two-group answer, else `G1`, `G2`, … .
fn group_label(l: &crate::core::localization::Localization) -> String {
    l.half()
        .map_or_else(|| format!("G{}", l.group + 1), |h| h.label().to_string())
}

struct TextRows<W: Write> {
    format: OutputFormat,
    out: W,
    header_done: bool,
}

impl<W: Write> TextRows<W> {
    fn new(format: OutputFormat, out: W) -> Self {
        TextRows {
            format,
            out,
            header_done: false,
        }
    }

    fn header(&mut self) -> io::Result<()> {
        if !self.header_done && self.format == OutputFormat::Csv {
            writeln!(self.out, "{}", CSV_COLUMNS.join(","))?;
        }
        self.header_done = true;
        Ok(())
    }
}

impl<W: Write> RowSink for TextRows<W> {
    fn write_row(&mut self, index: usize, from: &Provenance, scored: &Scored) -> io::Result<()> {
        self.header()?;
        let (onset_sample, onset_time) = match from.onset {
            Some((s, t)) => (s.to_string(), format!("{t:.6}")),
            None => (String::new(), String::new()),
        };
        if self.format == OutputFormat::Jsonl {
            let mut row =
                serde_json::json!({ "index": index, "source": from.source, "window": from.window });
            if let Some((sample, time)) = from.onset {
                row["onset_sample"] = sample.into();
                row["onset_time_s"] = time.into();
            }
            match scored {
                Ok(l) => {
                    row["p_upper"] = l.p_upper.into();
                    row["half"] = group_label(l).into();
                    row["p_leaf"] = serde_json::json!(l.p_leaf);
                    row["region"] = l.region.to_string().into();
                    row["p_region"] = l.p_region.into();
                }
                Err(r) => {
                    row["reason"] = r.to_string().into();
                    row["reason_code"] = r.code().into();
                }
            }
            return writeln!(self.out, "{row}");
        }
        let source = csv_quote(&from.source);
        let w = from.window;
        match scored {
            Ok(l) => writeln!(
                self.out,
                "{index},{source},{w},{onset_sample},{onset_time},{},{},{},{},{},{},{},{},",
                l.p_upper,
                group_label(l),
                l.p_leaf[0],
                l.p_leaf[1],
                l.p_leaf[2],
                l.p_leaf[3],
                l.region,
                l.p_region
            ),
            Err(r) => writeln!(
                self.out,
                "{index},{source},{w},{onset_sample},{onset_time},,,,,,,,,{}",
                csv_quote(&r.to_string())
            ),
        }
    }

    fn finish(mut self: Box<Self>) -> io::Result<()> {
        self.header()?;
        self.out.flush()
    }
}

struct BufferedNpyRows<W: Write> {
    out: W,
    values: Vec<f32>,
}

impl<W: Write> RowSink for BufferedNpyRows<W> {
    fn write_row(&mut self, _: usize, _: &Provenance, scored: &Scored) -> io::Result<()> {
        self.values.extend(npy_row(scored));
        Ok(())
    }

    fn finish(mut self: Box<Self>) -> io::Result<()> {
        let columns = NPY_COLUMNS.len();
        crate::pipeline::npy::write_f32_array(
            &mut self.out,
            &[columns as u64],
            (self.values.len() / columns) as u64,
            self.values.chunks_exact(columns),
        )?;
        self.out.flush()
    }
}

struct StreamedNpyRows<W: Write + Seek> {
    npy: NpyStreamWriter<W>,
}

impl<W: Write + Seek> RowSink for StreamedNpyRows<W> {
    fn write_row(&mut self, _: usize, _: &Provenance, scored: &Scored) -> io::Result<()> {
        self.npy.write_row(&npy_row(scored))
    }

    fn finish(self: Box<Self>) -> io::Result<()> {
        self.npy.finish().map(|_| ())
    }
}
