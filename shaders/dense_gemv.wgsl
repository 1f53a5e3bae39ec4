// Dense layer for batches of 1 to 4 windows on a large GPU (batch-1
// latency): a GEMV split over blocks of GEMV_ROWS = 4 rows (workgroup_id.x)
// and `p.splits` slices of the inputs (workgroup_id.y = split + splits ·
// tile of GEMV_WINDOWS = 4 windows), so fc1 (1 024 rows × 12 800 inputs)
// launches 256 · splits workgroups where dense.wgsl launches 256. The 64
// invocations of a workgroup stride over their slice in vec4s, consecutive
// invocations reading consecutive vec4s of each row (coalesced), and add
// their sums in the workgroup: in workgroup memory (dense_gemv_workgroup.wgsl)
// or with `subgroupAdd` at any subgroup width (dense_gemv_subgroup.wgsl),
// each appended to this file. Slice s of window b writes its 4 rows at
// output[(b · splits + s) · out_features + row], slice 0 with the bias;
// dense_reduce.wgsl then adds the slices and applies the ReLU.
// The parameters, bindings, `rows4` and `load_w` come from dense_layer.wgsl
// and the weight-format file, prepended.

const GEMV_ROWS: u32 = 4u;
const GEMV_WINDOWS: u32 = 4u;

// Where one workgroup works.
struct GemvSite {
    row0: u32,
    window0: u32,
    split: u32,
    // Windows of the tile inside the batch (0 to GEMV_WINDOWS).
    windows: u32,
}

fn gemv_site(wid: vec3<u32>) -> GemvSite {
    var s: GemvSite;
    s.row0 = wid.x * GEMV_ROWS;
    s.split = wid.y % p.splits;
    s.window0 = wid.y / p.splits * GEMV_WINDOWS;
    let batch = batch_info[p.batch_slot];
    s.windows = min(GEMV_WINDOWS, max(batch, s.window0) - s.window0);
    return s;
}

// One invocation's sums over its share of the slice: window t of the tile
// in `a[t]`, a lane per row.
fn gemv_accumulate(s: GemvSite, lid: u32) -> array<vec4<f32>, GEMV_WINDOWS> {
    let in4 = p.in_features / 4u;
    let chunk = (in4 + p.splits - 1u) / p.splits;
    let start = s.split * chunk;
    let end = min(start + chunk, in4);
    // Rows and windows past the last read the last again; their sums are
    // dropped at the store.
    let last_row = p.out_features - 1u;
    let r0 = min(s.row0, last_row);
    let r1 = min(s.row0 + 1u, last_row);
    let r2 = min(s.row0 + 2u, last_row);
    let r3 = min(s.row0 + 3u, last_row);
    let last = max(batch_info[p.batch_slot], 1u) - 1u;
    let x0 = min(s.window0, last) * in4;
    let x1 = min(s.window0 + 1u, last) * in4;
    let x2 = min(s.window0 + 2u, last) * in4;
    let x3 = min(s.window0 + 3u, last) * in4;
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    if s.windows <= 1u {
        for (var i = start + lid; i < end; i += WORKGROUP) {
            a0 += rows4(load_w(r0, i), load_w(r1, i), load_w(r2, i), load_w(r3, i), input[x0 + i]);
        }
    } else {
        for (var i = start + lid; i < end; i += WORKGROUP) {
            let w0 = load_w(r0, i);
            let w1 = load_w(r1, i);
            let w2 = load_w(r2, i);
            let w3 = load_w(r3, i);
            a0 += rows4(w0, w1, w2, w3, input[x0 + i]);
            a1 += rows4(w0, w1, w2, w3, input[x1 + i]);
            a2 += rows4(w0, w1, w2, w3, input[x2 + i]);
            a3 += rows4(w0, w1, w2, w3, input[x3 + i]);
        }
    }
    return array<vec4<f32>, GEMV_WINDOWS>(a0, a1, a2, a3);
}

// Writes window t of the tile's partial sums for the block's rows.
fn gemv_store(s: GemvSite, t: u32, sums: vec4<f32>) {
    let window = s.window0 + t;
    for (var r = 0u; r < GEMV_ROWS; r++) {
        let row = s.row0 + r;
        if row < p.out_features {
            var v = sums[r];
            if s.split == 0u {
                v += bias[row];
            }
            output[(window * p.splits + s.split) * p.out_features + row] = v;
        }
    }
}
