// dense_gemv.wgsl's entry point where wgpu's SUBGROUP feature is present, at
// whatever width the adapter's subgroups have (8 to 64 here, up to 128
// allowed): each subgroup adds its lanes' sums with `subgroupAdd`, a
// register reduction, and the workgroup adds one value per subgroup, found
// by `subgroup_id`, instead of a 6-level tree with a barrier per level.

var<workgroup> subgroup_sums: array<array<vec4<f32>, GEMV_WINDOWS>, WORKGROUP>;

@compute @workgroup_size(64)
fn dense_gemv_subgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
    @builtin(subgroup_id) subgroup: u32,
    @builtin(num_subgroups) subgroups: u32,
) {
    let s = gemv_site(wid);
    let a = gemv_accumulate(s, lid);
    let sums = array<vec4<f32>, GEMV_WINDOWS>(
        subgroupAdd(a[0]),
        subgroupAdd(a[1]),
        subgroupAdd(a[2]),
        subgroupAdd(a[3]),
    );
    if lane == 0u {
        subgroup_sums[subgroup] = sums;
    }
    workgroupBarrier();
    if lid < s.windows {
        var total = vec4<f32>(0.0);
        for (var k = 0u; k < subgroups; k++) {
            total += subgroup_sums[k][lid];
        }
        gemv_store(s, lid, total);
    }
}
