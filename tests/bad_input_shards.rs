//! Bad input to sharded runs (`score --shard K/N`) and `rlcnn merge`:
//! every collision is scored by exactly one part wherever the cuts fall,
//! whatever the rows' widths, and `merge` refuses parts that are not the
//! whole parts of one run (other weights, other options, cut off, edited
//! manifests, changed inputs, overlapping rows) with a message naming the
//! part and the difference.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::bad_input::gru_weights;
use common::cli::{init_weights, rlcnn, s, stderr};
use rlcnn::pipeline::merge::{manifest_path, ShardManifest};
use rlcnn::pipeline::output::OutputFormat;
use rlcnn::pipeline::shard::Shard;

// Cases 1 and 2 (cuts at every row, N parts cut anywhere).
#[path = "bad_input_shards/cuts.rs"]
mod cuts;

/// The shipped sample trials laid end to end in files of `trials` trials
/// each (time running on), in a folder of their own.
fn shipped_trial_files(dir: &Path, trials: &[usize]) -> PathBuf {
    let data = dir.join("trials");
    std::fs::create_dir(&data).unwrap();
    let samples: Vec<String> = common::shipped_sample_recordings()
        .iter()
        .map(|p| std::fs::read_to_string(p).unwrap())
        .collect();
    let mut next = 0usize;
    for (f, &count) in trials.iter().enumerate() {
        let mut text = String::from("t,ax,ay,az,gx,gy,gz\n");
        for trial in 0..count {
            let rows = samples[next % samples.len()].lines().skip(1);
            next += 1;
            for row in rows {
                let (t, rest) = row.split_once(',').unwrap();
                let t: f64 = t.parse::<f64>().unwrap() + 0.8 * trial as f64;
                text += &format!("{t:.6},{rest}\n");
            }
        }
        std::fs::write(
            data.join(format!("{}-{count}.csv", (b'a' + f as u8) as char)),
            text,
        )
        .unwrap();
    }
    data
}

fn score(weights: &Path, input: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["score", "--weights", s(weights), "--input", s(input)];
    args.extend(["--backend", "cpu", "--output", s(out), "-q"]);
    args.extend_from_slice(extra);
    rlcnn(&args)
}

fn score_ok(weights: &Path, input: &Path, out: &Path, extra: &[&str]) {
    let o = score(weights, input, out, extra);
    assert!(
        matches!(o.status.code(), Some(0 | 3)),
        "{extra:?}: {}",
        stderr(&o)
    );
}

fn merge(parts: &[&Path], out: &Path) -> Output {
    let mut args = vec!["merge", "--output", s(out), "-q"];
    args.extend(parts.iter().map(|p| s(p)));
    rlcnn(&args)
}

/// Parts `K/n` of `input` in `dir`, as `name-K.FORMAT`.
fn parts(
    weights: &Path,
    input: &Path,
    dir: &Path,
    name: &str,
    n: u32,
    extra: &[&str],
) -> Vec<PathBuf> {
    let format = extra
        .windows(2)
        .find(|w| w[0] == "--format")
        .map_or("csv", |w| w[1]);
    (1..=n)
        .map(|k| {
            let part = dir.join(format!("{name}-{k}.{format}"));
            let shard = format!("{k}/{n}");
            let mut args = vec!["--shard", shard.as_str()];
            args.extend_from_slice(extra);
            score_ok(weights, input, &part, &args);
            part
        })
        .collect()
}

fn refs(parts: &[PathBuf]) -> Vec<&Path> {
    parts.iter().map(PathBuf::as_path).collect()
}

/// Merge refuses (exit 1, no output) with a message holding every one of `words`.
fn assert_refused(o: &Output, out: &Path, words: &[&str]) {
    assert_eq!(o.status.code(), Some(1), "{}", stderr(o));
    for w in words {
        assert!(stderr(o).contains(w), "{w:?} in: {}", stderr(o));
    }
    assert!(!out.exists(), "no merged file from refused parts");
}

// 3. Case: the shipped trials in files of 1, 2, 5 and 8 trials, scored as 4
//    shards with the shipped weights and merged: one run's rows, byte for
//    byte (no collision twice near the cut inside the third file).
#[test]
fn shipped_trials_in_four_shards_merge_to_one_runs_rows() {
    let dir = tempfile::tempdir().unwrap();
    let data = shipped_trial_files(dir.path(), &[1, 2, 5, 8]);
    let weights = Path::new("weights/rlcnn-case1.f16.safetensors");
    let single = dir.path().join("single.csv");
    score_ok(weights, &data, &single, &[]);
    let parts = parts(weights, &data, dir.path(), "part", 4, &[]);
    let merged = dir.path().join("merged.csv");
    let o = merge(&refs(&parts), &merged);
    assert!(o.status.success(), "{}", stderr(&o));
    let (merged, single) = (
        std::fs::read_to_string(&merged).unwrap(),
        std::fs::read_to_string(&single).unwrap(),
    );
    assert!(
        single.lines().count() > 8,
        "one run finds the trials' collisions"
    );
    assert_eq!(merged, single, "merged parts differ from one run");
}

/// Three recordings of uneven length, onsets across the cuts of 2 and 3 shards.
fn data_set(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    std::fs::create_dir_all(&data).unwrap();
    for (i, samples) in [(0usize, 6_000usize), (1, 9_000), (2, 3_000)] {
        let onsets: Vec<usize> = (0..samples / 1200).map(|k| 600 + k * 1100).collect();
        common::bad_input::write_recording(
            &data.join(format!("rec-{i}.csv")),
            samples,
            &onsets,
            i as u64,
        );
    }
    data
}

// 4. Case: parts of other weights, other detector or reading options, or
//    another precision are refused, naming the part and the setting.
#[test]
fn merge_refuses_parts_scored_with_other_weights_or_options() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let other_weights = init_weights(dir.path());
    let data = data_set(dir.path());
    let base = parts(&weights, &data, dir.path(), "base", 2, &[]);
    let out = dir.path().join("merged.csv");
    let cases: [(&Path, &[&str], &str); 5] = [
        (&other_weights, &[], "weights_sha256"),
        (&weights, &["--threshold-k", "3"], "detector"),
        (&weights, &["--max-gap-periods", "3"], "recording"),
        (&weights, &["--accel-full-scale", "12"], "full_scale"),
        (&weights, &["--precision", "f16"], "precision"),
    ];
    for (i, (w, extra, setting)) in cases.into_iter().enumerate() {
        let other = dir.path().join(format!("other-{i}.csv"));
        let mut args = vec!["--shard", "2/2"];
        args.extend_from_slice(extra);
        score_ok(w, &data, &other, &args);
        let o = merge(&[&base[0], &other], &out);
        assert_refused(&o, &out, &[s(&other), setting, "not of one sharded run"]);
    }
    let o = merge(&refs(&base), &out);
    assert!(o.status.success(), "{}", stderr(&o));
}

// 5. Case: a part cut off at a row boundary (or with a row dropped), in
//    each format, is refused: its bytes are not the ones `score` wrote.
#[test]
fn merge_refuses_a_cut_off_part() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    let out = dir.path().join("merged");
    for format in ["csv", "jsonl", "npy"] {
        let p = parts(
            &weights,
            &data,
            dir.path(),
            format,
            2,
            &["--format", format],
        );
        let bytes = std::fs::read(&p[1]).unwrap();
        let cut = match format {
            // Its last row dropped, at the newline before it.
            "npy" => bytes.len() - 24,
            _ => {
                bytes[..bytes.len() - 1]
                    .iter()
                    .rposition(|&b| b == b'\n')
                    .unwrap()
                    + 1
            }
        };
        std::fs::write(&p[1], &bytes[..cut]).unwrap();
        let o = merge(&refs(&p), &out);
        assert_refused(&o, &out, &[s(&p[1]), "not the ones `score` wrote"]);
    }
}

// 6. Case: manifests edited from N = 3 to N = 2, a part dropped: refused.
#[test]
fn merge_refuses_manifests_edited_to_another_shard_count() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    let p = parts(&weights, &data, dir.path(), "p", 3, &[]);
    for (part, shard) in [(&p[0], "1/2"), (&p[1], "2/2")] {
        let m = manifest_path(part);
        let text = std::fs::read_to_string(&m).unwrap();
        let from = format!("\"{}/3\"", &shard[..1]);
        assert!(text.contains(&from), "{text}");
        std::fs::write(&m, text.replace(&from, &format!("\"{shard}\""))).unwrap();
    }
    let out = dir.path().join("merged.csv");
    let o = merge(&[&p[0], &p[1]], &out);
    assert_refused(
        &o,
        &out,
        &["p-1.csv.shard.json", "changed since `score` wrote it"],
    );
}

/// Parts written by hand with sealed manifests: `rows` of a real output,
/// as shard k of `n`, over `inputs`.
fn handmade_part(
    dir: &Path,
    name: &str,
    text: &str,
    k: u32,
    n: u32,
    inputs: &[PathBuf],
    format: OutputFormat,
) -> PathBuf {
    let part = dir.join(name);
    std::fs::write(&part, text).unwrap();
    let sizes: Vec<u64> = inputs
        .iter()
        .map(|p| std::fs::metadata(p).unwrap().len())
        .collect();
    let mut manifest = ShardManifest::new(
        Shard::new(k, n).unwrap(),
        format,
        inputs,
        &sizes,
        Default::default(),
        "test".into(),
    );
    let rows = text.lines().count() - usize::from(format == OutputFormat::Csv);
    manifest.seal(&part, rows as u64, Vec::new()).unwrap();
    std::fs::write(manifest_path(&part), manifest.to_json()).unwrap();
    part
}

// 7. Case: two parts holding a row for the same collision (same source and
//    onset) are refused, in CSV and JSON Lines, naming both places.
#[test]
fn merge_refuses_two_rows_for_one_collision() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    let inputs: Vec<PathBuf> = (0..3).map(|i| data.join(format!("rec-{i}.csv"))).collect();
    for (format, kind) in [("csv", OutputFormat::Csv), ("jsonl", OutputFormat::Jsonl)] {
        let single = dir.path().join(format!("single.{format}"));
        score_ok(&weights, &data, &single, &["--format", format]);
        let text = std::fs::read_to_string(&single).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let (header, body) = if format == "csv" {
            (lines[0], &lines[1..])
        } else {
            ("", &lines[..])
        };
        let join = |rows: &[&str]| {
            let mut t = if header.is_empty() {
                String::new()
            } else {
                format!("{header}\n")
            };
            rows.iter().for_each(|r| t += &format!("{r}\n"));
            t
        };
        assert!(body.len() >= 4);
        // Part 2 repeats part 1's last row.
        let half = body.len() / 2;
        let a = handmade_part(
            dir.path(),
            &format!("a.{format}"),
            &join(&body[..half]),
            1,
            2,
            &inputs,
            kind,
        );
        let b = handmade_part(
            dir.path(),
            &format!("b.{format}"),
            &join(&body[half - 1..]),
            2,
            2,
            &inputs,
            kind,
        );
        let out = dir.path().join(format!("merged.{format}"));
        let o = merge(&[&a, &b], &out);
        assert_refused(
            &o,
            &out,
            &[s(&b), "a second row for", "the parts overlap", s(&a)],
        );
    }
}

// 8. `--shard` outside 1 ≤ K ≤ N, or not K/N: a usage error (exit 2)
//    before any work, no output.
#[test]
fn bad_shard_values_are_usage_errors() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    let out = dir.path().join("part.csv");
    for bad in ["5/4", "0/3", "1/0", "3", "a/b", "-1/2", "1/2/3", ""] {
        let o = score(&weights, &data, &out, &[&format!("--shard={bad}")]);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", stderr(&o));
        assert!(stderr(&o).contains("--shard"), "{bad:?}: {}", stderr(&o));
        assert!(!out.exists() && !manifest_path(&out).exists(), "{bad:?}");
    }
}

// 9. `--shard 1/1`: the whole run as one part; merged, one run's bytes.
// 10. More shards than bytes (N above the inputs' size): most parts own
//     nothing and are header-only; the merge is one run's output.
#[test]
fn one_shard_and_more_shards_than_bytes_merge_to_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    let single = dir.path().join("single.csv");
    score_ok(&weights, &data, &single, &[]);
    let merged = dir.path().join("merged.csv");
    let one = parts(&weights, &data, dir.path(), "one", 1, &[]);
    assert!(merge(&refs(&one), &merged).status.success());
    assert_eq!(
        std::fs::read(&merged).unwrap(),
        std::fs::read(&single).unwrap()
    );
    // A recording of three rows: no collision, 3 rows' worth of bytes.
    let tiny = dir.path().join("tiny");
    std::fs::create_dir(&tiny).unwrap();
    std::fs::write(
        tiny.join("t.csv"),
        "t,ax,ay,az,gx,gy,gz\n0,0,0,9.8,0,0,0\n0.0006666666666666666,0,0,9.8,0,0,0\n",
    )
    .unwrap();
    let bytes = std::fs::metadata(tiny.join("t.csv")).unwrap().len() as u32;
    let single_tiny = dir.path().join("single-tiny.csv");
    score_ok(&weights, &tiny, &single_tiny, &[]);
    let many = parts(&weights, &tiny, dir.path(), "many", bytes + 3, &[]);
    std::fs::remove_file(&merged).unwrap();
    let o = merge(&refs(&many), &merged);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(&merged).unwrap(),
        std::fs::read(&single_tiny).unwrap()
    );
}

// 11. An empty input file among the inputs: the shard owning it reports it
//     (exit 4), and `merge` writes the other rows, names it and exits 4, as
//     one run does.
#[test]
fn an_empty_input_in_a_shard_set_is_named_by_merge_with_exit_4() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    std::fs::write(data.join("rec-1b.csv"), "").unwrap();
    let single = dir.path().join("single.csv");
    assert_eq!(score(&weights, &data, &single, &[]).status.code(), Some(4));
    let p: Vec<PathBuf> = (1..=3)
        .map(|k| {
            let part = dir.path().join(format!("e-{k}.csv"));
            let o = score(&weights, &data, &part, &["--shard", &format!("{k}/3")]);
            assert!(matches!(o.status.code(), Some(0 | 3 | 4)), "{}", stderr(&o));
            part
        })
        .collect();
    let merged = dir.path().join("merged.csv");
    let o = merge(&refs(&p), &merged);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    assert!(stderr(&o).contains("rec-1b.csv"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(&merged).unwrap(),
        std::fs::read(&single).unwrap()
    );
}

// 12. One part given twice under two paths (a symbolic link), and
// 13. --output naming a part or a part's manifest: refused before any
//     work, the parts untouched.
#[test]
fn a_part_under_two_paths_and_an_output_naming_a_part_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    let p = parts(&weights, &data, dir.path(), "p", 2, &[]);
    let link = dir.path().join("link.csv");
    std::os::unix::fs::symlink(&p[0], &link).unwrap();
    std::os::unix::fs::symlink(manifest_path(&p[0]), manifest_path(&link)).unwrap();
    let out = dir.path().join("merged.csv");
    let o = merge(&[&p[0], &link, &p[1]], &out);
    assert_refused(&o, &out, &["given twice"]);
    let before = std::fs::read(&p[1]).unwrap();
    for target in [p[1].clone(), manifest_path(&p[0])] {
        let o = merge(&refs(&p), &target);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains("--output"), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(&p[1]).unwrap(), before);
    assert!(
        merge(&refs(&p), &out).status.success(),
        "the parts still merge"
    );
}

// 14. A part without its manifest, 15. a manifest of an older rlcnn
//     (rlcnn-shard/1), 16. a part replaced by another part's bytes, and
// 17. parts of different formats: each refused, naming the part.
#[test]
fn merge_refuses_missing_old_swapped_and_mixed_format_parts() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    let p = parts(&weights, &data, dir.path(), "p", 3, &[]);
    let j = parts(&weights, &data, dir.path(), "j", 3, &["--format", "jsonl"]);
    let out = dir.path().join("merged.csv");
    let o = merge(&[&p[0], &p[1], &j[2]], &out);
    assert_refused(&o, &out, &[s(&j[2]), "output format"]);
    // Part 3's bytes in part 2's place.
    let swapped = dir.path().join("swapped.csv");
    std::fs::copy(&p[2], &swapped).unwrap();
    std::fs::copy(manifest_path(&p[1]), manifest_path(&swapped)).unwrap();
    let o = merge(&[&p[0], &swapped, &p[2]], &out);
    assert_refused(&o, &out, &[s(&swapped), "not the ones `score` wrote"]);
    let old = r#"{"kind":"rlcnn-shard/1","shard":"3/3","format":"csv","inputs":[]}"#;
    std::fs::write(manifest_path(&p[2]), old).unwrap();
    let o = merge(&refs(&p), &out);
    assert_refused(
        &o,
        &out,
        &["p-3.csv.shard.json", "older rlcnn", "score this part again"],
    );
    std::fs::remove_file(manifest_path(&p[2])).unwrap();
    let o = merge(&refs(&p), &out);
    assert_refused(&o, &out, &["p-3.csv.shard.json", "manifest beside it"]);
}

// 18. An input changed between the shards' runs: grown or shrunk, or
//     changed in place near a cut (same size): refused, naming the input;
//     only touched (its time changed, not its bytes): merged as one run.
#[test]
fn an_input_changed_between_shard_runs_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = data_set(dir.path());
    let first = |name: &str| {
        let part = dir.path().join(format!("{name}-1.csv"));
        score_ok(&weights, &data, &part, &["--shard", "1/2"]);
        part
    };
    let second = |name: &str| {
        let part = dir.path().join(format!("{name}-2.csv"));
        score_ok(&weights, &data, &part, &["--shard", "2/2"]);
        part
    };
    let out = dir.path().join("merged.csv");
    let rec = data.join("rec-1.csv");
    let original = std::fs::read(&rec).unwrap();
    // Grown by a row.
    let a = first("grown");
    let mut grown = original.clone();
    let last_t = 9_000.0 / common::RATE;
    grown.extend(format!("{last_t},0,0,9.81,0,0,0\n").bytes());
    std::fs::write(&rec, &grown).unwrap();
    let o = merge(&[&a, &second("grown")], &out);
    assert_refused(&o, &out, &["rec-1.csv", "bytes when this part was scored"]);
    // The same size, a digit changed next to the cut of 2 shards (in rec-1).
    std::fs::write(&rec, &original).unwrap();
    let a = first("edited");
    let sizes: Vec<u64> = (0..3)
        .map(|i| {
            std::fs::metadata(data.join(format!("rec-{i}.csv")))
                .unwrap()
                .len()
        })
        .collect();
    let cut = (sizes.iter().sum::<u64>().div_ceil(2) - sizes[0]) as usize;
    let mut edited = original.clone();
    // In the first axis value of the row after the cut, not in time.
    let row = cut + edited[cut..].iter().position(|&b| b == b'\n').unwrap();
    let ax = row + edited[row..].iter().position(|&b| b == b',').unwrap();
    let at = ax
        + edited[ax..]
            .iter()
            .position(|b| b"012345678".contains(b))
            .unwrap();
    edited[at] += 1;
    std::fs::write(&rec, &edited).unwrap();
    let o = merge(&[&a, &second("edited")], &out);
    assert_refused(&o, &out, &["rec-1.csv", "changed between the shards' runs"]);
    // Only its modification time changed.
    std::fs::write(&rec, &original).unwrap();
    let a = first("touched");
    std::fs::File::options()
        .write(true)
        .open(&rec)
        .unwrap()
        .set_modified(std::time::SystemTime::now() + std::time::Duration::from_secs(3600))
        .unwrap();
    let o = merge(&[&a, &second("touched")], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let single = dir.path().join("single.csv");
    score_ok(&weights, &data, &single, &[]);
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(&single).unwrap()
    );
}
