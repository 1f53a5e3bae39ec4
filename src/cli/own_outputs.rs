//! What rlcnn's runs write, told apart from recordings by their headers:
//! the inputs of a run skip (rather than refuse) an earlier run's outputs,
//! and `segment` writes its index with the header named here.

use std::path::Path;

use rlcnn::pipeline::recording::has_extension;

/// The header of `segment`'s index.
pub const INDEX_COLUMNS: [&str; 5] = ["window", "source", "onset_sample", "onset_time_s", "status"];

/// Whether `path` is what an rlcnn run writes: a `score` CSV or a `segment`
/// index (by their header line), or an NPY of `segment` windows
/// (`[N, 400, 6]` float32) or of `score --format npy` rows (`[N, C]` float32
/// whose first rows hold probabilities (`p_upper` or `p_group`, then the
/// widest leaf's, NaN past a smaller group's) and a region number, which
/// no recording does; six columns for the paper's layout, and for any
/// other C − 2 is the widest group's region count).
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
        &[n, columns] if (3..=64).contains(&columns) => {
            let columns = columns as usize;
            let Ok(mut npy) = rlcnn::pipeline::npy::NpyArray::open(path, "rows", |_| Ok(())) else {
                return false;
            };
            let rows = n.min(1024) as usize;
            let mut values = Vec::new();
            if npy.read_values(rows * columns, &mut values).is_err() {
                return false;
            }
            // At most 16 groups of the widest leaf's regions.
            let most_regions = (16 * (columns - 2)) as f32;
            values.chunks_exact(columns).all(|r| {
                let (probabilities, region) = r.split_at(columns - 1);
                r.iter().all(|v| v.is_nan())
                    || ((0.0..=1.0).contains(&probabilities[0])
                        && probabilities[1..]
                            .iter()
                            .all(|p| p.is_nan() || (0.0..=1.0).contains(p))
                        && (1.0..=most_regions).contains(&region[0])
                        && region[0].fract() == 0.0)
            })
        }
        _ => false,
    }
}
