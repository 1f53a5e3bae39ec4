//! Writing one row per window: CSV or JSON Lines.

use std::io::{self, Write};

use crate::localizer::Scored;

/// Output formats of `rlcnn score`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    Csv,
    Jsonl,
}

/// CSV column names, in order.
pub const CSV_COLUMNS: [&str; 10] = [
    "index", "p_upper", "half", "p_leaf_1", "p_leaf_2", "p_leaf_3", "p_leaf_4", "region",
    "p_region", "reason",
];

/// Writes rows in one format; the CSV header goes before the first row.
pub struct RowWriter<W: Write> {
    format: OutputFormat,
    out: W,
    header_done: bool,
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

    pub fn write_row(&mut self, index: usize, scored: &Scored) -> io::Result<()> {
        self.write_header()?;
        match (self.format, scored) {
            (OutputFormat::Csv, Ok(l)) => writeln!(
                self.out,
                "{index},{},{},{},{},{},{},{},{},",
                l.p_upper,
                l.half,
                l.p_leaf[0],
                l.p_leaf[1],
                l.p_leaf[2],
                l.p_leaf[3],
                l.region,
                l.p_region
            ),
            (OutputFormat::Csv, Err(r)) => {
                writeln!(self.out, "{index},,,,,,,,,{}", csv_quote(&r.to_string()))
            }
            (OutputFormat::Jsonl, Ok(l)) => writeln!(
                self.out,
                "{}",
                serde_json::json!({
                    "index": index,
                    "p_upper": l.p_upper,
                    "half": l.half.label(),
                    "p_leaf": l.p_leaf,
                    "region": l.region.to_string(),
                    "p_region": l.p_region,
                })
            ),
            (OutputFormat::Jsonl, Err(r)) => writeln!(
                self.out,
                "{}",
                serde_json::json!({ "index": index, "reason": r.to_string(), "reason_code": r.code() })
            ),
        }
    }

    pub fn into_inner(self) -> W {
        self.out
    }
}
