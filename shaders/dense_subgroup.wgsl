// Dense layer for adapters whose subgroups are exactly 8 lanes (lavapipe on
// AVX2); the host picks it only there. Same result as dense.wgsl.
//
// Why: llvmpipe runs 8 invocations per AVX2 register and performs each
// storage load lane by lane, so a kernel's speed is set by loads per FMA. The
// tiled kernel loads the same weight vec4 in every lane. Here each lane loads
// a different vec4 and `subgroupBroadcast` hands it to the others, a register
// shuffle instead of 8 loads.
//
// Each subgroup computes a block of 16 rows × 16 windows over the whole
// input. Lane l loads rows l and l + 8 of the block and windows l and l + 8;
// per input vec4 it broadcasts the 16 windows' values and accumulates its 2
// rows × 16 windows: 4 loads, 16 broadcasts and 128 FMAs, against the tiled
// kernel's 12 loads per 128 FMAs. No reduction is needed.
// A workgroup is 8 subgroups: 8 row blocks (128 rows, workgroup_id.x) of one
// tile of 16 windows (workgroup_id.y). Invocations 8s … 8s + 7 are taken to
// form subgroup s, as on llvmpipe (the engine's tests check the results).

const SUBGROUP_LANES: u32 = 8u;
const BLOCK_ROWS: u32 = 16u;
const BLOCK_WINDOWS: u32 = 16u;

// One weight vec4's products with four windows' input vec4s.
fn dots4(w: vec4<f32>, a: vec4<f32>, b: vec4<f32>, c: vec4<f32>, d: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(dot(w, a), dot(w, b), dot(w, c), dot(w, d));
}

@compute @workgroup_size(64)
fn dense_subgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let batch = batch_info[p.batch_slot];
    let row0 = (wid.x * (WORKGROUP / SUBGROUP_LANES) + lid / SUBGROUP_LANES) * BLOCK_ROWS;
    let b0 = wid.y * BLOCK_WINDOWS;
    // A whole subgroup leaves or stays, so the broadcasts below run in
    // subgroup-uniform control flow.
    if row0 >= p.out_features || b0 >= batch {
        return;
    }
    let in4 = p.in_features / 4u;
    // Rows and windows past the end read the last one again; their sums are
    // dropped at the store.
    let last_row = p.out_features - 1u;
    let ra = min(row0 + lane, last_row);
    let rb = min(row0 + lane + 8u, last_row);
    let last = batch - 1u;
    let xa = min(b0 + lane, last) * in4;
    let xb = min(b0 + lane + 8u, last) * in4;
    // Row a (lane) and row b (lane + 8), windows 0-3, 4-7, 8-11, 12-15 of the
    // tile; constant indices only, so they stay in registers.
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    var c0 = vec4<f32>(0.0);
    var c1 = vec4<f32>(0.0);
    var c2 = vec4<f32>(0.0);
    var c3 = vec4<f32>(0.0);
    for (var i = 0u; i < in4; i++) {
        let wa = load_w(ra, i);
        let wb = load_w(rb, i);
        let va = input[xa + i];
        let vb = input[xb + i];
        let x0 = subgroupBroadcast(va, 0u);
        let x1 = subgroupBroadcast(va, 1u);
        let x2 = subgroupBroadcast(va, 2u);
        let x3 = subgroupBroadcast(va, 3u);
        let x4 = subgroupBroadcast(va, 4u);
        let x5 = subgroupBroadcast(va, 5u);
        let x6 = subgroupBroadcast(va, 6u);
        let x7 = subgroupBroadcast(va, 7u);
        let x8 = subgroupBroadcast(vb, 0u);
        let x9 = subgroupBroadcast(vb, 1u);
        let x10 = subgroupBroadcast(vb, 2u);
        let x11 = subgroupBroadcast(vb, 3u);
        let x12 = subgroupBroadcast(vb, 4u);
        let x13 = subgroupBroadcast(vb, 5u);
        let x14 = subgroupBroadcast(vb, 6u);
        let x15 = subgroupBroadcast(vb, 7u);
        a0 += dots4(wa, x0, x1, x2, x3);
        a1 += dots4(wa, x4, x5, x6, x7);
        a2 += dots4(wa, x8, x9, x10, x11);
        a3 += dots4(wa, x12, x13, x14, x15);
        c0 += dots4(wb, x0, x1, x2, x3);
        c1 += dots4(wb, x4, x5, x6, x7);
        c2 += dots4(wb, x8, x9, x10, x11);
        c3 += dots4(wb, x12, x13, x14, x15);
    }
    let row_a = row0 + lane;
    let row_b = row_a + 8u;
    for (var j = 0u; j < 4u; j++) {
        let sums_a = array<f32, 4>(a0[j], a1[j], a2[j], a3[j]);
        let sums_b = array<f32, 4>(c0[j], c1[j], c2[j], c3[j]);
        for (var q = 0u; q < 4u; q++) {
            let window = b0 + 4u * q + j;
            if window < batch {
                if row_a < p.out_features {
                    store_output(window, row_a, sums_a[q]);
                }
                if row_b < p.out_features {
                    store_output(window, row_b, sums_b[q]);
                }
            }
        }
    }
}
