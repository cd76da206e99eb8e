//! The host side of one call to the plan pipelines ([`Upload`]): requests packed into the
//! [`RequestInfo`] records of `shaders/layout.wgsl`, with their inputs, samples and plan slots.

use bytemuck::Zeroable;

use super::layout::{RequestInfo, check_dynamics, plan_slot_len};
use crate::eval::{EvalError, EvalRequest, PackedDynamics, Samples};

/// What one call uploads to the plan pipelines: every request's settings, the dynamics models
/// they use (each once), their inputs and samples, and the plan slots.
#[derive(Default)]
pub(super) struct Upload {
    pub(super) requests: Vec<RequestInfo>,
    pub(super) dynamics: Vec<f32>,
    pub(super) dyn_offsets: Vec<(*const PackedDynamics, u32)>,
    pub(super) inputs: Vec<f32>,
    pub(super) samples: usize,
    pub(super) sample_data: Vec<f32>,
    pub(super) plan: Vec<f32>,
    pub(super) total: usize,
    pub(super) max_k: usize,
}

fn offset(v: usize, what: &str) -> Result<u32, EvalError> {
    u32::try_from(v)
        .map_err(|_| EvalError::Invalid(format!("{what} too large for the GPU evaluator")))
}

impl Upload {
    fn push_inputs(&mut self, values: &[f32]) -> Result<u32, EvalError> {
        let at = offset(self.inputs.len(), "inputs")?;
        self.inputs.extend_from_slice(values);
        Ok(at)
    }

    /// Adds a request with `k` samples (`len` values each); returns its index.
    pub(super) fn add(
        &mut self,
        r: &EvalRequest<'_>,
        k: usize,
        len: usize,
        horizon: usize,
    ) -> Result<RequestInfo, EvalError> {
        let d = r.dynamics;
        let kind = matches!(r.samples, Samples::PoseChanges(_)) as u32;
        let mut info = RequestInfo::zeroed();
        if kind == 0 {
            check_dynamics(d).map_err(EvalError::Invalid)?;
            let key = d as *const _;
            let base = match self.dyn_offsets.iter().find(|(p, _)| *p == key) {
                Some(&(_, b)) => b,
                None => {
                    let b = offset(self.dynamics.len(), "dynamics models")?;
                    self.dynamics.extend_from_slice(&d.buffer);
                    self.dyn_offsets.push((key, b));
                    b
                }
            };
            info.dyn_base = base;
            info.n_dyn = d.layers.len() as u32;
            for (dst, l) in info.dyn_layers.iter_mut().zip(&d.layers) {
                *dst = l.into();
            }
        }
        let dim = if kind == 0 { d.action_dim } else { 3 };
        info.k = offset(k, "samples")?;
        info.first = offset(self.total, "samples")?;
        info.sample_off = offset(self.samples, "samples")?;
        info.len = len as u32;
        info.action_dim = dim as u32;
        info.state_dim = if kind == 0 { d.state_dim as u32 } else { 0 };
        info.kind = kind;
        info.state_off = self.push_inputs(if kind == 0 { r.state } else { &[] })?;
        info.embed_off =
            self.push_inputs(if r.reward.needs_perception() { r.embedding } else { &[] })?;
        info.target_off = self.push_inputs(&r.reward.target)?;
        if kind == 0 {
            info.bounds_off = self.push_inputs(&d.action_low)?;
            self.push_inputs(&d.action_high)?;
        }
        info.needs_perception = r.reward.needs_perception() as u32;
        info.views = r.views.mirror as u32 | (r.views.zoom as u32) << 1;
        let rw = r.reward;
        info.w_collision = rw.collision;
        info.goal_x = rw.goal[0];
        info.goal_y = rw.goal[1];
        info.goal_radius = rw.goal_radius;
        info.w_heading = rw.heading;
        info.w_angle = rw.angle;
        info.w_progress = rw.progress;
        info.w_action = rw.action;
        info.w_pose = rw.pose;
        info.w_track = rw.track;
        info.w_cost_to_go = rw.cost_to_go;
        [info.turn_right, info.turn_left] = d.turning;
        info.plan_off = offset(self.plan.len(), "plan state")?;
        self.plan.resize(self.plan.len() + plan_slot_len(len, horizon), 0.0);
        self.total += k;
        self.samples += k * len;
        self.max_k = self.max_k.max(k);
        Ok(info)
    }
}
