//! The `wide-subgroup` kernels at a second subgroup width. lavapipe's
//! subgroups are 8 lanes on AVX2; with `LP_NATIVE_VECTOR_WIDTH=128` llvmpipe
//! builds 4-lane subgroups, so the GEMV's `subgroupAdd` reduction (one value
//! per subgroup, by `subgroup_id`) runs over 16 subgroups a workgroup
//! instead of 8. Run through the binary, since the variable must be set
//! before the Vulkan driver loads. Fails (never skips) without lavapipe.

mod common;

use std::process::Command;

use rlcnn::pipeline::input::write_npy_windows;

use common::cli::{init_weights, s, stderr, stdout};

fn rlcnn_with_lanes(lanes_bits: &str, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(args)
        .env("LP_NATIVE_VECTOR_WIDTH", lanes_bits)
        .env("WGPU_ADAPTER_NAME", "llvmpipe")
        .output()
        .expect("run rlcnn")
}

#[test]
fn wide_subgroup_kernels_match_the_reference_with_4_lane_subgroups() {
    let info = rlcnn_with_lanes("128", &["info"]);
    assert!(
        stdout(&info).contains("subgroups of 4 lanes"),
        "this test needs lavapipe (apt-get install mesa-vulkan-drivers), whose subgroups are \
         4 lanes with LP_NATIVE_VECTOR_WIDTH=128:\n{}",
        stdout(&info)
    );
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    // 3 windows: the split-K GEMV's batches (up to 4 windows).
    let input = dir.path().join("in.npy");
    write_npy_windows(&input, &common::random_windows(3, 17)).unwrap();
    let verify = |kernels: &str| {
        rlcnn_with_lanes(
            "128",
            &[
                "verify",
                "--weights",
                s(&weights),
                "--input",
                s(&input),
                "--adapter",
                "llvmpipe",
                "--kernels",
                kernels,
            ],
        )
    };
    for kernels in ["wide-subgroup", "wide"] {
        let o = verify(kernels);
        let out = stdout(&o);
        assert!(o.status.success(), "{kernels}: {out}{}", stderr(&o));
        assert!(
            out.contains("verify: PASS") && out.contains(&format!("{kernels} kernels")),
            "{out}"
        );
    }
    // The 8-lane kernels are refused at 4 lanes, with the reason.
    let o = verify("subgroup8");
    assert!(!o.status.success());
    assert!(stderr(&o).contains("4-lane subgroups"), "{}", stderr(&o));
}
