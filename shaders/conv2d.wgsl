// 2-D convolution, square kernel, stride 1, symmetric zero padding, with bias.
// Maps are channel-major per window: [window][channel][y][x].
// Weight is PyTorch's [out][in][k][k].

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
@group(0) @binding(4) var<storage, read> weight: array<f32>;
@group(0) @binding(5) var<storage, read> bias: array<f32>;
@group(0) @binding(6) var<storage, read_write> output: array<f32>;

@compute @workgroup_size(64)
fn conv2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_index(gid, nwg);
    let plane = p.out_height * p.out_width;
    let per_window = p.out_channels * plane;
    if idx >= batch_info[p.batch_slot] * per_window {
        return;
    }
    let b = idx / per_window;
    let co = (idx % per_window) / plane;
    let y = (idx % plane) / p.out_width;
    let x = idx % p.out_width;
    var src = b;
    if p.gather_offset != NONE {
        src = indices[p.gather_offset + b];
    }
    let in_plane = p.height * p.width;
    let in_base = src * p.in_channels * in_plane;
    var acc = bias[co];
    for (var ci = 0u; ci < p.in_channels; ci++) {
        let w_base = (co * p.in_channels + ci) * p.kernel * p.kernel;
        for (var ky = 0u; ky < p.kernel; ky++) {
            let sy = i32(y + ky) - i32(p.padding);
            if sy < 0 || sy >= i32(p.height) {
                continue;
            }
            for (var kx = 0u; kx < p.kernel; kx++) {
                let sx = i32(x + kx) - i32(p.padding);
                if sx < 0 || sx >= i32(p.width) {
                    continue;
                }
                acc += input[in_base + ci * in_plane + u32(sy) * p.width + u32(sx)] * weight[w_base + ky * p.kernel + kx];
            }
        }
    }
    output[idx] = acc;
}
