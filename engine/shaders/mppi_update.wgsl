// MPPI's update on the device: one workgroup per request computes
// mean = sum_k w_k a_k / sum_k w_k with w_k = exp(gamma (R_k - max R)) into the request's mean
// slot, so the next iteration (or the plan pass) samples around it without a readback.
// Twin: `mppi_update` in engine/src/planner/mppi.rs (same reduction, f64 there, f32 here).
// Needs layout.wgsl and bindings.wgsl in front. Dispatch: (requests, 1, 1).

const WG: u32 = 256u;
const MAX_SEQ_UPDATE: u32 = 64u;

var<workgroup> partial: array<f32, 256>;

// Tree reduction of `partial` (sum, or max when `take_max`); every invocation gets the result.
fn reduce(lid: u32, value: f32, take_max: bool) -> f32 {
    partial[lid] = value;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            if (take_max) {
                partial[lid] = max(partial[lid], partial[lid + s]);
            } else {
                partial[lid] = partial[lid] + partial[lid + s];
            }
        }
        workgroupBarrier();
    }
    return workgroupUniformLoad(&partial[0]);
}

fn is_finite(v: f32) -> bool {
    return v == v && abs(v) <= 3.4028235e38;
}

@compute @workgroup_size(256)
fn mppi_update(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let r = requests[wid.x];
    let lid = lid3.x;
    let total = pass_.total;
    let rewards = total * pass_.horizon * 4u + r.first;
    var best = -3.4028235e38;
    for (var k = lid; k < r.k; k += WG) {
        let v = outputs[rewards + k];
        if (is_finite(v)) {
            best = max(best, v);
        }
    }
    best = reduce(lid, best, true);
    if (best <= -3.4028235e38) {
        return; // every reward NaN or infinite: keep the previous mean (uniform across the group)
    }
    let len = r.len;
    var acc: array<f32, 64>; // MAX_SEQ, zeroed
    var weight = 0.0;
    for (var k = lid; k < r.k; k += WG) {
        let v = outputs[rewards + k];
        let w = exp(r.temperature * (v - best));
        if (!is_finite(v) || !(w > 0.0)) {
            continue;
        }
        weight += w;
        let row = r.sample_off + k * len;
        for (var i = 0u; i < len; i++) {
            acc[i] += w * samples[row + i];
        }
    }
    let sum_w = reduce(lid, weight, false);
    for (var i = 0u; i < len; i++) {
        let a = reduce(lid, acc[i], false);
        if (lid == 0u && sum_w > 0.0) {
            plan[r.plan_off + i] = a / sum_w;
        }
    }
}
