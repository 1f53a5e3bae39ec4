// Root → leaf routing on the GPU. One workgroup reads every window's root
// output from the results, picks its leaf (a sigmoid root: leaf 0 when
// P(group 0) ≥ threshold, else leaf 1; a softmax root: the argmax of its
// probabilities, the first on ties), compacts the window indices of each
// leaf into that leaf's list (stable: in window order, by workgroup prefix
// sums, two leaves per sum), stores leaf g's count in batch_info[1 + g], and
// writes the indirect dispatch arguments of every leaf kernel, so no
// read-back separates the stages.

struct RoutingParams {
    result_stride: u32,
    // Entries between one leaf's list in `indices` and the next's (leaf g's
    // list starts at g · list_stride).
    list_stride: u32,
    // Entries in `plan`: every leaf's kernels, leaf 0's first.
    plan_len: u32,
    threshold: f32,
    // Leaves, i.e. lists (≤ MAX_LEAVES).
    leaves: u32,
    // 0: a sigmoid root (one probability, compared with `threshold`);
    // else a softmax root over this many probabilities (argmax).
    root_classes: u32,
    _pad0: u32,
    _pad1: u32,
}

// How one leaf kernel's workgroup count follows from its leaf's window count:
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
    // The leaf whose kernel this is (whose count sizes it).
    leaf: u32,
}

@group(0) @binding(0) var<uniform> p: RoutingParams;
@group(0) @binding(1) var<storage, read_write> batch_info: array<u32>;
@group(0) @binding(2) var<storage, read_write> indices: array<u32>;
@group(0) @binding(3) var<storage, read> results: array<f32>;
@group(0) @binding(4) var<storage, read> plan: array<PlanEntry>;
@group(0) @binding(5) var<storage, read_write> dispatch_args: array<u32>;

const ROUTE_WG: u32 = 256u;
const MAX_X: u32 = 65535u;
const MAX_LEAVES: u32 = 16u;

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

// The leaf window b goes to.
fn leaf_of(b: u32) -> u32 {
    let row = b * p.result_stride;
    if p.root_classes == 0u {
        return select(1u, 0u, results[row] >= p.threshold);
    }
    var best = 0u;
    for (var k = 1u; k < p.root_classes; k++) {
        if results[row + k] > results[row + best] {
            best = k;
        }
    }
    return best;
}

@compute @workgroup_size(256)
fn route(@builtin(local_invocation_index) lid: u32) {
    if lid == 0u {
        batch_shared = batch_info[0];
    }
    let batch = workgroupUniformLoad(&batch_shared);
    // Windows listed so far, per leaf (the same in every invocation).
    var bases: array<u32, MAX_LEAVES>;
    let leaves = min(p.leaves, MAX_LEAVES);
    for (var start = 0u; start < batch; start += ROUTE_WG) {
        let b = start + lid;
        var leaf = MAX_LEAVES;
        if b < batch {
            leaf = leaf_of(b);
        }
        // Leaves `pair` and `pair + 1` share one sum: low 16 bits count the
        // first's windows, high 16 bits the second's (≤ 256 each).
        for (var pair = 0u; pair < leaves; pair += 2u) {
            var flag = 0u;
            if leaf == pair {
                flag = 1u;
            } else if leaf == pair + 1u {
                flag = 1u << 16u;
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
                indices[pair * p.list_stride + bases[pair] + (before & 0xffffu)] = b;
            } else if flag != 0u {
                indices[(pair + 1u) * p.list_stride + bases[pair + 1u] + (before >> 16u)] = b;
            }
            let total = scan[ROUTE_WG - 1u];
            bases[pair] += total & 0xffffu;
            if pair + 1u < leaves {
                bases[pair + 1u] += total >> 16u;
            }
            workgroupBarrier();
        }
    }
    if lid == 0u {
        for (var g = 0u; g < leaves; g++) {
            batch_info[1u + g] = bases[g];
        }
        for (var k = 0u; k < p.plan_len; k++) {
            let e = plan[k];
            write_args(k, e, bases[min(e.leaf, MAX_LEAVES - 1u)]);
        }
    }
}
