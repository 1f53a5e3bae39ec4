//! `rlcnn report`: Tables 5–7 from `eval --json` files, and RESULTS.md's
//! generated tables against the evaluation files they name.

use std::path::{Path, PathBuf};
use std::process::Command;

use rlcnn::core::model::Architecture;
use rlcnn::research::metrics::{Confusion, Evaluation};
use rlcnn::research::report::{CaseEvaluation, Report};

/// An `eval --json` document whose region matrix gets `right` of `per_region`
/// windows of every region right and sends the rest to the mirror region
/// (R1 ↔ R8, R2 ↔ R7, …), so halves are wrong exactly when regions are.
fn eval_json(architecture: &str, case: usize, right: u64, per_region: u64) -> String {
    let mut regions = Confusion::new(8);
    for r in 0..8 {
        regions.counts[r][r] = right;
        regions.counts[r][7 - r] = per_region - right;
    }
    let evaluation = Evaluation::from_regions(regions);
    serde_json::json!({
        "weights": format!("{architecture}-case{case}.safetensors"),
        "architecture": architecture,
        "case": case,
        "split": "test",
        "rejected": 0,
        "seconds": 0.5,
        "backend": "cpu reference",
        "evaluation": evaluation,
    })
    .to_string()
}

fn parse(name: &str, text: &str) -> rlcnn::Result<CaseEvaluation> {
    CaseEvaluation::parse(Path::new(name), text)
}

#[test]
fn figures_are_recomputed_from_the_region_matrix() {
    let cell = parse("a.json", &eval_json("bi-gru", 3, 9, 10)).unwrap();
    assert_eq!(cell.architecture, Architecture::BiGru);
    assert_eq!(cell.case, 3);
    assert_eq!(cell.evaluation.windows, 80);
    assert_eq!(cell.evaluation.accuracy, 0.9);
    // Every wrong window crosses to the other half: U recall 36 / 40.
    assert_eq!(
        cell.evaluation.halves.counts,
        vec![vec![36, 4], vec![4, 36]]
    );
    assert!((cell.evaluation.half_f_score[0] - 0.9).abs() < 1e-12);
    assert!((cell.evaluation.region_f_score[7] - 0.9).abs() < 1e-12);
}

#[test]
fn tables_hold_each_case_best_in_bold_and_means_only_over_five_cases() {
    let mut cells = Vec::new();
    for case in 1..=5 {
        // GRU 5–9 of 10 right per case; RL-CNN only on cases 1 and 2, at 8 of 10.
        cells.push(parse("g", &eval_json("gru", case, 4 + case as u64, 10)).unwrap());
        if case <= 2 {
            cells.push(parse("r", &eval_json("rl-cnn", case, 8, 10)).unwrap());
        }
    }
    let markdown = Report::new(cells).unwrap().to_markdown();
    let line = |prefix: &str| {
        markdown
            .lines()
            .find(|l| l.starts_with(prefix))
            .unwrap_or_else(|| panic!("no line {prefix:?} in\n{markdown}"))
            .to_string()
    };
    // Columns in the paper's order whatever the order given.
    assert_eq!(line("| case "), "| case | windows | RL-CNN | GRU |");
    assert_eq!(line("| 1 |"), "| 1 | 80 | **80.00 %** | 50.00 % |");
    assert_eq!(line("| 2 |"), "| 2 | 80 | **80.00 %** | 60.00 % |");
    assert_eq!(line("| 3 |"), "| 3 | 80 | – | **70.00 %** |");
    assert_eq!(
        line("| mean of 1–5 |"),
        "| mean of 1–5 | | – | **70.00 %** |"
    );
    // Tables 6 and 7 for every case, with only the models evaluated on it.
    assert_eq!(
        markdown
            .matches("### Table 6: F-score per region, case")
            .count(),
        5
    );
    assert_eq!(
        markdown
            .matches("### Table 7: F-score of the upper")
            .count(),
        5
    );
    let case5 = &markdown[markdown
        .find("Table 6: F-score per region, case 5")
        .unwrap()..];
    assert!(case5.contains("| region | GRU |\n"), "{case5}");
    assert!(case5.contains("| R8 | **90.00 %** |\n"), "{case5}");
    assert!(case5.contains("| L | **90.00 %** |\n"), "{case5}");
}

#[test]
fn ties_at_two_decimals_are_all_bold() {
    let cells = vec![
        parse("a", &eval_json("gru", 1, 10, 10)).unwrap(),
        parse("b", &eval_json("bi-gru", 1, 10, 10)).unwrap(),
    ];
    let markdown = Report::new(cells).unwrap().to_markdown();
    assert!(
        markdown.contains("| 1 | 80 | **100.00 %** | **100.00 %** |"),
        "{markdown}"
    );
}

#[test]
fn bad_evaluation_files_are_refused_naming_the_file_and_the_problem() {
    let good = eval_json("gru", 2, 7, 10);
    let mut value: serde_json::Value = serde_json::from_str(&good).unwrap();
    let cases: Vec<(&str, serde_json::Value, &str)> = vec![
        ("split", serde_json::json!("validation"), "zero-shot"),
        ("case", serde_json::json!(6), "case 6"),
        ("architecture", serde_json::json!("resnet"), "\"resnet\""),
    ];
    for (field, bad, expected) in cases {
        let mut v = value.clone();
        v[field] = bad;
        let err = parse("bad.eval.json", &v.to_string())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("bad.eval.json: "), "{err}");
        assert!(err.contains(expected), "{field}: {err}");
    }
    let mut seven_rows = value.clone();
    seven_rows["evaluation"]["regions"]["counts"]
        .as_array_mut()
        .unwrap()
        .pop();
    let err = parse("m.json", &seven_rows.to_string())
        .unwrap_err()
        .to_string();
    assert!(err.contains("m.json") && err.contains("8×8"), "{err}");

    value["evaluation"]["accuracy"] = serde_json::json!(0.75);
    let err = parse("acc.json", &value.to_string())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("acc.json") && err.contains("disagree"),
        "{err}"
    );

    let err = parse("log.txt", "epoch 1/8: loss 0.7")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("log.txt") && err.contains("not an `rlcnn eval --json` file"),
        "{err}"
    );

    let twice = vec![
        parse("first.json", &good).unwrap(),
        parse("second.json", &good).unwrap(),
    ];
    let err = Report::new(twice).unwrap_err().to_string();
    assert!(
        err.contains("first.json") && err.contains("second.json"),
        "{err}"
    );
}

#[test]
fn the_cli_writes_the_tables_and_fails_on_a_bad_file() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("gru-case1.eval.json");
    std::fs::write(&good, eval_json("gru", 1, 6, 10)).unwrap();
    let out = dir.path().join("tables.md");
    let run = |args: &[&Path]| {
        Command::new(env!("CARGO_BIN_EXE_rlcnn"))
            .arg("report")
            .args(args)
            .output()
            .unwrap()
    };
    let o = run(&[&good, Path::new("--out"), &out]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let tables = std::fs::read_to_string(&out).unwrap();
    assert!(tables.contains("| 1 | 80 | **60.00 %** |"), "{tables}");

    let missing = dir.path().join("missing.eval.json");
    let o = run(&[&good, &missing]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("missing.eval.json"), "{stderr}");
}

/// `--png-dir` draws both confusion matrices of every evaluation, named
/// after its file (dots as dashes), as `eval --png-prefix` would.
#[cfg(feature = "figures")]
#[test]
fn the_cli_redraws_the_confusion_matrices_from_the_json() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("gru-case1.eval.json");
    let b = dir.path().join("dcnn-case2.f16.eval.json");
    std::fs::write(&a, eval_json("gru", 1, 6, 10)).unwrap();
    std::fs::write(&b, eval_json("dcnn", 2, 9, 10)).unwrap();
    let figures = dir.path().join("figures");
    std::fs::create_dir(&figures).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .arg("report")
        .args([&a, &b])
        .arg("--png-dir")
        .arg(&figures)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut names: Vec<String> = std::fs::read_dir(&figures)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "dcnn-case2-f16-halves.png",
            "dcnn-case2-f16-regions.png",
            "gru-case1-halves.png",
            "gru-case1-regions.png"
        ]
    );
    for name in names {
        let bytes = std::fs::read(figures.join(&name)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{name}");
    }
}

const BEGIN: &str = "<!-- rlcnn report: begin -->\n";
const END: &str = "<!-- rlcnn report: end -->";

/// RESULTS.md carries `rlcnn report`'s output between two markers; it must be
/// what the evaluation files it names give today, so a table edited by hand,
/// or an evaluation rerun without regenerating the tables, fails here.
#[test]
fn results_md_tables_are_the_report_of_the_evaluation_files_they_name() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let results = std::fs::read_to_string(root.join("RESULTS.md")).unwrap();
    let start = results
        .find(BEGIN)
        .expect("RESULTS.md has the report's begin marker")
        + BEGIN.len();
    let end = results[start..]
        .find(END)
        .expect("RESULTS.md has the report's end marker")
        + start;
    let shipped = &results[start..end];
    let command = shipped
        .lines()
        .find_map(|l| l.strip_prefix("Generated by `rlcnn report "))
        .and_then(|l| l.strip_suffix("`."))
        .expect("the report names its evaluation files");
    let files: Vec<PathBuf> = command.split(' ').map(|f| root.join(f)).collect();
    assert!(files.len() >= 7, "{files:?}");
    let mut regenerated = Report::read(&files).unwrap().to_markdown();
    // The report names the files as given; RESULTS.md names them from the repo root.
    regenerated = regenerated.replace(&format!("{}/", root.display()), "");
    assert_eq!(shipped, regenerated);
}
