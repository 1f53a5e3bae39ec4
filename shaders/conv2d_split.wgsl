// 2-D convolution for small batches on a large GPU. The portable kernel
// (conv2d.wgsl) gives each invocation 16 channels × 4 positions, so at
// batch 1 RL-CNN's conv2 is 13 workgroups: a few of a big card's SMs.
// Here an invocation computes 4 output channels (one weight vec4) at one
// group of 4 positions over a slice of the (input channel, kernel row)
// pairs, and `p.k_slices` neighbouring invocations (a power of two ≤ 16,
// chosen on the host so batch 1 launches ≥ 256 workgroups where the layer
// allows) share a site and add their slices in workgroup memory. Same
// result as conv2d.wgsl up to the order of the sums.
// The parameters, bindings, `group_site`, `taps4` and `store_quad` come from
// conv2d_layer.wgsl, prepended.

var<workgroup> slice_sums: array<array<vec4<f32>, 4>, WORKGROUP>;

@compute @workgroup_size(64)
fn conv2d_split(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = linear_index(gid, nwg);
    // 64 is a multiple of k_slices, so a site's slices share a workgroup.
    let slices = p.k_slices;
    let slice = idx % slices;
    let site = idx / slices;
    let quads = (p.out_channels + 3u) / 4u;
    let groups = position_groups();
    let per_window = quads * groups;
    let live = site < batch_info[p.batch_slot] * per_window;
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    var s: ConvSite;
    var quad = 0u;
    if live {
        quad = (site % per_window) / groups;
        s = group_site(site / per_window, site % groups);
        let in_plane = p.height * p.width;
        let rows = p.in_channels * p.kernel;
        for (var r = slice; r < rows; r += slices) {
            let ci = r / p.kernel;
            let ky = r % p.kernel;
            let ch = s.in_base + ci * in_plane;
            for (var kx = 0u; kx < p.kernel; kx++) {
                let v = taps4(s, ch, s.ok, ky, kx);
                let w = weight[((ci * p.kernel + ky) * p.kernel + kx) * s.w_stride + quad];
                a0 += v.x * w;
                a1 += v.y * w;
                a2 += v.z * w;
                a3 += v.w * w;
            }
        }
    }
    // Every invocation, live or not, takes part in the reduction's barriers.
    slice_sums[lid] = array<vec4<f32>, 4>(a0, a1, a2, a3);
    workgroupBarrier();
    for (var stride = slices / 2u; stride > 0u; stride /= 2u) {
        if slice < stride {
            for (var j = 0u; j < 4u; j++) {
                slice_sums[lid][j] += slice_sums[lid + stride][j];
            }
        }
        workgroupBarrier();
    }
    if live && slice == 0u {
        let sums = slice_sums[lid];
        store_quad(s, quad, sums[0], sums[1], sums[2], sums[3]);
    }
}
