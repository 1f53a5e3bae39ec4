// Two micro-kernels that measure the adapter's ceilings in the same run as the
// model, so the model's kernels can be stated as a fraction of them:
// - copy_vec4: a streaming vec4 copy (bandwidth: bytes read + written / time);
// - fma_loop: a register-blocked chain of vec4 FMAs with no memory traffic in
//   the loop (arithmetic rate: 2 FLOPs per lane per FMA / time).

struct CeilingParams {
    // copy: vec4s to copy; fma: loop iterations per invocation.
    n: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: CeilingParams;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

@compute @workgroup_size(64)
fn copy_vec4(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg);
    if i < p.n {
        dst[i] = src[i];
    }
}

// FMAs per iteration per invocation: 8 independent vec4 chains.
@compute @workgroup_size(64)
fn fma_loop(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg);
    let seed = f32(i & 255u) * 1e-3;
    let m = vec4<f32>(0.9999, 0.9998, 0.9997, 0.9996);
    let c = vec4<f32>(seed, 1e-4, 2e-4, 3e-4);
    var a0 = vec4<f32>(seed);
    var a1 = a0 + 0.1;
    var a2 = a0 + 0.2;
    var a3 = a0 + 0.3;
    var a4 = a0 + 0.4;
    var a5 = a0 + 0.5;
    var a6 = a0 + 0.6;
    var a7 = a0 + 0.7;
    for (var k = 0u; k < p.n; k++) {
        a0 = fma(a0, m, c);
        a1 = fma(a1, m, c);
        a2 = fma(a2, m, c);
        a3 = fma(a3, m, c);
        a4 = fma(a4, m, c);
        a5 = fma(a5, m, c);
        a6 = fma(a6, m, c);
        a7 = fma(a7, m, c);
    }
    // One write per invocation keeps the loop from being optimized away.
    dst[i] = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7;
}
