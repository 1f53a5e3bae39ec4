// 2-D convolution for large batches as an implicit GEMM with workgroup-memory
// tiles. M: the batch's output positions, taken in groups of 4 (4
// consecutive positions, or one 2×2 pool cell); N: the output channels;
// K: the in_channels · kernel² filter taps. A workgroup of 256 computes 16
// groups (64 positions) × 64 channels, each invocation 4 positions × 4
// channels (4 vec4 accumulators). Per slice of GEMM_TAPS = 16 taps it
// stages the im2col inputs ([tap][group] vec4s over a group's 4 positions)
// and the weights ([tap][channel quad]) in workgroup memory: each value
// loaded from memory once per tile is used 16 times from there (the
// portable kernel reloads the inputs for every channel block). The next
// slice is loaded into registers while the current one is used (double
// buffering through registers, one barrier pair per slice).
// The parameters, bindings, `group_site`, `taps4`, `position_groups` and
// `store_quad` come from conv2d_layer.wgsl, prepended.

const GEMM_GROUPS: u32 = 16u;
const GEMM_QUADS: u32 = 16u;
const GEMM_TAPS: u32 = 16u;

var<workgroup> tile_in: array<array<vec4<f32>, GEMM_GROUPS>, GEMM_TAPS>;
var<workgroup> tile_w: array<array<vec4<f32>, GEMM_QUADS>, GEMM_TAPS>;

// Input values of tap `t` (in im2col order: channel, row, column) at the
// site's 4 positions; zero past the last tap and where `taps4` gives zero.
fn im2col(s: ConvSite, t: u32, taps: u32) -> vec4<f32> {
    if !s.live || t >= taps {
        return vec4<f32>(0.0);
    }
    let k2 = p.kernel * p.kernel;
    let ci = t / k2;
    let r = t % k2;
    return taps4(s, s.in_base + ci * p.height * p.width, s.ok, r / p.kernel, r % p.kernel);
}

// Weights of tap `t` for channel quad `quad` (zero past the last tap or
// past the padded channels).
fn filter_quad(t: u32, taps: u32, quad: u32, w_stride: u32) -> vec4<f32> {
    if t >= taps || quad >= w_stride {
        return vec4<f32>(0.0);
    }
    return weight[t * w_stride + quad];
}

@compute @workgroup_size(256)
fn conv2d_gemm(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let w_stride = (p.out_channels + CO_BLOCK - 1u) / CO_BLOCK * 4u;
    let n_tiles = (w_stride + GEMM_QUADS - 1u) / GEMM_QUADS;
    let tile = wid.x + wid.y * nwg.x;
    let tile_n = tile % n_tiles;
    let tile_m = tile / n_tiles;
    let groups = position_groups();
    let total_groups = batch_info[p.batch_slot] * groups;
    let taps = p.in_channels * p.kernel * p.kernel;
    let slices = (taps + GEMM_TAPS - 1u) / GEMM_TAPS;
    // Loading: group lid / 16 of the tile at tap lid % 16 of the slice, and
    // channel quad lid % 16 at tap lid / 16.
    let load_g = tile_m * GEMM_GROUPS + lid / GEMM_TAPS;
    let load_t = lid % GEMM_TAPS;
    var load_site: ConvSite;
    if load_g < total_groups {
        load_site = group_site(load_g / groups, load_g % groups);
    }
    let w_tap = lid / GEMM_QUADS;
    let w_quad = tile_n * GEMM_QUADS + lid % GEMM_QUADS;
    // Computing: group lid / 16, channel quad lid % 16 of the tile.
    let tm = lid / GEMM_QUADS;
    let tn = lid % GEMM_QUADS;
    var next_in = im2col(load_site, load_t, taps);
    var next_w = filter_quad(w_tap, taps, w_quad, w_stride);
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    for (var k = 0u; k < slices; k++) {
        tile_in[load_t][lid / GEMM_TAPS] = next_in;
        tile_w[w_tap][lid % GEMM_QUADS] = next_w;
        workgroupBarrier();
        let t0 = (k + 1u) * GEMM_TAPS;
        next_in = im2col(load_site, t0 + load_t, taps);
        next_w = filter_quad(t0 + w_tap, taps, w_quad, w_stride);
        for (var t = 0u; t < GEMM_TAPS; t++) {
            let v = tile_in[t][tm];
            let w = tile_w[t][tn];
            a0 += v.x * w;
            a1 += v.y * w;
            a2 += v.z * w;
            a3 += v.w * w;
        }
        workgroupBarrier();
    }
    let g = tile_m * GEMM_GROUPS + tm;
    let quad = tile_n * GEMM_QUADS + tn;
    if g < total_groups && quad * 4u < p.out_channels {
        store_quad(group_site(g / groups, g % groups), quad, a0, a1, a2, a3);
    }
}
