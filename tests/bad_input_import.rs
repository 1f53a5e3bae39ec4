//! `rlcnn import` of PyTorch `state_dict` files written the way PyTorch
//! users write them, and of malicious files: layers placed by what the file
//! proves (never by sorting names), messages in PyTorch terms and bounded
//! in length. The ONNX cases are in `bad_input_import_onnx.rs`.

mod common;
mod import_helpers;

use std::collections::BTreeMap;
use std::sync::Arc;

use common::cli::stderr;
use import_helpers::*;
use rlcnn::backend::reference::ReferenceBackend;
use rlcnn::core::model::Architecture;
use rlcnn::core::weights::{ModelWeights, Tensor};
use rlcnn::interop::{import, ImportOptions};
use safetensors::tensor::Dtype;

#[test]
fn case10_batch_norms_named_against_their_order_are_refused_with_both_readings() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 101);
    // bn_pre follows conv_a, bn_post conv_b; by name bn_post sorts first.
    let path = dir.path().join("ab.safetensors");
    write(
        &path,
        &renamed(&w, users_names(["conv_a", "conv_b"], ["bn_pre", "bn_post"])),
    );
    let out = dir.path().join("ab.rlcnn.safetensors");
    let o = import_cli(&path, &out, &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(!out.exists());
    assert!(
        said.contains("(a) root.conv_a → root.bn_post, root.conv_b → root.bn_pre")
            && said.contains("(b) root.conv_a → root.bn_pre, root.conv_b → root.bn_post")
            && said.contains("--layer bn_pre=bn1 --layer bn_post=bn2"),
        "{said}"
    );
    assert_bounded(&said);
    // Told which: the same network as PyTorch's.
    let o = import_cli(
        &path,
        &out,
        &["--layer", "bn_pre=bn1", "--layer", "bn_post=bn2"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(same_tensors(&ModelWeights::load(&out).unwrap(), &w));
    // Pinned in one stage only: the other stages still leave two readings.
    let o = import_cli(&path, &out, &["--layer", "root.bn_pre=bn1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("stage `upper`"), "{}", stderr(&o));
    // A pin that does not fit is refused, naming it.
    let o = import_cli(&path, &out, &["--layer", "bn_pre=conv1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("is a batch norm, not a convolution"),
        "{}",
        stderr(&o)
    );
    let o = import_cli(&path, &out, &["--layer", "root.nothing=bn1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("no module `root.nothing`"),
        "{}",
        stderr(&o)
    );
    assert_bounded(&stderr(&o));
    let o = import_cli(&path, &out, &["--layer", "bn_pre=bn9"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "a malformed option is a usage error"
    );
}

#[test]
fn case10_what_the_file_proves_places_the_layers_whatever_their_names_sort_to() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 102);
    // conv_post sorts before conv_pre: the input channels say conv_pre is
    // first; bn_pre pairs with conv_pre by the part of the names that differs.
    let cases: Vec<(&str, BTreeMap<String, Tensor>, &str)> = vec![
        (
            "pre-post",
            renamed(
                &w,
                users_names(["conv_pre", "conv_post"], ["bn_pre", "bn_post"]),
            ),
            "the part of their names that differs",
        ),
        // Blocks: each batch norm shares its module with one convolution.
        (
            "blocks",
            renamed(
                &w,
                users_names(
                    ["z_block.conv", "a_block.conv"],
                    ["z_block.norm", "a_block.norm"],
                ),
            ),
            "the module they share",
        ),
        // nn.Sequential: the module tree's numbers are its order.
        (
            "sequential",
            renamed(
                &w,
                users_names(["features.0", "features.4"], ["features.1", "features.5"]),
            ),
            "the module tree's numbering",
        ),
    ];
    for (name, tensors, how) in cases {
        let path = dir.path().join(format!("{name}.safetensors"));
        write(&path, &tensors);
        let back = import(&path, &none()).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(same_tensors(&back.weights, &w), "{name}: tensors differ");
        let notes = back.notes.join("\n");
        assert!(notes.contains(how), "{name}: {notes}");
    }
}

#[test]
fn case12_torch_save_files_are_named_with_the_way_to_save_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    // torch.save's zip: its first entry is `archive/data.pkl`.
    let mut zip = b"PK\x03\x04\x14\x00\x00\x00\x00\x00\x00\x00\x00\x00".to_vec();
    zip.extend_from_slice(&[0u8; 12]);
    zip.extend_from_slice(&16u16.to_le_bytes());
    zip.extend_from_slice(&0u16.to_le_bytes());
    zip.extend_from_slice(b"archive/data.pkl");
    zip.extend_from_slice(&[0x80, 0x02, b'}', b'q', 0]);
    // The legacy format: a pickle from its first byte.
    let legacy = [
        0x80u8, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8,
    ];
    for (name, bytes) in [("model.pt", zip.as_slice()), ("model.pth", &legacy)] {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
        let said = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{said}");
        assert!(
            said.contains(name)
                && said.contains("torch.save")
                && said.contains("save_file(")
                && said.contains("state_dict")
                && !said.contains("header too large"),
            "{said}"
        );
        assert_bounded(&said);
    }
}

#[test]
fn case12_stage_prefixes_of_the_users_own_are_named_and_mapped() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 103);
    let prefixed = renamed(&w, |stage, layer| {
        let stage = match stage {
            "root" => "model_root",
            "upper" => "leaf_up",
            _ => "leaf_down",
        };
        format!("{stage}.{layer}")
    });
    let path = dir.path().join("prefixed.safetensors");
    write(&path, &prefixed);
    let out = dir.path().join("o.safetensors");
    let o = import_cli(&path, &out, &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(
        said.contains("`leaf_down.`, `leaf_up.`, `model_root.`")
            && said.contains("--stage-prefix root=model_root. --stage-prefix upper=leaf_up. --stage-prefix lower=leaf_down."),
        "{said}"
    );
    assert_bounded(&said);
    let o = import_cli(
        &path,
        &out,
        &[
            "--stage-prefix",
            "root=model_root",
            "--stage-prefix",
            "upper=leaf_up.",
            "--stage-prefix",
            "lower=leaf_down.",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(same_tensors(&ModelWeights::load(&out).unwrap(), &w));
    // A prefix that matches nothing, a stage rlcnn has not, one given twice.
    let o = import_cli(&path, &out, &["--stage-prefix", "root=nowhere."]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("matches no tensor"), "{}", stderr(&o));
    let o = import_cli(&path, &out, &["--stage-prefix", "middle=model_root."]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let o = import_cli(
        &path,
        &out,
        &["--stage-prefix", "root=a.", "--stage-prefix", "root=b."],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("repeats"), "{}", stderr(&o));

    // nn.DataParallel's `module.` (or a training wrapper's `model.`) over
    // the stages: read without it.
    let wrapped: BTreeMap<String, Tensor> = w
        .tensors()
        .map(|(n, t)| (format!("module.{n}"), t.clone()))
        .collect();
    let path = dir.path().join("wrapped.safetensors");
    write(&path, &wrapped);
    let back = import(&path, &none()).unwrap();
    assert!(same_tensors(&back.weights, &w));
    assert!(
        back.notes.iter().any(|n| n.contains("`module.`")),
        "{:?}",
        back.notes
    );
}

/// The root's logit with `fc3` replaced by one unit `row` of `two`.
fn root_logits_with_unit(
    w: &ModelWeights,
    two: &(Tensor, Tensor),
    unit: usize,
    windows: &[rlcnn::core::window::Window],
) -> Vec<f32> {
    let mut t: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    let cols = two.0.shape[1];
    t.insert(
        "root.fc3.weight".into(),
        Tensor {
            shape: vec![1, cols],
            data: two.0.data[unit * cols..(unit + 1) * cols].to_vec(),
        },
    );
    t.insert(
        "root.fc3.bias".into(),
        Tensor {
            shape: vec![1],
            data: vec![two.1.data[unit]],
        },
    );
    let m = ModelWeights::from_tensors(w.metadata.clone(), t).unwrap();
    let outputs = common::run(&ReferenceBackend::new(Arc::new(m)), windows);
    (0..outputs.len())
        .map(|i| outputs.window(i).root_logits[0])
        .collect()
}

#[test]
fn case12_a_two_unit_softmax_root_is_the_same_sigmoid_root() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 104);
    let mut tensors: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    let two = (
        Tensor {
            shape: vec![2, 128],
            data: common::random_f32(256, 7, -0.2, 0.2),
        },
        Tensor {
            shape: vec![2],
            data: vec![0.31, -0.17],
        },
    );
    tensors.insert("root.fc3.weight".into(), two.0.clone());
    tensors.insert("root.fc3.bias".into(), two.1.clone());
    let path = dir.path().join("softmax.safetensors");
    write(&path, &tensors);
    let windows = common::random_windows(6, 9);
    let z0 = root_logits_with_unit(&w, &two, 0, &windows);
    let z1 = root_logits_with_unit(&w, &two, 1, &windows);
    for (upper, given) in [(1usize, None), (0, Some(0usize))] {
        let back = import(
            &path,
            &ImportOptions {
                root_upper_unit: given,
                ..none()
            },
        )
        .unwrap();
        let said = format!("{:?} {:?}", back.assumptions, back.notes);
        assert!(said.contains("two softmax units"), "{said}");
        assert_eq!(
            given.is_none(),
            back.assumptions.iter().any(|a| a.contains("softmax")),
            "{said}"
        );
        let got = common::run(&ReferenceBackend::new(Arc::new(back.weights)), &windows);
        for i in 0..got.len() {
            let o = got.window(i);
            // softmax over the two logits, computed here in f64.
            let (a, b) = (z0[i] as f64, z1[i] as f64);
            let m = a.max(b);
            let (ea, eb) = ((a - m).exp(), (b - m).exp());
            let p_upper = if upper == 1 {
                eb / (ea + eb)
            } else {
                ea / (ea + eb)
            };
            assert!(
                (o.root_probabilities[0] as f64 - p_upper).abs() < 2e-6,
                "window {i}: {} vs softmax {p_upper}",
                o.root_probabilities[0]
            );
        }
    }
    // Not for a one-unit root.
    let plain = dir.path().join("plain.safetensors");
    write(
        &plain,
        &w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect(),
    );
    let err = import(
        &plain,
        &ImportOptions {
            root_upper_unit: Some(0),
            ..none()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("ends in one"), "{err}");
}

#[test]
fn case12_a_floor_pooled_fc1_gets_the_ceil_mode_hint() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::BnDcnn, 112);
    let mut t: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    // nn.MaxPool2d(2): 400×6 → 200×3 → 100×1, so fc1 reads 64 × 100 = 6 400.
    t.insert(
        "root.fc1.weight".into(),
        Tensor {
            shape: vec![1024, 6400],
            data: vec![0.01; 1024 * 6400],
        },
    );
    let path = dir.path().join("floor.safetensors");
    write(&path, &t);
    let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(
        said.contains("6400 features") && said.contains("nn.MaxPool2d(2, ceil_mode=True)"),
        "{said}"
    );
    assert_bounded(&said);
}

#[test]
fn own_files_of_other_kinds_are_named_for_what_they_are() {
    let dir = tempfile::tempdir().unwrap();
    let onnx = dir.path().join("onnx");
    rlcnn::interop::export_onnx(
        &common::random_weights(Architecture::Gru, 3),
        &onnx,
        Default::default(),
    )
    .unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("empty.safetensors", vec![], "the file is empty"),
        ("model.weights.bin", b"\x89HDF\r\n\x1a\n\0\0\0\0\0\0\0\0".to_vec(), "tools/keras_weights.py"),
        ("windows.safetensors", b"\x93NUMPY\x01\x00v\x00{'descr'".to_vec(), "a NumPy `.npy` array"),
        ("model.bin", std::fs::read(onnx.join("root.onnx")).unwrap(), "give it a `.onnx` name"),
        ("keras.zip", b"PK\x03\x04\x14\x00\x00\x00\x00\x00\x00\x00\x00\x00\0\0\0\0\0\0\0\0\0\0\0\0\x0d\x00\x00\x00metadata.json".to_vec(), "a Keras `.keras` archive"),
    ];
    for (name, bytes, want) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
        let said = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{name}: {said}");
        assert!(said.contains(name) && said.contains(want), "{name}: {said}");
        assert_bounded(&said);
    }
}

/// A BN-DCNN as an `nn.Sequential` names it: 0 conv, 1 bn, 4 conv, 5 bn,
/// 9 linear, 11 linear.
fn sequential_names(_: &str, layer: &str) -> String {
    match layer {
        "conv1" => "features.0",
        "bn1" => "features.1",
        "conv2" => "features.4",
        "bn2" => "features.5",
        "fc1" => "features.9",
        "fc2" => "features.11",
        other => panic!("{other}"),
    }
    .to_string()
}

#[test]
fn own_bias_free_convolutions_and_affine_free_batch_norms_are_the_same_layers() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::BnDcnn, 113);
    // nn.Conv2d(…, bias=False) before each batch norm, BatchNorm2d(affine=False).
    let mut t = renamed(&w, sequential_names);
    for gone in [
        "features.0.bias",
        "features.4.bias",
        "features.1.weight",
        "features.1.bias",
    ] {
        t.remove(gone).unwrap();
    }
    let path = dir.path().join("nobias.safetensors");
    write(&path, &t);
    let back = import(&path, &none()).unwrap();
    let mut want: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    for (name, v) in [
        ("root.conv1.bias", 0.0),
        ("root.conv2.bias", 0.0),
        ("root.bn1.weight", 1.0),
        ("root.bn1.bias", 0.0),
    ] {
        want.get_mut(name)
            .unwrap()
            .data
            .iter_mut()
            .for_each(|x| *x = v);
    }
    let want = ModelWeights::from_tensors(w.metadata.clone(), want).unwrap();
    assert!(same_tensors(&back.weights, &want));
    let notes = back.notes.join("\n");
    assert!(
        notes.contains("bias=False") && notes.contains("affine=False"),
        "{notes}"
    );
    // Without running statistics a batch norm cannot score one window.
    let mut t = renamed(&w, sequential_names);
    t.remove("features.1.running_mean").unwrap();
    t.remove("features.1.running_var").unwrap();
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`features.1`") && err.contains("track_running_stats=True"),
        "{err}"
    );
}

#[test]
fn own_bad_tensors_are_named_as_the_file_names_them() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::BnDcnn, 114);
    let path = dir.path().join("bad.safetensors");
    // A NaN in the second convolution.
    let mut t = renamed(&w, sequential_names);
    t.get_mut("features.4.weight").unwrap().data[5] = f32::NAN;
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`root.conv2.weight` (the file's `features.4.weight`) holds 1 non-finite value(s), the first at flat index 5"),
        "{err}"
    );
    // The last linear layer saved transposed.
    let mut t = renamed(&w, sequential_names);
    let fc2 = t["features.11.weight"].clone();
    let mut data = vec![0.0; fc2.data.len()];
    for i in 0..8 {
        for j in 0..1024 {
            data[j * 8 + i] = fc2.data[i * 1024 + j];
        }
    }
    t.insert(
        "features.11.weight".into(),
        Tensor {
            shape: vec![1024, 8],
            data,
        },
    );
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`features.11.weight` is [1024, 8], but the layer before it, `features.9`, gives 1024 features: is it stored transposed?"),
        "{err}"
    );
    // The same under rlcnn's names: validation names it, with the hint.
    let mut t: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    t.get_mut("root.fc2.weight").unwrap().shape = vec![1024, 8];
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`root.fc2.weight` has shape [1024, 8], expected [8, 1024] (transposed?"),
        "{err}"
    );
    // An integer tensor.
    write_as(&path, &renamed(&w, sequential_names), Dtype::I32);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("has dtype I32; expected a float type"),
        "{err}"
    );
    // Two tensors under one name (a hand-made header): refused, not one dropped.
    let header = br#"{"a.weight":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"a.weight":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(&[0u8; 8]);
    std::fs::write(&path, &bytes).unwrap();
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("bad.safetensors") && err.contains("not a readable safetensors"),
        "{err}"
    );
}

#[test]
fn own_f64_and_bf16_state_dicts_import_at_f32() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::BnDcnn, 115);
    let t = renamed(&w, sequential_names);
    let path = dir.path().join("f64.safetensors");
    write_as(&path, &t, Dtype::F64);
    assert!(
        same_tensors(&import(&path, &none()).unwrap().weights, &w),
        "f32 → f64 → f32 is exact"
    );
    write_as(&path, &t, Dtype::BF16);
    let back = import(&path, &none()).unwrap().weights;
    for (name, t) in w.tensors() {
        let want: Vec<f32> = t
            .data
            .iter()
            .map(|v| half::bf16::from_f32(*v).to_f32())
            .collect();
        assert_eq!(back.tensor(name).data, want, "{name}");
    }
}

#[test]
fn own_many_problems_make_a_bounded_message() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::Dcnn, 116);
    let mut t: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    for i in 0..150 {
        t.insert(
            format!("root.extra{i}.scale"),
            Tensor {
                shape: vec![2],
                data: vec![1.0, 2.0],
            },
        );
    }
    let path = dir.path().join("junk.safetensors");
    write(&path, &t);
    let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(said.contains("… and 142 more"), "{said}");
    assert_bounded(&said);
    // Two stages under their own names beside a `root.`: named, not a list of what is missing.
    let w = common::random_weights(Architecture::RlCnn, 117);
    let t = renamed(&w, |stage, layer| {
        let stage = match stage {
            "upper" => "up",
            "lower" => "down",
            s => s,
        };
        format!("{stage}.{layer}")
    });
    let path = dir.path().join("updown.safetensors");
    write(&path, &t);
    let out = dir.path().join("o.safetensors");
    let o = import_cli(&path, &out, &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(
        said.contains("--stage-prefix upper=up. --stage-prefix lower=down."),
        "{said}"
    );
    assert_bounded(&said);
    let o = import_cli(
        &path,
        &out,
        &["--stage-prefix", "upper=up", "--stage-prefix", "lower=down"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(same_tensors(&ModelWeights::load(&out).unwrap(), &w));
}

#[test]
fn own_stages_in_a_module_list_are_named_with_their_full_prefixes() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 119);
    let t = renamed(&w, |stage, layer| {
        let i = ["root", "upper", "lower"]
            .iter()
            .position(|s| *s == stage)
            .unwrap();
        format!("stages.{i}.{layer}")
    });
    let path = dir.path().join("list.safetensors");
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`stages.0.`, `stages.1.`, `stages.2.`"),
        "{err}"
    );
    let mapped = ImportOptions {
        stage_prefixes: vec![
            ("root".into(), "stages.0.".into()),
            ("upper".into(), "stages.1.".into()),
            ("lower".into(), "stages.2.".into()),
        ],
        ..none()
    };
    assert!(same_tensors(&import(&path, &mapped).unwrap().weights, &w));
}
