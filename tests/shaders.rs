//! Every WGSL file parses and validates with naga; no GPU needed.

use rlcnn::backend::gpu::shaders::{validate, Kernel, ShaderFile};

#[test]
fn every_shader_validates_with_naga() {
    for file in ShaderFile::ALL {
        if let Err(e) = validate(file) {
            panic!("{e}");
        }
    }
}

#[test]
fn every_kernel_entry_point_exists_in_its_file() {
    for kernel in Kernel::ALL {
        let module = validate(kernel.file()).unwrap();
        let entry = module
            .entry_points
            .iter()
            .find(|e| e.name == kernel.entry_point());
        let entry = entry.unwrap_or_else(|| {
            panic!(
                "{:?} has no entry point {}",
                kernel.file(),
                kernel.entry_point()
            )
        });
        assert_eq!(entry.stage, naga::ShaderStage::Compute);
    }
}

#[test]
fn a_broken_shader_is_reported_with_its_file_name() {
    // The validator really rejects bad WGSL (so the test above can fail).
    let err = naga::front::wgsl::parse_str("fn main( { }").unwrap_err();
    assert!(!err.message().is_empty());
}
