//! The one data-set format: `rlcnn dataset build` from a lab's recordings,
//! labels table and a 2 × 3 layout (counts per point, every rejection named,
//! the sources' hashes, bounded memory), `rlcnn synth`'s set in the same
//! format (today's windows, byte for byte), and the format-1 folders earlier
//! versions wrote.

use std::alloc::{GlobalAlloc, Layout as AllocLayout, System};
use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::process::Command;

use rlcnn::core::layout::Layout;
use rlcnn::pipeline::input::write_npy_windows;
use rlcnn::pipeline::recording::{Recording, Sample};
use rlcnn::research::dataset::{self, build::BuildOptions, Example};
use rlcnn::research::synth::{self, SynthParams};
use sha2::{Digest, Sha256};

// Heap bytes live on each thread, and the most since the last reset: the
// streaming test measures its own thread, whatever other tests do.
struct PerThread;
thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}
fn count(delta: isize) {
    let _ = LIVE.try_with(|live| {
        let now = live.get() + delta;
        live.set(now);
        let _ = PEAK.try_with(|peak| peak.set(peak.get().max(now)));
    });
}
unsafe impl GlobalAlloc for PerThread {
    unsafe fn alloc(&self, layout: AllocLayout) -> *mut u8 {
        let p = System.alloc(layout);
        if !p.is_null() {
            count(layout.size() as isize);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, layout: AllocLayout) {
        System.dealloc(p, layout);
        count(-(layout.size() as isize));
    }
    unsafe fn realloc(&self, p: *mut u8, layout: AllocLayout, new_size: usize) -> *mut u8 {
        let q = System.realloc(p, layout, new_size);
        if !q.is_null() {
            count(new_size as isize - layout.size() as isize);
        }
        q
    }
}
#[global_allocator]
static GLOBAL: PerThread = PerThread;

/// The most heap `f` held at once on this thread beyond what was live before.
fn peak_heap_bytes<T>(f: impl FnOnce() -> T) -> (T, isize) {
    let before = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(before));
    let out = f();
    (out, PEAK.with(Cell::get) - before)
}

/// A 2 × 3 face, two points per region, as a lab would write it.
fn two_by_three_toml() -> String {
    let mut text = String::from("name = \"two-by-three\"\n");
    for (g, regions) in [("U", ["A", "B", "C"]), ("L", ["D", "E", "F"])] {
        text += &format!("\n[[groups]]\nname = \"{g}\"\n");
        for (r, region) in regions.iter().enumerate() {
            let y = if g == "U" { 3.0 } else { -3.0 };
            text += &format!(
                "[[groups.regions]]\nname = \"{region}\"\npoints = [{{ name = \"{region}1\", x_mm = {x}, y_mm = {y} }}, {{ name = \"{region}2\", x_mm = {x}, y_mm = {y2} }}]\n",
                x = r as f64 * 2.0 - 2.0,
                y2 = y * 1.5
            );
        }
    }
    text
}

fn params() -> SynthParams {
    SynthParams {
        trials_per_point: 1,
        ..SynthParams::default()
    }
}

/// Trial `t` at the synthetic point `p`: a recording with one collision.
fn trial(p: usize, t: usize) -> synth::Trial {
    synth::trial(&params(), synth::points(&params())[p], t)
}

fn write(dir: &Path, name: &str, samples: Vec<Sample>) -> PathBuf {
    let path = dir.join(name);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let recording = Recording {
        source: path.clone(),
        sample_rate_hz: 1_500.0,
        start_time_s: 0.0,
        samples,
    };
    synth::write_recording_csv(&path, &recording).unwrap();
    path
}

fn sha256_hex(path: &Path) -> String {
    Sha256::digest(std::fs::read(path).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A lab's folder: recordings, labels.csv, layout.toml. Returns the labels
/// table's path and the (line, expected reason) of every row meant to fail.
fn lab_folder(dir: &Path) -> (PathBuf, Vec<(usize, &'static str)>) {
    let layout_path = dir.join("layout.toml");
    std::fs::write(&layout_path, two_by_three_toml()).unwrap();
    let mut rows = vec!["recording,point,onset_sample,trial,configuration,operator".to_string()];
    // One recording per point, A1 twice (two trials).
    for (i, point) in [
        "A1", "A2", "B1", "B2", "C1", "C2", "D1", "D2", "E1", "E2", "F1", "F2",
    ]
    .iter()
    .enumerate()
    {
        let name = format!("recs/{point}-1.csv");
        write(dir, &name, trial(i * 4, 0).recording.samples);
        rows.push(format!("{name},{point},,1,elbow-up,ann"));
    }
    write(dir, "recs/A1-2.csv", trial(0, 1).recording.samples);
    rows.push("recs/A1-2.csv,A1,,2,elbow-down,bo".into());
    // Two collisions in one recording, each labelled with its onset.
    let (a, b) = (trial(1, 0), trial(2, 0));
    let mut two = a.recording.samples.clone();
    two.extend(&b.recording.samples);
    write(dir, "recs/two.csv", two);
    let onset_a = synth::cut(&params(), &a).unwrap().unwrap().onset_sample;
    let onset_b = 1_200 + synth::cut(&params(), &b).unwrap().unwrap().onset_sample;
    rows.push(format!("recs/two.csv,B1,{onset_a},3,,ann"));
    rows.push(format!("recs/two.csv,B2,{onset_b},3,,ann"));
    let bad_rows: Vec<(&str, &'static str)> = vec![
        // The same two-collision recording without an onset.
        (
            "recs/two.csv,C1,,4,,ann",
            "collisions where one was expected",
        ),
        ("recs/quiet.csv,C1,,5,,ann", "no collision found"),
        (
            "recs/short.csv,C2,,6,,ann",
            "too close to the recording's edge",
        ),
        (
            "recs/A2-1.csv,A2,5,7,,ann",
            "too close to the recording's edge",
        ),
        (
            "recs/A2-1.csv,Z9,,8,,ann",
            "point \"Z9\" is not in the layout",
        ),
        ("recs/missing.csv,D1,,9,,ann", "no such file"),
        ("recs/garbage.csv,D2,,10,,ann", "cannot be read"),
        ("recs/A1-2.csv,A1,,2,elbow-down,bo", "duplicate of line 14"),
        (
            "recs/A1-1.csv,E1,notanumber,11,,ann",
            "onset_sample \"notanumber\"",
        ),
    ];
    let quiet = synth::trial(
        &SynthParams {
            axial_peak_m_s2: 0.0,
            rotation_peak_per_mm: 0.0,
            ..params()
        },
        synth::points(&params())[5],
        0,
    );
    write(dir, "recs/quiet.csv", quiet.recording.samples);
    let cut_short = trial(7, 0);
    let end = cut_short.true_onset_sample + 100;
    write(
        dir,
        "recs/short.csv",
        cut_short.recording.samples[..end].to_vec(),
    );
    std::fs::write(dir.join("recs/garbage.csv"), "hello\nworld\n").unwrap();
    let mut expected = Vec::new();
    for (row, reason) in bad_rows {
        rows.push(row.into());
        expected.push((rows.len(), reason));
    }
    let labels = dir.join("labels.csv");
    std::fs::write(&labels, rows.join("\n") + "\n").unwrap();
    (labels, expected)
}

#[test]
fn a_lab_set_gets_its_windows_per_point_and_every_row_accounted_for() {
    let dir = tempfile::tempdir().unwrap();
    let (labels, expected) = lab_folder(dir.path());
    let layout = Layout::from_toml_str(&two_by_three_toml()).unwrap();
    let out = dir.path().join("set");
    let built = dataset::build::build(&labels, &layout, &out, &BuildOptions::default()).unwrap();
    let m = &built.manifest;
    assert_eq!(built.label_rows, 15 + expected.len());
    assert_eq!(m.generator, "rlcnn dataset build 0.1.0");
    assert_eq!(m.windows, 15);
    let counts: Vec<(&str, usize)> = m
        .windows_per_point
        .iter()
        .map(|p| (p.point.as_str(), p.windows))
        .collect();
    let mut want: Vec<(&str, usize)> = layout
        .points()
        .iter()
        .map(|p| (p.spec.name.as_str(), 1))
        .collect();
    want[0].1 = 2; // A1: two trials
    want[2].1 = 2; // B1: its recording and the two-collision one
    want[3].1 = 2; // B2
    assert_eq!(counts, want);
    // Every failing row, with its line and reason; no other.
    let got: Vec<(usize, &str)> = m
        .rejected
        .iter()
        .map(|r| (r.line, r.reason.as_str()))
        .collect();
    assert_eq!(got.len(), expected.len(), "{got:#?}");
    for ((line, reason), (want_line, want_reason)) in got.iter().zip(&expected) {
        assert_eq!(line, want_line, "{reason}");
        assert!(
            reason.contains(want_reason),
            "line {line}: {reason:?}, expected {want_reason:?}"
        );
    }
    // Every source file with its size and hash; the labels table first.
    assert_eq!(m.sources[0].path, "labels.csv");
    for source in &m.sources {
        let path = dir.path().join(&source.path);
        assert_eq!(source.sha256, sha256_hex(&path), "{}", source.path);
        assert_eq!(source.bytes, std::fs::metadata(&path).unwrap().len());
    }
    assert!(!m.sources.iter().any(|s| s.path.contains("missing")));
    // It reads back: names from the layout, the labels' metadata kept.
    let set = dataset::read(&out).unwrap();
    assert_eq!(set.layout, layout);
    assert_eq!(set.manifest, *m);
    assert_eq!(set.manifest.extra_columns, ["operator"]);
    let first = &set.examples[0];
    assert_eq!((first.point, first.region.index(), first.group), (0, 0, 0));
    assert_eq!(first.recording, "recs/A1-1.csv");
    assert_eq!(first.trial.as_deref(), Some("1"));
    assert_eq!(first.configuration.as_deref(), Some("elbow-up"));
    assert_eq!(first.extra, ["ann"]);
    let f2 = set
        .examples
        .iter()
        .find(|e| e.recording == "recs/F2-1.csv")
        .unwrap();
    assert_eq!((f2.point, f2.region.index(), f2.group), (11, 5, 1));
    // The window the detector cut is the generator's own cut of that trial.
    let want = synth::cut(&params(), &trial(0, 0)).unwrap().unwrap();
    assert_eq!(first.onset_sample, want.onset_sample);
    for (a, b) in first.window.values().iter().zip(want.window.values()) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
    }
    // The rows with onsets cut there.
    let two: Vec<&Example> = set
        .examples
        .iter()
        .filter(|e| e.recording == "recs/two.csv")
        .collect();
    let b = synth::cut(&params(), &trial(2, 0)).unwrap().unwrap();
    assert_eq!(two[1].onset_sample, 1_200 + b.onset_sample);
    for (x, y) in two[1].window.values().iter().zip(b.window.values()) {
        assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{x} vs {y}");
    }
    let labels_csv = std::fs::read_to_string(out.join("labels.csv")).unwrap();
    assert!(labels_csv.starts_with(
        "window,point,region,group,recording,trial,configuration,onset_sample,true_onset_sample,operator\n0,A1,A,U,recs/A1-1.csv,1,elbow-up,"
    ), "{labels_csv}");
    // Nothing but the set in its folder, nothing left beside it.
    let mut files: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert_eq!(
        files,
        ["dataset.json", "labels.csv", "layout.toml", "windows.npy"]
    );
    assert!(!std::fs::read_dir(dir.path()).unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .ends_with(".partial")));
}

fn rlcnn(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_command_summarizes_refuses_and_names_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let (labels, _) = lab_folder(dir.path());
    let (l, layout) = (labels.to_str().unwrap(), dir.path().join("layout.toml"));
    let out = dir.path().join("set");
    let o = rlcnn(&[
        "dataset",
        "build",
        "--labels",
        l,
        "--layout",
        layout.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    // Written, with rows rejected: exit 3, each count and rejection listed.
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(
        err.contains("15 windows from 24 label rows (9 rejected)"),
        "{err}"
    );
    assert!(
        err.contains("  B1: 2 windows") && err.contains("  F2: 1 windows"),
        "{err}"
    );
    assert!(
        err.contains(&format!(
            "rejected: {l} line 22: recs/missing.csv: no such file"
        )),
        "{err}"
    );
    // An existing set is never written over.
    let before = std::fs::read(out.join("dataset.json")).unwrap();
    let o = rlcnn(&[
        "dataset",
        "build",
        "--labels",
        l,
        "--layout",
        "paper",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("exists and is not empty"));
    assert_eq!(std::fs::read(out.join("dataset.json")).unwrap(), before);
    // No row gives a window (the paper's layout has none of these points):
    // refused, nothing written.
    let none = dir.path().join("none");
    let o = rlcnn(&[
        "dataset",
        "build",
        "--labels",
        l,
        "--layout",
        "paper",
        "--out",
        none.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("none of its 24 label rows gave a window")
            && err.contains("line 2: recs/A1-1.csv: point \"A1\" is not in the layout"),
        "{err}"
    );
    assert!(!none.exists());
    // A malformed table: the file and the line.
    let bad = dir.path().join("bad.csv");
    std::fs::write(
        &bad,
        "recording,point\nrecs/A1-1.csv,A1\nrecs/A2-1.csv,A2,extra\n",
    )
    .unwrap();
    let o = rlcnn(&[
        "dataset",
        "build",
        "--labels",
        bad.to_str().unwrap(),
        "--layout",
        "paper",
        "--out",
        none.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(bad.to_str().unwrap()) && err.contains("line 3"),
        "{err}"
    );
    std::fs::write(&bad, "recording,spot\nrecs/A1-1.csv,A1\n").unwrap();
    let o = rlcnn(&[
        "dataset",
        "build",
        "--labels",
        bad.to_str().unwrap(),
        "--layout",
        "paper",
        "--out",
        none.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("line 1") && err.contains("recording and point"),
        "{err}"
    );
    // A layout that is not one: its file and what is wrong.
    let bad_layout = dir.path().join("bad.toml");
    std::fs::write(
        &bad_layout,
        "name = \"x\"\n[[groups]]\nname = \"U\"\nregions = []\n",
    )
    .unwrap();
    let o = rlcnn(&[
        "dataset",
        "build",
        "--labels",
        l,
        "--layout",
        bad_layout.to_str().unwrap(),
        "--out",
        none.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("has no regions"),
        "{err}"
    );
    assert!(!none.exists());
}

#[test]
fn the_synthetic_set_is_the_same_format_with_todays_windows() {
    let params = SynthParams {
        trials_per_point: 2,
        seed: 9,
        ..SynthParams::default()
    };
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let manifest = dataset::write(dir.path(), &params, &set, Vec::new()).unwrap();
    // windows.npy byte for byte as the writer before this format wrote it.
    let before = dir.path().join("before.npy");
    let windows: Vec<_> = set.examples.iter().map(|e| e.window.clone()).collect();
    write_npy_windows(&before, &windows).unwrap();
    assert_eq!(
        std::fs::read(dir.path().join("windows.npy")).unwrap(),
        std::fs::read(&before).unwrap()
    );
    let back = dataset::read(dir.path()).unwrap();
    assert_eq!(back.layout, Layout::paper());
    assert_eq!(back.examples, set.examples);
    assert_eq!(back.manifest, manifest);
    assert_eq!(manifest.format, 2);
    assert_eq!(manifest.windows_at("R3.2"), 2);
    // The cases are the generator's zero-shot points, by name.
    for case in 1..=5 {
        let split = synth::split_case(&params, &set.examples, case - 1);
        let names: Vec<String> = split
            .zero_shot_points
            .iter()
            .map(|&p| format!("R{}.{}", p / 6 + 1, p % 6 + 1))
            .collect();
        assert_eq!(manifest.cases[case - 1].points, names);
        assert_eq!(manifest.cases[case - 1].test_windows, split.test.len());
        for repeat in 1..=3 {
            assert_eq!(
                back.split_repeat(case, repeat).unwrap(),
                synth::split_case_repeat(&params, &set.examples, case - 1, repeat - 1)
            );
        }
    }
    let labels = std::fs::read_to_string(dir.path().join("labels.csv")).unwrap();
    let first = &set.examples[0];
    assert!(
        labels.contains(&format!(
            "\n0,R1.1,R1,U,recordings/p00-t000.csv,0,,{},{}\n",
            first.onset_sample,
            first.true_onset_sample.unwrap()
        )),
        "{}",
        &labels[..300]
    );
}

/// Format 1, as `rlcnn synth` wrote it before: no layout.toml, integer
/// points, `params` in the manifest.
fn write_format_1(dir: &Path, params: &SynthParams, set: &synth::DataSet) {
    let windows: Vec<_> = set.examples.iter().map(|e| e.window.clone()).collect();
    write_npy_windows(dir.join("windows.npy"), &windows).unwrap();
    let points = synth::points(params);
    let mut text = String::from(
        "window,point,region,half,radial_index,trial,onset_sample,true_onset_sample,recording\n",
    );
    for (i, e) in set.examples.iter().enumerate() {
        let p = points[e.point];
        let t: usize = e.trial.as_deref().unwrap().parse().unwrap();
        text += &format!(
            "{i},{},{},{},{},{t},{},{},{}\n",
            e.point,
            e.region,
            e.region.half().label(),
            p.radial_index,
            e.onset_sample,
            e.true_onset_sample.unwrap(),
            synth::trial_file_name(p, t)
        );
    }
    std::fs::write(dir.join("labels.csv"), text).unwrap();
    let cases: Vec<serde_json::Value> = (0..5)
        .map(|c| {
            let split = synth::split_case(params, &set.examples, c);
            serde_json::json!({"case": c + 1, "zero_shot_points": split.zero_shot_points.to_vec(),
                "zero_shot_windows": split.test.len(),
                "collision_point_windows": split.train.len() + split.validation.len()})
        })
        .collect();
    let manifest = serde_json::json!({"generator": "rlcnn synth 0.1.0", "params": params,
        "windows": set.examples.len(), "dropped_trials": set.dropped, "cases": cases});
    std::fs::write(dir.join("dataset.json"), manifest.to_string()).unwrap();
}

#[test]
fn format_1_folders_read_as_the_paper_layout_with_the_same_splits() {
    let params = SynthParams {
        trials_per_point: 2,
        seed: 4,
        ..SynthParams::default()
    };
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let dir = tempfile::tempdir().unwrap();
    write_format_1(dir.path(), &params, &set);
    let back = dataset::read(dir.path()).unwrap();
    assert_eq!(back.manifest.format, 1);
    assert_eq!(back.layout, Layout::paper());
    assert_eq!(back.examples, set.examples);
    assert_eq!(back.manifest.synth_params.as_ref(), Some(&params));
    for case in 1..=5 {
        assert_eq!(
            back.split_repeat(case, 2).unwrap(),
            synth::split_case_repeat(&params, &set.examples, case - 1, 1)
        );
        let split = synth::split_case(&params, &set.examples, case - 1);
        assert_eq!(back.manifest.cases[case - 1].test_windows, split.test.len());
        assert_eq!(back.manifest.cases[case - 1].points.len(), 8);
    }
    assert_eq!(back.manifest.windows_at("R8.6"), 2);
}

#[test]
fn the_build_holds_a_chunk_of_a_recording_not_the_recording_nor_the_set() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("layout.toml"), two_by_three_toml()).unwrap();
    // 400 000 samples (9.6 MB as samples, ~25 MB as CSV), one collision
    // near the end.
    let long_params = SynthParams {
        recording_samples: 400_000,
        onset_sample: 399_000,
        ..params()
    };
    let samples = synth::trial(&long_params, synth::points(&long_params)[3], 0)
        .recording
        .samples;
    let one_recording = samples.len() * std::mem::size_of::<Sample>();
    let long = write(dir.path(), "long-1.csv", samples);
    for copy in 2..=3 {
        std::fs::copy(&long, dir.path().join(format!("long-{copy}.csv"))).unwrap();
    }
    let layout = Layout::from_toml_str(&two_by_three_toml()).unwrap();
    let mut peaks = Vec::new();
    for recordings in [1, 3] {
        let mut rows = String::from("recording,point\n");
        for r in 1..=recordings {
            rows += &format!("long-{r}.csv,A1\n");
        }
        let labels = dir.path().join(format!("labels-{recordings}.csv"));
        std::fs::write(&labels, rows).unwrap();
        let out = dir.path().join(format!("set-{recordings}"));
        // The detector runs over all of it: the ringing 400 samples after
        // this onset is not another collision. Its own state is about one
        // noise block (65 536 samples by default, a few MB whatever the
        // recording's length); a smaller one keeps the bound below tight.
        let mut options = BuildOptions::default();
        options.detector.refractory_samples = 1_000;
        options.detector.noise_block_samples = 8_192;
        let (built, peak) =
            peak_heap_bytes(|| dataset::build::build(&labels, &layout, &out, &options).unwrap());
        assert_eq!(
            built.manifest.windows, recordings,
            "{:?}",
            built.manifest.rejected
        );
        eprintln!("{recordings} recording(s): peak {peak} B");
        peaks.push(peak);
    }
    // Far below one recording's samples, and no more for three recordings
    // than for one (give or take the labels and a few windows).
    for &peak in &peaks {
        assert!(
            peak < one_recording as isize / 4,
            "peak {peak} B, one recording {one_recording} B"
        );
    }
    assert!(peaks[1] < peaks[0] + 200_000, "peaks {peaks:?}");
}
