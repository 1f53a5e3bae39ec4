// Dense weights quantized to int8 per output row: w ≈ q / 127 · row_max[row],
// q in [-127, 127], four per u32 (lowest byte first). A quarter of the bytes
// of f32, f32 accumulation.
@group(0) @binding(3) var<storage, read> weight: array<u32>;
@group(0) @binding(6) var<storage, read> row_max: array<f32>;

fn load_w(row: u32, i: u32) -> vec4<f32> {
    return unpack4x8snorm(weight[row * (p.in_features / 4u) + i]) * row_max[row];
}
