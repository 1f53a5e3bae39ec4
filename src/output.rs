//! Writing one row per window: CSV or JSON Lines.

use std::io::{self, Write};

use crate::localizer::Scored;

/// Output formats of `rlcnn score`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    Csv,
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

/// Writes rows in one format; the CSV header goes before the first row.
pub struct RowWriter<W: Write> {
    format: OutputFormat,
    out: W,
    header_done: bool,
    /// NPY rows, held until `finish` (the header needs the row count).
    npy_rows: Vec<f32>,
}

fn csv_quote(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

impl<W: Write> RowWriter<W> {
    pub fn new(format: OutputFormat, out: W) -> Self {
        RowWriter {
            format,
            out,
            header_done: false,
            npy_rows: Vec::new(),
        }
    }

    /// Writes the CSV header if no row has been written yet (so an input with
    /// no windows still yields a well-formed file).
    pub fn write_header(&mut self) -> io::Result<()> {
        if !self.header_done && self.format == OutputFormat::Csv {
            writeln!(self.out, "{}", CSV_COLUMNS.join(","))?;
        }
        self.header_done = true;
        Ok(())
    }

    pub fn write_row(
        &mut self,
        index: usize,
        from: &Provenance,
        scored: &Scored,
    ) -> io::Result<()> {
        self.write_header()?;
        let (onset_sample, onset_time) = match from.onset {
            Some((s, t)) => (s.to_string(), format!("{t:.6}")),
            None => (String::new(), String::new()),
        };
        match self.format {
            OutputFormat::Npy => {
                match scored {
                    Ok(l) => {
                        self.npy_rows.push(l.p_upper);
                        self.npy_rows.extend(l.p_leaf);
                        self.npy_rows.push(l.region.number() as f32);
                    }
                    Err(_) => self.npy_rows.extend([f32::NAN; 6]),
                }
                Ok(())
            }
            OutputFormat::Csv => {
                let source = csv_quote(&from.source);
                let w = from.window;
                match scored {
                    Ok(l) => writeln!(
                        self.out,
                        "{index},{source},{w},{onset_sample},{onset_time},{},{},{},{},{},{},{},{},",
                        l.p_upper,
                        l.half,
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
            OutputFormat::Jsonl => {
                let mut row = serde_json::json!({ "index": index, "source": from.source, "window": from.window });
                if let Some((sample, time)) = from.onset {
                    row["onset_sample"] = sample.into();
                    row["onset_time_s"] = time.into();
                }
                match scored {
                    Ok(l) => {
                        row["p_upper"] = l.p_upper.into();
                        row["half"] = l.half.label().into();
                        row["p_leaf"] = serde_json::json!(l.p_leaf);
                        row["region"] = l.region.to_string().into();
                        row["p_region"] = l.p_region.into();
                    }
                    Err(r) => {
                        row["reason"] = r.to_string().into();
                        row["reason_code"] = r.code().into();
                    }
                }
                writeln!(self.out, "{row}")
            }
        }
    }

    /// Writes what is held back (the NPY array) and returns the sink.
    pub fn finish(mut self) -> io::Result<W> {
        if self.format == OutputFormat::Npy {
            use npyz::WriterBuilder;
            let rows = (self.npy_rows.len() / NPY_COLUMNS.len()) as u64;
            let mut w = npyz::WriteOptions::new()
                .default_dtype()
                .shape(&[rows, NPY_COLUMNS.len() as u64])
                .writer(&mut self.out)
                .begin_nd()?;
            w.extend(self.npy_rows.iter().copied())?;
            w.finish()?;
        }
        Ok(self.out)
    }
}
