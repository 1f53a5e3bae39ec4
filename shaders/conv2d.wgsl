// 2-D convolution, square kernel, stride 1, symmetric zero padding, with bias.
// Maps are channel-major per window: [window][channel][y][x].
//
// Register-blocked as a small GEMM: each invocation computes CO_BLOCK = 16
// output channels at POS_BLOCK = 4 consecutive output positions of one window,
// 64 accumulators in 16 vec4s. Per filter tap it loads 4 input values and 4
// weight vec4s and does 16 vec4 FMAs (8 FLOPs per load; llvmpipe, for one,
// performs each storage load lane by lane, so loads per FMA set the speed).
// Neighbouring invocations share the channel block, so their weight loads
// coincide. The block sizes, parameters, bindings, `tap` and `store` come
// from conv2d_layer.wgsl, prepended.

@compute @workgroup_size(64)
fn conv2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_index(gid, nwg);
    let plane = p.out_height * p.out_width;
    let groups = (plane + POS_BLOCK - 1u) / POS_BLOCK;
    let blocks = (p.out_channels + CO_BLOCK - 1u) / CO_BLOCK;
    let per_window = blocks * groups;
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
    // vec4s of weights per tap: the padded output channels / 4.
    let w_stride = blocks * 4u;
    // Output coordinates minus the padding, once per position (integer
    // division is slow on some adapters).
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
    let ok1 = pos0 + 1u < plane;
    let ok2 = pos0 + 2u < plane;
    let ok3 = pos0 + 3u < plane;
    var acc: array<vec4<f32>, 16>;
    for (var ci = 0u; ci < p.in_channels; ci++) {
        let ch = in_base + ci * in_plane;
        for (var ky = 0u; ky < p.kernel; ky++) {
            for (var kx = 0u; kx < p.kernel; kx++) {
                let w = ((ci * p.kernel + ky) * p.kernel + kx) * w_stride + block * 4u;
                let w0 = weight[w];
                let w1 = weight[w + 1u];
                let w2 = weight[w + 2u];
                let w3 = weight[w + 3u];
                let v0 = tap(ch, true, y0, x0, ky, kx);
                let v1 = tap(ch, ok1, y1, x1, ky, kx);
                let v2 = tap(ch, ok2, y2, x2, ky, kx);
                let v3 = tap(ch, ok3, y3, x3, ky, kx);
                acc[0] += v0 * w0;
                acc[1] += v0 * w1;
                acc[2] += v0 * w2;
                acc[3] += v0 * w3;
                acc[4] += v1 * w0;
                acc[5] += v1 * w1;
                acc[6] += v1 * w2;
                acc[7] += v1 * w3;
                acc[8] += v2 * w0;
                acc[9] += v2 * w1;
                acc[10] += v2 * w2;
                acc[11] += v2 * w3;
                acc[12] += v3 * w0;
                acc[13] += v3 * w1;
                acc[14] += v3 * w2;
                acc[15] += v3 * w3;
            }
        }
    }
    // Constant indices only: a dynamically indexed accumulator array would be
    // kept in memory instead of registers.
    let out_base = b * p.out_channels * plane;
    store(out_base, pos0, block, acc[0], acc[1], acc[2], acc[3]);
    store(out_base, pos0 + 1u, block, acc[4], acc[5], acc[6], acc[7]);
    store(out_base, pos0 + 2u, block, acc[8], acc[9], acc[10], acc[11]);
    store(out_base, pos0 + 3u, block, acc[12], acc[13], acc[14], acc[15]);
}
