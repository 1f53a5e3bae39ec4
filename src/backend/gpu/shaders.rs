//! The WGSL kernels: sources embedded from `shaders/`, their entry points and
//! bindings, and naga validation that needs no GPU.

/// Definitions shared by every kernel, prepended to each file.
const COMMON: &str = include_str!("../../../shaders/common.wgsl");

use super::params::Precision;

/// One operation family per file; the dense family has one weight-format
/// file per [`Precision`], prepended to `dense.wgsl`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShaderFile {
    Conv2d,
    BatchNorm,
    MaxPool,
    Dense(Precision),
    Activation,
    Routing,
    Ceiling,
    Recurrent,
}

impl ShaderFile {
    pub const ALL: [ShaderFile; 10] = [
        ShaderFile::Conv2d,
        ShaderFile::BatchNorm,
        ShaderFile::MaxPool,
        ShaderFile::Dense(Precision::F32),
        ShaderFile::Dense(Precision::F16),
        ShaderFile::Dense(Precision::Int8),
        ShaderFile::Activation,
        ShaderFile::Routing,
        ShaderFile::Ceiling,
        ShaderFile::Recurrent,
    ];

    pub fn file_name(&self) -> &'static str {
        match self {
            ShaderFile::Conv2d => "conv2d.wgsl",
            ShaderFile::BatchNorm => "batch_norm.wgsl",
            ShaderFile::MaxPool => "max_pool.wgsl",
            ShaderFile::Dense(Precision::F32) => "dense.wgsl + dense_weights_f32.wgsl",
            ShaderFile::Dense(Precision::F16) => "dense.wgsl + dense_weights_f16.wgsl",
            ShaderFile::Dense(Precision::Int8) => "dense.wgsl + dense_weights_int8.wgsl",
            ShaderFile::Activation => "activation.wgsl",
            ShaderFile::Routing => "routing.wgsl",
            ShaderFile::Ceiling => "ceiling.wgsl",
            ShaderFile::Recurrent => "recurrent.wgsl",
        }
    }

    fn body(&self) -> &'static str {
        match self {
            ShaderFile::Conv2d => include_str!("../../../shaders/conv2d.wgsl"),
            ShaderFile::BatchNorm => include_str!("../../../shaders/batch_norm.wgsl"),
            ShaderFile::MaxPool => include_str!("../../../shaders/max_pool.wgsl"),
            ShaderFile::Dense(_) => include_str!("../../../shaders/dense.wgsl"),
            ShaderFile::Activation => include_str!("../../../shaders/activation.wgsl"),
            ShaderFile::Routing => include_str!("../../../shaders/routing.wgsl"),
            ShaderFile::Ceiling => include_str!("../../../shaders/ceiling.wgsl"),
            ShaderFile::Recurrent => include_str!("../../../shaders/recurrent.wgsl"),
        }
    }

    /// A file prepended to the body, if any.
    fn prelude(&self) -> &'static str {
        match self {
            ShaderFile::Dense(Precision::F32) => {
                include_str!("../../../shaders/dense_weights_f32.wgsl")
            }
            ShaderFile::Dense(Precision::F16) => {
                include_str!("../../../shaders/dense_weights_f16.wgsl")
            }
            ShaderFile::Dense(Precision::Int8) => {
                include_str!("../../../shaders/dense_weights_int8.wgsl")
            }
            _ => "",
        }
    }

    /// The complete WGSL module: the common definitions, the prelude, then the file.
    pub fn source(&self) -> String {
        format!("{COMMON}\n{}\n{}", self.prelude(), self.body())
    }
}

/// One compute entry point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    Conv2d,
    BatchNorm,
    MaxPool,
    Dense(Precision),
    Relu,
    SigmoidHead,
    SoftmaxHead,
    Route,
    CopyVec4,
    FmaLoop,
    Recurrent,
}

impl Kernel {
    pub const ALL: [Kernel; 13] = [
        Kernel::Conv2d,
        Kernel::BatchNorm,
        Kernel::MaxPool,
        Kernel::Dense(Precision::F32),
        Kernel::Dense(Precision::F16),
        Kernel::Dense(Precision::Int8),
        Kernel::Relu,
        Kernel::SigmoidHead,
        Kernel::SoftmaxHead,
        Kernel::Route,
        Kernel::CopyVec4,
        Kernel::FmaLoop,
        Kernel::Recurrent,
    ];

    pub fn file(&self) -> ShaderFile {
        match self {
            Kernel::Conv2d => ShaderFile::Conv2d,
            Kernel::BatchNorm => ShaderFile::BatchNorm,
            Kernel::MaxPool => ShaderFile::MaxPool,
            Kernel::Dense(precision) => ShaderFile::Dense(*precision),
            Kernel::Relu | Kernel::SigmoidHead | Kernel::SoftmaxHead => ShaderFile::Activation,
            Kernel::Route => ShaderFile::Routing,
            Kernel::CopyVec4 | Kernel::FmaLoop => ShaderFile::Ceiling,
            Kernel::Recurrent => ShaderFile::Recurrent,
        }
    }

    pub fn entry_point(&self) -> &'static str {
        match self {
            Kernel::Conv2d => "conv2d",
            Kernel::BatchNorm => "batch_norm",
            Kernel::MaxPool => "max_pool",
            Kernel::Dense(_) => "dense",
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
            Kernel::Conv2d => &[0, 1, 2, 3, 4, 5, 6],
            Kernel::BatchNorm => &[0, 1, 2, 3, 4],
            Kernel::MaxPool => &[0, 1, 2, 3],
            Kernel::Dense(Precision::Int8) => &[0, 1, 2, 3, 4, 5, 6],
            Kernel::Dense(_) => &[0, 1, 2, 3, 4, 5],
            Kernel::Relu => &[0, 1, 3],
            Kernel::SigmoidHead | Kernel::SoftmaxHead => &[0, 1, 2, 3, 4],
            Kernel::Route => &[0, 1, 2, 3, 4, 5],
            Kernel::CopyVec4 => &[0, 1, 2],
            Kernel::FmaLoop => &[0, 2],
            Kernel::Recurrent => &[0, 1, 2, 3, 4, 5, 6, 7, 8],
        }
    }
}

/// Parses and validates one shader file with naga, as wgpu would before
/// creating a pipeline. Returns the message naga gives, naming the file.
pub fn validate(file: ShaderFile) -> Result<naga::Module, String> {
    let source = file.source();
    let module = naga::front::wgsl::parse_str(&source)
        .map_err(|e| format!("{}: {}", file.file_name(), e.emit_to_string(&source)))?;
    // unpack2x16float (f16 dense weights) needs this capability, which
    // wgpu grants on Vulkan, Metal and DX12; no `shader-f16` feature.
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::SHADER_FLOAT16_IN_FLOAT32,
    )
    .validate(&module)
    .map_err(|e| format!("{}: {}", file.file_name(), e.emit_to_string(&source)))?;
    Ok(module)
}
