// Activations: ReLU in place, and the stage heads (sigmoid, softmax) that
// turn logits into probabilities and write them into the results buffer,
// scattered back to each window's position in the whole batch.
//
// Results are result_stride floats per window; each head writes its
// probabilities from its result offset and its logits logit_offset further
// on (the host's ResultLayout). For the paper's models (stride 16, logits
// from 8):
//   two-stage model: [p_upper, p_leaf_1..4, leaf (0 upper, 1 lower), 0, 0,
//                     logit_upper, logit_leaf_1..4, 0, 0, 0]
//   single-stage:    [p_R1..p_R8, logit_R1..logit_R8]
// Other layouts: the root's G values, the largest leaf's M, the leaf that
// ran, the logits from the next multiple of 4.

struct ActivationParams {
    // relu: values per window; heads: classes (1 for sigmoid).
    per_window: u32,
    batch_slot: u32,
    // NONE, or the offset in `indices` mapping compact rows to batch windows.
    scatter_offset: u32,
    // Where in a window's results the probabilities go.
    result_offset: u32,
    // NONE, or where to record which leaf ran (its value: `leaf_id`).
    leaf_slot: u32,
    leaf_id: u32,
    result_stride: u32,
    // How far after its probabilities the head writes its logits.
    logit_offset: u32,
}

@group(0) @binding(0) var<uniform> p: ActivationParams;
@group(0) @binding(1) var<storage, read> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read> indices: array<u32>;
@group(0) @binding(3) var<storage, read_write> data: array<f32>;
@group(0) @binding(4) var<storage, read_write> results: array<f32>;

@compute @workgroup_size(64)
fn relu(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_index(gid, nwg);
    if idx >= batch_info[p.batch_slot] * p.per_window {
        return;
    }
    data[idx] = max(data[idx], 0.0);
}

fn result_base(b: u32) -> u32 {
    var w = b;
    if p.scatter_offset != NONE {
        w = indices[p.scatter_offset + b];
    }
    if p.leaf_slot != NONE {
        results[w * p.result_stride + p.leaf_slot] = f32(p.leaf_id);
    }
    return w * p.result_stride + p.result_offset;
}

@compute @workgroup_size(64)
fn sigmoid_head(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = linear_index(gid, nwg);
    if b >= batch_info[p.batch_slot] {
        return;
    }
    let base = result_base(b);
    for (var k = 0u; k < p.per_window; k++) {
        let logit = data[b * p.per_window + k];
        results[base + k] = 1.0 / (1.0 + exp(-logit));
        results[base + p.logit_offset + k] = logit;
    }
}

@compute @workgroup_size(64)
fn softmax_head(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = linear_index(gid, nwg);
    if b >= batch_info[p.batch_slot] {
        return;
    }
    let row = b * p.per_window;
    var m = data[row];
    for (var k = 1u; k < p.per_window; k++) {
        m = max(m, data[row + k]);
    }
    var sum = 0.0;
    for (var k = 0u; k < p.per_window; k++) {
        sum += exp(data[row + k] - m);
    }
    let base = result_base(b);
    for (var k = 0u; k < p.per_window; k++) {
        results[base + k] = exp(data[row + k] - m) / sum;
        results[base + p.logit_offset + k] = data[row + k];
    }
}
