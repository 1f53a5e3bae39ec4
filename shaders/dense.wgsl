// Dense layer: out[b][o] = act(bias[o] + Σ_i weight[o][i] · in[b][i]).
// Weights are read through `load_w(row, i)`: the i-th vec4 of row `row`, in
// f32 whatever the storage (f32, packed f16, or int8 with a per-row scale).
// One workgroup per block of ROWS = 4 output rows (workgroup_id.x) and tile
// of TILE = 8 windows (workgroup_id.y). The 64 invocations stride over the
// inputs in vec4s; per step each loads the 4 rows' weight vec4s once and uses
// them for every window of the tile, accumulating in 8 vec4 registers (one
// per window, a lane per row), then the workgroup reduces. Accumulators use
// constant indices only, so they stay in registers.
// in_features must be a multiple of 4 (checked on the host).

const TILE: u32 = 8u;
const ROWS: u32 = 4u;

// The parameters, the other bindings, `rows4` and `store_output` come from
// dense_layer.wgsl, also prepended.

var<workgroup> partial: array<array<vec4<f32>, TILE>, WORKGROUP>;

@compute @workgroup_size(64)
fn dense(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let o0 = wid.x * ROWS;
    let b0 = wid.y * TILE;
    let batch = batch_info[p.batch_slot];
    let in4 = p.in_features / 4u;
    let last_row = p.out_features - 1u;
    // Rows past the last read the last row again; their sums are dropped.
    let r0 = min(o0, last_row);
    let r1 = min(o0 + 1u, last_row);
    let r2 = min(o0 + 2u, last_row);
    let r3 = min(o0 + 3u, last_row);
    let tile = min(TILE, max(batch, b0) - b0);
    // Windows past the batch read the last window again; dropped likewise.
    let last = max(batch, 1u) - 1u;
    let x0 = min(b0, last) * in4;
    let x1 = min(b0 + 1u, last) * in4;
    let x2 = min(b0 + 2u, last) * in4;
    let x3 = min(b0 + 3u, last) * in4;
    let x4 = min(b0 + 4u, last) * in4;
    let x5 = min(b0 + 5u, last) * in4;
    let x6 = min(b0 + 6u, last) * in4;
    let x7 = min(b0 + 7u, last) * in4;
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    var a4 = vec4<f32>(0.0);
    var a5 = vec4<f32>(0.0);
    var a6 = vec4<f32>(0.0);
    var a7 = vec4<f32>(0.0);
    if tile <= 1u {
        // One window (batch-1 latency): weight bandwidth is all that matters.
        for (var i = lid; i < in4; i += WORKGROUP) {
            a0 += rows4(load_w(r0, i), load_w(r1, i), load_w(r2, i), load_w(r3, i), input[x0 + i]);
        }
    } else {
        for (var i = lid; i < in4; i += WORKGROUP) {
            let w0 = load_w(r0, i);
            let w1 = load_w(r1, i);
            let w2 = load_w(r2, i);
            let w3 = load_w(r3, i);
            a0 += rows4(w0, w1, w2, w3, input[x0 + i]);
            a1 += rows4(w0, w1, w2, w3, input[x1 + i]);
            a2 += rows4(w0, w1, w2, w3, input[x2 + i]);
            a3 += rows4(w0, w1, w2, w3, input[x3 + i]);
            a4 += rows4(w0, w1, w2, w3, input[x4 + i]);
            a5 += rows4(w0, w1, w2, w3, input[x5 + i]);
            a6 += rows4(w0, w1, w2, w3, input[x6 + i]);
            a7 += rows4(w0, w1, w2, w3, input[x7 + i]);
        }
    }
    partial[lid] = array<vec4<f32>, TILE>(a0, a1, a2, a3, a4, a5, a6, a7);
    workgroupBarrier();
    for (var stride = WORKGROUP / 2u; stride > 0u; stride /= 2u) {
        if lid < stride {
            for (var t = 0u; t < TILE; t++) {
                partial[lid][t] += partial[lid + stride][t];
            }
        }
        workgroupBarrier();
    }
    // Invocation t writes window b0 + t, all 4 rows.
    if lid < tile {
        let sums = partial[0][lid];
        for (var r = 0u; r < ROWS; r++) {
            if o0 + r < p.out_features {
                store_output(b0 + lid, o0 + r, sums[r]);
            }
        }
    }
}
