//! Putting the parts of a sharded run (`score --shard K/N`) together into
//! what one run over the same inputs writes, byte for byte: rows in input
//! order, `index` counted over the whole run and `window` within each file.
//!
//! Each part has a manifest beside it ([`manifest_path`], see
//! [`ShardManifest`]). The parts must be whole (their bytes those `score`
//! wrote), agree on everything that changes rows (the weights, the options,
//! the inputs and the format), hold each shard 1..=N exactly once, and hold
//! no collision twice.

mod manifest;

use std::collections::HashMap;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::pipeline::output::CSV_COLUMNS;

pub use manifest::{
    file_sha256, manifest_path, ManifestInput, ShardManifest, MANIFEST_KIND, WHOLE_HASH_BYTES,
};

/// What [`merge`] put together.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MergeSummary {
    /// Shards merged (N).
    pub shards: u32,
    /// Rows written.
    pub rows: usize,
    /// The inputs that failed when the parts were scored (as `score`
    /// reported them): their rows are missing, as from one run's output.
    pub failed_inputs: Vec<String>,
}

/// Merges `parts` (each with its manifest) into `out`, checking first that
/// they are the N whole parts of one sharded run (see the module's notes),
/// and while merging that no collision has a row in two parts. Returns
/// how many rows were written.
pub fn merge<W: Write + Seek>(parts: &[PathBuf], mut out: W) -> Result<MergeSummary> {
    let mut manifests = Vec::with_capacity(parts.len());
    for part in parts {
        let (shard, manifest) = ShardManifest::read_checked(part)?;
        manifests.push((shard, manifest, part.clone()));
    }
    let Some((first_shard, first, first_part)) = manifests.first().cloned() else {
        return Err(Error::InvalidArgument("no parts to merge".into()));
    };
    let n = first_shard.count();
    let mut by_index: Vec<Option<(PathBuf, u64)>> = vec![None; n as usize];
    for (shard, manifest, part) in &manifests {
        manifest.check_same_run(part, &first, &first_part)?;
        let slot = &mut by_index[shard.index() as usize - 1];
        if let Some((other, _)) = slot {
            return Err(Error::InvalidArgument(format!(
                "shard {}/{n} is given twice: {} and {}",
                shard.index(),
                other.display(),
                part.display()
            )));
        }
        *slot = Some((part.clone(), manifest.rows));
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
    let ordered: Vec<(PathBuf, u64)> = by_index.into_iter().flatten().collect();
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
    // A file failing where two parts read it is named once.
    let mut failed_inputs: Vec<String> = Vec::new();
    for failed in manifests.iter().flat_map(|(_, m, _)| &m.failed_inputs) {
        if !failed_inputs.contains(failed) {
            failed_inputs.push(failed.clone());
        }
    }
    Ok(MergeSummary {
        shards: n,
        rows,
        failed_inputs,
    })
}

/// A part holding another row count than its manifest says.
fn rows_differ(part: &Path, rows: usize, expected: u64) -> Error {
    Error::input(
        part,
        format!("{rows} rows, its manifest says {expected}: score this part again"),
    )
}

/// Rewrites `index` and `window` of every row; the rest of each row is
/// copied as it is.
fn merge_text(parts: &[(PathBuf, u64)], out: &mut dyn Write, csv: bool) -> Result<usize> {
    // The columns follow the weights' layout (`score` names them from it),
    // and the manifests have checked that every part was scored with the
    // same weights: the first part's header is every part's.
    let header = if csv {
        csv_header_of(&parts[0].0)?
    } else {
        String::new()
    };
    let mut index = 0usize;
    let mut windows: HashMap<String, usize> = HashMap::new();
    // (source, onset sample or, for NPY windows, the file's window number)
    // → (part, line) of its first row: a second row is an overlap of parts.
    let mut seen: HashMap<(String, String), (usize, usize)> = HashMap::new();
    let mut write = |bytes: &[u8]| -> Result<()> {
        out.write_all(bytes)
            .map_err(|e| Error::io(Path::new("<merge output>"), e))
    };
    if csv {
        write(format!("{header}\n").as_bytes())?;
    }
    for (k, (part, expected_rows)) in parts.iter().enumerate() {
        let first_index = index;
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
                let onset = &tail[..field_end(tail).ok_or_else(|| bad("not a row of `score`"))?];
                let key = if onset.is_empty() { fields[2] } else { onset };
                once(
                    &mut seen,
                    parts,
                    (source.to_string(), key.to_string()),
                    k,
                    line_no,
                )?;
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
                let key = match row.get("onset_sample") {
                    Some(onset) if !onset.is_null() => onset.to_string(),
                    _ => row.get("window").map(|w| w.to_string()).unwrap_or_default(),
                };
                once(&mut seen, parts, (source.clone(), key), k, line_no)?;
                let window = windows.entry(source).or_default();
                row.insert("index".into(), index.into());
                row.insert("window".into(), (*window).into());
                *window += 1;
                write(format!("{}\n", serde_json::Value::Object(row)).as_bytes())?;
                body = next;
            }
            index += 1;
        }
        if (index - first_index) as u64 != *expected_rows {
            return Err(rows_differ(part, index - first_index, *expected_rows));
        }
    }
    out.flush()
        .map_err(|e| Error::io(Path::new("<merge output>"), e))?;
    Ok(index)
}

/// Notes the row of `key` at `line` of part `k`; an error if an earlier
/// row had that key (one collision scored by two parts).
fn once(
    seen: &mut HashMap<(String, String), (usize, usize)>,
    parts: &[(PathBuf, u64)],
    key: (String, String),
    k: usize,
    line: usize,
) -> Result<()> {
    use std::collections::hash_map::Entry;
    match seen.entry(key) {
        Entry::Vacant(slot) => {
            slot.insert((k, line));
            Ok(())
        }
        Entry::Occupied(first) => {
            let ((source, at), (first_k, first_line)) = (first.key(), *first.get());
            Err(Error::input(
                &parts[k].0,
                format!(
                    "line {line}: a second row for {source} at {at} (the first is line {first_line} of {}): the parts overlap",
                    parts[first_k].0.display()
                ),
            ))
        }
    }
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

/// The header of `score`'s CSV output `part` (its first line): the
/// columns merge rewrites first, then the layout's.
fn csv_header_of(part: &Path) -> Result<String> {
    use std::io::BufRead;
    let file = std::fs::File::open(part).map_err(|e| Error::io(part, e))?;
    let mut first = String::new();
    std::io::BufReader::new(file)
        .take(1 << 16)
        .read_line(&mut first)
        .map_err(|e| Error::io(part, e))?;
    let header = first.strip_suffix('\n').unwrap_or(&first);
    let leading = CSV_COLUMNS[..4].join(",");
    if !header.starts_with(&format!("{leading},")) {
        return Err(Error::input(
            part,
            format!(
                "line 1: expected the header of `score`'s CSV, starting {leading:?} (the paper's layout: {:?})",
                CSV_COLUMNS.join(",")
            ),
        ));
    }
    Ok(header.to_string())
}

/// Concatenates `[n, C]` float32 parts into one array, streamed the way
/// `score` streams its own (the row count patched into the header at the
/// end). C follows the weights' layout ([`crate::pipeline::output::NPY_COLUMNS`]
/// for the paper's):
/// the first part's, which every part must have.
fn merge_npy<W: Write + Seek>(parts: &[(PathBuf, u64)], out: W) -> Result<usize> {
    let columns = {
        let first = crate::pipeline::npy::NpyArray::open(&parts[0].0, "rows", |shape| {
            // At most a few dozen columns: 16 groups' probabilities, the
            // widest leaf's and the region.
            (shape.len() == 2 && (2..=256).contains(&shape[1]))
                .then_some(())
                .ok_or_else(|| "expected [N, C] (rows of `score --format npy`)".to_string())
        })?;
        first.shape[1] as usize
    };
    let err = |e| Error::io(Path::new("<merge output>"), e);
    let mut writer =
        crate::pipeline::npy::NpyStreamWriter::new(out, &[columns as u64]).map_err(err)?;
    let mut values: Vec<f32> = Vec::new();
    for (part, expected_rows) in parts {
        let first_row = writer.rows();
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
        let rows = (writer.rows() - first_row) as usize;
        if rows as u64 != *expected_rows {
            return Err(rows_differ(part, rows, *expected_rows));
        }
    }
    let rows = writer.rows() as usize;
    writer.finish().map_err(err)?;
    Ok(rows)
}
