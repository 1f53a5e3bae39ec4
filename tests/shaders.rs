//! Every WGSL file parses and validates with naga, and agrees with the Rust
//! side on every shared constant, parameter block and workgroup size; no
//! GPU needed.

use std::collections::HashMap;

use rlcnn::backend::gpu::params::{
    uniform_layouts, GEMM_WORKGROUP, ROUTE_WORKGROUP, SHARED_CONSTANTS, WORKGROUP,
};
use rlcnn::backend::gpu::shaders::{
    validate, validate_native_f16, validate_source, Kernel, ShaderFile,
};

#[test]
fn every_shader_validates_with_naga() {
    for file in ShaderFile::all() {
        if let Err(e) = validate(file) {
            panic!("{e}");
        }
    }
}

#[test]
fn the_f16_weight_modules_validate_with_native_f16_and_declare_f16_arrays() {
    let mut native = 0;
    for file in ShaderFile::all() {
        let module = validate_native_f16(file).unwrap_or_else(|e| panic!("{e}"));
        let has_f16_array = module.types.iter().any(|(_, t)| match &t.inner {
            naga::TypeInner::Array { base, .. } => matches!(
                module.types[*base].inner,
                naga::TypeInner::Vector {
                    scalar: naga::Scalar {
                        kind: naga::ScalarKind::Float,
                        width: 2
                    },
                    ..
                }
            ),
            _ => false,
        });
        // Only the f16 dense modules change, and those read f16 arrays.
        assert_eq!(
            has_f16_array,
            file.has_f16_weights(),
            "{}",
            file.file_name()
        );
        native += has_f16_array as usize;
        if !file.has_f16_weights() {
            assert_eq!(
                file.source_with(true),
                file.source(),
                "{}",
                file.file_name()
            );
        }
    }
    assert_eq!(native, 5, "every f16 dense module has a native form");
}

#[test]
fn every_kernel_entry_point_exists_in_its_file_and_every_entry_point_is_a_kernel() {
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
    // The other way round: a kernel added to a file but not to Kernel::ALL
    // would never get a pipeline.
    for file in ShaderFile::all() {
        for entry in validate(file).unwrap().entry_points {
            assert!(
                Kernel::ALL
                    .iter()
                    .any(|k| k.file() == file && k.entry_point() == entry.name),
                "{}: entry point {} is not in Kernel::ALL",
                file.file_name(),
                entry.name
            );
        }
    }
}

#[test]
fn a_broken_shader_is_reported_with_its_file_name() {
    let file = ShaderFile::BatchNorm;
    // The real source with one statement broken, reported as the file.
    let broken = file
        .source()
        .replacen("fn batch_norm(", "fn batch_norm((", 1);
    assert_ne!(broken, file.source(), "the test must change the source");
    let err = validate_source(&file.file_name(), &broken, false).unwrap_err();
    assert!(
        err.starts_with("batch_norm.wgsl: "),
        "the message names the file: {err}"
    );
    // A shader that parses but does not validate (a type error) is caught
    // by the validator, not only the parser, and named the same way.
    let mistyped = file.source().replacen(
        "fn linear_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {\n    return gid.x",
        "fn linear_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {\n    return 1.5 + gid.x",
        1,
    );
    assert_ne!(mistyped, file.source(), "the test must change the source");
    let err = validate_source(&file.file_name(), &mistyped, false).unwrap_err();
    assert!(err.starts_with("batch_norm.wgsl: "), "{err}");
    // The unbroken source passes the same call.
    validate_source(&file.file_name(), &file.source(), false).unwrap();
}

/// A module's `const NAME: u32 = …;` values.
fn constants(module: &naga::Module) -> HashMap<String, u32> {
    module
        .constants
        .iter()
        .filter_map(|(_, c)| {
            let name = c.name.clone()?;
            match module.global_expressions[c.init] {
                naga::Expression::Literal(naga::Literal::U32(v)) => Some((name, v)),
                naga::Expression::Literal(naga::Literal::I32(v)) => Some((name, v as u32)),
                naga::Expression::Literal(naga::Literal::AbstractInt(v)) => Some((name, v as u32)),
                _ => None,
            }
        })
        .collect()
}

#[test]
fn shared_constants_have_the_same_value_in_rust_and_wgsl() {
    for constant in SHARED_CONSTANTS {
        let module = validate(constant.file).unwrap();
        let values = constants(&module);
        let value = values.get(constant.wgsl).unwrap_or_else(|| {
            panic!(
                "{} declares no u32 constant {}",
                constant.file.file_name(),
                constant.wgsl
            )
        });
        assert_eq!(
            *value,
            constant.value,
            "{} in {}: WGSL says {value}, Rust {}",
            constant.wgsl,
            constant.file.file_name(),
            constant.value
        );
    }
}

#[test]
fn every_parameter_block_has_the_layout_of_its_wgsl_struct() {
    let layouts = uniform_layouts();
    for layout in &layouts {
        let module = validate(layout.file).unwrap();
        let (members, span) = module
            .types
            .iter()
            .find_map(|(_, t)| match &t.inner {
                naga::TypeInner::Struct { members, span }
                    if t.name.as_deref() == Some(layout.name) =>
                {
                    Some((members.clone(), *span))
                }
                _ => None,
            })
            .unwrap_or_else(|| panic!("{} has no struct {}", layout.file.file_name(), layout.name));
        assert_eq!(
            span as usize, layout.size,
            "{}: WGSL size {span}, Rust {}",
            layout.name, layout.size
        );
        let named: Vec<(String, usize)> = members
            .iter()
            .filter_map(|m| {
                let name = m.name.clone()?;
                (!name.starts_with('_')).then_some((name, m.offset as usize))
            })
            .collect();
        let rust: Vec<(String, usize)> = layout
            .members
            .iter()
            .map(|(n, o)| (n.to_string(), *o))
            .collect();
        assert_eq!(
            named, rust,
            "{}: (member, offset) in WGSL vs Rust",
            layout.name
        );
    }
    // Every WGSL struct used as a uniform has a Rust twin in the list.
    for file in ShaderFile::all() {
        let module = validate(file).unwrap();
        for (_, var) in module.global_variables.iter() {
            if var.space != naga::AddressSpace::Uniform {
                continue;
            }
            let name = module.types[var.ty].name.clone().unwrap_or_default();
            assert!(
                layouts.iter().any(|l| l.name == name),
                "{}: uniform struct {name} has no Rust layout in uniform_layouts()",
                file.file_name()
            );
        }
    }
}

#[test]
fn every_kernel_runs_the_workgroup_size_the_host_dispatches_for() {
    for kernel in Kernel::ALL {
        let module = validate(kernel.file()).unwrap();
        let entry = module
            .entry_points
            .iter()
            .find(|e| e.name == kernel.entry_point())
            .unwrap();
        // The routing kernel is one workgroup of its own size, the GEMMs
        // 256, every other kernel WORKGROUP invocations per workgroup. The
        // profile's invocation counts use the same figure.
        assert_eq!(
            entry.workgroup_size,
            [kernel.workgroup_invocations(), 1, 1],
            "{}",
            kernel.entry_point()
        );
        let want = match kernel {
            Kernel::Route => ROUTE_WORKGROUP,
            Kernel::Conv2dGemm | Kernel::DenseGemm(_) => GEMM_WORKGROUP,
            _ => WORKGROUP,
        };
        assert_eq!(kernel.workgroup_invocations(), want, "{kernel:?}");
    }
}
