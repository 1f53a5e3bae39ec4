// What both conv kernels (conv2d.wgsl, conv2d_subgroup.wgsl) share: the
// block sizes, the parameter block, the bindings, where an invocation works,
// the input tap, the 16 FMAs of a tap and the store.
//
// With `pool` set, a 2×2 / 2 max pool that follows the conv (TensorFlow
// 'same': cells past the map's edge hold nothing and never win) runs in the
// store: an invocation's 4 positions are then exactly one pool cell, and it
// writes the cell's maximum, so the full-size map is never stored.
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
    // 1: a 2×2 / 2 max pool in the store; the output is then the pooled map.
    pool: u32,
    pooled_height: u32,
    pooled_width: u32,
    // Pool padding before the first row and column ('same': 0 here, the
    // padding is at the end), subtracted from the cell's first position.
    pool_pad_top: u32,
    pool_pad_left: u32,
    // conv2d_split.wgsl only: invocations sharing a site, each adding a
    // slice of the (input channel, kernel row) pairs (a power of two ≤ 16).
    k_slices: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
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

// Position groups per channel block: 4 consecutive positions each, or with
// pooling one pool cell each.
fn position_groups() -> u32 {
    if p.pool != 0u {
        return p.pooled_height * p.pooled_width;
    }
    return (p.out_height * p.out_width + POS_BLOCK - 1u) / POS_BLOCK;
}

// Values per channel plane of the output.
fn out_plane() -> u32 {
    if p.pool != 0u {
        return p.pooled_height * p.pooled_width;
    }
    return p.out_height * p.out_width;
}

// Index of a window's first output value.
fn out_base(window: u32) -> u32 {
    return window * p.out_channels * out_plane();
}

fn conv_site(idx: u32, group_multiple: u32) -> ConvSite {
    let groups = (position_groups() + group_multiple - 1u) / group_multiple * group_multiple;
    let blocks = (p.out_channels + CO_BLOCK - 1u) / CO_BLOCK;
    let per_window = blocks * groups;
    if idx >= batch_info[p.batch_slot] * per_window {
        var dead: ConvSite;
        return dead;
    }
    var s = group_site(idx / per_window, idx % groups);
    s.block = (idx % per_window) / groups;
    return s;
}

// The site of position group `group` of `window` (channel block 0): where
// its input starts and its 4 positions. A group past the last (padding)
// has no position that exists.
fn group_site(window: u32, group: u32) -> ConvSite {
    var s: ConvSite;
    s.live = true;
    s.window = window;
    let plane = p.out_height * p.out_width;
    var src = window;
    if p.gather_offset != NONE {
        src = indices[p.gather_offset + window];
    }
    s.in_base = src * p.in_channels * p.height * p.width;
    s.w_stride = (p.out_channels + CO_BLOCK - 1u) / CO_BLOCK * 4u;
    let pad = i32(p.padding);
    if p.pool != 0u {
        // The cell's 2×2 positions, row-major; a position past the map's
        // edge (the 'same' padding) or a group past the last cell is off.
        let cells = p.pooled_height * p.pooled_width;
        let c = min(group, cells - 1u);
        let y0 = i32(c / p.pooled_width * 2u) - i32(p.pool_pad_top);
        let x0 = i32(c % p.pooled_width * 2u) - i32(p.pool_pad_left);
        let y = vec4<i32>(y0, y0, y0 + 1, y0 + 1);
        let x = vec4<i32>(x0, x0 + 1, x0, x0 + 1);
        s.ok = vec4<bool>(group < cells) & (y >= vec4<i32>(0)) & (y < vec4<i32>(i32(p.out_height)))
            & (x >= vec4<i32>(0)) & (x < vec4<i32>(i32(p.out_width)));
        s.y = y - pad;
        s.x = x - pad;
        // pos0 is the cell: the stores write one value per channel there.
        s.pos0 = group;
        return s;
    }
    s.pos0 = group * POS_BLOCK;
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

// Writes the site's results: its 4 positions' 16 channels each, or with
// pooling the maximum over the cell's positions that exist (ReLU after the
// maximum: the two commute).
fn store_site(s: ConvSite, acc: ptr<function, array<vec4<f32>, 16>>) {
    let base = out_base(s.window);
    if p.pool == 0u {
        store(base, s.pos0, s.block, (*acc)[0], (*acc)[1], (*acc)[2], (*acc)[3]);
        store(base, s.pos0 + 1u, s.block, (*acc)[4], (*acc)[5], (*acc)[6], (*acc)[7]);
        store(base, s.pos0 + 2u, s.block, (*acc)[8], (*acc)[9], (*acc)[10], (*acc)[11]);
        store(base, s.pos0 + 3u, s.block, (*acc)[12], (*acc)[13], (*acc)[14], (*acc)[15]);
        return;
    }
    let cells = p.pooled_height * p.pooled_width;
    if s.pos0 >= cells {
        return;
    }
    // Per block of 4 channels, the max over the positions that exist; the
    // cell's first position always exists ('same' pads only at the end).
    var m = array<vec4<f32>, 4>((*acc)[0], (*acc)[1], (*acc)[2], (*acc)[3]);
    if s.ok.y {
        m[0] = max(m[0], (*acc)[4]);
        m[1] = max(m[1], (*acc)[5]);
        m[2] = max(m[2], (*acc)[6]);
        m[3] = max(m[3], (*acc)[7]);
    }
    if s.ok.z {
        m[0] = max(m[0], (*acc)[8]);
        m[1] = max(m[1], (*acc)[9]);
        m[2] = max(m[2], (*acc)[10]);
        m[3] = max(m[3], (*acc)[11]);
    }
    if s.ok.w {
        m[0] = max(m[0], (*acc)[12]);
        m[1] = max(m[1], (*acc)[13]);
        m[2] = max(m[2], (*acc)[14]);
        m[3] = max(m[3], (*acc)[15]);
    }
    for (var k = 0u; k < CO_BLOCK; k++) {
        let co = s.block * CO_BLOCK + k;
        if co < p.out_channels {
            var v = m[k / 4u][k % 4u] + bias[co];
            if p.relu != 0u {
                v = max(v, 0.0);
            }
            output[base + co * cells + s.pos0] = v;
        }
    }
}


// Writes 4 channels (channels 4·quad …) at the site's 4 positions, or with
// pooling their maximum over the cell's positions that exist; `a_j` holds
// position j's 4 channels. The quad-sized store of conv2d_split.wgsl and
// conv2d_gemm.wgsl.
fn store_quad(s: ConvSite, quad: u32, a0: vec4<f32>, a1: vec4<f32>, a2: vec4<f32>, a3: vec4<f32>) {
    let base = out_base(s.window);
    let co0 = quad * 4u;
    if p.pool == 0u {
        let plane = p.out_height * p.out_width;
        let a = array<vec4<f32>, 4>(a0, a1, a2, a3);
        for (var j = 0u; j < POS_BLOCK; j++) {
            let pos = s.pos0 + j;
            if pos < plane {
                for (var c = 0u; c < 4u; c++) {
                    let co = co0 + c;
                    if co < p.out_channels {
                        var v = a[j][c] + bias[co];
                        if p.relu != 0u {
                            v = max(v, 0.0);
                        }
                        output[base + co * plane + pos] = v;
                    }
                }
            }
        }
        return;
    }
    let cells = p.pooled_height * p.pooled_width;
    if s.pos0 >= cells {
        return;
    }
    var m = a0;
    if s.ok.y {
        m = max(m, a1);
    }
    if s.ok.z {
        m = max(m, a2);
    }
    if s.ok.w {
        m = max(m, a3);
    }
    for (var c = 0u; c < 4u; c++) {
        let co = co0 + c;
        if co < p.out_channels {
            var v = m[c] + bias[co];
            if p.relu != 0u {
                v = max(v, 0.0);
            }
            output[base + co * cells + s.pos0] = v;
        }
    }
}
