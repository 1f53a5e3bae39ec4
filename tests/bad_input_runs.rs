//! Bad input and failures end to end, cases 9–16 of the table in docs/src/bad-input.md
//! "What rlcnn does with bad input" (cases 1–8 are in `bad_input.rs`):
//! weights, a device that hangs, exit codes, how outputs are written,
//! folders and shards.

mod common;

use std::path::Path;
use std::process::Command;

use common::bad_input::*;
use common::cli::{rlcnn, s, stderr, stdout};

#[test]
fn case09_weights_that_are_not_a_regular_file_or_lie_about_their_size_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec.csv");
    write_recording(&rec, 3_000, &[1_000], 9);
    let fifo = dir.path().join("fifo");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    // A 4 GiB sparse file (no disk used) that says its header is 100 bytes.
    let sparse = dir.path().join("sparse.safetensors");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&sparse).unwrap();
        f.write_all(&100u64.to_le_bytes()).unwrap();
        f.write_all(&[b' '; 100]).unwrap();
        f.set_len(4 << 30).unwrap();
    }
    let huge_header = dir.path().join("huge-header.safetensors");
    std::fs::write(&huge_header, u64::MAX.to_le_bytes()).unwrap();
    for (weights, needle) in [
        (Path::new("/dev/zero"), "not a regular file"),
        (fifo.as_path(), "not a regular file"),
        (sparse.as_path(), "not JSON"),
        (huge_header.as_path(), "header length"),
    ] {
        let o = score_cpu(weights, &["--input", s(&rec)]);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{}", stderr(&o));
        assert!(stderr(&o).contains(s(weights)), "{}", stderr(&o));
    }
}

#[test]
fn case10_a_gpu_that_does_not_finish_in_time_ends_the_run_and_leaves_the_old_output() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = dir.path().join("w.npy");
    rlcnn::pipeline::input::write_npy_windows(&input, &common::random_windows(8, 10)).unwrap();
    let out = dir.path().join("scores.csv");
    std::fs::write(&out, "an earlier run's scores\n").unwrap();
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--backend",
        "gpu",
        "--gpu-timeout-s",
        "0.000001",
        "--output",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("did not finish"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(&out).unwrap(),
        "an earlier run's scores\n"
    );
    assert!(
        hidden_files(dir.path()).is_empty(),
        "{:?}",
        hidden_files(dir.path())
    );
}

#[test]
fn case11_exit_codes_have_one_meaning_each() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let good = dir.path().join("good.npy");
    rlcnn::pipeline::input::write_npy_windows(&good, &common::random_windows(3, 11)).unwrap();
    let mut windows = common::random_windows(3, 12);
    windows[1].values_mut()[5] = f32::NAN;
    let rejected = dir.path().join("rejected.npy");
    rlcnn::pipeline::input::write_npy_windows(&rejected, &windows).unwrap();
    let broken = dir.path().join("broken.csv");
    std::fs::write(&broken, "t,ax\n0,1\n").unwrap();
    let code = |inputs: &[&Path]| {
        let mut args = vec!["--input"];
        args.extend(inputs.iter().map(|p| s(p)));
        score_cpu(&weights, &args).status.code()
    };
    assert_eq!(code(&[&good]), Some(0), "every window scored");
    assert_eq!(
        code(&[&good, &rejected]),
        Some(3),
        "windows rejected, every input read"
    );
    assert_eq!(code(&[&good, &broken]), Some(4), "an input failed");
    assert_eq!(
        code(&[&rejected, &broken]),
        Some(4),
        "an input failed and windows rejected"
    );
    assert_eq!(code(&[&broken]), Some(1), "nothing could be read");
    let o = score_cpu(&weights, &["--input", s(&good), "--no-such-option"]);
    assert_eq!(o.status.code(), Some(2), "usage");
}

#[test]
fn case12_segment_writes_its_outputs_whole_or_not_at_all() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (windows, index) = (d.join("w.npy"), d.join("index.csv"));
    std::fs::write(&windows, "old windows").unwrap();
    std::fs::write(&index, "old index").unwrap();
    let broken = d.join("broken.csv");
    std::fs::write(&broken, "t,ax\n0,1\n").unwrap();
    let o = rlcnn(&[
        "segment",
        s(&broken),
        "--output",
        s(&windows),
        "--index",
        s(&index),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("nothing was written"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&windows).unwrap(), "old windows");
    assert_eq!(std::fs::read_to_string(&index).unwrap(), "old index");
    assert!(hidden_files(d).is_empty(), "{:?}", hidden_files(d));

    let recs = d.join("recs");
    std::fs::create_dir(&recs).unwrap();
    write_recording(&recs.join("a.csv"), 6_000, &[1_000, 3_000, 5_800], 12);
    write_recording(&recs.join("b.csv"), 4_000, &[2_000], 13);
    let o = rlcnn(&[
        "segment",
        s(&recs),
        "--output",
        s(&windows),
        "--index",
        s(&index),
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "one edge collision: {}",
        stderr(&o)
    );
    let npy = npyz::NpyFile::new(std::fs::File::open(&windows).unwrap()).unwrap();
    assert_eq!(
        npy.shape(),
        &[3, 400, 6],
        "the streamed header's count was patched in"
    );
    let values: Vec<f32> = npy.into_vec().unwrap();
    assert_eq!(values.len(), 3 * 2_400);
    let index_rows = rows(&std::fs::read_to_string(&index).unwrap());
    assert_eq!(index_rows.len(), 4);
    let numbered: Vec<&str> = index_rows.iter().map(|r| r[0].as_str()).collect();
    assert_eq!(numbered, ["0", "1", "", "2"]);
    // The windows are the recordings' own samples, as `score` reads them.
    let rec =
        rlcnn::pipeline::recording::read_csv(&recs.join("b.csv"), &Default::default()).unwrap();
    let onset: usize = index_rows[3][2].parse().unwrap();
    assert_eq!(values[2 * 2_400], rec.samples[onset - 30][0]);
    assert!(hidden_files(d).is_empty(), "{:?}", hidden_files(d));
}

#[test]
fn case13_outputs_go_through_unique_temporary_files_and_a_folder_is_refused_first() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("scores.csv");
    let a = rlcnn::core::files::PendingFile::create(&target).unwrap();
    let b = rlcnn::core::files::PendingFile::create(&target).unwrap();
    assert_ne!(
        a.temp_path(),
        b.temp_path(),
        "two runs never share a temporary file"
    );
    for p in [&a, &b] {
        assert_eq!(p.temp_path().parent(), Some(dir.path()));
        assert!(p
            .temp_path()
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with(".scores.csv."));
    }
    a.write_all_and_commit(b"first\n").unwrap();
    {
        // The permissions of any new file (0666 less the umask), not a
        // temporary file's owner-only 0600.
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&target).unwrap().permissions().mode() & 0o777;
        let umask = Command::new("sh").args(["-c", "umask"]).output().unwrap();
        let umask = u32::from_str_radix(String::from_utf8_lossy(&umask.stdout).trim(), 8).unwrap();
        assert_eq!(mode, 0o666 & !umask, "mode {mode:o}, umask {umask:o}");
    }
    drop(b); // an interrupted run: its temporary file goes, the output stays
    assert_eq!(std::fs::read_to_string(&target).unwrap(), "first\n");
    assert!(hidden_files(dir.path()).is_empty());

    // An --output that is a folder is refused before anything else, even
    // before the (here missing) weights are looked at.
    let folder = dir.path().join("out");
    std::fs::create_dir(&folder).unwrap();
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&dir.path().join("missing.safetensors")),
        "--input",
        s(&target),
        "--output",
        s(&folder),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("is a folder"), "{}", stderr(&o));
    // An --output in a folder that does not exist, likewise.
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&dir.path().join("missing.safetensors")),
        "--input",
        s(&target),
        "--output",
        s(&dir.path().join("no/such/folder/x.csv")),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("cannot be used"), "{}", stderr(&o));
}

#[test]
fn case14_folder_inputs_any_case_each_once_and_never_the_runs_own_output() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    write_recording(&data.join("A.CSV"), 3_000, &[1_000], 14);
    write_recording(&data.join("b.csv"), 3_000, &[1_500], 15);
    rlcnn::pipeline::input::write_npy_windows(data.join("c.Npy"), &common::random_windows(2, 16))
        .unwrap();
    write_recording(&data.join(".hidden.csv"), 3_000, &[1_000], 17);
    std::fs::write(data.join("notes.txt"), "not data").unwrap();
    let out = data.join("scores.csv");
    let score = || {
        score_cpu(
            &weights,
            &[
                "--input",
                s(&data),
                s(&data.join("b.csv")),
                "--output",
                s(&out),
            ],
        )
    };
    let o = score();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("named twice"), "{}", stderr(&o));
    let first = std::fs::read_to_string(&out).unwrap();
    let sources: std::collections::BTreeSet<String> =
        rows(&first).iter().map(|r| r[1].clone()).collect();
    let names: Vec<String> = sources
        .iter()
        .map(|p| {
            Path::new(p)
                .file_name()
                .unwrap()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    assert_eq!(names, ["A.CSV", "b.csv", "c.Npy"], "{first}");
    assert_eq!(rows(&first).len(), 4, "b.csv once: {first}");
    // Run again: scores.csv is now in the folder, and is not read back.
    let o = score();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), first);
}

#[test]
fn case15_a_recording_too_short_for_a_collision_is_said_so() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let short = dir.path().join("short.csv");
    write_recording(&short, 250, &[], 18);
    let summary = dir.path().join("summary.json");
    let o = score_cpu(
        &weights,
        &["--input", s(&short), "--summary-json", s(&summary)],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(rows(&stdout(&o)).len(), 0);
    assert!(
        stderr(&o).contains("short.csv: 250 samples")
            && stderr(&o).contains("no collision can be found"),
        "{}",
        stderr(&o)
    );
    let sj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(sj["inputs_too_short"], 1, "{sj}");
    assert!(
        sj["notes"][0].as_str().unwrap().contains("250 samples"),
        "{sj}"
    );
    let o = rlcnn(&[
        "segment",
        s(&short),
        "--output",
        s(&dir.path().join("w.npy")),
        "--index",
        s(&dir.path().join("i.csv")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("250 samples"), "{}", stderr(&o));
}

#[test]
fn case16_only_valid_shards_can_be_made() {
    use rlcnn::pipeline::recording::Shard;
    assert!(Shard::new(0, 0).is_err());
    assert!(Shard::new(1, 0).is_err());
    assert!(Shard::new(0, 3).is_err());
    assert!(Shard::new(4, 3).is_err());
    for bad in [
        "0/0",
        "1/0",
        "3/2",
        "x/2",
        "1/",
        "/",
        "-1/3",
        "1/4294967296",
    ] {
        assert!(Shard::parse(bad).is_err(), "{bad}");
    }
    // The valid ones tile any byte count, an empty data set included.
    for total in [0u64, 1, 2, 10, 1_000_003] {
        let ranges: Vec<_> = (1..=3)
            .map(|k| Shard::new(k, 3).unwrap().byte_range(total))
            .collect();
        assert_eq!(ranges[0].start, 0, "{total}");
        assert_eq!(ranges[2].end, total, "{total}");
        assert!(
            ranges.windows(2).all(|r| r[0].end == r[1].start),
            "{total}: {ranges:?}"
        );
    }
}
