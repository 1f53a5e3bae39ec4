// Max pooling with TensorFlow 'same' padding: output ceil(n / stride), the
// padding (at the end for 2×2/2) is never read, so a padded cell never wins.

struct MaxPoolParams {
    channels: u32,
    height: u32,
    width: u32,
    out_height: u32,
    out_width: u32,
    size: u32,
    stride: u32,
    pad_top: u32,
    pad_left: u32,
    batch_slot: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: MaxPoolParams;
@group(0) @binding(1) var<storage, read> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read> input: array<f32>;
@group(0) @binding(3) var<storage, read_write> output: array<f32>;

@compute @workgroup_size(64)
fn max_pool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_index(gid, nwg);
    let plane = p.out_height * p.out_width;
    if idx >= batch_info[p.batch_slot] * p.channels * plane {
        return;
    }
    let bc = idx / plane; // window · channels + channel
    let oy = (idx % plane) / p.out_width;
    let ox = idx % p.out_width;
    let base = bc * p.height * p.width;
    var best = -3.40282347e38;
    for (var ky = 0u; ky < p.size; ky++) {
        let y = i32(oy * p.stride + ky) - i32(p.pad_top);
        if y < 0 || y >= i32(p.height) {
            continue;
        }
        for (var kx = 0u; kx < p.size; kx++) {
            let x = i32(ox * p.stride + kx) - i32(p.pad_left);
            if x < 0 || x >= i32(p.width) {
                continue;
            }
            best = max(best, input[base + u32(y) * p.width + u32(x)]);
        }
    }
    output[idx] = best;
}
