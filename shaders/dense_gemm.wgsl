// Dense layer for large batches as a tiled GEMM with workgroup-memory tiles:
// a workgroup of 256 computes GEMM_TILE = 64 windows (workgroup_id.y) × 64
// rows (workgroup_id.x), each invocation 4 windows × 4 rows (4 vec4
// accumulators, a lane per row). Per slice of GEMM_K4 = 4 input vec4s (16
// inputs) it stages both operands in workgroup memory, each invocation
// loading one vec4 of each (coalesced along the inputs), so every weight
// loaded is used for 64 windows, against 8 in dense.wgsl. The next slice is
// loaded into registers while the current one is used (double buffering
// through registers, one barrier pair per slice).
// The parameters, bindings, `rows4`, `store_output` and `load_w` come from
// dense_layer.wgsl and the weight-format file, prepended.

const GEMM_TILE: u32 = 64u;
const GEMM_K4: u32 = 4u;

var<workgroup> tile_x: array<array<vec4<f32>, GEMM_TILE>, GEMM_K4>;
var<workgroup> tile_w: array<array<vec4<f32>, GEMM_TILE>, GEMM_K4>;

@compute @workgroup_size(256)
fn dense_gemm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let in4 = p.in_features / 4u;
    let batch = batch_info[p.batch_slot];
    let row0 = wid.x * GEMM_TILE;
    let window0 = wid.y * GEMM_TILE;
    // Loading: operand row lid / 4, vec4 lid % 4 of the slice. Windows and
    // rows past the last read the last again; dropped at the store.
    let load_r = lid / GEMM_K4;
    let load_k = lid % GEMM_K4;
    let x_base = min(window0 + load_r, max(batch, 1u) - 1u) * in4;
    let w_row = min(row0 + load_r, p.out_features - 1u);
    // Computing: windows 4 · (lid / 16) …, rows 4 · (lid % 16) … of the tile.
    let tm = lid / 16u * 4u;
    let tn = lid % 16u * 4u;
    let slices = (in4 + GEMM_K4 - 1u) / GEMM_K4;
    var next_x = vec4<f32>(0.0);
    var next_w = vec4<f32>(0.0);
    if load_k < in4 {
        next_x = input[x_base + load_k];
        next_w = load_w(w_row, load_k);
    }
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    for (var k = 0u; k < slices; k++) {
        tile_x[load_k][load_r] = next_x;
        tile_w[load_k][load_r] = next_w;
        workgroupBarrier();
        let i = (k + 1u) * GEMM_K4 + load_k;
        next_x = vec4<f32>(0.0);
        next_w = vec4<f32>(0.0);
        if i < in4 {
            next_x = input[x_base + i];
            next_w = load_w(w_row, i);
        }
        for (var kk = 0u; kk < GEMM_K4; kk++) {
            let w0 = tile_w[kk][tn];
            let w1 = tile_w[kk][tn + 1u];
            let w2 = tile_w[kk][tn + 2u];
            let w3 = tile_w[kk][tn + 3u];
            a0 += rows4(w0, w1, w2, w3, tile_x[kk][tm]);
            a1 += rows4(w0, w1, w2, w3, tile_x[kk][tm + 1u]);
            a2 += rows4(w0, w1, w2, w3, tile_x[kk][tm + 2u]);
            a3 += rows4(w0, w1, w2, w3, tile_x[kk][tm + 3u]);
        }
        workgroupBarrier();
    }
    let sums = array<vec4<f32>, 4>(a0, a1, a2, a3);
    for (var i = 0u; i < 4u; i++) {
        let window = window0 + tm + i;
        if window < batch {
            for (var j = 0u; j < 4u; j++) {
                let row = row0 + tn + j;
                if row < p.out_features {
                    store_output(window, row, sums[i][j]);
                }
            }
        }
    }
}
