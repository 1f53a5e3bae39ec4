// Conventions shared by every rlcnn kernel (prepended to each shader file at
// load time, so each file stays one operation family):
// - Elementwise kernels run one invocation per output value, 64 per
//   workgroup, dispatched as (x, y) workgroups with x ≤ 65 535; the linear
//   index is gid.x + gid.y · (num_workgroups.x · 64).
// - The batch size is read from `batch_info[batch_slot]`, written by the host
//   (slot 0: the whole batch) or by the routing kernel (slot 1 + g: the
//   windows routed to leaf g; upper 0 and lower 1 in the 2 × 4 model), so one
//   recorded command buffer serves every batch and the leaves run on
//   GPU-side counts.

const WORKGROUP: u32 = 64u;
const NONE: u32 = 0xffffffffu;

fn linear_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WORKGROUP;
}
