// Batch normalization in eval mode, in place, as the per-channel affine map
// y = x · scale + shift with scale = gamma / sqrt(var + eps) and
// shift = beta − mean · scale folded on the host at load time; optionally
// followed by ReLU (the network always applies ReLU after batch norm).

struct BatchNormParams {
    channels: u32,
    plane: u32,
    batch_slot: u32,
    relu: u32,
}

@group(0) @binding(0) var<uniform> p: BatchNormParams;
@group(0) @binding(1) var<storage, read> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read> scale: array<f32>;
@group(0) @binding(3) var<storage, read> shift: array<f32>;
@group(0) @binding(4) var<storage, read_write> data: array<f32>;

@compute @workgroup_size(64)
fn batch_norm(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_index(gid, nwg);
    if idx >= batch_info[p.batch_slot] * p.channels * p.plane {
        return;
    }
    let c = (idx / p.plane) % p.channels;
    var v = data[idx] * scale[c] + shift[c];
    if p.relu != 0u {
        v = max(v, 0.0);
    }
    data[idx] = v;
}
