// Dense weights in f32: row-major [out][in / 4] vec4s.
@group(0) @binding(3) var<storage, read> weight: array<vec4<f32>>;

fn load_w(row: u32, i: u32) -> vec4<f32> {
    return weight[row * (p.in_features / 4u) + i];
}
