// dense_gemv.wgsl's entry point for any adapter: the 64 invocations' sums
// are added by a tree in workgroup memory.

var<workgroup> gemv_sums: array<array<vec4<f32>, GEMV_WINDOWS>, WORKGROUP>;

@compute @workgroup_size(64)
fn dense_gemv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let s = gemv_site(wid);
    gemv_sums[lid] = gemv_accumulate(s, lid);
    workgroupBarrier();
    for (var stride = WORKGROUP / 2u; stride > 0u; stride /= 2u) {
        if lid < stride {
            for (var t = 0u; t < GEMV_WINDOWS; t++) {
                gemv_sums[lid][t] += gemv_sums[lid + stride][t];
            }
        }
        workgroupBarrier();
    }
    if lid < s.windows {
        gemv_store(s, lid, gemv_sums[0][lid]);
    }
}
