// CEM's elite update on the device: one workgroup per request finds the `elites` best finite
// rewards of the round (the elite threshold by bisection over the rewards' ordered bit
// patterns), keeps the best sequence seen so far, and fits mean, covariance (+ jitter, raised
// until it factors) and its Cholesky factor into the request's plan slot, which the next
// round's MODE_CEM_GAUSSIAN pass samples from.
// Twin: `cem_update` (selection, best) and `fit` / `cholesky` in engine/src/planner/cem.rs.
// Needs layout.wgsl and bindings.wgsl in front. Dispatch: (requests, 1, 1).

const WG: u32 = 256u;

var<workgroup> counts: array<u32, 256>;
var<workgroup> partial: array<f32, 256>;
var<workgroup> best_index: array<u32, 256>;

// Rewards as u32 keys in the order of the floats (larger key = larger reward).
fn order_key(v: f32) -> u32 {
    let b = bitcast<u32>(v);
    return select(b | 0x80000000u, ~b, (b & 0x80000000u) != 0u);
}

fn finite(v: f32) -> bool {
    return v == v && abs(v) <= 3.4028235e38;
}

fn count_at_least(lid: u32, count: u32, rewards: u32, key: u32) -> u32 {
    var n = 0u;
    for (var k = lid; k < count; k += WG) {
        let v = outputs[rewards + k];
        if (finite(v) && order_key(v) >= key) {
            n += 1u;
        }
    }
    counts[lid] = n;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            counts[lid] += counts[lid + s];
        }
        workgroupBarrier();
    }
    return workgroupUniformLoad(&counts[0]);
}

fn sum_all(lid: u32, value: f32) -> f32 {
    partial[lid] = value;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            partial[lid] += partial[lid + s];
        }
        workgroupBarrier();
    }
    return workgroupUniformLoad(&partial[0]);
}

@compute @workgroup_size(256)
fn cem_update(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let r = requests[wid.x];
    let count = select(r.k, pass_.count, pass_.count != 0u);
    let lid = lid3.x;
    let len = r.len;
    let rewards = pass_.total * pass_.horizon * 4u + r.first;
    let mean = r.plan_off;
    let best = r.plan_off + len;
    let best_reward = r.plan_off + 2u * len;
    let cov = r.plan_off + 2u * len + 2u;
    let chol = cov + len * len;

    let finite_n = count_at_least(lid, count, rewards, 0u);
    if (finite_n == 0u) {
        return;
    }
    let e = min(r.elites, finite_n);
    // The largest key with at least e rewards at or above it: the e-th largest reward.
    var threshold = 0u;
    for (var b = 0u; b < 32u; b++) {
        let candidate = threshold | (0x80000000u >> b);
        if (count_at_least(lid, count, rewards, candidate) >= e) {
            threshold = candidate;
        }
    }
    let m = count_at_least(lid, count, rewards, threshold); // e, more on ties

    // Best sample of the round (lowest index among equal rewards).
    var top_v = -3.4028235e38;
    var top_k = 0xffffffffu;
    for (var k = lid; k < count; k += WG) {
        let v = outputs[rewards + k];
        if (finite(v) && (v > top_v || top_k == 0xffffffffu)) {
            top_v = v;
            top_k = k;
        }
    }
    partial[lid] = top_v;
    best_index[lid] = top_k;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            let ov = partial[lid + s];
            let ok_ = best_index[lid + s];
            if (ok_ != 0xffffffffu && (best_index[lid] == 0xffffffffu || ov > partial[lid]
                || (ov == partial[lid] && ok_ < best_index[lid]))) {
                partial[lid] = ov;
                best_index[lid] = ok_;
            }
        }
        workgroupBarrier();
    }
    let round_best = partial[0];
    let round_top = best_index[0];
    let previous_best = plan[best_reward];
    storageBarrier();
    workgroupBarrier();
    if (round_best > previous_best) {
        for (var i = lid; i < len; i += WG) {
            plan[best + i] = samples[r.sample_off + round_top * len + i];
        }
        if (lid == 0u) {
            plan[best_reward] = round_best;
        }
    }

    // Mean of the elites.
    let inv_m = 1.0 / f32(m);
    for (var i = 0u; i < len; i++) {
        var s_i = 0.0;
        for (var k = lid; k < count; k += WG) {
            let v = outputs[rewards + k];
            if (finite(v) && order_key(v) >= threshold) {
                s_i += samples[r.sample_off + k * len + i];
            }
        }
        let total_i = sum_all(lid, s_i);
        if (lid == 0u) {
            plan[mean + i] = total_i * inv_m;
        }
    }
    storageBarrier();
    workgroupBarrier();
    // Covariance, lower triangle: one (a, b) entry per invocation at a time.
    for (var pi = lid; pi < len * len; pi += WG) {
        let a = pi / len;
        let b = pi % len;
        if (b > a) {
            continue;
        }
        let ma = plan[mean + a];
        let mb = plan[mean + b];
        var s_ab = 0.0;
        for (var k = 0u; k < count; k++) {
            let v = outputs[rewards + k];
            if (finite(v) && order_key(v) >= threshold) {
                let row = r.sample_off + k * len;
                s_ab += (samples[row + a] - ma) * (samples[row + b] - mb);
            }
        }
        plan[cov + a * len + b] = s_ab * inv_m;
    }
    storageBarrier();
    workgroupBarrier();
    // Cholesky of cov + jitter I, jitter raised tenfold until it factors (one invocation).
    if (lid == 0u) {
        var jit = max(r.jitter, 1e-9);
        for (var attempt = 0u; attempt < 40u; attempt++) {
            var good = true;
            for (var i = 0u; i < len && good; i++) {
                for (var j = 0u; j <= i; j++) {
                    var s = plan[cov + i * len + j];
                    if (i == j) {
                        s += jit;
                    }
                    for (var q = 0u; q < j; q++) {
                        s -= plan[chol + i * len + q] * plan[chol + j * len + q];
                    }
                    if (i == j) {
                        if (!(s > 0.0) || !finite(s)) {
                            good = false;
                            break;
                        }
                        plan[chol + i * len + i] = sqrt(s);
                    } else {
                        plan[chol + i * len + j] = s / plan[chol + j * len + j];
                    }
                }
                for (var j = i + 1u; j < len; j++) {
                    plan[chol + i * len + j] = 0.0;
                }
            }
            if (good) {
                break;
            }
            jit *= 10.0;
        }
        plan[best_reward + 1u] = f32(m);
    }
}
