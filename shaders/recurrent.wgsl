// One direction of a recurrent layer (LSTM or GRU, PyTorch gate order and
// equations) over a window's time steps, from a zero state; writes the last
// hidden state. The window is read as `steps` rows of `input_size` features
// (a [1][steps][axes] map is exactly that, row-major).
//
// The steps are sequential, so the parallelism is across windows and gate
// rows: one workgroup runs one window (workgroup index = window), its 64
// invocations stride over the gates · hidden rows. Per step: every row's
// W_ih x_t + b_ih and W_hh h + b_hh into workgroup memory, a barrier, the
// cell update of each hidden unit, a barrier. h and c live in workgroup
// memory for the whole sequence, so the recurrence never leaves the chip.
// Both pre-activations are kept apart because the GRU's candidate gate
// needs r · (W_hn h + b_hn).
//
// Bidirectional layers run this twice (reverse = 0, 1), each writing its
// `hidden` values at `out_offset` of a row of `out_stride` floats; the
// dispatch with `zero_tail` = 1 also zeroes the row's padding after its
// values, so a following dense layer can read whole vec4s.

const MAX_HIDDEN: u32 = 64u;
const MAX_ROWS: u32 = 256u; // 4 gates × MAX_HIDDEN

struct RecurrentParams {
    steps: u32,
    input_size: u32,
    hidden: u32,
    // 0: LSTM (gates i, f, g, o); 1: GRU (gates r, z, n).
    cell: u32,
    reverse: u32,
    out_stride: u32,
    out_offset: u32,
    zero_tail: u32,
    batch_slot: u32,
    // NONE, or the offset in `indices` of the list of input windows to read.
    gather_offset: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: RecurrentParams;
@group(0) @binding(1) var<storage, read> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read> indices: array<u32>;
@group(0) @binding(3) var<storage, read> input: array<f32>;
@group(0) @binding(4) var<storage, read> w_ih: array<f32>;
@group(0) @binding(5) var<storage, read> w_hh: array<f32>;
@group(0) @binding(6) var<storage, read> b_ih: array<f32>;
@group(0) @binding(7) var<storage, read> b_hh: array<f32>;
@group(0) @binding(8) var<storage, read_write> output: array<f32>;

var<workgroup> pre_x: array<f32, MAX_ROWS>;
var<workgroup> pre_h: array<f32, MAX_ROWS>;
var<workgroup> h: array<f32, MAX_HIDDEN>;
var<workgroup> c: array<f32, MAX_HIDDEN>;

fn sigmoid(v: f32) -> f32 {
    return 1.0 / (1.0 + exp(-v));
}

// Some drivers compute tanh as (e^2x − 1) / (e^2x + 1), which is NaN once
// e^2x overflows; tanh(±15) is ±1 in f32 already.
fn tanh_clamped(v: f32) -> f32 {
    return tanh(clamp(v, -15.0, 15.0));
}

@compute @workgroup_size(64)
fn recurrent(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    // Uniform across the workgroup (workgroup id, read-only storage), so the
    // early return keeps every barrier below in uniform control flow.
    let window = wid.x + wid.y * nwg.x;
    if window >= batch_info[p.batch_slot] {
        return;
    }
    var src = window;
    if p.gather_offset != NONE {
        src = indices[p.gather_offset + window];
    }
    let base = src * p.steps * p.input_size;
    let hidden = p.hidden;
    let rows = select(4u, 3u, p.cell == 1u) * hidden;
    for (var j = lid; j < hidden; j += WORKGROUP) {
        h[j] = 0.0;
        c[j] = 0.0;
    }
    workgroupBarrier();
    for (var s = 0u; s < p.steps; s++) {
        var t = s;
        if p.reverse != 0u {
            t = p.steps - 1u - s;
        }
        let x = base + t * p.input_size;
        for (var r = lid; r < rows; r += WORKGROUP) {
            var ax = b_ih[r];
            let wi = r * p.input_size;
            for (var i = 0u; i < p.input_size; i++) {
                ax += w_ih[wi + i] * input[x + i];
            }
            var ah = b_hh[r];
            let wh = r * hidden;
            for (var k = 0u; k < hidden; k++) {
                ah += w_hh[wh + k] * h[k];
            }
            pre_x[r] = ax;
            pre_h[r] = ah;
        }
        workgroupBarrier();
        for (var j = lid; j < hidden; j += WORKGROUP) {
            if p.cell == 0u {
                let ig = sigmoid(pre_x[j] + pre_h[j]);
                let fg = sigmoid(pre_x[hidden + j] + pre_h[hidden + j]);
                let gg = tanh_clamped(pre_x[2u * hidden + j] + pre_h[2u * hidden + j]);
                let og = sigmoid(pre_x[3u * hidden + j] + pre_h[3u * hidden + j]);
                let cj = fg * c[j] + ig * gg;
                c[j] = cj;
                h[j] = og * tanh_clamped(cj);
            } else {
                let rg = sigmoid(pre_x[j] + pre_h[j]);
                let zg = sigmoid(pre_x[hidden + j] + pre_h[hidden + j]);
                let ng = tanh_clamped(pre_x[2u * hidden + j] + rg * pre_h[2u * hidden + j]);
                h[j] = (1.0 - zg) * ng + zg * h[j];
            }
        }
        workgroupBarrier();
    }
    let out = window * p.out_stride + p.out_offset;
    for (var j = lid; j < hidden; j += WORKGROUP) {
        output[out + j] = h[j];
    }
    if p.zero_tail != 0u {
        for (var j = p.out_offset + hidden + lid; j < p.out_stride; j += WORKGROUP) {
            output[window * p.out_stride + j] = 0.0;
        }
    }
}
