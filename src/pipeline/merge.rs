//! Putting the parts of a sharded run (`score --shard K/N`) together into
//! what one run over the same inputs writes, byte for byte: rows in input
//! order, `index` counted over the whole run and `window` within each file.
//!
//! Each part has a manifest beside it ([`manifest_path`]): the shard, the
//! output format and the inputs (paths as given, and sizes). The parts must
//! agree on the inputs and the format, and hold each shard 1..=N exactly once.

use std::collections::HashMap;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::pipeline::output::{OutputFormat, CSV_COLUMNS, NPY_COLUMNS};
use crate::pipeline::shard::Shard;

/// What a shard's output was made from, written beside it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardManifest {
    /// `"rlcnn-shard/1"`.
    pub kind: String,
    /// K/N.
    pub shard: String,
    /// `csv`, `jsonl` or `npy`.
    pub format: String,
    /// The inputs in reading order: (path as given, size in bytes).
    pub inputs: Vec<(String, u64)>,
}

const MANIFEST_KIND: &str = "rlcnn-shard/1";

impl ShardManifest {
    /// The manifest of `shard`'s output in `format` over `inputs`.
    pub fn new(shard: Shard, format: OutputFormat, inputs: &[PathBuf], sizes: &[u64]) -> Self {
        ShardManifest {
            kind: MANIFEST_KIND.into(),
            shard: format!("{}/{}", shard.index(), shard.count()),
            format: format_name(format).into(),
            inputs: inputs
                .iter()
                .zip(sizes)
                .map(|(p, &s)| (p.display().to_string(), s))
                .collect(),
        }
    }
}

/// The manifest beside `part`: `PART.shard.json`.
pub fn manifest_path(part: &Path) -> PathBuf {
    let mut name = part.as_os_str().to_owned();
    name.push(".shard.json");
    PathBuf::from(name)
}

fn format_name(format: OutputFormat) -> &'static str {
    match format {
        OutputFormat::Csv => "csv",
        OutputFormat::Jsonl => "jsonl",
        OutputFormat::Npy => "npy",
    }
}

/// What [`merge`] put together.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MergeSummary {
    /// Shards merged (N).
    pub shards: u32,
    /// Rows written.
    pub rows: usize,
}

/// Merges `parts` (each with its manifest) into `out`, checking first that
/// they are the N parts of one sharded run: the same inputs and format,
/// every shard present once. Returns how many rows were written.
pub fn merge<W: Write + Seek>(parts: &[PathBuf], mut out: W) -> Result<MergeSummary> {
    let mut manifests = Vec::with_capacity(parts.len());
    for part in parts {
        let path = manifest_path(part);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            Error::io(
                &path,
                std::io::Error::new(
                    e.kind(),
                    format!(
                        "{e}; a part of `score --shard` is written with its manifest beside it"
                    ),
                ),
            )
        })?;
        let manifest: ShardManifest = serde_json::from_str(&text)
            .map_err(|e| Error::input(&path, format!("not a shard manifest: {e}")))?;
        if manifest.kind != MANIFEST_KIND {
            return Err(Error::input(
                &path,
                format!(
                    "manifest kind {:?}, expected {MANIFEST_KIND:?}",
                    manifest.kind
                ),
            ));
        }
        let shard =
            Shard::parse(&manifest.shard).map_err(|e| Error::input(&path, e.to_string()))?;
        manifests.push((shard, manifest, part.clone()));
    }
    let Some((first_shard, first, first_part)) = manifests.first().cloned() else {
        return Err(Error::InvalidArgument("no parts to merge".into()));
    };
    let n = first_shard.count();
    let mut by_index: Vec<Option<PathBuf>> = vec![None; n as usize];
    for (shard, manifest, part) in &manifests {
        let differs = |what: &str| {
            Error::input(
                part,
                format!(
                    "{what} differ from {}'s: the parts are not of one sharded run",
                    first_part.display()
                ),
            )
        };
        if shard.count() != n {
            return Err(differs("the shard count (N)"));
        }
        if manifest.format != first.format {
            return Err(differs("the output format"));
        }
        if manifest.inputs != first.inputs {
            return Err(differs("the inputs (paths or sizes)"));
        }
        let slot = &mut by_index[shard.index() as usize - 1];
        if let Some(other) = slot {
            return Err(Error::InvalidArgument(format!(
                "shard {}/{n} is given twice: {} and {}",
                shard.index(),
                other.display(),
                part.display()
            )));
        }
        *slot = Some(part.clone());
    }
    let missing: Vec<String> = (1..=n)
        .filter(|k| by_index[*k as usize - 1].is_none())
        .map(|k| format!("{k}/{n}"))
        .collect();
    if !missing.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "shard(s) {} missing: merge needs all {n} parts",
            missing.join(", ")
        )));
    }
    let ordered: Vec<PathBuf> = by_index.into_iter().flatten().collect();
    let rows = match first.format.as_str() {
        "csv" => merge_text(&ordered, &mut out, true)?,
        "jsonl" => merge_text(&ordered, &mut out, false)?,
        "npy" => merge_npy(&ordered, out)?,
        other => {
            return Err(Error::input(
                &first_part,
                format!("unknown output format {other:?} in the manifest"),
            ))
        }
    };
    Ok(MergeSummary { shards: n, rows })
}

/// Rewrites `index` and `window` of every row; the rest of each row is
/// copied as it is.
fn merge_text(parts: &[PathBuf], out: &mut dyn Write, csv: bool) -> Result<usize> {
    let header = CSV_COLUMNS.join(",");
    let mut index = 0usize;
    let mut windows: HashMap<String, usize> = HashMap::new();
    let mut write = |bytes: &[u8]| -> Result<()> {
        out.write_all(bytes)
            .map_err(|e| Error::io(Path::new("<merge output>"), e))
    };
    if csv {
        write(format!("{header}\n").as_bytes())?;
    }
    for part in parts {
        let mut text = String::new();
        std::fs::File::open(part)
            .and_then(|mut f| f.read_to_string(&mut text))
            .map_err(|e| Error::io(part, e))?;
        let mut body = text.as_str();
        if csv {
            let Some(rest) = body.strip_prefix(&format!("{header}\n")) else {
                return Err(Error::input(
                    part,
                    format!("line 1: expected the header {header:?}"),
                ));
            };
            body = rest;
        }
        let mut line_no = if csv { 1 } else { 0 };
        while !body.is_empty() {
            line_no += 1;
            let bad = |what: &str| Error::input(part, format!("line {line_no}: {what}"));
            if csv {
                let (fields, rest) =
                    split_csv_fields(body, 3).ok_or_else(|| bad("not a row of `score`"))?;
                let (source, tail) = (fields[1], rest);
                let (record_end, next) =
                    csv_record_end(tail).ok_or_else(|| bad("unterminated row"))?;
                let window = windows.entry(source.to_string()).or_default();
                write(format!("{index},{source},{window},").as_bytes())?;
                write(&tail.as_bytes()[..record_end])?;
                *window += 1;
                body = next;
            } else {
                let (line, next) = body
                    .split_once('\n')
                    .ok_or_else(|| bad("unterminated line"))?;
                let mut row: serde_json::Map<String, serde_json::Value> =
                    serde_json::from_str(line)
                        .map_err(|e| bad(&format!("not a JSON object: {e}")))?;
                let source = row
                    .get("source")
                    .and_then(|s| s.as_str())
                    .ok_or_else(|| bad("no \"source\""))?
                    .to_string();
                let window = windows.entry(source).or_default();
                row.insert("index".into(), index.into());
                row.insert("window".into(), (*window).into());
                *window += 1;
                write(format!("{}\n", serde_json::Value::Object(row)).as_bytes())?;
                body = next;
            }
            index += 1;
        }
    }
    out.flush()
        .map_err(|e| Error::io(Path::new("<merge output>"), e))?;
    Ok(index)
}

/// The first `n` fields of a CSV record (quoted fields kept with their
/// quotes, as written) and the text after the n-th field's comma.
fn split_csv_fields(text: &str, n: usize) -> Option<(Vec<&str>, &str)> {
    let mut fields = Vec::with_capacity(n);
    let mut rest = text;
    for _ in 0..n {
        let end = field_end(rest)?;
        fields.push(&rest[..end]);
        if rest.as_bytes().get(end) != Some(&b',') {
            return None;
        }
        rest = &rest[end + 1..];
    }
    Some((fields, rest))
}

/// Where the field at the start of `text` ends (at a comma, a newline or the end).
fn field_end(text: &str) -> Option<usize> {
    let bytes = text.as_bytes();
    if bytes.first() == Some(&b'"') {
        let mut i = 1;
        loop {
            match bytes.get(i)? {
                b'"' if bytes.get(i + 1) == Some(&b'"') => i += 2,
                b'"' => return Some(i + 1),
                _ => i += 1,
            }
        }
    }
    Some(
        bytes
            .iter()
            .position(|&b| b == b',' || b == b'\n')
            .unwrap_or(bytes.len()),
    )
}

/// The length of the record at the start of `text`, its newline included,
/// and the text after it.
fn csv_record_end(text: &str) -> Option<(usize, &str)> {
    let mut i = 0;
    loop {
        i += field_end(&text[i..])?;
        match text.as_bytes().get(i)? {
            b',' => i += 1,
            b'\n' => return Some((i + 1, &text[i + 1..])),
            _ => return None,
        }
    }
}

/// Concatenates `[n, 6]` float32 parts into one array, streamed the way
/// `score` streams its own (the row count patched into the header at the end).
fn merge_npy<W: Write + Seek>(parts: &[PathBuf], out: W) -> Result<usize> {
    let columns = NPY_COLUMNS.len();
    let err = |e| Error::io(Path::new("<merge output>"), e);
    let mut writer =
        crate::pipeline::npy::NpyStreamWriter::new(out, &[columns as u64]).map_err(err)?;
    let mut values: Vec<f32> = Vec::new();
    for part in parts {
        let mut npy = crate::pipeline::npy::NpyArray::open(part, "rows", |shape| {
            (shape.len() == 2 && shape[1] == columns as u64)
                .then_some(())
                .ok_or_else(|| format!("expected [N, {columns}] (rows of `score --format npy`)"))
        })?;
        while npy.remaining() > 0 {
            let n = (npy.remaining() as usize).min(columns << 12);
            values.clear();
            npy.read_values(n, &mut values)?;
            for row in values.chunks_exact(columns) {
                writer.write_row(row).map_err(err)?;
            }
        }
    }
    let rows = writer.rows() as usize;
    writer.finish().map_err(err)?;
    Ok(rows)
}
