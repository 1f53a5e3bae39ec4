//! Writing one row per window: CSV, JSON Lines or NPY.

use std::io::{self, Seek, Write};

use crate::core::layout::Layout;
use crate::core::localization::Localization;
use crate::localizer::Scored;
use crate::pipeline::npy::NpyStreamWriter;

/// Output formats of `rlcnn score`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    /// CSV with a header.
    Csv,
    /// One JSON object per line.
    Jsonl,
    /// NPY `[N, C]` float32, one row per window ([`OutputColumns::npy`]:
    /// for the paper's layout `[N, 6]`: p_upper, p_leaf_1..4, region number
    /// 1–8); NaN throughout for a rejected window. Written at the end.
    Npy,
}

/// Columns of the NPY output for the paper's layout.
pub const NPY_COLUMNS: [&str; 6] = [
    "p_upper", "p_leaf_1", "p_leaf_2", "p_leaf_3", "p_leaf_4", "region",
];

/// CSV column names for the paper's layout, in order.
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

/// The output columns of a model over one port layout (decision of the
/// file formats: the paper's layout gives exactly [`CSV_COLUMNS`],
/// [`NPY_COLUMNS`] and today's JSON keys).
///
/// For another layout: the root's column is `p_upper` (P(group 0)) for up
/// to two groups and `p_group` (the chosen group's probability) for more;
/// `half` holds the group's name; `p_leaf_1` … `p_leaf_M` with M the
/// largest group's region count (empty in CSV, NaN in NPY past the chosen
/// group's regions); `region` the region's name (NPY: its global number,
/// 1-based). JSON rows of a layout not named as the paper's carry `group`,
/// `p_groups` and `region` by name.
#[derive(Clone, Debug, PartialEq)]
pub struct OutputColumns {
    groups: Vec<String>,
    regions: Vec<String>,
    widest: usize,
    paper: bool,
}

/// Whether `a` and `b` name the same groups and regions (points aside).
fn same_names(a: &Layout, b: &Layout) -> bool {
    a.shape() == b.shape()
        && a.group_names() == b.group_names()
        && a.region_names() == b.region_names()
}

impl OutputColumns {
    /// The columns for answers over `layout`.
    pub fn for_layout(layout: &Layout) -> Self {
        OutputColumns {
            groups: layout.group_names().into_iter().map(String::from).collect(),
            regions: layout
                .region_names()
                .into_iter()
                .map(String::from)
                .collect(),
            widest: layout.shape().into_iter().max().unwrap_or(0),
            paper: same_names(layout, &Layout::paper()),
        }
    }

    /// The paper's layout's columns.
    pub fn paper() -> Self {
        OutputColumns::for_layout(&Layout::paper())
    }

    /// The root's column: `p_upper` up to two groups, `p_group` beyond.
    fn root_column(&self) -> &'static str {
        if self.groups.len() <= 2 {
            "p_upper"
        } else {
            "p_group"
        }
    }

    fn root_value(&self, l: &Localization) -> f32 {
        if self.groups.len() <= 2 {
            l.p_upper
        } else {
            l.p_group()
        }
    }

    fn leaf_columns(&self) -> impl Iterator<Item = String> + '_ {
        (1..=self.widest).map(|k| format!("p_leaf_{k}"))
    }

    /// CSV column names, in order.
    pub fn csv(&self) -> Vec<String> {
        let mut c: Vec<String> = CSV_COLUMNS[..5].iter().map(|s| s.to_string()).collect();
        c.push(self.root_column().into());
        c.push("half".into());
        c.extend(self.leaf_columns());
        c.extend(["region", "p_region", "reason"].map(String::from));
        c
    }

    /// NPY column names, in order.
    pub fn npy(&self) -> Vec<String> {
        let mut c = vec![self.root_column().to_string()];
        c.extend(self.leaf_columns());
        c.push("region".into());
        c
    }

    fn group_name(&self, l: &Localization) -> String {
        self.groups
            .get(l.group)
            .cloned()
            .unwrap_or_else(|| format!("G{}", l.group + 1))
    }

    fn region_name(&self, l: &Localization) -> String {
        self.regions
            .get(l.region.index())
            .cloned()
            .unwrap_or_else(|| l.region.to_string())
    }

    /// The NPY row of one answer; NaN throughout for a rejected window.
    fn npy_row(&self, scored: &Scored, row: &mut Vec<f32>) {
        match scored {
            Ok(l) => {
                row.push(self.root_value(l));
                row.extend((0..self.widest).map(|k| l.p_leaf.get(k).copied().unwrap_or(f32::NAN)));
                row.push(l.region.number() as f32);
            }
            Err(_) => row.extend(std::iter::repeat_n(f32::NAN, self.widest + 2)),
        }
    }
}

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
pub fn stream_rows<W: Write + 'static>(
    format: OutputFormat,
    columns: OutputColumns,
    out: W,
) -> Box<dyn RowSink> {
    match format {
        OutputFormat::Npy => Box::new(BufferedNpyRows {
            out,
            columns,
            values: Vec::new(),
        }),
        _ => Box::new(TextRows::new(format, columns, out)),
    }
}

/// Rows to a file: NPY rows are streamed to it and the count patched into
/// the header at the end, so memory stays flat whatever the row count.
pub fn file_rows<W: Write + Seek + 'static>(
    format: OutputFormat,
    columns: OutputColumns,
    out: W,
) -> io::Result<Box<dyn RowSink>> {
    Ok(match format {
        OutputFormat::Npy => Box::new(StreamedNpyRows {
            npy: NpyStreamWriter::new(out, &[columns.npy().len() as u64])?,
            columns,
            row: Vec::new(),
        }),
        _ => Box::new(TextRows::new(format, columns, out)),
    })
}

fn csv_quote(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

struct TextRows<W: Write> {
    format: OutputFormat,
    columns: OutputColumns,
    out: W,
    header_done: bool,
}

impl<W: Write> TextRows<W> {
    fn new(format: OutputFormat, columns: OutputColumns, out: W) -> Self {
        TextRows {
            format,
            columns,
            out,
            header_done: false,
        }
    }

    fn header(&mut self) -> io::Result<()> {
        if !self.header_done && self.format == OutputFormat::Csv {
            writeln!(self.out, "{}", self.columns.csv().join(","))?;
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
            let c = &self.columns;
            match scored {
                Ok(l) if c.paper => {
                    row["p_upper"] = l.p_upper.into();
                    row["half"] = c.group_name(l).into();
                    row["p_leaf"] = serde_json::json!(l.p_leaf);
                    row["region"] = c.region_name(l).into();
                    row["p_region"] = l.p_region.into();
                }
                Ok(l) => {
                    row[c.root_column()] = c.root_value(l).into();
                    row["group"] = c.group_name(l).into();
                    row["p_groups"] = serde_json::json!(l.p_groups);
                    row["p_leaf"] = serde_json::json!(l.p_leaf);
                    row["region"] = c.region_name(l).into();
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
        let c = &self.columns;
        write!(
            self.out,
            "{index},{source},{w},{onset_sample},{onset_time},"
        )?;
        match scored {
            Ok(l) => {
                write!(
                    self.out,
                    "{},{},",
                    c.root_value(l),
                    csv_quote(&c.group_name(l))
                )?;
                for k in 0..c.widest {
                    match l.p_leaf.get(k) {
                        Some(p) => write!(self.out, "{p},")?,
                        None => write!(self.out, ",")?,
                    }
                }
                writeln!(self.out, "{},{},", csv_quote(&c.region_name(l)), l.p_region)
            }
            Err(r) => {
                for _ in 0..c.widest + 4 {
                    write!(self.out, ",")?;
                }
                writeln!(self.out, "{}", csv_quote(&r.to_string()))
            }
        }
    }

    fn finish(mut self: Box<Self>) -> io::Result<()> {
        self.header()?;
        self.out.flush()
    }
}

struct BufferedNpyRows<W: Write> {
    out: W,
    columns: OutputColumns,
    values: Vec<f32>,
}

impl<W: Write> RowSink for BufferedNpyRows<W> {
    fn write_row(&mut self, _: usize, _: &Provenance, scored: &Scored) -> io::Result<()> {
        self.columns.npy_row(scored, &mut self.values);
        Ok(())
    }

    fn finish(mut self: Box<Self>) -> io::Result<()> {
        let columns = self.columns.npy().len();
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
    columns: OutputColumns,
    row: Vec<f32>,
}

impl<W: Write + Seek> RowSink for StreamedNpyRows<W> {
    fn write_row(&mut self, _: usize, _: &Provenance, scored: &Scored) -> io::Result<()> {
        self.row.clear();
        self.columns.npy_row(scored, &mut self.row);
        self.npy.write_row(&self.row)
    }

    fn finish(self: Box<Self>) -> io::Result<()> {
        self.npy.finish().map(|_| ())
    }
}
