//! What rlcnn's runs write, told apart from recordings by their headers:
//! the inputs of a run skip (rather than refuse) an earlier run's outputs,
//! and `segment` writes its index with the header named here.

use std::path::Path;

use rlcnn::pipeline::recording::has_extension;

/// The header of `segment`'s index.
pub const INDEX_COLUMNS: [&str; 5] = ["window", "source", "onset_sample", "onset_time_s", "status"];

/// Whether `path` is what an rlcnn run writes: a `score` CSV or a `segment`
/// index (by their header line), or an NPY of `segment` windows
/// (`[N, 400, 6]` float32) or of `score --format npy` rows (`[N, 6]` float32
/// whose first rows hold probabilities and a region number 1–8, which no
/// recording does).
pub fn looks_like_own_output(path: &Path) -> bool {
    if has_extension(path, "csv") {
        let Ok(file) = std::fs::File::open(path) else {
            return false;
        };
        let mut first = String::new();
        let mut head = std::io::BufReader::new(std::io::Read::take(file, 4096));
        let _ = std::io::BufRead::read_line(&mut head, &mut first);
        let first = first.trim_end();
        // A score CSV of any layout: its first five columns and `reason` last.
        let score = rlcnn::pipeline::output::CSV_COLUMNS;
        return (first.starts_with(&(score[..5].join(",") + ","))
            && first.ends_with(",region,p_region,reason"))
            || first == INDEX_COLUMNS.join(",");
    }
    let Ok(header) = rlcnn::pipeline::npy::read_npy_header(path) else {
        return false;
    };
    if header.descr != "<f4" || header.fortran_order {
        return false;
    }
    match header.shape.as_slice() {
        [_, 400, 6] => true,
        [n, 6] => {
            let Ok(mut npy) = rlcnn::pipeline::npy::NpyArray::open(path, "rows", |_| Ok(())) else {
                return false;
            };
            let rows = (*n).min(1024) as usize;
            let mut values = Vec::new();
            if npy.read_values(rows * 6, &mut values).is_err() {
                return false;
            }
            values.chunks_exact(6).all(|r| {
                r.iter().all(|v| v.is_nan())
                    || (r[..5].iter().all(|p| (0.0..=1.0).contains(p))
                        && (1.0..=8.0).contains(&r[5])
                        && r[5].fract() == 0.0)
            })
        }
        _ => false,
    }
}
