//! The WGSL kernels: sources embedded from `shaders/`, their entry points and
//! bindings, and naga validation that needs no GPU.

/// Definitions shared by every kernel, prepended to each file.
const COMMON: &str = include_str!("../../../shaders/common.wgsl");

use super::params::{Precision, ROUTE_WORKGROUP, WORKGROUP};

/// One operation family per file. The dense and conv families have two
/// kernels each, a portable one and one for 8-lane subgroups
/// (`*_subgroup.wgsl`), sharing a prepended `*_layer.wgsl`; the dense ones
/// are also prepended with one weight-format file per [`Precision`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShaderFile {
    /// Conv2d.wgsl.
    Conv2d,
    /// Conv2d_subgroup.wgsl.
    Conv2dSubgroup,
    /// Batch_norm.wgsl.
    BatchNorm,
    /// Max_pool.wgsl.
    MaxPool,
    /// Dense.wgsl with the weight format of a precision.
    Dense(Precision),
    /// Dense_subgroup.wgsl with the weight format of a precision.
    DenseSubgroup(Precision),
    /// Activation.wgsl (ReLU and the heads).
    Activation,
    /// Routing.wgsl.
    Routing,
    /// Ceiling.wgsl (micro-kernels for the ceilings).
    Ceiling,
    /// Recurrent.wgsl (LSTM and GRU).
    Recurrent,
}

impl ShaderFile {
    /// Every file, in the order of the kernels ([`Kernel::ALL`], the one
    /// list): a file exists to hold kernels.
    pub fn all() -> Vec<ShaderFile> {
        let mut files = Vec::new();
        for kernel in Kernel::ALL {
            if !files.contains(&kernel.file()) {
                files.push(kernel.file());
            }
        }
        files
    }

    /// The file's name under `shaders/`.
    pub fn file_name(&self) -> &'static str {
        match self {
            ShaderFile::Conv2d => "conv2d.wgsl",
            ShaderFile::Conv2dSubgroup => "conv2d_subgroup.wgsl",
            ShaderFile::BatchNorm => "batch_norm.wgsl",
            ShaderFile::MaxPool => "max_pool.wgsl",
            ShaderFile::Dense(Precision::F32) => "dense.wgsl + dense_weights_f32.wgsl",
            ShaderFile::Dense(Precision::F16) => "dense.wgsl + dense_weights_f16.wgsl",
            ShaderFile::Dense(Precision::Int8) => "dense.wgsl + dense_weights_int8.wgsl",
            ShaderFile::DenseSubgroup(Precision::F32) => {
                "dense_subgroup.wgsl + dense_weights_f32.wgsl"
            }
            ShaderFile::DenseSubgroup(Precision::F16) => {
                "dense_subgroup.wgsl + dense_weights_f16.wgsl"
            }
            ShaderFile::DenseSubgroup(Precision::Int8) => {
                "dense_subgroup.wgsl + dense_weights_int8.wgsl"
            }
            ShaderFile::Activation => "activation.wgsl",
            ShaderFile::Routing => "routing.wgsl",
            ShaderFile::Ceiling => "ceiling.wgsl",
            ShaderFile::Recurrent => "recurrent.wgsl",
        }
    }

    fn body(&self) -> &'static str {
        match self {
            ShaderFile::Conv2d => include_str!("../../../shaders/conv2d.wgsl"),
            ShaderFile::Conv2dSubgroup => include_str!("../../../shaders/conv2d_subgroup.wgsl"),
            ShaderFile::BatchNorm => include_str!("../../../shaders/batch_norm.wgsl"),
            ShaderFile::MaxPool => include_str!("../../../shaders/max_pool.wgsl"),
            ShaderFile::Dense(_) => include_str!("../../../shaders/dense.wgsl"),
            ShaderFile::DenseSubgroup(_) => include_str!("../../../shaders/dense_subgroup.wgsl"),
            ShaderFile::Activation => include_str!("../../../shaders/activation.wgsl"),
            ShaderFile::Routing => include_str!("../../../shaders/routing.wgsl"),
            ShaderFile::Ceiling => include_str!("../../../shaders/ceiling.wgsl"),
            ShaderFile::Recurrent => include_str!("../../../shaders/recurrent.wgsl"),
        }
    }

    /// Files prepended to the body, if any.
    fn prelude(&self) -> [&'static str; 2] {
        const LAYER: &str = include_str!("../../../shaders/dense_layer.wgsl");
        match self {
            ShaderFile::Dense(p) | ShaderFile::DenseSubgroup(p) => [
                match p {
                    Precision::F32 => include_str!("../../../shaders/dense_weights_f32.wgsl"),
                    Precision::F16 => include_str!("../../../shaders/dense_weights_f16.wgsl"),
                    Precision::Int8 => include_str!("../../../shaders/dense_weights_int8.wgsl"),
                },
                LAYER,
            ],
            ShaderFile::Conv2d | ShaderFile::Conv2dSubgroup => {
                [include_str!("../../../shaders/conv2d_layer.wgsl"), ""]
            }
            _ => ["", ""],
        }
    }

    /// Whether the file needs wgpu's `SUBGROUP` feature.
    pub fn needs_subgroups(&self) -> bool {
        matches!(
            self,
            ShaderFile::DenseSubgroup(_) | ShaderFile::Conv2dSubgroup
        )
    }

    /// The complete WGSL module: the common definitions, the preludes, then the file.
    pub fn source(&self) -> String {
        let [a, b] = self.prelude();
        format!("{COMMON}\n{a}\n{b}\n{}", self.body())
    }
}

/// One compute entry point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// The portable convolution.
    Conv2d,
    /// The convolution for 8-lane subgroups.
    Conv2dSubgroup,
    /// Batch normalization (inference).
    BatchNorm,
    /// Max pooling.
    MaxPool,
    /// The portable dense layer, weights in a precision.
    Dense(Precision),
    /// The dense layer for 8-lane subgroups, weights in a precision.
    DenseSubgroup(Precision),
    /// ReLU.
    Relu,
    /// The sigmoid head (RL-CNN's root).
    SigmoidHead,
    /// The softmax head.
    SoftmaxHead,
    /// Routing windows to the leaves.
    Route,
    /// The bandwidth micro-kernel.
    CopyVec4,
    /// The FMA micro-kernel.
    FmaLoop,
    /// An LSTM or GRU layer.
    Recurrent,
}

impl Kernel {
    /// Invocations per workgroup (the WGSL `@workgroup_size`): the routing
    /// kernel's own [`ROUTE_WORKGROUP`], [`WORKGROUP`] for every other.
    pub fn workgroup_invocations(self) -> u32 {
        match self {
            Kernel::Route => ROUTE_WORKGROUP,
            _ => WORKGROUP,
        }
    }

    /// Every kernel; the shader files are derived from it ([`ShaderFile::all`]).
    pub const ALL: [Kernel; 17] = [
        Kernel::Conv2d,
        Kernel::Conv2dSubgroup,
        Kernel::BatchNorm,
        Kernel::MaxPool,
        Kernel::Dense(Precision::F32),
        Kernel::Dense(Precision::F16),
        Kernel::Dense(Precision::Int8),
        Kernel::DenseSubgroup(Precision::F32),
        Kernel::DenseSubgroup(Precision::F16),
        Kernel::DenseSubgroup(Precision::Int8),
        Kernel::Relu,
        Kernel::SigmoidHead,
        Kernel::SoftmaxHead,
        Kernel::Route,
        Kernel::CopyVec4,
        Kernel::FmaLoop,
        Kernel::Recurrent,
    ];

    /// The WGSL file holding the kernel.
    pub fn file(&self) -> ShaderFile {
        match self {
            Kernel::Conv2d => ShaderFile::Conv2d,
            Kernel::Conv2dSubgroup => ShaderFile::Conv2dSubgroup,
            Kernel::BatchNorm => ShaderFile::BatchNorm,
            Kernel::MaxPool => ShaderFile::MaxPool,
            Kernel::Dense(precision) => ShaderFile::Dense(*precision),
            Kernel::DenseSubgroup(precision) => ShaderFile::DenseSubgroup(*precision),
            Kernel::Relu | Kernel::SigmoidHead | Kernel::SoftmaxHead => ShaderFile::Activation,
            Kernel::Route => ShaderFile::Routing,
            Kernel::CopyVec4 | Kernel::FmaLoop => ShaderFile::Ceiling,
            Kernel::Recurrent => ShaderFile::Recurrent,
        }
    }

    /// Its entry point's name.
    pub fn entry_point(&self) -> &'static str {
        match self {
            Kernel::Conv2d => "conv2d",
            Kernel::Conv2dSubgroup => "conv2d_subgroup",
            Kernel::BatchNorm => "batch_norm",
            Kernel::MaxPool => "max_pool",
            Kernel::Dense(_) => "dense",
            Kernel::DenseSubgroup(_) => "dense_subgroup",
            Kernel::Relu => "relu",
            Kernel::SigmoidHead => "sigmoid_head",
            Kernel::SoftmaxHead => "softmax_head",
            Kernel::Route => "route",
            Kernel::CopyVec4 => "copy_vec4",
            Kernel::FmaLoop => "fma_loop",
            Kernel::Recurrent => "recurrent",
        }
    }

    /// The binding numbers the entry point uses, in order; bind groups list
    /// their buffers in this order (binding 0 is always the uniform params).
    pub fn bindings(&self) -> &'static [u32] {
        match self {
            Kernel::Conv2d | Kernel::Conv2dSubgroup => &[0, 1, 2, 3, 4, 5, 6],
            Kernel::BatchNorm => &[0, 1, 2, 3, 4],
            Kernel::MaxPool => &[0, 1, 2, 3],
            Kernel::Dense(Precision::Int8) | Kernel::DenseSubgroup(Precision::Int8) => {
                &[0, 1, 2, 3, 4, 5, 6]
            }
            Kernel::Dense(_) | Kernel::DenseSubgroup(_) => &[0, 1, 2, 3, 4, 5],
            Kernel::Relu => &[0, 1, 3],
            Kernel::SigmoidHead | Kernel::SoftmaxHead => &[0, 1, 2, 3, 4],
            Kernel::Route => &[0, 1, 2, 3, 4, 5],
            Kernel::CopyVec4 => &[0, 1, 2],
            Kernel::FmaLoop => &[0, 2],
            Kernel::Recurrent => &[0, 1, 2, 3, 4, 5, 6, 7, 8],
        }
    }
}

impl super::params::KernelVariant {
    /// The convolution kernel of this variant.
    pub fn conv_kernel(&self) -> Kernel {
        match self {
            super::params::KernelVariant::Tiled => Kernel::Conv2d,
            super::params::KernelVariant::Subgroup8 => Kernel::Conv2dSubgroup,
        }
    }
}

/// Parses and validates one shader file with naga, as wgpu would before
/// creating a pipeline. Returns the message naga gives, naming the file.
pub fn validate(file: ShaderFile) -> Result<naga::Module, String> {
    validate_source(file.file_name(), &file.source(), file.needs_subgroups())
}

/// [`validate`] for any WGSL `source`, reported as `name`, with the
/// capabilities wgpu grants the kernels (and subgroups where `subgroups`).
pub fn validate_source(name: &str, source: &str, subgroups: bool) -> Result<naga::Module, String> {
    let module = naga::front::wgsl::parse_str(source)
        .map_err(|e| format!("{name}: {}", e.emit_to_string(source)))?;
    // unpack2x16float (f16 dense weights) needs this capability, which
    // wgpu grants on Vulkan, Metal and DX12; no `shader-f16` feature.
    let mut capabilities = naga::valid::Capabilities::SHADER_FLOAT16_IN_FLOAT32;
    if subgroups {
        // What wgpu's SUBGROUP feature grants compute shaders.
        capabilities |= naga::valid::Capabilities::SUBGROUP;
    }
    let mut validator =
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), capabilities);
    if subgroups {
        validator
            .subgroup_stages(naga::valid::ShaderStages::COMPUTE)
            .subgroup_operations(naga::valid::SubgroupOperationSet::all());
    }
    validator
        .validate(&module)
        .map_err(|e| format!("{name}: {}", e.emit_to_string(source)))?;
    Ok(module)
}
