//! The tables `tests/shaders.rs` checks the WGSL against: every constant
//! the host and the kernels share, and every parameter block's layout.

use crate::backend::lowering::Precision;

use super::super::shaders::{ShaderFile, ROUTE_WORKGROUP, WORKGROUP};
use super::blocks::{
    ActivationParams, BatchNormParams, CeilingParams, Conv2dParams, DenseParams, MaxPoolParams,
    PlanEntry, RecurrentParams, RoutingParams, MAX_LEAVES, NONE, RECURRENT_MAX_HIDDEN,
};
use super::dispatch::{
    CONV_CO_BLOCK, CONV_GEMM_GROUPS, CONV_GEMM_QUADS, CONV_POS_BLOCK, DENSE_GEMM_TILE, DENSE_ROWS,
    DENSE_SUBGROUP_BLOCK_ROWS, DENSE_SUBGROUP_TILE, DENSE_TILE, GEMV_ROWS, GEMV_WINDOWS,
    MAX_WORKGROUPS, SUBGROUP_LANES,
};

/// A constant both sides use, with the shader file that declares it.
pub struct SharedConstant {
    /// Its name in the WGSL.
    pub wgsl: &'static str,
    /// The WGSL file the constant appears in.
    pub file: ShaderFile,
    /// Its value.
    pub value: u32,
}

const fn shared(wgsl: &'static str, file: ShaderFile, value: u32) -> SharedConstant {
    SharedConstant { wgsl, file, value }
}

/// Every constant the host and the kernels must agree on; `tests/shaders.rs`
/// reads each file through naga and compares the values.
pub const SHARED_CONSTANTS: [SharedConstant; 20] = [
    // common.wgsl is prepended to every file.
    shared("WORKGROUP", ShaderFile::BatchNorm, WORKGROUP),
    shared("NONE", ShaderFile::BatchNorm, NONE),
    shared("CO_BLOCK", ShaderFile::Conv2d, CONV_CO_BLOCK),
    shared("POS_BLOCK", ShaderFile::Conv2d, CONV_POS_BLOCK),
    shared("CO_BLOCK", ShaderFile::Conv2dSubgroup, CONV_CO_BLOCK),
    shared("SUBGROUP_LANES", ShaderFile::Conv2dSubgroup, SUBGROUP_LANES),
    shared("TILE", ShaderFile::Dense(Precision::F32), DENSE_TILE),
    shared("ROWS", ShaderFile::Dense(Precision::F32), DENSE_ROWS),
    shared(
        "SUBGROUP_LANES",
        ShaderFile::DenseSubgroup(Precision::F32),
        SUBGROUP_LANES,
    ),
    shared(
        "BLOCK_ROWS",
        ShaderFile::DenseSubgroup(Precision::F32),
        DENSE_SUBGROUP_BLOCK_ROWS,
    ),
    shared(
        "BLOCK_WINDOWS",
        ShaderFile::DenseSubgroup(Precision::F32),
        DENSE_SUBGROUP_TILE,
    ),
    shared(
        "MAX_HIDDEN",
        ShaderFile::Recurrent,
        RECURRENT_MAX_HIDDEN as u32,
    ),
    shared("MAX_LEAVES", ShaderFile::Routing, MAX_LEAVES),
    shared("MAX_X", ShaderFile::Routing, MAX_WORKGROUPS),
    shared("ROUTE_WG", ShaderFile::Routing, ROUTE_WORKGROUP),
    shared(
        "GEMV_ROWS",
        ShaderFile::DenseGemv(Precision::F32),
        GEMV_ROWS,
    ),
    shared(
        "GEMV_WINDOWS",
        ShaderFile::DenseGemv(Precision::F32),
        GEMV_WINDOWS,
    ),
    shared(
        "GEMM_TILE",
        ShaderFile::DenseGemm(Precision::F32),
        DENSE_GEMM_TILE,
    ),
    shared("GEMM_GROUPS", ShaderFile::Conv2dGemm, CONV_GEMM_GROUPS),
    shared("GEMM_QUADS", ShaderFile::Conv2dGemm, CONV_GEMM_QUADS),
];

/// A `#[repr(C)]` parameter block and its WGSL twin: the struct's name,
/// size and each named member's offset, as Rust lays them out.
pub struct UniformLayout {
    /// The WGSL struct's name.
    pub name: &'static str,
    /// The WGSL file that declares it.
    pub file: ShaderFile,
    /// Its size in bytes, as the Rust mirror has it.
    pub size: usize,
    /// Its members and their offsets, in bytes.
    pub members: Vec<(&'static str, usize)>,
}

macro_rules! uniform_layout {
    ($ty:ty, $name:literal in $file:expr; $($field:ident),+ $(,)?) => {
        UniformLayout {
            name: $name,
            file: $file,
            size: std::mem::size_of::<$ty>(),
            members: vec![$((stringify!($field), std::mem::offset_of!($ty, $field))),+],
        }
    };
}

/// Every parameter block the host uploads, for comparison with the WGSL
/// structs (`tests/shaders.rs`; padding members are compared by size only).
pub fn uniform_layouts() -> Vec<UniformLayout> {
    let dense = ShaderFile::Dense(Precision::F32);
    vec![
        uniform_layout!(Conv2dParams, "Conv2dParams" in ShaderFile::Conv2d;
            in_channels, height, width, out_channels, kernel, padding, out_height,
            out_width, batch_slot, gather_offset, relu, pool, pooled_height, pooled_width,
            pool_pad_top, pool_pad_left, k_slices),
        uniform_layout!(BatchNormParams, "BatchNormParams" in ShaderFile::BatchNorm;
            channels, plane, batch_slot, relu),
        uniform_layout!(MaxPoolParams, "MaxPoolParams" in ShaderFile::MaxPool;
            channels, height, width, out_height, out_width, size, stride, pad_top,
            pad_left, batch_slot),
        uniform_layout!(RecurrentParams, "RecurrentParams" in ShaderFile::Recurrent;
            steps, input_size, hidden, cell, reverse, out_stride, out_offset, zero_tail,
            batch_slot, gather_offset),
        uniform_layout!(DenseParams, "DenseParams" in dense;
            in_features, out_features, batch_slot, relu, splits),
        uniform_layout!(ActivationParams, "ActivationParams" in ShaderFile::Activation;
            per_window, batch_slot, scatter_offset, result_offset, leaf_slot, leaf_id,
            result_stride, logit_offset),
        uniform_layout!(RoutingParams, "RoutingParams" in ShaderFile::Routing;
            result_stride, list_stride, plan_len, threshold, leaves, root_classes),
        uniform_layout!(PlanEntry, "PlanEntry" in ShaderFile::Routing;
            mode, per_window, divisor, fixed_x, leaf),
        uniform_layout!(CeilingParams, "CeilingParams" in ShaderFile::Ceiling; n),
    ]
}
