//! `rlcnn monitor` end to end: the shipped sample recordings replayed into
//! the real-time monitor give the batch path's collisions, at real speed or
//! as fast as possible, with their latencies in the JSON report; bad input
//! gets an error naming it and a documented exit code.

mod common;

use std::time::Instant;

use common::cli::{rlcnn, s, stderr, stdout};

const SHIPPED: &str = "weights/rlcnn-case1.f16.safetensors";

#[test]
fn monitor_replays_the_samples_and_reports_every_collision() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("monitor.json");
    let out = rlcnn(&[
        "monitor",
        "weights/samples",
        "--weights",
        SHIPPED,
        "--pace",
        "fast",
        "--backend",
        "cpu",
        "--threads",
        "1",
        "--json",
        s(&json),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    // The batch path's onsets (`rlcnn segment weights/samples`).
    for (file, onset) in [("p01-t000", 560), ("p08-t000", 577), ("p44-t000", 578)] {
        assert!(
            text.contains(&format!("{file}.csv: collision at sample {onset} (")),
            "{file} at {onset}:\n{text}"
        );
    }
    assert_eq!(text.matches(": collision at sample").count(), 8, "{text}");
    assert!(
        text.contains("batch-1 localize_one on this backend: p50"),
        "{text}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["pace"], "fast");
    assert_eq!(report["localizes_off_thread"], false);
    let streams = report["streams"].as_array().unwrap();
    assert_eq!(streams.len(), 8);
    for stream in streams {
        assert_eq!(stream["stats"]["samples"], 1200);
        assert_eq!(stream["stats"]["collisions"], 1);
        assert_eq!(stream["stats"]["decision_latency"]["count"], 1);
        assert!(stream["stats"]["quiet_push"]["count"].as_u64().unwrap() >= 70);
    }
}

#[test]
fn real_time_pace_takes_the_recordings_duration() {
    let start = Instant::now();
    let out = rlcnn(&[
        "monitor",
        "weights/samples/p12-t000.csv",
        "--weights",
        SHIPPED,
        "--backend",
        "cpu",
        "--execution",
        "thread",
        "--quiet",
    ]);
    let took = start.elapsed();
    assert!(out.status.success(), "{}", stderr(&out));
    // 1 200 samples at 1 500 Hz in 10 ms control periods: 0.79 s at least.
    assert!(took.as_secs_f64() >= 0.78, "{took:?}");
    let text = stdout(&out);
    assert!(text.contains("1200 samples, 1 collision(s)"), "{text}");
    assert!(!text.contains(": collision at sample"), "--quiet: {text}");
}

#[test]
fn monitor_reports_bad_input_with_its_exit_code() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "t,ax,ay,az,gx,gy,gz\n0,1,2\n").unwrap();
    let out = rlcnn(&[
        "monitor",
        s(&bad),
        "weights/samples/p01-t000.csv",
        "--weights",
        SHIPPED,
        "--pace",
        "fast",
        "--backend",
        "cpu",
    ]);
    assert_eq!(out.status.code(), Some(4), "{}", stderr(&out));
    assert!(stderr(&out).contains("bad.csv"), "{}", stderr(&out));
    assert!(stdout(&out).contains("p01-t000.csv: collision at sample 560"));
    let out = rlcnn(&[
        "monitor",
        "weights/samples",
        "--weights",
        SHIPPED,
        "--noise-window-samples",
        "10",
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("--noise-window-samples"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn monitor_names_the_groups_and_regions_of_another_layout() {
    use rlcnn::core::layout::Layout;
    use rlcnn::core::model::Architecture;
    use rlcnn::core::weights::{InitOptions, ModelWeights, StorageDtype};
    let dir = tempfile::tempdir().unwrap();
    let mut layout = Layout::from_shape(&[4, 2, 3]);
    layout.name = "three-face".into();
    for (g, group) in layout.groups.iter_mut().enumerate() {
        group.name = ["top", "side", "bottom"][g].into();
        for (k, region) in group.regions.iter_mut().enumerate() {
            region.name = format!("{}{}", &group.name[..1], k + 1);
        }
    }
    let mut w = ModelWeights::random_for_layout(
        Architecture::RlCnn,
        &layout,
        InitOptions {
            seed: 3,
            randomize_statistics: true,
        },
    )
    .unwrap();
    w.metadata.normalization = ModelWeights::load(SHIPPED).unwrap().metadata.normalization;
    let weights = dir.path().join("three.safetensors");
    w.save(&weights, StorageDtype::F16).unwrap();
    let json = dir.path().join("monitor.json");
    let out = rlcnn(&[
        "monitor",
        "weights/samples/p01-t000.csv",
        "--weights",
        s(&weights),
        "--pace",
        "fast",
        "--backend",
        "cpu",
        "--threads",
        "1",
        "--json",
        s(&json),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let line = text
        .lines()
        .find(|l| l.contains("collision at sample 560 ("))
        .unwrap_or_else(|| panic!("{text}"));
    // `… : B2 p=0.412 (group bottom P=0.377), decided in …`
    let answer = line.split("s): ").nth(1).unwrap();
    let region = answer.split(' ').next().unwrap();
    let index = layout
        .region_index(region)
        .unwrap_or_else(|| panic!("{region} is not the layout's: {line}"));
    let (group, _) = layout.group_of_region(index).unwrap();
    assert!(
        answer.contains(&format!("(group {} P=", layout.groups[group].name)),
        "{line}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["layout"]["name"], "three-face");
    assert_eq!(report["layout"]["groups"][2]["name"], "bottom");
    assert_eq!(
        report["layout"]["groups"][1]["regions"],
        serde_json::json!(["s1", "s2"])
    );
}
