//! `rlcnn report`: Tables 5–7 from `eval --json` files, and RESULTS.md's
//! generated tables against the evaluation files they name.

use std::path::{Path, PathBuf};
use std::process::Command;

use rlcnn::core::model::Architecture;
use rlcnn::research::metrics::{Confusion, Evaluation};
use rlcnn::research::report::{paired, CaseEvaluation, Report};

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

/// RESULTS.md carries `rlcnn report`'s output between pairs of markers (the
/// single-run tables and the whole protocol's); each must be what the
/// evaluation files it names give today, so a table edited by hand, or an
/// evaluation rerun without regenerating the tables, fails here.
#[test]
fn results_md_tables_are_the_report_of_the_evaluation_files_they_name() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let results = std::fs::read_to_string(root.join("RESULTS.md")).unwrap();
    let mut rest = results.as_str();
    let mut blocks = 0;
    while let Some(begin) = rest.find(BEGIN) {
        let start = begin + BEGIN.len();
        let end = rest[start..]
            .find(END)
            .expect("each report's begin marker has an end marker")
            + start;
        let shipped = &rest[start..end];
        let command = shipped
            .lines()
            .find_map(|l| l.strip_prefix("Generated by `rlcnn report "))
            .and_then(|l| l.strip_suffix("`."))
            .expect("the report names its evaluation files and options");
        let files: Vec<PathBuf> = command.split(' ').map(|f| root.join(f)).collect();
        assert!(files.len() >= 7, "{files:?}");
        let report = Report::read(&files).unwrap();
        let mut regenerated = report.to_markdown();
        // The paired comparisons `--paired A,B` added, by their headings.
        let by_paper_name = |name: &str| {
            Architecture::ALL
                .into_iter()
                .find(|a| a.paper_name() == name)
                .unwrap_or_else(|| panic!("no model is called {name}"))
        };
        for heading in shipped.lines().filter_map(|l| {
            l.strip_prefix("### Paired comparison: ")
                .and_then(|l| l.strip_suffix(", accuracy"))
        }) {
            let (a, b) = heading.split_once(" − ").expect("A − B");
            let pairing = paired::compare(&report, by_paper_name(a), by_paper_name(b)).unwrap();
            regenerated += &paired::markdown(&pairing);
        }
        // The report names the files as given; RESULTS.md names them from the repo root.
        regenerated = regenerated.replace(&format!("{}/", root.display()), "");
        assert_eq!(shipped, regenerated, "report block {}", blocks + 1);
        blocks += 1;
        rest = &rest[end..];
    }
    assert!(
        blocks >= 2,
        "RESULTS.md has the single-run and the protocol's reports"
    );
}

/// An `eval --json` document of a repeated run: `right` of 100 windows of
/// every region right, the rest sent to the mirror region.
fn repeated_eval_json(architecture: &str, case: usize, repeat: usize, right: u64) -> String {
    let mut value: serde_json::Value =
        serde_json::from_str(&eval_json(architecture, case, right, 100)).unwrap();
    value["repeat"] = serde_json::json!(repeat);
    value["hold_out"] = serde_json::json!(format!("case:{case}"));
    value["region_names"] = serde_json::json!(["R1", "R2", "R3", "R4", "R5", "R6", "R7", "R8"]);
    value["group_names"] = serde_json::json!(["U", "L"]);
    value["regions_per_group"] = serde_json::json!([4, 4]);
    value.to_string()
}

#[test]
fn repeats_give_mean_and_sample_sd_with_the_papers_figures_beside() {
    let mut cells = Vec::new();
    // GRU on case 1: 60, 70, 80 % over three repeats (mean 70, sd 10);
    // on case 2: 50 % twice (sd 0). RL-CNN on case 1 only, 90 % once.
    for (repeat, right) in [(1, 60), (2, 70), (3, 80)] {
        let name = format!("gru-case1-r{repeat}.eval.json");
        cells.push(parse(&name, &repeated_eval_json("gru", 1, repeat, right)).unwrap());
    }
    for repeat in [1, 2] {
        cells.push(parse("g2", &repeated_eval_json("gru", 2, repeat, 50)).unwrap());
    }
    cells.push(parse("r1", &repeated_eval_json("rl-cnn", 1, 1, 90)).unwrap());
    let report = Report::new(cells).unwrap();
    assert!(!report.is_single_run());
    let markdown = report.to_markdown();
    let line = |prefix: &str| {
        markdown
            .lines()
            .find(|l| l.starts_with(prefix))
            .unwrap_or_else(|| panic!("no line {prefix:?} in\n{markdown}"))
            .to_string()
    };
    assert_eq!(
        line("| hold-out "),
        "| hold-out | windows | repeats | RL-CNN | GRU |"
    );
    assert_eq!(
        line("| 1 |"),
        "| 1 | 800 | 1–3 | **90.00 %** | 70.00 ± 10.00 % |"
    );
    assert_eq!(line("| 2 |"), "| 2 | 800 | 2 | – | **50.00 ± 0.00 %** |");
    // The paper's Table 5 beside: RL-CNN 85.33 %, GRU 75.04 % on case 1.
    assert_eq!(
        line("| 1, the paper |"),
        "| 1, the paper | | | 85.33 % | 75.04 % |"
    );
    // Mean of the two cases per repeat (GRU: 55, 60; repeat 3 lacks case 2).
    assert_eq!(
        line("| mean of the 2 |"),
        "| mean of the 2 | | | – | **57.50 ± 3.54 %** |"
    );
    // Per repeat.
    assert_eq!(line("| 1 | 3 |"), "| 1 | 3 | – | **80.00 %** |");
    // Table 6 averages each repeat's cases: R1 F-score is its accuracy here
    // (mirror errors): GRU repeats (60+50)/2, (70+50)/2, 80.
    assert_eq!(line("| R1 |"), "| R1 | **90.00 %** | 65.00 ± 13.23 % |");
    assert_eq!(
        line("| R4, the paper |"),
        "| R4, the paper | 70.29 % | 22.76 % |"
    );
    assert_eq!(line("| L |"), "| L | **90.00 %** | 65.00 ± 13.23 % |");
}

#[test]
fn the_paired_comparison_gives_differences_their_mean_and_a_bootstrap_interval() {
    let mut cells = Vec::new();
    // RL-CNN 81–84 % against BN-DCNN's 80 %: differences 1, 2, 3, 4 points.
    for repeat in 1..=4 {
        cells.push(
            parse(
                "a",
                &repeated_eval_json("rl-cnn", 1, repeat, 80 + repeat as u64),
            )
            .unwrap(),
        );
        cells.push(parse("b", &repeated_eval_json("bn-dcnn", 1, repeat, 80)).unwrap());
    }
    // A repeat only one model has is no pair.
    cells.push(parse("c", &repeated_eval_json("rl-cnn", 1, 5, 99)).unwrap());
    let report = Report::new(cells).unwrap();
    let pairing = rlcnn::research::report::paired::compare(
        &report,
        Architecture::RlCnn,
        Architecture::BnDcnn,
    )
    .unwrap();
    let c = &pairing.comparison;
    assert_eq!(c.differences.len(), 4);
    for (d, want) in c.differences.iter().zip([0.01, 0.02, 0.03, 0.04]) {
        assert!((d - want).abs() < 1e-12, "{d}");
    }
    assert!((c.mean - 0.025).abs() < 1e-12);
    assert!((c.sd.unwrap() - 0.012_910).abs() < 1e-6);
    let (lo, hi) = c.interval_95;
    assert!(
        0.01 - 1e-12 <= lo && lo < c.mean && c.mean < hi && hi <= 0.04 + 1e-12,
        "{lo} {hi}"
    );
    assert_eq!((c.resamples, c.seed), (10_000, 1));
    let md = rlcnn::research::report::paired::markdown(&pairing);
    assert!(
        md.contains("| `case:1` | 3 | 83.00 % | 80.00 % | +3.00 |"),
        "{md}"
    );
    assert!(
        md.contains("mean difference **+2.50 points** (sd 1.29)"),
        "{md}"
    );
    let err =
        rlcnn::research::report::paired::compare(&report, Architecture::Gru, Architecture::BnDcnn)
            .unwrap_err()
            .to_string();
    assert!(err.contains("gru,bn-dcnn"), "{err}");
}

#[test]
fn the_cli_writes_paired_comparisons_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    for repeat in 1..=4 {
        for (model, right) in [
            ("rl-cnn", 80 + repeat as u64),
            ("bn-dcnn", 80),
            ("dcnn", 70),
        ] {
            let f = dir
                .path()
                .join(format!("{model}-case1-r{repeat}.eval.json"));
            std::fs::write(&f, repeated_eval_json(model, 1, repeat, right)).unwrap();
            files.push(f);
        }
    }
    let json = dir.path().join("report.json");
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .arg("report")
        .args(&files)
        .args([
            "--paired",
            "rl-cnn,bn-dcnn",
            "--paired",
            "bn-dcnn,dcnn",
            "--json",
        ])
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let markdown = String::from_utf8_lossy(&o.stdout);
    assert!(
        markdown.contains("### Paired comparison: RL-CNN − BN-DCNN, accuracy"),
        "{markdown}"
    );
    assert!(
        markdown.contains("mean difference **+10.00 points** (sd 0.00)"),
        "{markdown}"
    );
    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let runs = value["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 3);
    let rl = runs.iter().find(|r| r["model"] == "rl-cnn").unwrap();
    assert_eq!(rl["repeats"], serde_json::json!([1, 2, 3, 4]));
    assert!((rl["accuracy_summary"]["mean"].as_f64().unwrap() - 0.825).abs() < 1e-12);
    assert!((rl["paper_accuracy"].as_f64().unwrap() - 0.8533).abs() < 1e-12);
    assert!((value["paired"][0]["comparison"]["mean"].as_f64().unwrap() - 0.025).abs() < 1e-12);
    assert_eq!(value["group_names"], serde_json::json!(["U", "L"]));
    // A model not evaluated is refused, naming the pair.
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .arg("report")
        .args(&files)
        .args(["--paired", "gru,dcnn"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("gru,dcnn"));
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .arg("report")
        .args(&files)
        .args(["--paired", "gru"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--paired"));
}

#[test]
fn eval_json_records_the_repeat_the_hold_out_and_the_layouts_names() {
    use rlcnn::core::weights::{InitOptions, ModelWeights, StorageDtype};
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args([
            "synth",
            "--trials-per-point",
            "1",
            "--no-recordings",
            "--out",
        ])
        .arg(&data)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut weights = ModelWeights::random(
        Architecture::Dcnn,
        InitOptions {
            seed: 3,
            randomize_statistics: false,
        },
    );
    weights.metadata.extra.insert("repeat".into(), "2".into());
    weights
        .metadata
        .extra
        .insert("hold_out".into(), "case:3".into());
    let w = dir.path().join("w.safetensors");
    weights.save(&w, StorageDtype::F32).unwrap();
    let json = dir.path().join("e.eval.json");
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(["eval", "--backend", "cpu", "--weights"])
        .arg(&w)
        .arg("--data")
        .arg(&data)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("on case 3, repeat 2, Test split"));
    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(value["repeat"], 2);
    assert_eq!(value["hold_out"], "case:3");
    assert_eq!(value["case"], 3);
    assert_eq!(
        value["region_names"],
        serde_json::json!(["R1", "R2", "R3", "R4", "R5", "R6", "R7", "R8"])
    );
    assert_eq!(value["group_names"], serde_json::json!(["U", "L"]));
    // One window per point: the 8 held-out points' windows.
    assert_eq!(value["evaluation"]["windows"], 8);
    let cell = CaseEvaluation::read(&json).unwrap();
    assert_eq!(
        (cell.case, cell.repeat, cell.hold_out.as_str()),
        (3, 2, "case:3")
    );
    // `--hold-out` overrides what the weights record.
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args([
            "eval",
            "--backend",
            "cpu",
            "--hold-out",
            "points:R1.1,R8.6",
            "--weights",
        ])
        .arg(&w)
        .arg("--data")
        .arg(&data)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(value["hold_out"], "points:R1.1,R8.6");
    assert_eq!(value["case"], serde_json::Value::Null);
    assert_eq!(value["evaluation"]["windows"], 2);
}
