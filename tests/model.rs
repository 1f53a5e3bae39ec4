//! The model description: parameter counts and shapes as in the paper.

use rlcnn::core::model::{Architecture, Head, Layer, MapShape, Model, Shape};

fn counts(stage: &rlcnn::core::model::Stage) -> Vec<usize> {
    stage
        .layers
        .iter()
        .map(Layer::parameter_count)
        .filter(|&n| n > 0)
        .collect()
}

#[test]
fn rl_cnn_parameter_counts_match_table_3() {
    let model = Model::new(Architecture::RlCnn);
    model.validate().unwrap();
    assert_eq!(
        counts(&model.root),
        vec![640, 256, 36_928, 256, 13_108_224, 131_200, 129]
    );
    for leaf in &model.leaves {
        assert_eq!(counts(leaf), vec![640, 256, 36_928, 256, 13_108_224, 4_100]);
    }
    assert_eq!(model.leaves[0].name, "upper");
    assert_eq!(model.leaves[1].name, "lower");
}

#[test]
fn feature_map_shapes_are_400x6_to_200x3_to_100x2() {
    let model = Model::new(Architecture::RlCnn);
    let shapes = model.root.shapes().unwrap();
    let maps: Vec<MapShape> = shapes
        .iter()
        .filter_map(|s| match s {
            Shape::Map(m) => Some(*m),
            _ => None,
        })
        .collect();
    let hw: Vec<(usize, usize, usize)> = maps
        .iter()
        .map(|m| (m.height, m.width, m.channels))
        .collect();
    assert!(hw.contains(&(400, 6, 64)));
    assert!(hw.contains(&(200, 3, 64)));
    assert_eq!(*hw.last().unwrap(), (100, 2, 64));
    assert!(shapes.contains(&Shape::Vector(12_800)));
    assert_eq!(model.root.head(), Some(Head::Binary));
    assert_eq!(model.leaves[0].head(), Some(Head::Classes(4)));
}

#[test]
fn baselines_are_single_stage_eight_region_models() {
    let dcnn = Model::new(Architecture::Dcnn);
    dcnn.validate().unwrap();
    assert!(dcnn.leaves.is_empty());
    assert!(!dcnn.has_batch_norm());
    // Table 2 with an 8-region head: 640, 36 928, 13 108 224, 1024·8 + 8.
    assert_eq!(counts(&dcnn.root), vec![640, 36_928, 13_108_224, 8_200]);
    let bn = Model::new(Architecture::BnDcnn);
    bn.validate().unwrap();
    assert!(bn.has_batch_norm());
    assert_eq!(
        counts(&bn.root),
        vec![640, 256, 36_928, 256, 13_108_224, 8_200]
    );
}

#[test]
fn recurrent_baselines_have_30_units_and_pytorch_tensor_names() {
    // (architecture, parameters): gates·30·(6 + 30) + 2·gates·30 per
    // direction, then the dense 8-way head.
    for (arch, recurrent, head) in [
        (Architecture::Lstm, 4_560, 248),
        (Architecture::BiLstm, 9_120, 488),
        (Architecture::Gru, 3_420, 248),
        (Architecture::BiGru, 6_840, 488),
    ] {
        let model = Model::new(arch);
        model.validate().unwrap();
        assert!(model.leaves.is_empty() && !model.has_batch_norm());
        assert_eq!(counts(&model.root), vec![recurrent, head], "{arch}");
        let shapes = model.root.shapes().unwrap();
        let features = if arch.recurrent().unwrap().1 { 60 } else { 30 };
        assert_eq!(
            shapes[0],
            rlcnn::core::model::Shape::Vector(features),
            "{arch}"
        );
        let names: Vec<String> = model.root.tensors().into_iter().map(|t| t.name).collect();
        assert!(names.contains(&"root.rnn.weight_hh_l0".to_string()));
        assert_eq!(
            names.contains(&"root.rnn.bias_ih_l0_reverse".to_string()),
            arch.recurrent().unwrap().1,
            "{arch}"
        );
        assert_eq!(Architecture::parse(arch.as_str()), Some(arch));
    }
    let mut model = Model::new(Architecture::Gru);
    model.root.input.width = 5;
    let err = model.validate().unwrap_err();
    assert!(err.contains("6 features"), "{err}");
}

#[test]
fn inconsistent_descriptions_are_refused() {
    let mut model = Model::new(Architecture::RlCnn);
    model.root.layers[0] = Layer::conv("conv1", 2, 64);
    let err = model.validate().unwrap_err();
    assert!(err.contains("expects 2 input channels"), "{err}");

    let mut model = Model::new(Architecture::RlCnn);
    model.leaves.pop();
    assert!(model.validate().is_err());
}

#[test]
fn tensor_names_follow_pytorch_state_dict() {
    let model = Model::new(Architecture::RlCnn);
    let names: Vec<String> = model
        .stages()
        .flat_map(|s| s.tensors())
        .map(|t| t.name)
        .collect();
    for expected in [
        "root.conv1.weight",
        "root.bn1.running_var",
        "root.fc3.bias",
        "upper.fc2.weight",
        "lower.conv2.weight",
    ] {
        assert!(names.iter().any(|n| n == expected), "{expected} missing");
    }
    let fc1 = model
        .root
        .tensors()
        .into_iter()
        .find(|t| t.name == "root.fc1.weight")
        .unwrap();
    assert_eq!(fc1.shape, vec![1024, 12_800]);
}
