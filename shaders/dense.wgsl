// Dense layer: out[b][o] = act(bias[o] + Σ_i weight[o][i] · in[b][i]).
// One workgroup per output row `o` (workgroup_id.x) and per tile of TILE
// windows (workgroup_id.y): the 64 invocations stride over the row in vec4s,
// so each weight vec4 is read once per tile, then reduce in workgroup memory.
// in_features must be a multiple of 4 (checked on the host).

const TILE: u32 = 8u;

struct DenseParams {
    in_features: u32,
    out_features: u32,
    batch_slot: u32,
    relu: u32,
}

@group(0) @binding(0) var<uniform> p: DenseParams;
@group(0) @binding(1) var<storage, read> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read> input: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> weight: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read_write> output: array<f32>;

var<workgroup> partial: array<array<f32, TILE>, WORKGROUP>;

@compute @workgroup_size(64)
fn dense(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o = wid.x;
    let b0 = wid.y * TILE;
    let batch = batch_info[p.batch_slot];
    let in4 = p.in_features / 4u;
    let tile = min(TILE, max(batch, b0) - b0);
    var acc: array<f32, TILE>;
    for (var i = lid; i < in4; i += WORKGROUP) {
        let w = weight[o * in4 + i];
        for (var t = 0u; t < tile; t++) {
            acc[t] += dot(w, input[(b0 + t) * in4 + i]);
        }
    }
    for (var t = 0u; t < TILE; t++) {
        partial[lid][t] = acc[t];
    }
    workgroupBarrier();
    for (var stride = WORKGROUP / 2u; stride > 0u; stride /= 2u) {
        if lid < stride {
            for (var t = 0u; t < TILE; t++) {
                partial[lid][t] += partial[lid + stride][t];
            }
        }
        workgroupBarrier();
    }
    if lid < tile {
        var v = partial[0][lid] + bias[o];
        if p.relu != 0u {
            v = max(v, 0.0);
        }
        output[(b0 + lid) * p.out_features + o] = v;
    }
}
