// What both conv kernels (conv2d.wgsl, conv2d_subgroup.wgsl) share: the
// block sizes, the parameter block, the bindings, the input tap and the store.
// Maps are channel-major per window: [window][channel][y][x]. Weights are
// stored output-channel-last ([in][ky][kx][out], out padded to a multiple of
// CO_BLOCK, see `conv_weight_out_last` on the host).

const CO_BLOCK: u32 = 16u;
const POS_BLOCK: u32 = 4u;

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
    // 1: ReLU on the output. The host folds a following batch norm into the
    // weights and bias, so conv + batch norm + ReLU is this one kernel.
    relu: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Conv2dParams;
@group(0) @binding(1) var<storage, read> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read> indices: array<u32>;
@group(0) @binding(3) var<storage, read> input: array<f32>;
@group(0) @binding(4) var<storage, read> weight: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> bias: array<f32>;
@group(0) @binding(6) var<storage, read_write> output: array<f32>;

// The input value at (y0 + ky, x0 + kx) of channel plane `ch`, where
// (y0, x0) is an output position minus the padding; zero in the padding and
// for positions past the last (`valid` false).
fn tap(ch: u32, valid: bool, y0: i32, x0: i32, ky: u32, kx: u32) -> f32 {
    let sy = y0 + i32(ky);
    let sx = x0 + i32(kx);
    if !valid || sy < 0 || sy >= i32(p.height) || sx < 0 || sx >= i32(p.width) {
        return 0.0;
    }
    return input[ch + u32(sy) * p.width + u32(sx)];
}

// Writes one position's 16 channels (plus bias), skipping padding channels
// and positions past the last.
fn store(out_base: u32, pos: u32, block: u32, a0: vec4<f32>, a1: vec4<f32>, a2: vec4<f32>, a3: vec4<f32>) {
    let plane = p.out_height * p.out_width;
    if pos >= plane {
        return;
    }
    let a = array<vec4<f32>, 4>(a0, a1, a2, a3);
    for (var k = 0u; k < CO_BLOCK; k++) {
        let co = block * CO_BLOCK + k;
        if co < p.out_channels {
            var v = a[k / 4u][k % 4u] + bias[co];
            if p.relu != 0u {
                v = max(v, 0.0);
            }
            output[out_base + co * plane + pos] = v;
        }
    }
}

