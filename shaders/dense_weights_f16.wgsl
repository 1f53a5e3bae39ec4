// Dense weights stored as f16, two per u32 (low half first), unpacked to f32
// in the shader: unpack2x16float needs no `shader-f16` feature. Half the bytes
// of f32, the same f32 accumulation.
@group(0) @binding(3) var<storage, read> weight: array<vec2<u32>>;

fn load_w(row: u32, i: u32) -> vec4<f32> {
    let packed = weight[row * (p.in_features / 4u) + i];
    return vec4<f32>(unpack2x16float(packed.x), unpack2x16float(packed.y));
}
