//! The fused rollout on the CPU: for a block of up to [`BLOCK`] samples of one request, the
//! dynamics MLP, the perception head over the horizon and the reward, all in buffers that stay
//! in cache and are reused from block to block (no allocation per sample or per step). Matrix
//! products go through `gemm`; the element-wise parts (ReLU, LSTM gates, reward) are plain loops
//! compiled for the best instruction set the CPU has (`pulp` dispatch), where the rational
//! activations of [`super::math`] vectorize.
//!
//! Twin of `shaders/rollout.wgsl`: the same stages under the same names in the same order —
//! `dynamics_mlp`, then `head` (per step pose embedding, attention where the model has it
//! (`attend`), gates, cell update, output), then
//! `task_reward` — for a block of samples here and one sample per invocation there.

use pulp::{Simd, WithSimd};

use super::bf16::{self, Bf16Scratch, PackedBf16};
use super::cell::{CellShape, attention_rows, logits, lstm_cell};
use super::gemm::{Mat, Strided, matmul, matmul_strided};
use super::math::{atan2, exp, wrap};
use super::profile::{Laps, Part};
use crate::eval::packed::{DenseRef, PackedDynamics, PackedPerception};
use crate::eval::views::View;
use crate::eval::{EvalRequest, Samples};
use crate::reward::{Reward, cost_to_go};

/// Samples per block: big enough for efficient products, small enough that a block's
/// activations (about 128 x 512 floats) stay in L2 next to the head's weights.
pub const BLOCK: usize = 128;

/// Per-thread buffers.
#[derive(Default)]
pub struct Scratch {
    x: Vec<f32>,
    y: Vec<f32>,
    xh: Vec<f32>,
    cell: Vec<f32>,
    gates: Vec<f32>,
    gates0: Vec<f32>,
    out1: Vec<f32>,
    embed: Vec<f32>,
    bf16: Bf16Scratch,
    view_dp: Vec<f32>,
    view_collision: Vec<f32>,
    attention: Vec<f32>,
    attention_max: Vec<f32>,
    attention_sum: Vec<f32>,
    /// Stage times when profiling ([`super::profile`]).
    laps: Laps,
}

/// The perception head's large weights in bf16 (packed once per evaluator): the LSTM's
/// `[embedding | h] x W`, its embedding rows alone (the first step, where `h0 x W_hh` is
/// shared), and the output layer. With it the dynamics MLP's products run in bf16 too (its
/// weights packed once per model, [`crate::eval::PackedDynamics::bf16_layers`]). The pose
/// embedding, the shared first-step `h0 x W_hh`, biases and element-wise work stay float32.
#[derive(Clone, Debug)]
pub struct HeadBf16 {
    lstm: PackedBf16,
    lstm_embed: PackedBf16,
    out1: PackedBf16,
}

impl HeadBf16 {
    /// Rounds and packs `p`'s head weights.
    pub fn pack(p: &PackedPerception) -> Self {
        let buf = &p.buffer;
        let (e, hid) = (p.embed, p.hidden);
        let w = p.lstm.weight(buf);
        let lstm = PackedBf16::pack(w, e + hid, 4 * hid);
        Self {
            lstm_embed: lstm.prefix(e),
            lstm,
            out1: PackedBf16::pack(p.out1.weight(buf), hid, p.out1.output),
        }
    }
}

/// The LSTM's input weights for one image (a request's view) of a model with attention.
///
/// The attended features enter the gates only as `features x W_f`, and the features are the
/// attention's convex combination of the map's cells: `features = a x map`. So
/// `features x W_f = a x (map x W_f)`: with the map's cells projected onto the gates once per
/// image (`cells x 4 hidden`, one small product per request), every sample's row of the LSTM's
/// input holds its attention weights instead of its attended features, and the per-sample
/// product of the features (`cells x features`) is gone. The gates' inner dimension becomes
/// `pose_embed + cells + hidden` (130 for the served model) instead of
/// `pose_embed + features + hidden` (144). Exact up to float rounding.
#[derive(Clone, Debug)]
pub struct ImageGates {
    /// `[(pose_embed + cells + hidden)][4 hidden]`: the pose embedding's rows of the LSTM's
    /// weight, `map x W_f`, then the rows of `h`.
    weight: Vec<f32>,
    /// Rows before `h`: `pose_embed + cells`.
    input: usize,
    /// In bf16 when the evaluator runs so: every row, and the rows before `h` (the first step,
    /// where `h0`'s share is one row's product).
    bf16: Option<(PackedBf16, PackedBf16)>,
}

impl ImageGates {
    /// For the image whose embedding is `init` (`[h0 | c0 | map]`); `None` without attention.
    pub fn new(p: &PackedPerception, bf16: bool, init: &[f32]) -> Option<Self> {
        let layer = p.attend.as_ref()?;
        let (ep, cells, f, hid) = (p.pose_embed, layer.output, p.features, p.hidden);
        let g4 = 4 * hid;
        let w = p.lstm.weight(&p.buffer);
        let input = ep + cells;
        let mut weight = vec![0.0; (input + hid) * g4];
        weight[..ep * g4].copy_from_slice(&w[..ep * g4]);
        let map = Mat::dense(&init[2 * hid..2 * hid + cells * f], cells, f);
        let w_f = Mat::dense(&w[ep * g4..(ep + f) * g4], f, g4);
        matmul(&mut weight[ep * g4..input * g4], g4, map, w_f, false);
        weight[input * g4..].copy_from_slice(&w[(ep + f) * g4..(ep + f + hid) * g4]);
        let bf16 = bf16.then(|| {
            let all = PackedBf16::pack(&weight, input + hid, g4);
            let first = all.prefix(input);
            (all, first)
        });
        Some(Self { weight, input, bf16 })
    }
}

/// One block of one request, with the output slices it fills.
pub struct BlockJob<'a> {
    /// Perception model.
    pub perception: &'a PackedPerception,
    /// The request.
    pub request: &'a EvalRequest<'a>,
    /// First sample of the block.
    pub start: usize,
    /// `[n][H][3]`.
    pub pose_changes: &'a mut [f32],
    /// `[n][H]`.
    pub collision: &'a mut [f32],
    /// `[n]`.
    pub reward: &'a mut [f32],
    /// Buffers.
    pub scratch: &'a mut Scratch,
    /// The head's bf16 weights when the evaluator runs in bf16, else float32 throughout.
    pub bf16: Option<&'a HeadBf16>,
    /// The evaluator's views ([`crate::eval::views`]), in embedding order: the embedding holds
    /// one image embedding per view; those the request names ([`EvalRequest::views`]) judge.
    pub views: &'a [View],
    /// With attention, the request's [`ImageGates`] per view, in the same order (`None` for a
    /// view that does not judge); empty without attention.
    pub gates: &'a [Option<ImageGates>],
}

impl WithSimd for BlockJob<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        rollout_block(self);
    }
}

/// One block of samples through the dynamics MLP alone, each sample from its own state: the
/// blocks after the first of a robot planned past its model's horizon
/// ([`crate::eval::blocks`], [`crate::eval::Evaluator::pose_changes`]).
pub struct StatesJob<'a> {
    /// The dynamics model.
    pub dynamics: &'a PackedDynamics,
    /// `[n][state_dim]`.
    pub states: &'a [f32],
    /// `[n][H][A]`.
    pub actions: &'a [f32],
    /// `[n][H][3]`.
    pub pose_changes: &'a mut [f32],
    /// Buffers.
    pub scratch: &'a mut Scratch,
    /// Products in bf16 (the dynamics model's packed layers).
    pub bf16: bool,
}

impl WithSimd for StatesJob<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        let Self { dynamics, states, actions, pose_changes, scratch: s, bf16 } = self;
        let n = pose_changes.len() / (3 * dynamics.horizon);
        s.laps.start();
        dynamics_mlp(dynamics, states, actions, n, s, bf16, pose_changes);
        s.laps.lap(Part::Dynamics);
        s.laps.finish();
    }
}

/// Runs a [`StatesJob`] with the best SIMD level of this CPU.
pub fn run_states(job: StatesJob<'_>) {
    pulp::Arch::new().dispatch(job);
}

/// Runs a block with the best SIMD level of this CPU.
pub fn run_block(job: BlockJob<'_>) {
    pulp::Arch::new().dispatch(job);
}

/// `dst[r] = bias` for `rows` rows of `width`.
#[inline(always)]
fn broadcast_bias(dst: &mut [f32], bias: &[f32], rows: usize) {
    let w = bias.len();
    for r in 0..rows {
        dst[r * w..(r + 1) * w].copy_from_slice(bias);
    }
}

/// `dst = bias + x * W` for the rows of `x`: in bf16 when the evaluator has `W` packed so
/// (`half`), in float32 from `weight` otherwise.
#[inline(always)]
fn dense_block(
    dst: &mut [f32],
    stride: usize,
    x: Mat<'_>,
    weight: &[f32],
    half: Option<&PackedBf16>,
    bias: &[f32],
    scratch: &mut Bf16Scratch,
) {
    match half {
        Some(packed) => bf16::matmul_bias(dst, stride, x, packed, bias, scratch),
        None => {
            broadcast_bias(dst, bias, x.rows);
            matmul(dst, stride, x, Mat::dense(weight, x.cols, bias.len()), true);
        }
    }
}

/// `out[k] = relu?(b[k] + sum_j x[j] W[j][k])` for one small input vector.
#[inline(always)]
fn dense_vec(buffer: &[f32], layer: &DenseRef, x: &[f32], relu: bool, out: &mut [f32]) {
    let (w, b) = (layer.weight(buffer), layer.bias(buffer));
    let o = layer.output;
    out[..o].copy_from_slice(b);
    for (j, &xj) in x.iter().enumerate().take(layer.input) {
        let row = &w[j * o..(j + 1) * o];
        for (acc, &wk) in out[..o].iter_mut().zip(row) {
            *acc += xj * wk;
        }
    }
    if relu {
        out[..o].iter_mut().for_each(|v| *v = v.max(0.0));
    }
}

#[inline(always)]
fn rollout_block(job: BlockJob<'_>) {
    let BlockJob {
        perception: p,
        request: r,
        start,
        pose_changes,
        collision,
        reward,
        scratch: s,
        bf16: half,
        views,
        gates,
    } = job;
    let h = p.horizon;
    let n = reward.len();
    s.laps.start();
    match r.samples {
        Samples::Actions(actions) => dynamics_mlp(
            r.dynamics,
            r.state,
            &actions[start * h * r.dynamics.action_dim..],
            n,
            s,
            half.is_some(),
            pose_changes,
        ),
        Samples::PoseChanges(poses) => {
            pose_changes.copy_from_slice(&poses[start * h * 3..(start + n) * h * 3])
        }
    }
    s.laps.lap(Part::Dynamics);
    if r.reward.needs_perception() {
        let len = p.embedding_len();
        let gates_of = |v: usize| gates.get(v).and_then(Option::as_ref);
        head(p, half, gates_of(0), &r.embedding[..len], pose_changes, n, s, collision);
        let judged = views.iter().enumerate().skip(1).filter(|(_, w)| r.views.holds(**w));
        for (v, view) in judged {
            let mut dp = std::mem::take(&mut s.view_dp);
            let mut other = std::mem::take(&mut s.view_collision);
            view.poses(pose_changes, h, &mut dp);
            other.resize(collision.len(), 0.0);
            s.laps.lap(Part::Views);
            let init = &r.embedding[v * len..(v + 1) * len];
            head(p, half, gates_of(v), init, &dp, n, s, &mut other);
            for (j, (c, &o)) in collision.iter_mut().zip(&other).enumerate() {
                if view.judges(j % h) {
                    *c = c.max(o);
                }
            }
            (s.view_dp, s.view_collision) = (dp, other);
            s.laps.lap(Part::Views);
        }
    } else {
        collision.fill(0.0);
    }
    let a_dim = r.dynamics.action_dim;
    for i in 0..n {
        let acts = match r.samples {
            Samples::Actions(a) => &a[(start + i) * h * a_dim..(start + i + 1) * h * a_dim],
            Samples::PoseChanges(_) => &[][..],
        };
        reward[i] = task_reward(
            r.reward,
            r.dynamics.turning,
            &pose_changes[i * h * 3..(i + 1) * h * 3],
            &collision[i * h..(i + 1) * h],
            acts,
        );
    }
    s.laps.lap(Part::Reward);
    s.laps.finish();
}

/// Dynamics MLP for `n` samples: `[state, actions]` -> `[n][H][3]` into `out` (products in bf16
/// with `half`). `state` is one state for every sample (`state_dim` values) or one per sample
/// (`[n][state_dim]`, [`StatesJob`]).
#[inline(always)]
fn dynamics_mlp(
    d: &PackedDynamics,
    state: &[f32],
    actions: &[f32],
    n: usize,
    s: &mut Scratch,
    half: bool,
    out: &mut [f32],
) {
    let buf = &d.buffer;
    let sd = d.state_dim;
    let seq = d.horizon * d.action_dim;
    let inp = sd + seq;
    let per_sample = state.len() != sd;
    debug_assert!(!per_sample || state.len() == n * sd, "one state, or one per sample");
    s.x.resize(n * inp, 0.0);
    for i in 0..n {
        let row = &mut s.x[i * inp..(i + 1) * inp];
        row[..sd].copy_from_slice(if per_sample { &state[i * sd..(i + 1) * sd] } else { state });
        row[sd..].copy_from_slice(&actions[i * seq..(i + 1) * seq]);
    }
    let layers = d.layers.len();
    for (li, layer) in d.layers.iter().enumerate() {
        let (i_w, o_w) = (layer.input, layer.output);
        let last = li + 1 == layers;
        let dst: &mut [f32] = if last {
            &mut out[..n * o_w]
        } else {
            s.y.resize(n * o_w, 0.0);
            &mut s.y[..]
        };
        let x = Mat::dense(&s.x[..n * i_w], n, i_w);
        let packed = half.then(|| &d.bf16_layers()[li]);
        dense_block(dst, o_w, x, layer.weight(buf), packed, layer.bias(buf), &mut s.bf16);
        if !last {
            dst.iter_mut().for_each(|v| *v = v.max(0.0));
            std::mem::swap(&mut s.x, &mut s.y);
        }
    }
}

/// Perception head for `n` samples: pose changes `[n][H][3]` -> collision probabilities `[n][H]`.
/// A model with attention needs its image's `gates` ([`ImageGates`]).
#[inline(always)]
fn head(
    p: &PackedPerception,
    half: Option<&HeadBf16>,
    gates: Option<&ImageGates>,
    init: &[f32],
    dp: &[f32],
    n: usize,
    s: &mut Scratch,
    collision: &mut [f32],
) {
    let buf = &p.buffer;
    let (h, hid, ep) = (p.horizon, p.hidden, p.pose_embed);
    debug_assert_eq!(p.attend.is_some(), gates.is_some(), "attention needs the image's gates");
    // The LSTM's input and its weights: [pose embedding | h] without attention,
    // [pose embedding | attention weights | h] with it (ImageGates).
    let (e, weight, packed, packed_embed) = match gates {
        Some(g) => {
            let b = g.bf16.as_ref();
            (g.input, &g.weight[..], b.map(|b| &b.0), b.map(|b| &b.1))
        }
        None => {
            (p.embed, p.lstm.weight(buf), half.map(|hb| &hb.lstm), half.map(|hb| &hb.lstm_embed))
        }
    };
    let w = e + hid; // one row of the LSTM's input
    let g4 = 4 * hid;
    let o1 = p.out1.output;
    s.xh.resize(n * w, 0.0);
    s.cell.resize(n * hid, 0.0);
    s.gates.resize(n * g4, 0.0);
    s.out1.resize(n * o1, 0.0);
    let widest = p.pose.iter().map(|l| l.output).max().unwrap_or(0).max(3);
    s.embed.resize(2 * widest, 0.0);
    for i in 0..n {
        s.xh[i * w + e..(i + 1) * w].copy_from_slice(&init[..hid]);
        s.cell[i * hid..(i + 1) * hid].copy_from_slice(&init[hid..2 * hid]);
    }
    let w2 = p.out2.weight(buf);
    let b2 = p.out2.bias(buf)[0];
    for t in 0..h {
        // Pose embedding into the first `e` columns.
        if let [layer] = p.pose.as_slice() {
            // One layer (the usual case): three multiply-adds per output, straight from the
            // pose changes (a product with an inner dimension of 3 is all overhead in gemm).
            let (wt, bias) = (layer.weight(buf), layer.bias(buf));
            let (row0, rest) = wt.split_at(ep);
            let (row1, row2) = rest.split_at(ep);
            for i in 0..n {
                let v = &dp[(i * h + t) * 3..(i * h + t) * 3 + 3];
                let out = &mut s.xh[i * w..i * w + ep];
                let lanes = out.iter_mut().zip(bias).zip(row0).zip(row1).zip(row2);
                for ((((o, &b), &a0), &a1), &a2) in lanes {
                    *o = (b + v[0] * a0 + v[1] * a1 + v[2] * a2).max(0.0);
                }
            }
        } else {
            for i in 0..n {
                let v = &dp[(i * h + t) * 3..(i * h + t) * 3 + 3];
                let (a, b) = s.embed.split_at_mut(widest);
                a[..3].copy_from_slice(v);
                let mut width = 3;
                let (mut cur, mut next) = (a, b);
                for layer in &p.pose {
                    dense_vec(buf, layer, &cur[..width], true, next);
                    width = layer.output;
                    std::mem::swap(&mut cur, &mut next);
                }
                s.xh[i * w..i * w + ep].copy_from_slice(&cur[..ep]);
            }
        }
        s.laps.lap(Part::PoseEmbed);
        if let (Some(layer), Some(_)) = (&p.attend, gates) {
            attend(p, layer, n, w, s);
        }
        // Gates: [embedding | h] x W + b, gate order i, f, g, o.
        if t == 0 {
            // Every sample starts from the same h0 (the image's), so its share of the gates,
            // b + h0 x W_hh, is one row's product instead of n; only the embeddings differ.
            s.gates0.clear();
            s.gates0.extend_from_slice(p.lstm.bias(buf));
            let h0 = Mat::dense(&init[..hid], 1, hid);
            matmul(&mut s.gates0, g4, h0, Mat::dense(&weight[e * g4..], hid, g4), true);
            let emb = Mat { data: &s.xh, rows: n, cols: e, stride: w };
            let we = &weight[..e * g4];
            dense_block(&mut s.gates, g4, emb, we, packed_embed, &s.gates0, &mut s.bf16);
        } else {
            let xh = Mat::dense(&s.xh, n, w);
            dense_block(&mut s.gates, g4, xh, weight, packed, p.lstm.bias(buf), &mut s.bf16);
        }
        s.laps.lap(Part::Gates);
        // Cell update; the new h goes straight back into the [embedding | h] rows.
        let shape = CellShape { n, hidden: hid, row: w, embed: e };
        lstm_cell(&s.gates, &mut s.cell, &mut s.xh, shape);
        s.laps.lap(Part::Cell);
        // Output MLP: relu(h W1 + b1) . w2 + b2 -> probability.
        let hview = Mat { data: &s.xh[e..], rows: n, cols: hid, stride: w };
        let (w1, b1) = (p.out1.weight(buf), p.out1.bias(buf));
        dense_block(&mut s.out1, o1, hview, w1, half.map(|hb| &hb.out1), b1, &mut s.bf16);
        logits(&s.out1, w2, b2, n, &mut collision[t..], h);
        s.laps.lap(Part::Output);
    }
}

/// Attention for `n` samples at one step: a softmax over the map's cells from each sample's
/// pose embedding (the first `pose_embed` columns of its LSTM input row), written into the
/// next `cells` columns, where [`ImageGates`] turns them into the attended features' share of
/// the gates. The logits are computed transposed, `[cells][n]`, so that the softmax over each
/// sample's cells runs as full-width vector passes across the block's samples: row by row (50
/// cells, a reduction each) it cost as much as the LSTM gates (`hint-bench plan --profile`).
#[inline(always)]
fn attend(p: &PackedPerception, layer: &DenseRef, n: usize, w: usize, s: &mut Scratch) {
    let buf = &p.buffer;
    let (ep, cells) = (p.pose_embed, layer.output);
    s.attention.resize(cells * n, 0.0);
    for (row, &b) in s.attention.chunks_exact_mut(n).zip(layer.bias(buf)) {
        row.fill(b);
    }
    // logits^T = W^T emb^T (W is stored [pose_embed][cells]; emb is the rows' first columns).
    let weight = Strided::transposed(layer.weight(buf), ep, cells);
    let emb = Strided { data: &s.xh, rows: ep, cols: n, row_stride: 1, col_stride: w };
    matmul_strided(&mut s.attention, (n, 1), weight, emb, true);
    s.laps.lap(Part::AttentionLogits);
    softmax_columns(&mut s.attention, n, &mut s.attention_max, &mut s.attention_sum);
    s.laps.lap(Part::Softmax);
    // Normalised and transposed into the rows, [cells][n] -> [n][cells].
    attention_rows(&s.attention, &s.attention_sum, (n, cells), &mut s.xh, (w, ep));
    s.laps.lap(Part::AttentionFeatures);
}

/// The softmax of every column of `a` (`[cells][n]`: column `i` is sample `i`'s logits), in
/// place but for the normalisation: `a` is left holding the exponentials and `sum` the
/// reciprocals of their column sums, which the caller multiplies in as it reads `a`; `max` is
/// scratch.
#[inline(always)]
fn softmax_columns(a: &mut [f32], n: usize, max: &mut Vec<f32>, sum: &mut Vec<f32>) {
    max.clear();
    max.resize(n, f32::NEG_INFINITY);
    for row in a.chunks_exact(n) {
        for (m, &v) in max.iter_mut().zip(row) {
            *m = m.max(v);
        }
    }
    sum.clear();
    sum.resize(n, 0.0);
    for row in a.chunks_exact_mut(n) {
        for ((v, &m), t) in row.iter_mut().zip(max.iter()).zip(sum.iter_mut()) {
            *v = exp(*v - m);
            *t += *v;
        }
    }
    sum.iter_mut().for_each(|t| *t = 1.0 / *t);
}

/// The yaw that faces `(x, y)` in the robot frame (x left, y forward, yaw positive right).
#[inline(always)]
fn bearing(x: f32, y: f32) -> f32 {
    atan2(-x, y)
}

/// The reward of one sample (formula in [`crate::reward`]) of a robot that turns at `turning`
/// at most ([`crate::eval::PackedDynamics::turning`]).
#[inline(always)]
pub fn task_reward(
    rw: &Reward,
    turning: [f32; 2],
    dp: &[f32],
    collision: &[f32],
    actions: &[f32],
) -> f32 {
    let h = collision.len();
    let [gx, gy] = rw.goal;
    let goal_bearing = bearing(gx, gy);
    let r2 = rw.goal_radius * rw.goal_radius;
    let mut total = 0.0f32;
    let (mut coll, mut heading, mut angle, mut pose, mut track) =
        (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
    let mut arrived = false;
    for t in 0..h {
        let (x, y, yaw) = (dp[t * 3], dp[t * 3 + 1], dp[t * 3 + 2]);
        let newly = !arrived && rw.goal_radius > 0.0 && (gx - x).powi(2) + (gy - y).powi(2) <= r2;
        if !arrived {
            coll += collision[t];
        }
        arrived |= newly;
        if rw.heading != 0.0 && !arrived {
            heading += wrap(yaw - goal_bearing).abs();
        }
        if rw.angle != 0.0 && !arrived {
            angle += wrap(bearing(gx - x, gy - y) - yaw).abs();
        }
        if rw.pose != 0.0 {
            pose += x.abs() + y.abs() + yaw.abs();
        }
        if rw.track != 0.0 {
            let tg = &rw.target[t * 3..t * 3 + 3];
            track += (x - tg[0]).powi(2) + (y - tg[1]).powi(2) + (yaw - tg[2]).powi(2);
        }
    }
    total -= rw.collision * coll
        + rw.heading * heading
        + rw.angle * angle
        + rw.pose * pose
        + rw.track * track;
    if rw.progress != 0.0 && h > 0 {
        let (x, y) = (dp[(h - 1) * 3], dp[(h - 1) * 3 + 1]);
        let now = (gx * gx + gy * gy).sqrt();
        let then = if arrived { 0.0 } else { ((gx - x).powi(2) + (gy - y).powi(2)).sqrt() };
        total += rw.progress * (now - then);
    }
    if rw.action != 0.0 {
        total -= rw.action * actions.iter().map(|a| a.abs()).sum::<f32>();
    }
    if rw.cost_to_go != 0.0 && !arrived && h > 0 {
        let end = [dp[(h - 1) * 3], dp[(h - 1) * 3 + 1], dp[(h - 1) * 3 + 2]];
        total -= rw.cost_to_go * cost_to_go(end, rw.goal, rw.goal_radius, turning);
    }
    total
}
