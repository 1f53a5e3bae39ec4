//! The `rlcnn` binary on continuous recordings end to end: segment, score,
//! shards and resampling.

mod common;

use rlcnn::pipeline::input::write_npy_windows;

use common::cli::{init_weights, rlcnn, s, stderr};

#[test]
fn segment_then_score_recordings_in_a_folder() {
    let dir = tempfile::tempdir().unwrap();
    let rec_dir = dir.path().join("recordings");
    std::fs::create_dir(&rec_dir).unwrap();
    let header = "t,ax,ay,az,gx,gy,gz";
    std::fs::write(
        rec_dir.join("a.csv"),
        common::csv_of(
            &common::synthetic_recording(3_000, &[800, 1_900], 1),
            header,
        ),
    )
    .unwrap();
    std::fs::write(
        rec_dir.join("b.csv"),
        common::csv_of(
            &common::synthetic_recording(2_000, &[1_000, 1_800], 2),
            header,
        ),
    )
    .unwrap();
    std::fs::write(rec_dir.join("c.csv"), "t,ax\n0,1\n").unwrap();
    let (windows, index) = (dir.path().join("w.npy"), dir.path().join("index.csv"));
    let o = rlcnn(&[
        "segment",
        s(&rec_dir),
        "--output",
        s(&windows),
        "--index",
        s(&index),
    ]);
    let err = stderr(&o);
    assert_eq!(
        o.status.code(),
        Some(4),
        "a failed file (4 wins over the edge collision's 3): {err}"
    );
    assert!(
        err.contains("c.csv") && err.contains("missing column"),
        "{err}"
    );
    let text = std::fs::read_to_string(&index).unwrap();
    let rows: Vec<Vec<String>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    assert_eq!(rows.len(), 4, "{text}");
    let onsets: Vec<i64> = rows.iter().map(|r| r[2].parse().unwrap()).collect();
    for (got, want) in onsets.iter().zip([800, 1_900, 1_000, 1_800]) {
        assert!((got - want).abs() <= 2, "{text}");
    }
    assert!(rows[0][1].ends_with("a.csv") && rows[2][1].ends_with("b.csv"));
    assert_eq!(rows[3][0], "", "1 800 + 370 > 2 000: no window");
    assert!(rows[3][4].contains("too close"), "{text}");
    assert_eq!(rows[2][0], "2");
    let weights = init_weights(dir.path());
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&windows),
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        String::from_utf8(o.stdout).unwrap().lines().count(),
        4,
        "header + 3 windows"
    );

    // The recordings scored directly: every collision a row, with provenance;
    // the unreadable file is reported and the others go on (exit 4).
    let summary = dir.path().join("summary.json");
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&rec_dir),
        "--backend",
        "cpu",
        "--summary-json",
        s(&summary),
    ]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    let sj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let counts = (
        sj["windows"].as_u64(),
        sj["scored"].as_u64(),
        sj["inputs_failed"].as_u64(),
    );
    assert_eq!(counts, (Some(4), Some(3), Some(1)), "{sj}");
    assert_eq!(sj["rejected_by_reason"]["too-close-to-edge"], 1);
    assert!(stderr(&o).contains("1 too-close-to-edge"), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("input failed") && stderr(&o).contains("c.csv"),
        "{}",
        stderr(&o)
    );
    let out = String::from_utf8(o.stdout).unwrap();
    let rows: Vec<Vec<&str>> = out
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 4, "{out}");
    assert!(rows[0][1].ends_with("a.csv") && rows[3][1].ends_with("b.csv"));
    assert_eq!(
        (rows[2][2], rows[3][2]),
        ("0", "1"),
        "collision index within its recording"
    );
    assert!((rows[1][3].parse::<i64>().unwrap() - 1_900).abs() <= 2);
    let t: f64 = rows[1][4].parse().unwrap();
    assert!(
        (t - 1_900.0 / 1500.0).abs() < 3.0 / 1500.0,
        "onset time {t}"
    );
    assert!(
        rows[0][11].starts_with('R') && rows[3][11].is_empty() && rows[3][13].contains("too close"),
        "{out}"
    );
}

#[test]
fn shards_cover_the_inputs_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let data = dir.path().join("windows");
    std::fs::create_dir(&data).unwrap();
    for i in 0..7 {
        write_npy_windows(
            data.join(format!("part{i}.npy")),
            &common::random_windows(1, 40 + i),
        )
        .unwrap();
    }
    let mut seen: Vec<String> = Vec::new();
    for k in 1..=3 {
        let shard = format!("{k}/3");
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&data),
            "--backend",
            "cpu",
            "--shard",
            &shard,
        ]);
        assert!(o.status.success(), "{shard}: {}", stderr(&o));
        let out = String::from_utf8(o.stdout).unwrap();
        assert!(
            out.starts_with("index,source"),
            "every shard writes a header"
        );
        seen.extend(
            out.lines()
                .skip(1)
                .map(|l| l.split(',').nth(1).unwrap().to_string()),
        );
    }
    seen.sort();
    let mut all: Vec<String> = (0..7)
        .map(|i| data.join(format!("part{i}.npy")).display().to_string())
        .collect();
    all.sort();
    assert_eq!(seen, all, "each file in exactly one shard");
    for bad in ["0/3", "4/3", "x", "1/0"] {
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&data),
            "--shard",
            bad,
        ]);
        // A usage error, before any work.
        assert_eq!(o.status.code(), Some(2), "{bad}");
    }
}

#[test]
fn recordings_at_another_rate_need_resample_and_keep_their_sample_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let fast = dir.path().join("fast.csv");
    let rec = common::synthetic_recording_at(12_000, &[3_000, 8_000], 4, 3_000.0);
    std::fs::write(&fast, common::csv_of(&rec, "t,ax,ay,az,gx,gy,gz")).unwrap();
    let score = |extra: &[&str]| {
        let mut a = vec![
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&fast),
            "--backend",
            "cpu",
            "-q",
        ];
        a.extend_from_slice(extra);
        rlcnn(&a)
    };
    let o = score(&[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("fast.csv") && stderr(&o).contains("--resample"),
        "{}",
        stderr(&o)
    );
    let o = score(&["--resample"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8(o.stdout).unwrap();
    let rows: Vec<Vec<&str>> = out
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 2, "{out}");
    for (row, want) in rows.iter().zip([3_000i64, 8_000]) {
        // Onsets in the file's own 3 000 Hz samples (±2 model samples = ±4 here).
        let onset: i64 = row[3].parse().unwrap();
        assert!((onset - want).abs() <= 4, "{out}");
        let t: f64 = row[4].parse().unwrap();
        assert!((t - want as f64 / 3_000.0).abs() < 3.0 / 1_500.0, "{out}");
        assert!(row[11].starts_with('R'), "{out}");
    }
}
