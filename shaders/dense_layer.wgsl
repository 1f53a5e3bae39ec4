// What the dense kernels (dense.wgsl, dense_subgroup.wgsl, dense_gemv.wgsl,
// dense_gemm.wgsl) share: the parameter block, the bindings other than the
// weights, the output store and the 4-row product.

struct DenseParams {
    in_features: u32,
    out_features: u32,
    batch_slot: u32,
    relu: u32,
    // dense_gemv.wgsl only: the K slices partial sums are split into.
    splits: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: DenseParams;
@group(0) @binding(1) var<storage, read> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read> input: array<vec4<f32>>;
// Binding 3 (the weights) and `load_w` come from the dense_weights_*.wgsl
// file of the engine's precision.
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read_write> output: array<f32>;

// out[window][row] = act(sum + bias[row]).
fn store_output(window: u32, row: u32, sum: f32) {
    var v = sum + bias[row];
    if p.relu != 0u {
        v = max(v, 0.0);
    }
    output[window * p.out_features + row] = v;
}

// The 4 rows' products with one input vec4.
fn rows4(w0: vec4<f32>, w1: vec4<f32>, w2: vec4<f32>, w3: vec4<f32>, x: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(dot(w0, x), dot(w1, x), dot(w2, x), dot(w3, x));
}
