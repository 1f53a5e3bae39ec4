// What both conv kernels (conv2d.wgsl, conv2d_subgroup.wgsl) share: the
// block sizes, the parameter block, the bindings, where an invocation works,
// the input tap, the 16 FMAs of a tap and the store.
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

// Where one invocation works: its window, channel block and first output
// position, and the coordinates of its 4 positions minus the padding (once:
// integer division is slow on some adapters). Each channel block's position
// groups are padded to a multiple of `group_multiple` (1: not padded).
struct ConvSite {
    // false past the last window of the batch: the invocation does nothing.
    live: bool,
    window: u32,
    block: u32,
    pos0: u32,
    // Index of the window's first input value.
    in_base: u32,
    // vec4s of weights per tap: the padded output channels / 4.
    w_stride: u32,
    y: vec4<i32>,
    x: vec4<i32>,
    // Whether each of the 4 positions exists.
    ok: vec4<bool>,
}

fn conv_site(idx: u32, group_multiple: u32) -> ConvSite {
    var s: ConvSite;
    let plane = p.out_height * p.out_width;
    let groups = ((plane + POS_BLOCK - 1u) / POS_BLOCK + group_multiple - 1u)
        / group_multiple * group_multiple;
    let blocks = (p.out_channels + CO_BLOCK - 1u) / CO_BLOCK;
    let per_window = blocks * groups;
    s.live = idx < batch_info[p.batch_slot] * per_window;
    if !s.live {
        return s;
    }
    s.window = idx / per_window;
    s.block = (idx % per_window) / groups;
    s.pos0 = (idx % groups) * POS_BLOCK;
    var src = s.window;
    if p.gather_offset != NONE {
        src = indices[p.gather_offset + s.window];
    }
    s.in_base = src * p.in_channels * p.height * p.width;
    s.w_stride = blocks * 4u;
    let pad = i32(p.padding);
    let q = min(vec4<u32>(s.pos0) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(plane - 1u));
    s.y = vec4<i32>(q / p.out_width) - pad;
    s.x = vec4<i32>(q % p.out_width) - pad;
    s.ok = vec4<u32>(s.pos0) + vec4<u32>(0u, 1u, 2u, 3u) < vec4<u32>(plane);
    return s;
}

// The inputs of one filter tap at the site's 4 positions, zero where `ok`
// is false and in the padding.
fn taps4(s: ConvSite, ch: u32, ok: vec4<bool>, ky: u32, kx: u32) -> vec4<f32> {
    return vec4<f32>(
        tap(ch, ok.x, s.y.x, s.x.x, ky, kx),
        tap(ch, ok.y, s.y.y, s.x.y, ky, kx),
        tap(ch, ok.z, s.y.z, s.x.z, ky, kx),
        tap(ch, ok.w, s.y.w, s.x.w, ky, kx),
    );
}

// acc[4 · position + j] += v[position] · w_j: one tap's 16 vec4 FMAs. The
// accumulators take constant indices only: a dynamically indexed array would
// be kept in memory instead of registers.
fn accumulate(
    acc: ptr<function, array<vec4<f32>, 16>>,
    v: vec4<f32>,
    w0: vec4<f32>, w1: vec4<f32>, w2: vec4<f32>, w3: vec4<f32>,
) {
    (*acc)[0] += v.x * w0;
    (*acc)[1] += v.x * w1;
    (*acc)[2] += v.x * w2;
    (*acc)[3] += v.x * w3;
    (*acc)[4] += v.y * w0;
    (*acc)[5] += v.y * w1;
    (*acc)[6] += v.y * w2;
    (*acc)[7] += v.y * w3;
    (*acc)[8] += v.z * w0;
    (*acc)[9] += v.z * w1;
    (*acc)[10] += v.z * w2;
    (*acc)[11] += v.z * w3;
    (*acc)[12] += v.w * w0;
    (*acc)[13] += v.w * w1;
    (*acc)[14] += v.w * w2;
    (*acc)[15] += v.w * w3;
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

