// Root → leaf routing on the GPU. One workgroup reads every window's P(upper)
// from the results, compacts the window indices routed up and down into two
// lists (stable: in window order, by a workgroup prefix sum), stores the two
// counts in batch_info[1], batch_info[2], and writes the indirect dispatch
// arguments of every leaf kernel, so no read-back separates the stages.

struct RoutingParams {
    result_stride: u32,
    // Offset of the lower list in `indices` (the upper list starts at 0).
    lower_offset: u32,
    // Kernels per leaf, i.e. entries in `plan`; args are written for the upper
    // leaf's kernels first, then the lower leaf's.
    plan_len: u32,
    threshold: f32,
}

// How one leaf kernel's workgroup count follows from its window count:
// mode 0 (elementwise): n = ceil(count · per_window / divisor) workgroups,
//   split as (min(n, 65535), ceil(n / 65535));
// mode 1 (dense): (fixed_x, ceil(count / divisor) · per_window);
// mode 2 (single workgroup): (1, 1) when count > 0;
// mode 3 (tiles): n = ceil(count · per_window / divisor) · fixed_x
//   workgroups, split as in mode 0.
struct PlanEntry {
    mode: u32,
    per_window: u32,
    divisor: u32,
    fixed_x: u32,
}

@group(0) @binding(0) var<uniform> p: RoutingParams;
@group(0) @binding(1) var<storage, read_write> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read_write> indices: array<u32>;
@group(0) @binding(3) var<storage, read> results: array<f32>;
@group(0) @binding(4) var<storage, read> plan: array<PlanEntry>;
@group(0) @binding(5) var<storage, read_write> dispatch_args: array<u32>;

const ROUTE_WG: u32 = 256u;
const MAX_X: u32 = 65535u;

var<workgroup> scan: array<u32, ROUTE_WG>;
var<workgroup> batch_shared: u32;

fn write_args(slot: u32, e: PlanEntry, count: u32) {
    var x = 0u;
    var y = 0u;
    if e.mode == 0u {
        let n = (count * e.per_window + e.divisor - 1u) / e.divisor;
        x = min(n, MAX_X);
        y = (n + MAX_X - 1u) / MAX_X;
    } else if e.mode == 1u {
        x = e.fixed_x;
        y = (count + e.divisor - 1u) / e.divisor * e.per_window;
    } else if e.mode == 3u {
        let n = (count * e.per_window + e.divisor - 1u) / e.divisor * e.fixed_x;
        x = min(n, MAX_X);
        y = (n + MAX_X - 1u) / MAX_X;
    } else {
        x = 1u;
        y = min(count, 1u);
    }
    if y == 0u {
        x = 0u;
    }
    dispatch_args[slot * 3u] = x;
    dispatch_args[slot * 3u + 1u] = max(y, 1u);
    dispatch_args[slot * 3u + 2u] = 1u;
}

@compute @workgroup_size(256)
fn route(@builtin(local_invocation_index) lid: u32) {
    if lid == 0u {
        batch_shared = batch_info[0];
    }
    let batch = workgroupUniformLoad(&batch_shared);
    var up_base = 0u;
    var down_base = 0u;
    for (var start = 0u; start < batch; start += ROUTE_WG) {
        let b = start + lid;
        // Low 16 bits count windows routed up, high 16 bits down (≤ 256 each).
        var flag = 0u;
        if b < batch {
            if results[b * p.result_stride] >= p.threshold {
                flag = 1u;
            } else {
                flag = 1u << 16u;
            }
        }
        scan[lid] = flag;
        workgroupBarrier();
        for (var offset = 1u; offset < ROUTE_WG; offset *= 2u) {
            var add = 0u;
            if lid >= offset {
                add = scan[lid - offset];
            }
            workgroupBarrier();
            scan[lid] += add;
            workgroupBarrier();
        }
        let before = scan[lid] - flag;
        if flag == 1u {
            indices[up_base + (before & 0xffffu)] = b;
        } else if flag != 0u {
            indices[p.lower_offset + down_base + (before >> 16u)] = b;
        }
        let total = scan[ROUTE_WG - 1u];
        up_base += total & 0xffffu;
        down_base += total >> 16u;
        workgroupBarrier();
    }
    if lid == 0u {
        batch_info[1] = up_base;
        batch_info[2] = down_base;
        for (var k = 0u; k < p.plan_len; k++) {
            write_args(k, plan[k], up_base);
            write_args(p.plan_len + k, plan[k], down_base);
        }
    }
}
