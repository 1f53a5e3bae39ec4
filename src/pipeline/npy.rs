//! NPY framing that must never trust a header: the header length is checked
//! against the file size before anything is allocated, and every size derived
//! from a shape uses checked arithmetic. Also a writer that streams rows of
//! unknown count, patching the count into the header at the end.

use std::fs::File;
use std::io::{self, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The largest NPY header accepted. numpy writes a few hundred bytes and
/// itself refuses headers over 10 000 bytes unless told otherwise.
pub const MAX_HEADER_BYTES: u64 = 1 << 16;

const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Where the header text and the data of an NPY file of `file_len` bytes start: magic (6) +
/// version (2) + header length (2 bytes in v1, 4 in v2/v3) + header. Refuses
/// a header that is longer than the file or than [`MAX_HEADER_BYTES`].
pub(crate) fn header_span(path: &Path, file: &mut File, file_len: u64) -> Result<HeaderSpan> {
    let mut head = [0u8; 12];
    let n = read_up_to(file, &mut head).map_err(|e| Error::io(path, e))?;
    if n < 10 || &head[..6] != MAGIC {
        return Err(Error::input(path, "not an NPY file (no \\x93NUMPY magic)"));
    }
    let (prefix, header_len) = match head[6] {
        1 => (10u64, u16::from_le_bytes([head[8], head[9]]) as u64),
        2 | 3 if n == 12 => (
            12,
            u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as u64,
        ),
        2 | 3 => {
            return Err(Error::input(
                path,
                format!("truncated NPY header: {file_len} bytes"),
            ))
        }
        v => return Err(Error::input(path, format!("unsupported NPY version {v}"))),
    };
    if header_len > MAX_HEADER_BYTES {
        return Err(Error::input(
            path,
            format!("NPY header of {header_len} bytes declared; at most {MAX_HEADER_BYTES} are accepted"),
        ));
    }
    let data_offset = prefix + header_len;
    if data_offset > file_len {
        return Err(Error::input(
            path,
            format!(
                "truncated NPY header: it declares {header_len} bytes of header but the file has {file_len} bytes in all"
            ),
        ));
    }
    Ok(HeaderSpan {
        text_offset: prefix,
        data_offset,
    })
}

/// Where an NPY file's header text starts and its data starts.
#[derive(Clone, Copy, Debug)]
pub(crate) struct HeaderSpan {
    text_offset: u64,
    data_offset: u64,
}

fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// Element types rlcnn reads: float32 and float64, either byte order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FloatType {
    /// float32.
    F32 {
        /// Whether the bytes are big-endian (`>f4`).
        big_endian: bool,
    },
    /// float64.
    F64 {
        /// Whether the bytes are big-endian (`>f8`).
        big_endian: bool,
    },
}

impl FloatType {
    fn parse(descr: &str) -> Option<Self> {
        Some(match descr {
            "<f4" | "=f4" | "f4" => FloatType::F32 { big_endian: false },
            ">f4" => FloatType::F32 { big_endian: true },
            "<f8" | "=f8" | "f8" => FloatType::F64 { big_endian: false },
            ">f8" => FloatType::F64 { big_endian: true },
            _ => return None,
        })
    }

    /// Bytes per value.
    pub fn item_bytes(self) -> u64 {
        match self {
            FloatType::F32 { .. } => 4,
            FloatType::F64 { .. } => 8,
        }
    }
}

/// What an NPY header says, parsed by rlcnn itself so that no size is
/// computed from it before it has been checked.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NpyHeader {
    /// The dtype descriptor (`<f4`).
    pub descr: String,
    /// Whether the data is column-major.
    pub fortran_order: bool,
    /// The array's shape.
    pub shape: Vec<u64>,
}

/// Parses the Python literal dict of an NPY header, e.g.
/// `{'descr': '<f4', 'fortran_order': False, 'shape': (3, 400, 6), }`.
///
/// ```
/// let h = rlcnn::pipeline::npy::parse_header("{'descr': '<f8', 'fortran_order': False, 'shape': (7,), }").unwrap();
/// assert_eq!(h.shape, vec![7]);
/// assert!(rlcnn::pipeline::npy::parse_header("{'descr': '<f8'}").is_err());
/// ```
pub fn parse_header(text: &str) -> std::result::Result<NpyHeader, String> {
    let mut p = Literal {
        s: text.trim_end_matches(['\n', ' ', '\0']).as_bytes(),
        at: 0,
    };
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    p.expect(b'{')?;
    loop {
        p.skip_space();
        if p.eat(b'}') {
            break;
        }
        let key = p.string()?;
        p.skip_space();
        p.expect(b':')?;
        p.skip_space();
        match key.as_str() {
            "descr" => descr = Some(p.string()?),
            "fortran_order" => fortran = Some(p.boolean()?),
            "shape" => shape = Some(p.tuple()?),
            other => return Err(format!("unexpected key {other:?} in the NPY header")),
        }
        p.skip_space();
        if !p.eat(b',') {
            p.skip_space();
            p.expect(b'}')?;
            break;
        }
    }
    p.skip_space();
    if p.at != p.s.len() {
        return Err("text after the NPY header's dict".into());
    }
    Ok(NpyHeader {
        descr: descr.ok_or("the NPY header has no 'descr'")?,
        fortran_order: fortran.ok_or("the NPY header has no 'fortran_order'")?,
        shape: shape.ok_or("the NPY header has no 'shape'")?,
    })
}

/// A cursor over the header's Python literal.
struct Literal<'a> {
    s: &'a [u8],
    at: usize,
}

impl Literal<'_> {
    fn peek(&self) -> Option<u8> {
        self.s.get(self.at).copied()
    }
    fn skip_space(&mut self) {
        while matches!(self.peek(), Some(b' ' | b'\t' | b'\n' | b'\r')) {
            self.at += 1;
        }
    }
    fn eat(&mut self, c: u8) -> bool {
        if self.peek() == Some(c) {
            self.at += 1;
            true
        } else {
            false
        }
    }
    fn expect(&mut self, c: u8) -> std::result::Result<(), String> {
        if self.eat(c) {
            Ok(())
        } else {
            Err(format!(
                "malformed NPY header: expected {:?} at byte {}",
                c as char, self.at
            ))
        }
    }
    fn string(&mut self) -> std::result::Result<String, String> {
        let quote = match self.peek() {
            Some(q @ (b'\'' | b'"')) => q,
            _ => {
                return Err(format!(
                    "malformed NPY header: expected a string at byte {}",
                    self.at
                ))
            }
        };
        self.at += 1;
        let start = self.at;
        while let Some(c) = self.peek() {
            if c == quote {
                let text = std::str::from_utf8(&self.s[start..self.at])
                    .map_err(|_| "malformed NPY header: a string is not UTF-8".to_string())?;
                self.at += 1;
                return Ok(text.to_string());
            }
            if c == b'\\' {
                return Err("malformed NPY header: escapes in strings are not supported".into());
            }
            self.at += 1;
        }
        Err("malformed NPY header: unterminated string".into())
    }
    fn boolean(&mut self) -> std::result::Result<bool, String> {
        for (word, value) in [(&b"True"[..], true), (&b"False"[..], false)] {
            if self.s[self.at..].starts_with(word) {
                self.at += word.len();
                return Ok(value);
            }
        }
        Err(format!(
            "malformed NPY header: expected True or False at byte {}",
            self.at
        ))
    }
    fn tuple(&mut self) -> std::result::Result<Vec<u64>, String> {
        self.expect(b'(')?;
        let mut dims = Vec::new();
        loop {
            self.skip_space();
            if self.eat(b')') {
                return Ok(dims);
            }
            let start = self.at;
            while matches!(self.peek(), Some(b'0'..=b'9')) {
                self.at += 1;
            }
            let digits = std::str::from_utf8(&self.s[start..self.at]).expect("ASCII digits");
            let dim = digits.parse::<u64>().map_err(|_| {
                if digits.is_empty() {
                    format!("malformed NPY header: expected a dimension at byte {start}")
                } else {
                    format!("NPY shape dimension {digits} does not fit in 64 bits")
                }
            })?;
            self.eat(b'L'); // Python 2's long suffix
            dims.push(dim);
            if dims.len() > 32 {
                return Err("NPY shape has more than 32 dimensions".into());
            }
            self.skip_space();
            if !self.eat(b',') {
                self.skip_space();
                self.expect(b')')?;
                return Ok(dims);
            }
        }
    }
}

/// An open NPY file of floats whose header, dtype, order and size have been
/// checked; its values are read in order, converted to f32.
pub struct NpyArray {
    /// The file.
    pub path: PathBuf,
    /// Its shape.
    pub shape: Vec<u64>,
    /// Its value type.
    pub dtype: FloatType,
    reader: BufReader<File>,
    /// Values not read yet.
    remaining: u64,
    bytes: Vec<u8>,
    /// Where the values start in the file.
    data_offset: u64,
    values: u64,
}

impl NpyArray {
    /// Opens `path`, checking in this order, before anything proportional to
    /// the header is allocated: a regular file, the magic, the header length
    /// against the file size, the header, the shape (`accept_shape` returns
    /// what was expected when it refuses one), C order, a float dtype, and the
    /// data size against the file size (`what` names the first dimension's
    /// items in that message, e.g. "windows").
    pub fn open(
        path: &Path,
        what: &str,
        accept_shape: impl FnOnce(&[u64]) -> std::result::Result<(), String>,
    ) -> Result<Self> {
        let Opened {
            file,
            file_len,
            data_offset: offset,
            header,
        } = open_header(path)?;
        let shape = header.shape.clone();
        accept_shape(&shape)
            .map_err(|want| Error::input(path, format!("array has shape {shape:?}, {want}")))?;
        if header.fortran_order {
            return Err(Error::input(
                path,
                "array is in Fortran order; save it C-contiguous (np.ascontiguousarray)",
            ));
        }
        let dtype = FloatType::parse(&header.descr).ok_or_else(|| {
            Error::input(
                path,
                format!(
                    "array has dtype {}, expected float32 or float64",
                    header.descr
                ),
            )
        })?;
        let item_bytes = dtype.item_bytes();
        let items = shape.first().copied().unwrap_or(1);
        let per_item: Option<u64> = shape
            .iter()
            .skip(1)
            .try_fold(1u64, |a, &d| a.checked_mul(d));
        // Checked: a shape whose byte count overflows must not wrap into a size
        // that happens to match the file.
        let expected = data_bytes(&shape, item_bytes).and_then(|d| d.checked_add(offset));
        let Some(expected) = expected else {
            return Err(Error::input(
                path,
                format!(
                    "the header declares {items} {what} of shape {:?}, more bytes than any file holds (the file has {file_len} bytes)",
                    &shape[1.min(shape.len())..]
                ),
            ));
        };
        if file_len < expected {
            let item = per_item.unwrap_or(1).saturating_mul(item_bytes).max(1);
            let whole = (file_len - offset) / item;
            return Err(Error::input(
                path,
                format!(
                    "truncated: the header declares {items} {what} ({expected} bytes) but the file has {file_len} bytes ({whole} whole {what})"
                ),
            ));
        }
        if file_len > expected {
            return Err(Error::input(
                path,
                format!(
                    "{} bytes after the {items} {what} the header declares",
                    file_len - expected
                ),
            ));
        }
        Ok(NpyArray {
            path: path.to_path_buf(),
            remaining: (expected - offset) / item_bytes,
            shape,
            dtype,
            reader: BufReader::new(file),
            bytes: Vec::new(),
            data_offset: offset,
            values: (expected - offset) / item_bytes,
        })
    }

    /// Where the values start in the file, bytes.
    pub fn data_offset(&self) -> u64 {
        self.data_offset
    }

    /// Goes on reading from value `value` (0-based over the whole array).
    pub fn seek_value(&mut self, value: u64) -> Result<()> {
        if value > self.values {
            return Err(Error::input(
                &self.path,
                format!("value {value} is past the array's {}", self.values),
            ));
        }
        let byte = self.data_offset + value * self.dtype.item_bytes();
        self.reader
            .seek(SeekFrom::Start(byte))
            .map_err(|e| Error::io(&self.path, e))?;
        self.remaining = self.values - value;
        Ok(())
    }

    /// Values not read yet.
    pub fn remaining(&self) -> u64 {
        self.remaining
    }

    /// Appends the next `n` values to `out` as f32 (f64 values beyond f32's
    /// range become ±Inf, which the window checks then name).
    pub fn read_values(&mut self, n: usize, out: &mut Vec<f32>) -> Result<()> {
        if n as u64 > self.remaining {
            return Err(Error::input(
                &self.path,
                format!("asked for {n} values, {} remain", self.remaining),
            ));
        }
        let item = self.dtype.item_bytes() as usize;
        self.bytes.resize(n * item, 0);
        self.reader.read_exact(&mut self.bytes).map_err(|e| {
            if e.kind() == io::ErrorKind::UnexpectedEof {
                Error::input(&self.path, "ended before the values its header declares (was it truncated while being read?)")
            } else {
                Error::io(&self.path, e)
            }
        })?;
        out.reserve(n);
        match self.dtype {
            FloatType::F32 { big_endian } => out.extend(self.bytes.chunks_exact(4).map(|b| {
                let b = [b[0], b[1], b[2], b[3]];
                if big_endian {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            })),
            FloatType::F64 { big_endian } => out.extend(self.bytes.chunks_exact(8).map(|b| {
                let b = [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]];
                (if big_endian {
                    f64::from_be_bytes(b)
                } else {
                    f64::from_le_bytes(b)
                }) as f32
            })),
        }
        self.remaining -= n as u64;
        Ok(())
    }
}

/// Reads and parses the header text, which [`header_span`] has bounded.
fn read_header(path: &Path, file: &mut File, span: HeaderSpan) -> Result<NpyHeader> {
    file.seek(SeekFrom::Start(span.text_offset))
        .map_err(|e| Error::io(path, e))?;
    let mut text = vec![0u8; (span.data_offset - span.text_offset) as usize];
    file.read_exact(&mut text).map_err(|e| Error::io(path, e))?;
    let text = std::str::from_utf8(&text)
        .map_err(|_| Error::input(path, "unreadable NPY header: not UTF-8 text"))?;
    parse_header(text).map_err(|e| Error::input(path, format!("unreadable NPY header: {e}")))
}

/// A file whose NPY header has been read and parsed, positioned at its data.
struct Opened {
    file: File,
    file_len: u64,
    data_offset: u64,
    header: NpyHeader,
}

/// Opens `path` and reads its header: a regular file, the magic, the header
/// length against the file size, then the header text.
fn open_header(path: &Path) -> Result<Opened> {
    let file_len = crate::core::files::require_regular_file(path)?;
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    let span = header_span(path, &mut file, file_len)?;
    let header = read_header(path, &mut file, span)?;
    Ok(Opened {
        file,
        file_len,
        data_offset: span.data_offset,
        header,
    })
}

/// The header of an NPY file (after checking it is NPY and its header fits the file).
pub fn read_npy_header(path: &Path) -> Result<NpyHeader> {
    Ok(open_header(path)?.header)
}

/// The number of bytes `shape` of `item_bytes`-byte items takes, or `None`
/// when it overflows 64 bits (a header no real file can match).
pub fn data_bytes(shape: &[u64], item_bytes: u64) -> Option<u64> {
    shape
        .iter()
        .try_fold(item_bytes, |acc, &d| acc.checked_mul(d))
}

/// Streams float32 rows of a fixed tail shape into an NPY file whose first
/// dimension (the row count) is only known at the end: the header is written
/// with room for any count, and [`NpyStreamWriter::finish`] rewrites it.
///
/// ```
/// use std::io::Cursor;
/// use rlcnn::pipeline::npy::NpyStreamWriter;
/// let mut w = NpyStreamWriter::new(Cursor::new(Vec::new()), &[3]).unwrap();
/// w.write_row(&[1.0, 2.0, 3.0]).unwrap();
/// let bytes = w.finish().unwrap().into_inner();
/// let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
/// assert_eq!(npy.shape(), &[1, 3]);
/// ```
pub struct NpyStreamWriter<W: Write + Seek> {
    out: W,
    tail: Vec<u64>,
    values_per_row: usize,
    rows: u64,
    header_bytes: usize,
}

impl<W: Write + Seek> NpyStreamWriter<W> {
    /// Writes the provisional header; rows have shape `tail`.
    pub fn new(mut out: W, tail: &[u64]) -> io::Result<Self> {
        let values_per_row = tail.iter().product::<u64>() as usize;
        // The widest count a header may need to hold, so the final header fits
        // exactly in the space reserved now.
        let header = header(u64::MAX, tail, None);
        out.write_all(&header)?;
        Ok(NpyStreamWriter {
            out,
            tail: tail.to_vec(),
            values_per_row,
            rows: 0,
            header_bytes: header.len(),
        })
    }

    /// Appends one row of exactly `tail`'s product values.
    pub fn write_row(&mut self, values: &[f32]) -> io::Result<()> {
        if values.len() != self.values_per_row {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "an NPY row of {} values, expected {}",
                    values.len(),
                    self.values_per_row
                ),
            ));
        }
        write_f32(&mut self.out, values)?;
        self.rows += 1;
        Ok(())
    }

    /// Rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Rewrites the header with the row count and returns the sink,
    /// positioned at its end.
    pub fn finish(mut self) -> io::Result<W> {
        let header = header(self.rows, &self.tail, Some(self.header_bytes));
        self.out.seek(SeekFrom::Start(0))?;
        self.out.write_all(&header)?;
        self.out.seek(SeekFrom::End(0))?;
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Writes a whole float32 array `[rows, tail...]` whose row count is known,
/// row by row (each `rows` item holds the tail's product values), to a sink
/// that need not seek.
pub fn write_f32_array<'a>(
    out: &mut impl Write,
    tail: &[u64],
    count: u64,
    rows: impl IntoIterator<Item = &'a [f32]>,
) -> io::Result<()> {
    out.write_all(&header(count, tail, None))?;
    for row in rows {
        write_f32(out, row)?;
    }
    Ok(())
}

/// Little-endian float32 values.
fn write_f32(out: &mut impl Write, values: &[f32]) -> io::Result<()> {
    let mut bytes = Vec::with_capacity(values.len() * 4);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    out.write_all(&bytes)
}

/// An NPY v1 header for float32 `[rows, tail...]`, padded with spaces to
/// `total` bytes (or to a multiple of 64 when `None`), ending in a newline.
fn header(rows: u64, tail: &[u64], total: Option<usize>) -> Vec<u8> {
    let mut dims: Vec<String> = vec![rows.to_string()];
    dims.extend(tail.iter().map(u64::to_string));
    let shape = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
    let unpadded = 10 + dict.len() + 1;
    let total = total.unwrap_or_else(|| unpadded.div_ceil(64) * 64);
    let mut text = dict.into_bytes();
    text.resize(total - 10 - 1, b' ');
    text.push(b'\n');
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(text.len() as u16).to_le_bytes());
    out.extend_from_slice(&text);
    out
}
