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
// there). The block sizes, parameters, bindings, `tap` and `store` come from
// conv2d_layer.wgsl, prepended.

const SUBGROUP_LANES: u32 = 8u;

// acc[4 · position + j] += v_position · w_j: one tap's 16 vec4 FMAs.
fn accumulate(
    acc: ptr<function, array<vec4<f32>, 16>>,
    v0: f32, v1: f32, v2: f32, v3: f32,
    w0: vec4<f32>, w1: vec4<f32>, w2: vec4<f32>, w3: vec4<f32>,
) {
    (*acc)[0] += v0 * w0;
    (*acc)[1] += v0 * w1;
    (*acc)[2] += v0 * w2;
    (*acc)[3] += v0 * w3;
    (*acc)[4] += v1 * w0;
    (*acc)[5] += v1 * w1;
    (*acc)[6] += v1 * w2;
    (*acc)[7] += v1 * w3;
    (*acc)[8] += v2 * w0;
    (*acc)[9] += v2 * w1;
    (*acc)[10] += v2 * w2;
    (*acc)[11] += v2 * w3;
    (*acc)[12] += v3 * w0;
    (*acc)[13] += v3 * w1;
    (*acc)[14] += v3 * w2;
    (*acc)[15] += v3 * w3;
}

@compute @workgroup_size(64)
fn conv2d_subgroup(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let idx = linear_index(gid, nwg);
    let plane = p.out_height * p.out_width;
    let groups = ((plane + POS_BLOCK - 1u) / POS_BLOCK + SUBGROUP_LANES - 1u)
        / SUBGROUP_LANES * SUBGROUP_LANES;
    let blocks = (p.out_channels + CO_BLOCK - 1u) / CO_BLOCK;
    let per_window = blocks * groups;
    // per_window is a multiple of 8: whole subgroups leave or stay, so the
    // broadcasts below run in subgroup-uniform control flow.
    if idx >= batch_info[p.batch_slot] * per_window {
        return;
    }
    let b = idx / per_window;
    let block = (idx % per_window) / groups;
    let pos0 = (idx % groups) * POS_BLOCK;
    var src = b;
    if p.gather_offset != NONE {
        src = indices[p.gather_offset + b];
    }
    let in_plane = p.height * p.width;
    let in_base = src * p.in_channels * in_plane;
    let w_stride = blocks * 4u;
    let pad = i32(p.padding);
    let q0 = min(pos0, plane - 1u);
    let q1 = min(pos0 + 1u, plane - 1u);
    let q2 = min(pos0 + 2u, plane - 1u);
    let q3 = min(pos0 + 3u, plane - 1u);
    let y0 = i32(q0 / p.out_width) - pad;
    let x0 = i32(q0 % p.out_width) - pad;
    let y1 = i32(q1 / p.out_width) - pad;
    let x1 = i32(q1 % p.out_width) - pad;
    let y2 = i32(q2 / p.out_width) - pad;
    let x2 = i32(q2 % p.out_width) - pad;
    let y3 = i32(q3 / p.out_width) - pad;
    let x3 = i32(q3 % p.out_width) - pad;
    let ok0 = pos0 < plane;
    let ok1 = pos0 + 1u < plane;
    let ok2 = pos0 + 2u < plane;
    let ok3 = pos0 + 3u < plane;
    let taps = p.in_channels * p.kernel * p.kernel;
    let my_tap = lane / 4u;
    let my_vec = block * 4u + lane % 4u;
    var acc: array<vec4<f32>, 16>;
    // (ci, ky, kx) of tap t, advanced tap by tap: no division in the loop.
    var ci = 0u;
    var ky = 0u;
    var kx = 0u;
    for (var t = 0u; t < taps; t += 2u) {
        // With an odd tap count the last pair has no second tap: its lanes
        // reload the last tap's weights and its inputs read as zero.
        let second = t + 1u < taps;
        let mine = weight[min(t + my_tap, taps - 1u) * w_stride + my_vec];
        let w0 = subgroupBroadcast(mine, 0u);
        let w1 = subgroupBroadcast(mine, 1u);
        let w2 = subgroupBroadcast(mine, 2u);
        let w3 = subgroupBroadcast(mine, 3u);
        let u0 = subgroupBroadcast(mine, 4u);
        let u1 = subgroupBroadcast(mine, 5u);
        let u2 = subgroupBroadcast(mine, 6u);
        let u3 = subgroupBroadcast(mine, 7u);
        var ch = in_base + ci * in_plane;
        accumulate(
            &acc,
            tap(ch, ok0, y0, x0, ky, kx),
            tap(ch, ok1, y1, x1, ky, kx),
            tap(ch, ok2, y2, x2, ky, kx),
            tap(ch, ok3, y3, x3, ky, kx),
            w0, w1, w2, w3,
        );
        kx += 1u;
        if kx == p.kernel {
            kx = 0u;
            ky += 1u;
            if ky == p.kernel {
                ky = 0u;
                ci += 1u;
            }
        }
        ch = in_base + ci * in_plane;
        accumulate(
            &acc,
            tap(ch, ok0 && second, y0, x0, ky, kx),
            tap(ch, ok1 && second, y1, x1, ky, kx),
            tap(ch, ok2 && second, y2, x2, ky, kx),
            tap(ch, ok3 && second, y3, x3, ky, kx),
            u0, u1, u2, u3,
        );
        kx += 1u;
        if kx == p.kernel {
            kx = 0u;
            ky += 1u;
            if ky == p.kernel {
                ky = 0u;
                ci += 1u;
            }
        }
    }
    let out_base = b * p.out_channels * plane;
    store(out_base, pos0, block, acc[0], acc[1], acc[2], acc[3]);
    store(out_base, pos0 + 1u, block, acc[4], acc[5], acc[6], acc[7]);
    store(out_base, pos0 + 2u, block, acc[8], acc[9], acc[10], acc[11]);
    store(out_base, pos0 + 3u, block, acc[12], acc[13], acc[14], acc[15]);
}
