//! Wire requests to validated plan jobs, and plans to wire responses. Every check the service
//! makes of a request happens here, once, against the model snapshot it is admitted with; each
//! failure names the field (INVALID_ARGUMENT) or the robot (NOT_FOUND). What passes is a
//! [`ValidRequest`] that holds the snapshot and the robot's model, so nothing downstream looks a
//! name up again; [`response`] is the one conversion back to the wire. (The engine's planners
//! check their settings once more when they plan, as a library must for any caller: a few
//! comparisons, never a second source of errors for a request that passed here.)

use std::sync::Arc;
use std::time::Instant;

use hint_engine::eval::EvalError;
use hint_engine::eval::views::Views;
use hint_engine::models::RobotModel;
use hint_engine::plan::Plan;
use hint_engine::planner::{CemConfig, MppiConfig, PlannerKind, PlannerSettings};
use hint_engine::reward::{Reward, RewardKind};
use hint_proto::v1 as pb;
use tonic::Status;

use super::Served;
use super::config::ServerConfig;

/// A request that passed every check against the models it was admitted with.
#[derive(Clone)]
pub struct ValidRequest {
    /// The models and evaluator it was checked against; it is planned with them, even when a
    /// reload swaps others in meanwhile.
    pub served: Arc<Served>,
    /// The robot's model in that snapshot.
    pub robot: Arc<RobotModel>,
    /// Whether it is planned in blocks ([`RobotModel::in_blocks`]: the robot has them and the
    /// planner is HInt's), by the snapshot's block evaluator.
    pub in_blocks: bool,
    /// Current frame, `[rows][cols][3]` of the perception model.
    pub image: Vec<u8>,
    /// Previous frame (when the perception model stacks frames).
    pub previous: Option<Vec<u8>>,
    /// State.
    pub state: Vec<f32>,
    /// Reward with the goal filled in.
    pub reward: Reward,
    /// Planner.
    pub planner: PlannerSettings,
    /// Previous plan.
    pub warm_start: Option<Vec<f32>>,
    /// Seed.
    pub seed: u64,
    /// Echoed back.
    pub request_id: String,
}

impl ValidRequest {
    /// The views that judge its collisions: its robot's under the snapshot's ensemble
    /// ([`super::Ensemble::views_for`]; under `tuned`, its serving profile's).
    pub fn views(&self) -> Views {
        self.served.ensemble.views_for(self.robot.views())
    }
}

fn invalid(msg: impl Into<String>) -> Status {
    Status::invalid_argument(msg.into())
}

/// Largest magnitude a state, goal or warm-start value may have. Anything beyond is no robot's
/// state or goal in metres and radians, and overflows the models to infinities (the fuzz tests
/// found `state = [3.4e38, 0]` making the hierarchy fail INTERNAL).
pub const MAX_MAGNITUDE: f32 = 1e6;

fn finite(field: &str, values: &[f32]) -> Result<(), Status> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(invalid(format!("{field}[{i}] is not finite"))),
        None => match values.iter().position(|v| v.abs() > MAX_MAGNITUDE) {
            Some(i) => Err(invalid(format!(
                "{field}[{i}] is {:e}, outside +-{MAX_MAGNITUDE:e}",
                values[i]
            ))),
            None => Ok(()),
        },
    }
}

fn image(field: &str, im: Option<pb::Image>, hw: [usize; 2]) -> Result<Vec<u8>, Status> {
    let im = im.ok_or_else(|| invalid(format!("{field} is missing")))?;
    let (h, w, c) = (hw[0] as u32, hw[1] as u32, 3u32);
    if (im.height, im.width, im.channels) != (h, w, c) {
        return Err(invalid(format!(
            "{field} has shape {}x{}x{}, the perception model takes {h}x{w}x{c}",
            im.height, im.width, im.channels
        )));
    }
    let want = (h * w * c) as usize;
    if im.data.len() != want {
        return Err(invalid(format!(
            "{field}.data has {} bytes, its shape needs {want}",
            im.data.len()
        )));
    }
    Ok(im.data)
}

fn or<T: PartialEq + Default>(v: T, default: T) -> T {
    if v == T::default() { default } else { v }
}

/// Checks `r` against the models of `served` and the server's limits.
///
/// # Errors
/// INVALID_ARGUMENT naming the field, NOT_FOUND for an unknown robot.
pub fn validate(
    r: pb::PlanRequest,
    served: &Arc<Served>,
    limits: &ServerConfig,
) -> Result<ValidRequest, Status> {
    if r.robot.is_empty() {
        return Err(invalid("robot is missing"));
    }
    let models = &served.models;
    let robot = models
        .robot(&r.robot)
        .map_err(|_| {
            let known: Vec<&str> = models.robots.keys().map(String::as_str).collect();
            Status::not_found(format!(
                "robot '{}' is not served here (robots: {})",
                shown(&r.robot),
                known.join(", ")
            ))
        })?
        .clone();
    let d = &robot.dynamics;
    let planner_wire = pb::PlannerKind::try_from(r.planner)
        .map_err(|_| invalid(format!("planner {} is not a PlannerKind", r.planner)))?;
    let planner_kind = match planner_wire {
        pb::PlannerKind::Unspecified | pb::PlannerKind::HintMppi => PlannerKind::HintMppi,
        pb::PlannerKind::HintCem => PlannerKind::HintCem,
        pb::PlannerKind::Hierarchy => PlannerKind::Hierarchy,
    };
    let in_blocks = robot.in_blocks(planner_kind) && served.blocks.is_some();
    let horizon = robot.planned(in_blocks).horizon;
    if r.horizon != 0 && r.horizon as usize != horizon {
        return Err(invalid(format!(
            "horizon {} is not served: robot '{}' is planned {horizon} steps ahead by {}",
            r.horizon,
            robot.robot,
            planner_kind.name()
        )));
    }
    let hw = models.perception.image_hw;
    let image_bytes = image("image", r.image, hw)?;
    let previous = if models.perception.in_channels == 6 {
        Some(image("previous_image", r.previous_image, hw)?)
    } else {
        None
    };
    if r.state.len() != d.state_dim {
        return Err(invalid(format!(
            "state has {} values, robot '{}' has {} ({:?})",
            r.state.len(),
            robot.robot,
            d.state_dim,
            robot.manifest.state_names
        )));
    }
    finite("state", &r.state)?;
    let wire_kind = pb::RewardKind::try_from(r.reward)
        .map_err(|_| invalid(format!("reward {} is not a RewardKind", r.reward)))?;
    let kind = match wire_kind {
        pb::RewardKind::Unspecified => robot.reward_kind(),
        pb::RewardKind::GoalHeading => RewardKind::GoalHeading,
        pb::RewardKind::GoalAngle => RewardKind::GoalAngle,
        pb::RewardKind::NoGoal => RewardKind::NoGoal,
    };
    let (goal, goal_radius) = match (r.goal, kind) {
        (Some(g), _) => {
            finite("goal", &[g.x, g.y, g.radius])?;
            if g.radius < 0.0 {
                return Err(invalid(format!("goal.radius is {}, must be at least 0", g.radius)));
            }
            ([g.x, g.y], g.radius)
        }
        (None, RewardKind::NoGoal) => ([0.0, 0.0], 0.0),
        (None, _) => return Err(invalid("goal is missing (needed by the goal rewards)")),
    };
    let mut reward = Reward::preset(kind, goal).with_goal_radius(goal_radius);
    if wire_kind == pb::RewardKind::Unspecified {
        // The robot's serving profile: its weights over its preset.
        for (name, v) in robot.profile.reward.weights() {
            reward.set_weight(name, v).map_err(invalid)?;
        }
    }
    if let Some(w) = r.weights {
        let fields = [
            ("collision", w.collision),
            ("heading", w.heading),
            ("angle", w.angle),
            ("progress", w.progress),
            ("action", w.action),
            ("pose", w.pose),
            ("cost_to_go", w.cost_to_go),
        ];
        for (name, v) in fields {
            if let Some(v) = v {
                reward.set_weight(name, v).map_err(invalid)?;
            }
        }
    }
    let seq = horizon * d.action_dim;
    let warm_start = match r.warm_start.len() {
        0 => None,
        n if n == seq => {
            finite("warm_start", &r.warm_start)?;
            Some(r.warm_start)
        }
        n => {
            return Err(invalid(format!(
                "warm_start has {n} values, expected 0 or horizon x action_dim = {seq}"
            )));
        }
    };
    // Unset MPPI fields take the robot's profile's defaults (BADGR's where it has none).
    let profile_mppi = robot.mppi();
    let mppi = |p: Option<pb::MppiParams>| -> Result<MppiConfig, Status> {
        let p = p.unwrap_or_default();
        let d = profile_mppi.clone();
        let c = MppiConfig {
            samples: or(p.samples as usize, d.samples),
            noise: or(p.noise, d.noise),
            temperature: or(p.temperature, d.temperature),
            smoothing: or(p.smoothing, d.smoothing),
            iterations: or(p.iterations as usize, d.iterations),
        };
        if c.samples > limits.max_samples {
            return Err(invalid(format!(
                "mppi.samples {} is above the server's limit {}",
                c.samples, limits.max_samples
            )));
        }
        if c.iterations > limits.max_iterations {
            return Err(invalid(format!(
                "mppi.iterations {} is above the server's limit {}",
                c.iterations, limits.max_iterations
            )));
        }
        c.check().map_err(invalid)?;
        Ok(c)
    };
    let planner = match planner_wire {
        pb::PlannerKind::Unspecified | pb::PlannerKind::HintMppi => {
            PlannerSettings::Mppi(mppi(r.mppi)?)
        }
        pb::PlannerKind::Hierarchy => PlannerSettings::Hierarchy(mppi(r.mppi)?),
        pb::PlannerKind::HintCem => {
            let p = r.cem.unwrap_or_default();
            let d = CemConfig::default();
            let c = CemConfig {
                first_samples: or(p.first_samples as usize, d.first_samples),
                samples: or(p.samples as usize, d.samples),
                elites: or(p.elites as usize, d.elites),
                rounds: or(p.rounds as usize, d.rounds),
                jitter: or(p.jitter, d.jitter),
            };
            if c.first_samples.max(c.samples) > limits.max_samples {
                return Err(invalid(format!(
                    "cem.samples/first_samples {} is above the server's limit {}",
                    c.first_samples.max(c.samples),
                    limits.max_samples
                )));
            }
            if c.rounds > limits.max_iterations {
                return Err(invalid(format!(
                    "cem.rounds {} is above the server's limit {}",
                    c.rounds, limits.max_iterations
                )));
            }
            c.check().map_err(invalid)?;
            PlannerSettings::Cem(c)
        }
    };
    Ok(ValidRequest {
        served: served.clone(),
        robot,
        in_blocks,
        image: image_bytes,
        previous,
        state: r.state,
        reward,
        planner,
        warm_start,
        seed: r.seed,
        request_id: r.request_id,
    })
}

/// A backend failure as the client sees it: UNAVAILABLE when the backend failed (a lost GPU; the
/// server falls back to the CPU, so a retry is served), INTERNAL otherwise (a request that passed
/// validation and still does not fit is the server's fault, never the client's).
pub fn backend_status(e: &EvalError) -> Status {
    match e {
        EvalError::Backend(m) => Status::unavailable(format!("the evaluator failed: {m}; retry")),
        EvalError::Invalid(m) => {
            Status::internal(format!("the evaluator refused a checked request: {m}"))
        }
    }
}

/// Timings of one request, microseconds.
#[derive(Clone, Copy, Debug, Default)]
pub struct Timings {
    /// Encoding the batch's images.
    pub encode_us: u64,
    /// Planning the request's group.
    pub rollout_us: u64,
}

/// The response to `r`, planned as `plan` in a batch of `batch` requests.
pub fn response(
    r: &ValidRequest,
    plan: Plan,
    admitted: Instant,
    t: Timings,
    batch: usize,
    (requested, used): (usize, usize),
) -> pb::PlanResponse {
    let served = &r.served;
    let total = admitted.elapsed().as_micros() as u64;
    let queue_us = total.saturating_sub(t.encode_us + t.rollout_us);
    super::metrics::latency(&r.robot.robot, queue_us, t.encode_us + t.rollout_us, total);
    pb::PlanResponse {
        first_action: plan.first_action,
        horizon: r.robot.planned(r.in_blocks).horizon as u32,
        action_dim: r.robot.dynamics.action_dim as u32,
        actions: plan.actions,
        pose_changes: plan.pose_changes,
        collision_probabilities: plan.collision,
        score: plan.score,
        perception_version: served.perception_version_for(r.in_blocks).to_string(),
        dynamics_version: r.robot.manifest.version.clone(),
        timings: Some(pb::Timings {
            queue_us,
            encode_us: t.encode_us,
            rollout_us: t.rollout_us,
            total_us: total,
        }),
        backend: served.backend_for(&r.robot, r.in_blocks),
        batch_size: batch as u32,
        request_id: r.request_id.clone(),
        samples: plan.samples as u32,
        degraded: used < requested,
        requested_samples: requested as u32,
        round_samples: used as u32,
        error: None,
        plan_id: String::new(),
    }
}

/// A PlanStream response that carries a request's error (the stream goes on).
pub fn stream_error(status: &Status, request_id: String) -> pb::PlanResponse {
    pb::PlanResponse {
        request_id,
        error: Some(pb::PlanError { code: status.code() as u32, message: status.message().into() }),
        ..Default::default()
    }
}

/// Parses a `grpc-timeout` header value (`<digits><H|M|S|m|u|n>`).
pub fn parse_grpc_timeout(v: &str) -> Option<std::time::Duration> {
    use std::time::Duration;
    // Split at a character boundary whatever the value holds (header values reaching here are
    // ASCII, but the parser must not rely on it).
    let (cut, _) = v.char_indices().last()?;
    let (digits, unit) = v.split_at(cut);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// `name` cut to 64 characters for a message (a 100 KB robot name was once echoed whole).
pub fn shown(name: &str) -> String {
    const MAX: usize = 64;
    match name.char_indices().nth(MAX) {
        Some((end, _)) => format!("{}... ({} bytes)", &name[..end], name.len()),
        None => name.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_names_are_cut_in_messages() {
        let long = "r".repeat(100_000);
        let s = shown(&long);
        assert!(s.len() < 100, "{s}");
        assert!(s.ends_with("(100000 bytes)"));
        assert_eq!(shown("jackal"), "jackal");
    }

    #[test]
    fn grpc_timeouts_parse() {
        assert_eq!(parse_grpc_timeout("250m"), Some(std::time::Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout("3S"), Some(std::time::Duration::from_secs(3)));
        assert_eq!(parse_grpc_timeout("x"), None);
        assert_eq!(parse_grpc_timeout(""), None);
        assert_eq!(parse_grpc_timeout("1é"), None);
        let huge = parse_grpc_timeout("99999999999999999H").expect("parses, saturated");
        assert!(huge > std::time::Duration::from_secs(3600 * 24 * 365));
    }
}
