// Dense weights stored as f16, read as WGSL `f16` where the adapter has
// wgpu's SHADER_F16 feature (the module then starts with `enable f16;`).
// The same bytes as dense_weights_f16.wgsl's packed pairs (low half first
// is little-endian f16 order), so one upload serves both; the hardware
// converts on load instead of two unpack2x16float calls per vec4.
@group(0) @binding(3) var<storage, read> weight: array<vec4<f16>>;

fn load_w(row: u32, i: u32) -> vec4<f32> {
    return vec4<f32>(weight[row * (p.in_features / 4u) + i]);
}
