//! The README's lab recipe, end to end, as a lab would run it on its own
//! port: stand-in recordings in the shape of `examples/lab/layout.toml` (a
//! 2 × 3 face, several collisions per recording, onsets in the labels), then
//! `dataset build`, `train` with one random point per region held out,
//! `eval`, `report`, and `score` of the held-out recordings with the new
//! weights. Few epochs: this checks the plumbing and the counts, not the
//! accuracy.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use rlcnn::core::layout::Layout;
use rlcnn::research::dataset;
use rlcnn::research::protocol::{split_set, HoldOut};

fn rlcnn(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(args)
        .output()
        .expect("rlcnn runs")
}

fn ok(what: &str, out: Output) -> String {
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("UTF-8 output")
}

fn path(p: &Path) -> &str {
    p.to_str().expect("UTF-8 temp path")
}

#[test]
fn the_lab_recipe_runs_from_recordings_to_scored_held_out_recordings() {
    let tmp = tempfile::tempdir().unwrap();
    let lab = tmp.path().join("lab");
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));

    // 1. The lab's recordings, labels table and layout (3 trials a point).
    let made = Command::new("bash")
        .arg(repo.join("examples/lab/make-recordings.sh"))
        .args([path(&lab), "3"])
        .env("RLCNN", env!("CARGO_BIN_EXE_rlcnn"))
        .output()
        .expect("bash runs");
    ok("make-recordings.sh", made);
    let layout =
        Layout::from_toml_str(&std::fs::read_to_string(lab.join("layout.toml")).unwrap()).unwrap();
    assert_eq!(layout.shape(), [3, 3]);
    let labels = std::fs::read_to_string(lab.join("labels.csv")).unwrap();
    assert_eq!(
        labels.lines().count(),
        1 + 36 * 3,
        "one label row per collision"
    );
    assert_eq!(
        std::fs::read_dir(lab.join("recordings")).unwrap().count(),
        36
    );

    // 2. The data set: every label row becomes a window, 3 per point.
    let set_dir = tmp.path().join("lab-set");
    ok(
        "dataset build",
        rlcnn(&[
            "dataset",
            "build",
            "--labels",
            path(&lab.join("labels.csv")),
            "--layout",
            path(&lab.join("layout.toml")),
            "--out",
            path(&set_dir),
        ]),
    );
    let set = dataset::read(&set_dir).unwrap();
    assert_eq!(set.examples.len(), 108);
    assert_eq!(set.layout, layout);
    assert!(
        set.manifest.rejected.is_empty(),
        "{:?}",
        set.manifest.rejected
    );
    let counts = dataset::count_per_point(&set.layout, &set.examples);
    assert_eq!(counts.len(), 36);
    assert!(counts.iter().all(|c| c.windows == 3), "{counts:?}");
    // The source of every window is hashed: the labels table and 36 recordings.
    assert_eq!(set.manifest.sources.len(), 37);

    // 3. Train RL-CNN with one random point per region held out.
    let weights = tmp.path().join("lab.safetensors");
    ok(
        "train",
        rlcnn(&[
            "train",
            "--data",
            path(&set_dir),
            "--hold-out",
            "one-per-region:1",
            "--epochs",
            "1",
            "--threads",
            "2",
            "--quiet",
            "--out",
            path(&weights),
        ]),
    );
    let trained = rlcnn::ModelWeights::load(&weights).unwrap();
    assert_eq!(
        trained.metadata.layout, layout,
        "the weights carry the lab's layout"
    );
    assert_eq!(trained.model.leaves.len(), 2);

    // 4. Evaluate on the held-out points: one point per region, 3 windows each.
    let eval_json = tmp.path().join("lab.eval.json");
    ok(
        "eval",
        rlcnn(&[
            "eval",
            "--weights",
            path(&weights),
            "--data",
            path(&set_dir),
            "--backend",
            "cpu",
            "--json",
            path(&eval_json),
        ]),
    );
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&eval_json).unwrap()).unwrap();
    assert_eq!(eval["hold_out"], "one-per-region:1");
    assert_eq!(
        eval["region_names"],
        serde_json::json!(["T1", "T2", "T3", "B1", "B2", "B3"])
    );
    let split = split_set(&set, &HoldOut::parse("one-per-region:1").unwrap(), 1).unwrap();
    assert_eq!(split.held_out_points.len(), 6);
    assert_eq!(split.test.len(), 18);
    let report = ok("report", rlcnn(&["report", path(&eval_json)]));
    assert!(report.contains("RL-CNN"), "{report}");

    // 5. Score the held-out points' recordings with the new weights: every
    // collision found, each named by a region of the lab's layout.
    let held_out: Vec<PathBuf> = split
        .held_out_points
        .iter()
        .map(|&p| {
            let name = &layout.points()[p].spec.name;
            lab.join("recordings").join(format!("{name}.csv"))
        })
        .collect();
    let mut args = vec!["score", "--weights", path(&weights), "--quiet"];
    for r in &held_out {
        args.extend(["--input", path(r)]);
    }
    let rows = ok("score", rlcnn(&args));
    let mut lines = rows.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    let region = header
        .iter()
        .position(|c| *c == "region")
        .expect("a region column");
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(
        rows.len(),
        18,
        "3 collisions in each of the 6 held-out recordings"
    );
    let names = layout.region_names();
    for row in &rows {
        assert!(names.contains(&row[region]), "{row:?}");
    }
}
