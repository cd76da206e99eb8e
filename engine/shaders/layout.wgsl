// The structs the host fills, shared by every plan-time shader. Keep in sync with
// `engine/src/eval/gpu/layout.rs`: a test there checks every size and offset against this file.

// One dense layer in a packed buffer: weight [input][output] at `weight`, bias [output] at `bias`.
struct Dense {
    input: u32,
    output: u32,
    weight: u32,
    bias: u32,
}

// A stride-2 valid convolution over channel-last activations; its weight is [(ky, kx, c)][out_c].
struct Conv {
    kernel: u32,
    in_c: u32,
    in_h: u32,
    in_w: u32,
    out_h: u32,
    out_w: u32,
    out_c: u32,
    weight: u32,
    bias: u32,
    pad: array<u32, 3>,
}

// Offsets of the perception model in its packed buffer (`PackedPerception`).
struct Perception {
    horizon: u32,
    in_channels: u32,
    hidden: u32,
    embed: u32,
    n_dense: u32,
    n_pose: u32,
    pad0: array<u32, 2>,
    conv: array<Conv, 3>,
    dense: array<Dense, 8>,
    pose: array<Dense, 4>,
    lstm: Dense,
    out1: Dense,
    out2: Dense,
    // spatial attention's logits layer [POSE_EMBED][CELLS] (zeros without attention)
    attend: Dense,
}

// One request of a batch: its robot's dynamics model, where its inputs and results live,
// its reward weights and its planner settings.
struct Request {
    // samples of this request, and the index of its first sample in the batch
    k: u32,
    first: u32,
    // offset of its first sequence in `samples`
    sample_off: u32,
    // values per sequence (H * action_dim, or H * 3 for pose-change samples)
    len: u32,
    action_dim: u32,
    state_dim: u32,
    // 0: action sequences through the dynamics model; 1: pose changes (perception alone)
    kind: u32,
    n_dyn: u32,
    // offset of this robot's packed model in `dynamics` (layer offsets are relative to it)
    dyn_base: u32,
    // offsets into `inputs`
    state_off: u32,
    embed_off: u32,
    target_off: u32,
    // action bounds: low [action_dim] then high [action_dim]
    bounds_off: u32,
    // offset into `plan`: mean [len] | best [len] | best reward, elite count (2) | cov [len^2]
    // | chol [len^2] | result: sequence [len], pose changes [H][3], collision [H], reward (1)
    plan_off: u32,
    needs_perception: u32,
    has_warm: u32,
    elites: u32,
    // the views this request names (bit 0 mirrored, bit 1 zoomed); the shader's others are
    // not judged for it
    views: u32,
    pad_u: array<u32, 2>,
    dyn_layers: array<Dense, 4>,
    w_collision: f32,
    goal_x: f32,
    goal_y: f32,
    w_heading: f32,
    w_angle: f32,
    w_progress: f32,
    w_action: f32,
    w_pose: f32,
    w_track: f32,
    noise: f32,
    temperature: f32,
    smoothing: f32,
    jitter: f32,
    // radius of the goal region (0: a point goal; see engine/src/reward.rs, arrival)
    goal_radius: f32,
    // weight of the cost-to-go and the robot's tightest curvatures right and left (1/m; see
    // engine/src/reward.rs, cost-to-go)
    w_cost_to_go: f32,
    turn_right: f32,
    turn_left: f32,
    pad_f: array<f32, 3>,
    // per MPPI iteration or CEM round: the request's substream seed, low and high halves
    seeds: array<u32, 32>,
}

// What one dispatch does (a 256-byte slot of the pass buffer per dispatch).
struct Pass {
    mode: u32,
    round: u32,
    // samples in the whole batch (outputs are [total][H][3] | [total][H] | [total])
    total: u32,
    horizon: u32,
    // samples per request in this pass (0: each request's k)
    count: u32,
    // (uniform-buffer arrays need a 16-byte stride, so padding is spelled out)
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

const MODE_EVALUATE: u32 = 0u;     // sequences given in `samples`
const MODE_MPPI: u32 = 1u;         // draw smoothed Gaussian noise around the mean
const MODE_CEM_UNIFORM: u32 = 2u;  // uniform over the bounds (warm start as sample 0)
const MODE_CEM_GAUSSIAN: u32 = 3u; // mean + L z
const MODE_PLAN_MEAN: u32 = 4u;    // evaluate the MPPI mean into the result slot
const MODE_PLAN_BEST: u32 = 5u;    // evaluate the CEM best sequence into the result slot

const ENCODE_CONV: u32 = 0u;       // EncodePass.kind: a convolution layer
const ENCODE_DENSE: u32 = 1u;      // EncodePass.kind: a dense layer
