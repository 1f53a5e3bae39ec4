// 2-D convolution, square kernel, stride 1, symmetric zero padding, with bias.
// Maps are channel-major per window: [window][channel][y][x].
//
// Register-blocked as a small GEMM: each invocation computes CO_BLOCK = 16
// output channels at POS_BLOCK = 4 consecutive output positions of one window,
// 64 accumulators in 16 vec4s. Per filter tap it loads 4 input values and 4
// weight vec4s and does 16 vec4 FMAs (8 FLOPs per load; llvmpipe, for one,
// performs each storage load lane by lane, so loads per FMA set the speed).
// Neighbouring invocations share the channel block, so their weight loads
// coincide. The block sizes, parameters, bindings, `conv_site`, `tap`,
// `accumulate` and `store` come from conv2d_layer.wgsl, prepended.

@compute @workgroup_size(64)
fn conv2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = conv_site(linear_index(gid, nwg), 1u);
    if !s.live {
        return;
    }
    let in_plane = p.height * p.width;
    var acc: array<vec4<f32>, 16>;
    for (var ci = 0u; ci < p.in_channels; ci++) {
        let ch = s.in_base + ci * in_plane;
        for (var ky = 0u; ky < p.kernel; ky++) {
            for (var kx = 0u; kx < p.kernel; kx++) {
                let w = ((ci * p.kernel + ky) * p.kernel + kx) * s.w_stride + s.block * 4u;
                let w0 = weight[w];
                let w1 = weight[w + 1u];
                let w2 = weight[w + 2u];
                let w3 = weight[w + 3u];
                accumulate(&acc, taps4(s, ch, s.ok, ky, kx), w0, w1, w2, w3);
            }
        }
    }
    store_site(s, &acc);
}
