// 2-D convolution for adapters whose subgroups are exactly 8 lanes (lavapipe
// on AVX2); the host picks it only there. Same result as conv2d.wgsl, same
// blocking: each invocation computes CO_BLOCK = 16 output channels at
// POS_BLOCK = 4 consecutive output positions of one window.
//
// Why: the 8 lanes of a subgroup work on the same channel block, so in
// conv2d.wgsl each of them loads the same 4 weight vec4s per tap, and
// llvmpipe makes every such load lane by lane. Here the lanes take two taps
// at a time: lane l loads vec4 l % 4 of tap t + l / 4, and `subgroupBroadcast`
// hands the 8 vec4s to every lane. That is one vec4 load per lane per two
// taps instead of eight, for the same 32 vec4 FMAs.
//
// The position groups of a window are padded to a multiple of 8 so that a
// subgroup never straddles two channel blocks or windows; padding lanes load
// and broadcast like the others and store nothing. Invocations 8s … 8s + 7
// are taken to form subgroup s, as on llvmpipe (the tests check the results
// there). The block sizes, parameters, bindings, `conv_site`, `tap`,
// `accumulate` and `store` come from conv2d_layer.wgsl, prepended.

const SUBGROUP_LANES: u32 = 8u;

// (ci, ky, kx) of the next filter tap.
fn next_tap(ci: ptr<function, u32>, ky: ptr<function, u32>, kx: ptr<function, u32>) {
    *kx += 1u;
    if *kx == p.kernel {
        *kx = 0u;
        *ky += 1u;
        if *ky == p.kernel {
            *ky = 0u;
            *ci += 1u;
        }
    }
}

@compute @workgroup_size(64)
fn conv2d_subgroup(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    // Groups padded to whole subgroups: a whole subgroup is live or not, so
    // the broadcasts below run in subgroup-uniform control flow.
    let s = conv_site(linear_index(gid, nwg), SUBGROUP_LANES);
    if !s.live {
        return;
    }
    let in_plane = p.height * p.width;
    let taps = p.in_channels * p.kernel * p.kernel;
    let my_tap = lane / 4u;
    let my_vec = s.block * 4u + lane % 4u;
    var acc: array<vec4<f32>, 16>;
    // (ci, ky, kx) of tap t, advanced tap by tap: no division in the loop.
    var ci = 0u;
    var ky = 0u;
    var kx = 0u;
    for (var t = 0u; t < taps; t += 2u) {
        // With an odd tap count the last pair has no second tap: its lanes
        // reload the last tap's weights and its inputs read as zero.
        let second = t + 1u < taps;
        let mine = weight[min(t + my_tap, taps - 1u) * s.w_stride + my_vec];
        let w0 = subgroupBroadcast(mine, 0u);
        let w1 = subgroupBroadcast(mine, 1u);
        let w2 = subgroupBroadcast(mine, 2u);
        let w3 = subgroupBroadcast(mine, 3u);
        let u0 = subgroupBroadcast(mine, 4u);
        let u1 = subgroupBroadcast(mine, 5u);
        let u2 = subgroupBroadcast(mine, 6u);
        let u3 = subgroupBroadcast(mine, 7u);
        accumulate(&acc, taps4(s, s.in_base + ci * in_plane, s.ok, ky, kx), w0, w1, w2, w3);
        next_tap(&ci, &ky, &kx);
        let ok = s.ok & vec4<bool>(second);
        accumulate(&acc, taps4(s, s.in_base + ci * in_plane, ok, ky, kx), u0, u1, u2, u3);
        next_tap(&ci, &ky, &kx);
    }
    store_site(s, &acc);
}
