// 2-D convolution, square kernel, stride 1, symmetric zero padding, with bias.
// Maps are channel-major per window: [window][channel][y][x].
//
// Each invocation computes CO_BLOCK = 8 output channels at one (window, y, x):
// every input value it loads feeds 8 FMAs, and the weights are stored
// output-channel-last ([in][ky][kx][out], out padded to a multiple of 8, see
// `conv_weight_out_last` on the host), so the 8 weights of a tap are two vec4
// loads. Neighbouring invocations share the channel block, so their weight
// loads coincide.

const CO_BLOCK: u32 = 8u;

struct Conv2dParams {
    in_channels: u32,
    height: u32,
    width: u32,
    out_channels: u32,
    kernel: u32,
    padding: u32,
    out_height: u32,
    out_width: u32,
    batch_slot: u32,
    // NONE, or the offset in `indices` of the list of input windows to read
    // (a leaf's first layer gathers its windows from the whole batch).
    gather_offset: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Conv2dParams;
@group(0) @binding(1) var<storage, read> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read> indices: array<u32>;
@group(0) @binding(3) var<storage, read> input: array<f32>;
@group(0) @binding(4) var<storage, read> weight: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> bias: array<f32>;
@group(0) @binding(6) var<storage, read_write> output: array<f32>;

@compute @workgroup_size(64)
fn conv2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_index(gid, nwg);
    let plane = p.out_height * p.out_width;
    let blocks = (p.out_channels + CO_BLOCK - 1u) / CO_BLOCK;
    let per_window = blocks * plane;
    if idx >= batch_info[p.batch_slot] * per_window {
        return;
    }
    let b = idx / per_window;
    let block = (idx % per_window) / plane;
    let yx = idx % plane;
    let y = yx / p.out_width;
    let x = yx % p.out_width;
    var src = b;
    if p.gather_offset != NONE {
        src = indices[p.gather_offset + b];
    }
    let in_plane = p.height * p.width;
    let in_base = src * p.in_channels * in_plane;
    // vec4s of weights per tap: the padded output channels / 4.
    let w_stride = blocks * 2u;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    for (var ci = 0u; ci < p.in_channels; ci++) {
        for (var ky = 0u; ky < p.kernel; ky++) {
            let sy = i32(y + ky) - i32(p.padding);
            if sy < 0 || sy >= i32(p.height) {
                continue;
            }
            let row = in_base + ci * in_plane + u32(sy) * p.width;
            let tap_row = (ci * p.kernel + ky) * p.kernel;
            for (var kx = 0u; kx < p.kernel; kx++) {
                let sx = i32(x + kx) - i32(p.padding);
                if sx < 0 || sx >= i32(p.width) {
                    continue;
                }
                let v = input[row + u32(sx)];
                let w = (tap_row + kx) * w_stride + block * 2u;
                acc0 += v * weight[w];
                acc1 += v * weight[w + 1u];
            }
        }
    }
    let acc = array<vec4<f32>, 2>(acc0, acc1);
    let out_base = b * p.out_channels * plane + yx;
    for (var k = 0u; k < CO_BLOCK; k++) {
        let co = block * CO_BLOCK + k;
        if co < p.out_channels {
            output[out_base + co * plane] = acc[k / 4u][k % 4u] + bias[co];
        }
    }
}
