//! The manifest a shard's part carries beside it (`PART.shard.json`): what
//! makes parts belong together (the shard count, the output format, the
//! weights, every option that changes rows, the inputs) and what makes a
//! part whole (its row count and the SHA-256 of its bytes), sealed by a
//! SHA-256 of the manifest itself so that an edited manifest is refused.

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::pipeline::output::OutputFormat;
use crate::pipeline::shard::Shard;

/// The manifest's `kind`; version 1 (rlcnn before the compatibility
/// fields) is refused with a message saying to score the part again.
pub const MANIFEST_KIND: &str = "rlcnn-shard/2";

/// Bytes of an input hashed on each side of a cut, and at its start and
/// end; a file up to [`WHOLE_HASH_BYTES`] is hashed whole.
const SAMPLE_BYTES: u64 = 4096;
/// Files up to this size are hashed whole in [`ManifestInput::sampled_sha256`].
pub const WHOLE_HASH_BYTES: u64 = 64 << 10;
/// At most this many cuts of one file are sampled (evenly chosen), so a
/// shard never reads much of a file it does not own.
const MAX_SAMPLED_CUTS: usize = 256;

/// What a shard's output was made from, written beside it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardManifest {
    /// [`MANIFEST_KIND`].
    pub kind: String,
    /// K/N.
    pub shard: String,
    /// `csv`, `jsonl` or `npy`.
    pub format: String,
    /// Everything besides the inputs that changes the rows, by name (the
    /// weights' SHA-256, the detector, how recordings are read, the layout
    /// of NPY windows, the full scale, the backend kind and precision): the
    /// parts of one run agree on each.
    pub settings: BTreeMap<String, String>,
    /// The backend as it described itself (ISA, threads, adapter), for the
    /// record; not compared, as machines of one cluster may differ in it.
    pub backend: String,
    /// The inputs in reading order.
    pub inputs: Vec<ManifestInput>,
    /// The inputs that failed in this part, with why (as `score` reported them).
    pub failed_inputs: Vec<String>,
    /// Rows in the part (data rows; a CSV header is not counted).
    pub rows: u64,
    /// SHA-256 of the part's bytes, hex (what `sha256sum PART` prints).
    pub part_sha256: String,
    /// SHA-256 of this manifest written with this field empty, hex.
    pub manifest_sha256: String,
}

/// One input, as a shard saw it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManifestInput {
    /// The path as given (or as found in a folder given).
    pub path: String,
    /// Size in bytes (a folder: the files in it).
    pub bytes: u64,
    /// SHA-256 of the file's size and of samples of its bytes: its first and
    /// last 4 KiB and 4 KiB on each side of every cut of the N shards in it
    /// (the whole file up to 64 KiB; a folder's files by name). The same for
    /// every shard of a run, so an input changed between shards' runs is
    /// seen where it changed size or near a cut.
    pub sampled_sha256: String,
    /// The bytes of it this shard owned, `[start, end)`.
    pub part: [u64; 2],
}

impl ShardManifest {
    /// The manifest of `shard`'s output in `format` over `inputs` of
    /// `sizes` bytes (as the run measured them), made with `settings`;
    /// [`ShardManifest::seal`] completes it once the part is written.
    pub fn new(
        shard: Shard,
        format: OutputFormat,
        inputs: &[PathBuf],
        sizes: &[u64],
        settings: BTreeMap<String, String>,
        backend: String,
    ) -> Self {
        let parts = shard.parts(sizes);
        let cuts = cut_points(shard.count(), sizes);
        let mut offset = 0u64;
        let inputs = inputs
            .iter()
            .zip(sizes)
            .zip(&parts)
            .map(|((path, &size), part)| {
                let in_file: Vec<u64> = cuts
                    .iter()
                    .filter(|&&c| c > offset && c < offset + size)
                    .map(|c| c - offset)
                    .collect();
                offset += size;
                ManifestInput {
                    path: path.display().to_string(),
                    bytes: size,
                    sampled_sha256: sampled_sha256(path, size, &in_file),
                    part: [part.bytes.start, part.bytes.end],
                }
            })
            .collect();
        ShardManifest {
            kind: MANIFEST_KIND.into(),
            shard: format!("{}/{}", shard.index(), shard.count()),
            format: format_name(format).into(),
            settings,
            backend,
            inputs,
            failed_inputs: Vec::new(),
            rows: 0,
            part_sha256: String::new(),
            manifest_sha256: String::new(),
        }
    }

    /// Records the part written at `written` (a temporary file about to be
    /// renamed to the part): its `rows`, its bytes' SHA-256 and the inputs
    /// that failed; then seals the manifest.
    pub fn seal(&mut self, written: &Path, rows: u64, failed_inputs: Vec<String>) -> Result<()> {
        self.rows = rows;
        self.failed_inputs = failed_inputs;
        self.part_sha256 = file_sha256(written)?;
        self.manifest_sha256 = self.own_sha256();
        Ok(())
    }

    /// The manifest as written: pretty JSON and a newline.
    pub fn to_json(&self) -> String {
        format!(
            "{}\n",
            serde_json::to_string_pretty(self).expect("a manifest serializes")
        )
    }

    fn own_sha256(&self) -> String {
        let unsealed = ShardManifest {
            manifest_sha256: String::new(),
            ..self.clone()
        };
        hex(&Sha256::digest(
            serde_json::to_vec(&unsealed).expect("a manifest serializes"),
        ))
    }

    /// Reads the manifest of `part` and checks it and the part: its kind,
    /// its seal, its shard, the byte ranges it claims (those of its shard of
    /// its inputs' sizes) and the part's bytes against their SHA-256.
    pub fn read_checked(part: &Path) -> Result<(Shard, ShardManifest)> {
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
        let kind = serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|v| v.get("kind")?.as_str().map(String::from));
        match kind.as_deref() {
            Some(MANIFEST_KIND) => {}
            Some("rlcnn-shard/1") => {
                return Err(Error::input(
                    &path,
                    "a manifest of an older rlcnn (rlcnn-shard/1, without the weights, \
                     options and the part's checksum): score this part again",
                ))
            }
            Some(other) => {
                return Err(Error::input(
                    &path,
                    format!("manifest kind {other:?}, expected {MANIFEST_KIND:?}"),
                ))
            }
            None => {}
        }
        let manifest: ShardManifest = serde_json::from_str(&text)
            .map_err(|e| Error::input(&path, format!("not a shard manifest: {e}")))?;
        if manifest.own_sha256() != manifest.manifest_sha256 {
            return Err(Error::input(
                &path,
                "changed since `score` wrote it (its manifest_sha256 does not match its \
                 content): score this part again",
            ));
        }
        let shard =
            Shard::parse(&manifest.shard).map_err(|e| Error::input(&path, e.to_string()))?;
        let sizes: Vec<u64> = manifest.inputs.iter().map(|i| i.bytes).collect();
        for (input, owned) in manifest.inputs.iter().zip(shard.parts(&sizes)) {
            if input.part != [owned.bytes.start, owned.bytes.end] {
                return Err(Error::input(
                    &path,
                    format!(
                        "claims shard {} but holds bytes {:?} of {}, not shard {}'s {:?}",
                        manifest.shard, input.part, input.path, manifest.shard, owned.bytes
                    ),
                ));
            }
        }
        let actual = file_sha256(part)?;
        if actual != manifest.part_sha256 {
            return Err(Error::input(
                part,
                format!(
                    "its bytes are not the ones `score` wrote (SHA-256 {actual}, its manifest \
                     says {}): cut off, edited or replaced; score this part again",
                    manifest.part_sha256
                ),
            ));
        }
        Ok((shard, manifest))
    }

    /// Whether `self` (of `part`) belongs to the run of `first` (of
    /// `first_part`): an error naming `part` and the first difference.
    pub fn check_same_run(
        &self,
        part: &Path,
        first: &ShardManifest,
        first_part: &Path,
    ) -> Result<()> {
        let differs = |what: String| {
            Err(Error::input(
                part,
                format!(
                    "{what}: the parts are not of one sharded run (compared with {})",
                    first_part.display()
                ),
            ))
        };
        let (n, first_n) = (shard_count(&self.shard), shard_count(&first.shard));
        if n != first_n {
            return differs(format!(
                "the shard count (N) differs: {n}, {first_n} in the other"
            ));
        }
        if self.format != first.format {
            return differs(format!(
                "the output format differs: {}, {} in the other",
                self.format, first.format
            ));
        }
        let keys: std::collections::BTreeSet<&String> =
            self.settings.keys().chain(first.settings.keys()).collect();
        for key in keys {
            let (a, b) = (self.settings.get(key), first.settings.get(key));
            if a != b {
                let show = |v: Option<&String>| v.map_or("(none)".into(), |v| v.clone());
                return differs(format!(
                    "scored with another {key}: {}, the other with {}",
                    show(a),
                    show(b)
                ));
            }
        }
        if self.inputs.len() != first.inputs.len() {
            return differs(format!(
                "the inputs differ: {} input(s), {} in the other",
                self.inputs.len(),
                first.inputs.len()
            ));
        }
        for (k, (a, b)) in self.inputs.iter().zip(&first.inputs).enumerate() {
            if a.path != b.path {
                return differs(format!(
                    "the inputs differ: input {} is {}, {} in the other",
                    k + 1,
                    a.path,
                    b.path
                ));
            }
            if a.bytes != b.bytes {
                return differs(format!(
                    "the inputs differ: {} had {} bytes when this part was scored, {} when the other was (it changed between the shards' runs)",
                    a.path, a.bytes, b.bytes
                ));
            }
            if a.sampled_sha256 != b.sampled_sha256 {
                return differs(format!(
                    "the inputs differ: {} changed between the shards' runs (the SHA-256 of its sampled bytes differ)",
                    a.path
                ));
            }
        }
        Ok(())
    }
}

fn shard_count(shard: &str) -> &str {
    shard.split_once('/').map_or(shard, |(_, n)| n)
}

/// The manifest beside `part`: `PART.shard.json`.
pub fn manifest_path(part: &Path) -> PathBuf {
    let mut name = part.as_os_str().to_owned();
    name.push(".shard.json");
    PathBuf::from(name)
}

pub(super) fn format_name(format: OutputFormat) -> &'static str {
    match format {
        OutputFormat::Csv => "csv",
        OutputFormat::Jsonl => "jsonl",
        OutputFormat::Npy => "npy",
    }
}

/// The N−1 cuts between N shards of `sizes` laid end to end.
fn cut_points(n: u32, sizes: &[u64]) -> Vec<u64> {
    let total: u64 = sizes.iter().sum();
    (2..=n)
        .map(|k| Shard::new(k, n).expect("1 ≤ k ≤ n").byte_range(total).start)
        .collect()
}

/// SHA-256 of a file's bytes, hex.
pub fn file_sha256(path: &Path) -> Result<String> {
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut hasher = Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buffer).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
    }
    Ok(hex(&hasher.finalize()))
}

/// [`ManifestInput::sampled_sha256`] of `path` (`size` bytes, cut at
/// `cuts`). An input that cannot be read gets a description of why instead
/// (the shard owning its start reports it as failed).
fn sampled_sha256(path: &Path, size: u64, cuts: &[u64]) -> String {
    let mut hasher = Sha256::new();
    let result = if path.is_dir() {
        sample_folder(path, &mut hasher)
    } else {
        sample_file(path, size, cuts, &mut hasher)
    };
    match result {
        Ok(()) => hex(&hasher.finalize()),
        Err(e) => format!("unreadable ({:?})", e.kind()),
    }
}

fn sample_folder(path: &Path, hasher: &mut Sha256) -> std::io::Result<()> {
    let mut files: Vec<(std::ffi::OsString, u64)> = std::fs::read_dir(path)?
        .filter_map(|e| {
            let e = e.ok()?;
            let meta = e.metadata().ok()?;
            meta.is_file().then(|| (e.file_name(), meta.len()))
        })
        .collect();
    files.sort();
    for (name, size) in files {
        hasher.update(name.as_encoded_bytes());
        hasher.update([0]);
        sample_file(&path.join(&name), size, &[], hasher)?;
    }
    Ok(())
}

fn sample_file(path: &Path, size: u64, cuts: &[u64], hasher: &mut Sha256) -> std::io::Result<()> {
    hasher.update(size.to_le_bytes());
    let mut ranges: Vec<(u64, u64)> = if size <= WHOLE_HASH_BYTES {
        vec![(0, size)]
    } else {
        let step = cuts.len().div_ceil(MAX_SAMPLED_CUTS).max(1);
        let mut r = vec![(0, SAMPLE_BYTES), (size - SAMPLE_BYTES, size)];
        r.extend(
            cuts.iter()
                .step_by(step)
                .map(|&c| (c.saturating_sub(SAMPLE_BYTES), (c + SAMPLE_BYTES).min(size))),
        );
        r
    };
    ranges.sort_unstable();
    let mut file = std::fs::File::open(path)?;
    let mut buffer = Vec::new();
    let mut done_to = 0u64;
    for (start, end) in ranges {
        let start = start.max(done_to);
        if start >= end {
            continue;
        }
        file.seek(SeekFrom::Start(start))?;
        buffer.resize((end - start) as usize, 0);
        file.read_exact(&mut buffer)?;
        hasher.update(start.to_le_bytes());
        hasher.update(&buffer);
        done_to = end;
    }
    Ok(())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
