// The split-K GEMV's second pass (see dense_gemv.wgsl): out[b][o] =
// act(Σ_s partial[b][s][o]), one invocation per output value, reading the
// partial sums through binding 2. Slice 0 already holds the bias. The
// parameters and bindings come from dense_layer.wgsl, prepended.

@compute @workgroup_size(64)
fn dense_reduce(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_index(gid, nwg);
    if idx >= batch_info[p.batch_slot] * p.out_features {
        return;
    }
    let window = idx / p.out_features;
    let row = idx % p.out_features;
    var v = 0.0;
    for (var s = 0u; s < p.splits; s++) {
        let at = (window * p.splits + s) * p.out_features + row;
        v += input[at / 4u][at % 4u];
    }
    if p.relu != 0u {
        v = max(v, 0.0);
    }
    output[idx] = v;
}
