// The fused rollout: U = 4 invocations per (sample, request). It makes the sample's sequence
// (given, or drawn here for MPPI and CEM), rolls it out through the robot's dynamics MLP, runs
// the perception head over the horizon and computes the task reward — the stages of the CPU
// twin `engine/src/eval/cpu/rollout.rs` (`rollout_block`: `dynamics_mlp`, `head`,
// `task_reward`) under the same names in the same order, for one sample instead of a block of 128.
// Needs layout.wgsl, bindings.wgsl and rng.wgsl in front. Dispatch: (ceil(max K / S), requests, 1).

const MAX_SEQ: u32 = 64u;
const MAX_WIDTH: u32 = 256u;
// The perception model's sizes (H, HIDDEN, EMBED, POSE_EMBED, CELLS, FEATURES, EMBEDDING, ...)
// are constants the host puts in front of this file for the model it serves
// (`GpuEvaluator::new`), so every per-step loop has a fixed trip count and the arrays their
// exact size.

// Per-invocation arrays live in the entry point (function address space) and are passed to
// the stages by pointer.
alias Seq = array<f32, MAX_SEQ>;
alias Poses = array<f32, H * 3u>;
alias Steps = array<f32, H>;
alias Wide = array<f32, MAX_WIDTH>;

// Stage 0: the sequence of sample k into `seq` (and `samples`, where drawn here).
fn make_sequence(r: Request, k: u32, seq: ptr<function, Seq>, x: ptr<function, Wide>) {
    let len = r.len;
    let dim = select(r.action_dim, 3u, r.kind == 1u);
    let seed_lo = r.seeds[2u * pass_.round];
    let seed_hi = r.seeds[2u * pass_.round + 1u];
    let base = k * len;
    let mode = pass_.mode;
    if (mode == MODE_MPPI) {
        // a_i = beta (mean_i + sigma eps_i) + (1 - beta) a_{i - dim}, a_{-1} = mean_0, clipped
        let beta = r.smoothing;
        for (var i = 0u; i < len; i++) {
            let d = i % dim;
            let low = inputs[r.bounds_off + d];
            let high = inputs[r.bounds_off + dim + d];
            let sigma = r.noise * 0.5 * (high - low);
            let u = plan[r.plan_off + i] + sigma * normal(seed_lo, seed_hi, base + i);
            var prev = 0.0;
            if (i < dim) {
                prev = plan[r.plan_off + d];
            } else {
                prev = (*seq)[i - dim];
            }
            (*seq)[i] = clamp(beta * u + (1.0 - beta) * prev, low, high);
        }
    } else if (mode == MODE_CEM_UNIFORM) {
        // uniform over the bounds; the warm start (from the host) replaces sample 0
        for (var i = 0u; i < len; i++) {
            let d = i % dim;
            let low = inputs[r.bounds_off + d];
            let high = inputs[r.bounds_off + dim + d];
            if (k == 0u && r.has_warm == 1u) {
                (*seq)[i] = plan[r.plan_off + i];
            } else {
                (*seq)[i] = low + (high - low) * uniform01(seed_lo, seed_hi, base + i);
            }
        }
    } else if (mode == MODE_CEM_GAUSSIAN) {
        // mean + L z, clipped
        let chol = r.plan_off + 2u * len + 2u + len * len;
        for (var i = 0u; i < len; i++) {
            (*x)[i] = normal(seed_lo, seed_hi, base + i);
        }
        for (var i = 0u; i < len; i++) {
            let d = i % dim;
            var lz = 0.0;
            for (var j = 0u; j <= i; j++) {
                lz += plan[chol + i * len + j] * (*x)[j];
            }
            let low = inputs[r.bounds_off + d];
            let high = inputs[r.bounds_off + dim + d];
            (*seq)[i] = clamp(plan[r.plan_off + i] + lz, low, high);
        }
    } else if (mode == MODE_PLAN_MEAN) {
        for (var i = 0u; i < len; i++) {
            (*seq)[i] = plan[r.plan_off + i];
        }
    } else if (mode == MODE_PLAN_BEST) {
        for (var i = 0u; i < len; i++) {
            (*seq)[i] = plan[r.plan_off + len + i];
        }
    } else {
        // MODE_EVALUATE: the host's sequences
        for (var i = 0u; i < len; i++) {
            (*seq)[i] = samples[r.sample_off + k * len + i];
        }
    }
    if (mode == MODE_MPPI || mode == MODE_CEM_UNIFORM || mode == MODE_CEM_GAUSSIAN) {
        for (var i = 0u; i < len; i++) {
            samples[r.sample_off + k * len + i] = (*seq)[i];
        }
    }
}

// Twin: `dense_vec` — y = b + x W for one vector (ReLU if asked), weights in `dynamics`.
fn dynamics_layer(l: Dense, base: u32, relu: bool, x: ptr<function, Wide>, y: ptr<function, Wide>) {
    let quads = l.input / 4u;
    for (var o = 0u; o < l.output; o++) {
        var acc = dynamics[base + l.bias + o];
        // Four inputs per iteration (see LOOP BUDGET in shaders/README.md), then the rest.
        for (var q = 0u; q < quads; q++) {
            let i = 4u * q;
            let w = base + l.weight + i * l.output + o;
            acc += (*x)[i] * dynamics[w] + (*x)[i + 1u] * dynamics[w + l.output]
                + (*x)[i + 2u] * dynamics[w + 2u * l.output] + (*x)[i + 3u] * dynamics[w + 3u * l.output];
        }
        for (var i = 4u * quads; i < l.input; i++) {
            acc += (*x)[i] * dynamics[base + l.weight + i * l.output + o];
        }
        if (relu) {
            acc = max(acc, 0.0);
        }
        (*y)[o] = acc;
    }
    for (var o = 0u; o < l.output; o++) {
        (*x)[o] = (*y)[o];
    }
}

// Stage 1 (twin: `dynamics_mlp`): [state, a_0 .. a_{H-1}] -> [H][dx, dy, dyaw] into `dp`.
fn dynamics_mlp(r: Request, seq: ptr<function, Seq>, x: ptr<function, Wide>, y: ptr<function, Wide>, dp: ptr<function, Poses>) {
    for (var i = 0u; i < r.state_dim; i++) {
        (*x)[i] = inputs[r.state_off + i];
    }
    for (var i = 0u; i < r.len; i++) {
        (*x)[r.state_dim + i] = (*seq)[i];
    }
    for (var l = 0u; l < r.n_dyn; l++) {
        dynamics_layer(r.dyn_layers[l], r.dyn_base, l + 1u < r.n_dyn, x, y);
    }
    for (var i = 0u; i < H * 3u; i++) {
        (*dp)[i] = (*x)[i];
    }
}

fn sigmoid(v: f32) -> f32 {
    return 0.5 * tanh(0.5 * v) + 0.5;
}

// Stage 2 (twin: `head`): per step, pose embedding -> LSTM gates -> cell -> logit.
// Stage 2 is shared: U invocations work on one sample, each owning the hidden units
// j = u, u + U, u + 2U, ... of the LSTM; [embedding | h] of the workgroup's S samples lives in
// workgroup memory. The sample's lead invocation (u = 0) makes the pose embedding and collects
// the logit. Every invocation of the workgroup reaches every barrier.
const TAU: f32 = 6.2831855;
const U: u32 = 4u;
const S: u32 = 16u; // samples per workgroup: 64 / U
const UNITS: u32 = HIDDEN / U;

var<workgroup> xh: array<f32, S * XH>;
var<workgroup> partial: array<f32, 64>;
// Spatial attention (CELLS > 0): each sample's logits, then weights, over the map's cells.
var<workgroup> attention: array<f32, S * ATT_CELLS>;

// Stage 2 (twin: `head`): per step, pose embedding -> LSTM gates -> cell -> logit.
// `view` 0 is the image as taken; the others (an ensemble, VIEWS > 1) follow it in `inputs` in
// the CPU's embedding order (engine/src/eval/views.rs): with MIRRORS = 2 every odd view is
// mirrored (x and yaw negated), and views from MIRRORS on are zoomed (each forward offset
// divided by ZOOM, each heading squeezed to match, kept continuous along the sequence).
// With attention (CELLS > 0) the U invocations then share the softmax over the map's cells and
// the attended features, which enter [embedding | h] after the pose embedding (twin: `attend`).
fn head(r: Request, view: u32, s: u32, u: u32, lead: bool, dp: ptr<function, Poses>, x: ptr<function, Wide>, y: ptr<function, Wide>, coll: ptr<function, Steps>) {
    let p = perception_layout;
    let g4 = 4u * HIDDEN;
    let base = s * XH;
    let embed_off = r.embed_off + view * EMBEDDING;
    let flip = select(1.0, -1.0, MIRRORS == 2u && view % 2u == 1u);
    let zoomed = view >= MIRRORS;
    var prev_yaw = 0.0;
    var c: array<f32, UNITS>;
    var h_new: array<f32, UNITS>;
    for (var m = 0u; m < UNITS; m++) {
        let j = u + U * m;
        xh[base + EMBED + j] = inputs[embed_off + j];
        c[m] = inputs[embed_off + HIDDEN + j];
    }
    for (var t = 0u; t < H; t++) {
        // Pose embedding (lead): the pose change through the ReLU pose layers.
        if (lead) {
            var fwd = (*dp)[t * 3u + 1u];
            var yaw = (*dp)[t * 3u + 2u];
            if (zoomed) {
                fwd = fwd / ZOOM;
                let q = atan2(sin(yaw), cos(yaw) / ZOOM);
                yaw = q + floor((prev_yaw - q) / TAU + 0.5) * TAU;
                prev_yaw = yaw;
            }
            (*x)[0] = flip * (*dp)[t * 3u];
            (*x)[1] = fwd;
            (*x)[2] = flip * yaw;
            for (var l = 0u; l < p.n_pose; l++) {
                let layer = p.pose[l];
                for (var o = 0u; o < layer.output; o++) {
                    var acc = perception[layer.bias + o];
                    for (var i = 0u; i < layer.input; i++) {
                        acc += (*x)[i] * perception[layer.weight + i * layer.output + o];
                    }
                    (*y)[o] = max(acc, 0.0);
                }
                for (var o = 0u; o < layer.output; o++) {
                    (*x)[o] = (*y)[o];
                }
            }
            for (var i = 0u; i < POSE_EMBED; i++) {
                xh[base + i] = (*x)[i];
            }
        }
        workgroupBarrier();
        if (CELLS > 0u) {
            attend(s, u, embed_off);
        }
        // Gates [embedding | h] W + b (order i, f, g, o) of this invocation's units, then the
        // cell update; four inputs per iteration (LOOP BUDGET in shaders/README.md).
        let w = p.lstm.weight;
        for (var m = 0u; m < UNITS; m++) {
            let j = u + U * m;
            var g = vec4<f32>(
                perception[p.lstm.bias + j],
                perception[p.lstm.bias + HIDDEN + j],
                perception[p.lstm.bias + 2u * HIDDEN + j],
                perception[p.lstm.bias + 3u * HIDDEN + j],
            );
            for (var q = 0u; q < XH / 4u; q++) {
                let i = 4u * q;
                let r0 = w + i * g4 + j;
                let r1 = r0 + g4;
                let r2 = r1 + g4;
                let r3 = r2 + g4;
                g += xh[base + i] * vec4<f32>(perception[r0], perception[r0 + HIDDEN],
                    perception[r0 + 2u * HIDDEN], perception[r0 + 3u * HIDDEN]);
                g += xh[base + i + 1u] * vec4<f32>(perception[r1], perception[r1 + HIDDEN],
                    perception[r1 + 2u * HIDDEN], perception[r1 + 3u * HIDDEN]);
                g += xh[base + i + 2u] * vec4<f32>(perception[r2], perception[r2 + HIDDEN],
                    perception[r2 + 2u * HIDDEN], perception[r2 + 3u * HIDDEN]);
                g += xh[base + i + 3u] * vec4<f32>(perception[r3], perception[r3 + HIDDEN],
                    perception[r3 + 2u * HIDDEN], perception[r3 + 3u * HIDDEN]);
            }
            for (var i = 4u * (XH / 4u); i < XH; i++) {
                let row = w + i * g4 + j;
                g += xh[base + i] * vec4<f32>(perception[row], perception[row + HIDDEN],
                    perception[row + 2u * HIDDEN], perception[row + 3u * HIDDEN]);
            }
            let cn = sigmoid(g.y) * c[m] + sigmoid(g.x) * tanh(g.z);
            c[m] = cn;
            h_new[m] = sigmoid(g.w) * tanh(cn);
        }
        workgroupBarrier();
        for (var m = 0u; m < UNITS; m++) {
            xh[base + EMBED + u + U * m] = h_new[m];
        }
        workgroupBarrier();
        // Output MLP relu(h W1 + b1) . w2: this invocation's share of the units, then the lead
        // adds the U shares and b2 -> probability.
        var share = 0.0;
        let stride = p.out1.output;
        for (var o = u; o < stride; o += U) {
            var acc = perception[p.out1.bias + o];
            for (var q = 0u; q < HIDDEN / 4u; q++) {
                let i = 4u * q;
                let wi = p.out1.weight + i * stride + o;
                acc += xh[base + EMBED + i] * perception[wi]
                    + xh[base + EMBED + i + 1u] * perception[wi + stride]
                    + xh[base + EMBED + i + 2u] * perception[wi + 2u * stride]
                    + xh[base + EMBED + i + 3u] * perception[wi + 3u * stride];
            }
            for (var i = 4u * (HIDDEN / 4u); i < HIDDEN; i++) {
                acc += xh[base + EMBED + i] * perception[p.out1.weight + i * stride + o];
            }
            share += max(acc, 0.0) * perception[p.out2.weight + o];
        }
        partial[s * U + u] = share;
        workgroupBarrier();
        if (lead) {
            var logit = perception[p.out2.bias];
            for (var v = 0u; v < U; v++) {
                logit += partial[s * U + v];
            }
            (*coll)[t] = sigmoid(logit);
        }
        workgroupBarrier();
    }
}

// Spatial attention for sample `s` at one step (twin: `attend` in cpu/rollout.rs), shared by
// its U invocations: the logits of cells u, u + U, ... from the pose embedding in `xh`, the
// softmax over all cells, then features u, u + U, ... of the map (after h0 ++ c0 in `inputs`)
// weighted by it, into `xh` after the pose embedding. Every invocation reaches every barrier.
fn attend(s: u32, u: u32, embed_off: u32) {
    let a = perception_layout.attend;
    let base = s * XH;
    let row = s * ATT_CELLS;
    for (var o = u; o < CELLS; o += U) {
        var acc = perception[a.bias + o];
        for (var q = 0u; q < POSE_EMBED / 4u; q++) {
            let i = 4u * q;
            let w = a.weight + i * CELLS + o;
            acc += xh[base + i] * perception[w] + xh[base + i + 1u] * perception[w + CELLS]
                + xh[base + i + 2u] * perception[w + 2u * CELLS]
                + xh[base + i + 3u] * perception[w + 3u * CELLS];
        }
        for (var i = 4u * (POSE_EMBED / 4u); i < POSE_EMBED; i++) {
            acc += xh[base + i] * perception[a.weight + i * CELLS + o];
        }
        attention[row + o] = acc;
    }
    workgroupBarrier();
    var top = attention[row];
    for (var o = 1u; o < CELLS; o++) {
        top = max(top, attention[row + o]);
    }
    var sum = 0.0;
    for (var o = 0u; o < CELLS; o++) {
        sum += exp(attention[row + o] - top);
    }
    workgroupBarrier();
    for (var o = u; o < CELLS; o += U) {
        attention[row + o] = exp(attention[row + o] - top) / sum;
    }
    workgroupBarrier();
    let map = embed_off + 2u * HIDDEN;
    for (var f = u; f < FEATURES; f += U) {
        var acc = 0.0;
        for (var q = 0u; q < CELLS / 4u; q++) {
            let c = 4u * q;
            let m = map + c * FEATURES + f;
            acc += attention[row + c] * inputs[m] + attention[row + c + 1u] * inputs[m + FEATURES]
                + attention[row + c + 2u] * inputs[m + 2u * FEATURES]
                + attention[row + c + 3u] * inputs[m + 3u * FEATURES];
        }
        for (var c = 4u * (CELLS / 4u); c < CELLS; c++) {
            acc += attention[row + c] * inputs[map + c * FEATURES + f];
        }
        xh[base + POSE_EMBED + f] = acc;
    }
    workgroupBarrier();
}

fn wrap_angle(a: f32) -> f32 {
    // Rust's f32::round rounds halves away from zero; WGSL's round() to even.
    let q = a * (1.0 / 6.283185307179586);
    return a - 6.283185307179586 * (sign(q) * floor(abs(q) + 0.5));
}

// The yaw that faces (vx, vy) in the robot frame (x left, y forward, yaw positive right).
fn bearing(vx: f32, vy: f32) -> f32 {
    return atan2(-vx, vy);
}

// Curvatures below this (1/m) are no turn; a way of turning is usable at this share of the
// other's (twins: `STRAIGHT`, `USABLE` in engine/src/reward.rs).
const STRAIGHT: f32 = 0.05;
const USABLE: f32 = 0.25;

// The shortest forward path to within `radius` of a goal `forward`, `left` metres away for a
// car turning right at curvature `kappa` at most: a turn, then straight (twin:
// `turn_then_straight`).
fn turn_then_straight(forward: f32, left: f32, kappa: f32, radius: f32) -> f32 {
    let direct = sqrt(forward * forward + left * left);
    if (kappa < STRAIGHT) {
        if (forward > 0.0 && abs(left) <= radius) {
            return max(forward - radius, 0.0);
        }
        return direct + TAU / STRAIGHT;
    }
    let r = 1.0 / kappa;
    let vx = forward;
    let vy = left + r;
    let d = sqrt(vx * vx + vy * vy);
    if (d < r) {
        return TAU * r + direct;
    }
    let alpha = atan2(vy, vx) + acos(r / d);
    let a = 0.5 * 3.1415927 - alpha;
    // Rust's rem_euclid: into [0, TAU).
    var swept = a - TAU * trunc(a / TAU);
    if (swept < 0.0) {
        swept += TAU;
    }
    return max(r * swept + sqrt(max(d * d - r * r, 0.0)) - radius, 0.0);
}

// The cost-to-go of the last pose (x, y, yaw) to the goal region (twin: `cost_to_go`).
fn cost_to_go(r: Request, x: f32, y: f32, yaw: f32) -> f32 {
    let dx = r.goal_x - x;
    let dy = r.goal_y - y;
    let s = sin(yaw);
    let c = cos(yaw);
    let forward = -dx * s + dy * c;
    let left = dx * c + dy * s;
    let kr = r.turn_right;
    let kl = r.turn_left;
    let right_ok = kr >= STRAIGHT && kr >= USABLE * kl;
    let left_ok = kl >= STRAIGHT && kl >= USABLE * kr;
    var best = turn_then_straight(forward, left, select(0.0, kr, right_ok), r.goal_radius);
    if (left_ok) {
        best = min(best, turn_then_straight(forward, -left, kl, r.goal_radius));
    }
    return best;
}

// Stage 3 (twin: `task_reward`; formula in engine/src/reward.rs).
fn task_reward(r: Request, seq: ptr<function, Seq>, dp: ptr<function, Poses>, coll: ptr<function, Steps>) -> f32 {
    let gx = r.goal_x;
    let gy = r.goal_y;
    let goal_bearing = bearing(gx, gy);
    var s_coll = 0.0;
    var s_heading = 0.0;
    var s_angle = 0.0;
    var s_pose = 0.0;
    var s_track = 0.0;
    let r2 = r.goal_radius * r.goal_radius;
    var arrived = false;
    for (var t = 0u; t < H; t++) {
        let px = (*dp)[t * 3u];
        let py = (*dp)[t * 3u + 1u];
        let yaw = (*dp)[t * 3u + 2u];
        let newly = !arrived && r.goal_radius > 0.0
            && (gx - px) * (gx - px) + (gy - py) * (gy - py) <= r2;
        if (!arrived) {
            s_coll += (*coll)[t];
        }
        arrived = arrived || newly;
        if (r.w_heading != 0.0 && !arrived) {
            s_heading += abs(wrap_angle(yaw - goal_bearing));
        }
        if (r.w_angle != 0.0 && !arrived) {
            s_angle += abs(wrap_angle(bearing(gx - px, gy - py) - yaw));
        }
        if (r.w_pose != 0.0) {
            s_pose += abs(px) + abs(py) + abs(yaw);
        }
        if (r.w_track != 0.0) {
            let tg = r.target_off + t * 3u;
            let ex = px - inputs[tg];
            let ey = py - inputs[tg + 1u];
            let eyaw = yaw - inputs[tg + 2u];
            s_track += ex * ex + ey * ey + eyaw * eyaw;
        }
    }
    var total = -(r.w_collision * s_coll + r.w_heading * s_heading + r.w_angle * s_angle
        + r.w_pose * s_pose + r.w_track * s_track);
    if (r.w_progress != 0.0 && H > 0u) {
        let px = (*dp)[(H - 1u) * 3u];
        let py = (*dp)[(H - 1u) * 3u + 1u];
        let now = sqrt(gx * gx + gy * gy);
        var then = sqrt((gx - px) * (gx - px) + (gy - py) * (gy - py));
        if (arrived) {
            then = 0.0;
        }
        total += r.w_progress * (now - then);
    }
    if (r.w_action != 0.0 && r.kind == 0u) {
        var s_action = 0.0;
        for (var i = 0u; i < r.len; i++) {
            s_action += abs((*seq)[i]);
        }
        total -= r.w_action * s_action;
    }
    if (r.w_cost_to_go != 0.0 && !arrived && H > 0u) {
        let e = (H - 1u) * 3u;
        total -= r.w_cost_to_go * cost_to_go(r, (*dp)[e], (*dp)[e + 1u], (*dp)[e + 2u]);
    }
    return total;
}

// The chosen sequence's rollout into the request's result slot (MODE_PLAN_*).
fn write_plan(r: Request, seq: ptr<function, Seq>, dp: ptr<function, Poses>, coll: ptr<function, Steps>, reward: f32) {
    let res = r.plan_off + 2u * r.len + 2u + 2u * r.len * r.len;
    for (var i = 0u; i < r.len; i++) {
        plan[res + i] = (*seq)[i];
    }
    for (var i = 0u; i < H * 3u; i++) {
        plan[res + r.len + i] = (*dp)[i];
    }
    for (var t = 0u; t < H; t++) {
        plan[res + r.len + 3u * H + t] = (*coll)[t];
    }
    plan[res + r.len + 4u * H] = reward;
}

// A sample's results: outputs are [total][H][3] pose changes | [total][H] collision | [total] reward.
fn write_outputs(idx: u32, dp: ptr<function, Poses>, coll: ptr<function, Steps>, reward: f32) {
    let total = pass_.total;
    for (var i = 0u; i < H * 3u; i++) {
        outputs[idx * H * 3u + i] = (*dp)[i];
    }
    for (var t = 0u; t < H; t++) {
        outputs[total * H * 3u + idx * H + t] = (*coll)[t];
    }
    outputs[total * H * 4u + idx] = reward;
}

// Dispatch: (ceil(max K / S), requests, 1); the lead invocation (u = 0) of each sample does
// stages 0, 1 and 3, all U invocations of the sample share stage 2.
@compute @workgroup_size(64)
fn rollout(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = requests[wid.y];
    let count = select(r.k, pass_.count, pass_.count != 0u);
    let plan_mode = pass_.mode == MODE_PLAN_MEAN || pass_.mode == MODE_PLAN_BEST;
    // Whole workgroups past the request's samples leave together (uniform: no barrier missed).
    if (wid.x * S >= count || (plan_mode && wid.x > 0u)) {
        return;
    }
    let s = lid / U;
    let u = lid % U;
    let k = wid.x * S + s;
    let lead = u == 0u && k < count && !(plan_mode && k > 0u);
    let idx = r.first + k;
    var seq: Seq;
    var dp: Poses;
    var coll: Steps;
    var x: Wide;
    var y: Wide;
    if (lead) {
        make_sequence(r, k, &seq, &x);
        if (r.kind == 0u) {
            dynamics_mlp(r, &seq, &x, &y, &dp);
        } else {
            for (var i = 0u; i < H * 3u; i++) {
                dp[i] = seq[i];
            }
        }
    }
    if (r.needs_perception == 1u) {
        head(r, 0u, s, u, lead, &dp, &x, &y, &coll);
        // An ensemble: the largest of the views' probabilities, step by step.
        for (var v = 1u; v < VIEWS; v++) {
            // Only the views the request names (uniform across the workgroup: one request).
            let mirrored = MIRRORS == 2u && v % 2u == 1u;
            let zoomed = v >= MIRRORS;
            if ((mirrored && (r.views & 1u) == 0u) || (zoomed && (r.views & 2u) == 0u)) {
                continue;
            }
            var other: Steps;
            head(r, v, s, u, lead, &dp, &x, &y, &other);
            // The zoomed views judge the steps from ZOOM_FROM on.
            let first = select(0u, ZOOM_FROM, v >= MIRRORS);
            for (var t = first; t < H; t++) {
                coll[t] = max(coll[t], other[t]);
            }
        }
    }
    if (!lead) {
        return;
    }
    let reward = task_reward(r, &seq, &dp, &coll);
    if (plan_mode) {
        write_plan(r, &seq, &dp, &coll, reward);
    } else {
        write_outputs(idx, &dp, &coll, reward);
    }
}
