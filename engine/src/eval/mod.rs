//! Evaluators score sampled sequences with the integrated model: the image encoder once per
//! request, then per sample the robot's dynamics model and the perception head, then the task
//! reward. [`Evaluator`] is the interface the planners use; [`cpu::CpuEvaluator`] is the fused
//! CPU implementation (the fallback every user can run), [`gpu::GpuEvaluator`] the WGSL one, and
//! [`fallback::FallbackEvaluator`] serves on the GPU and switches to the CPU if the GPU fails.
//! [`device::Device::open`] picks one from `--device` and [`device::Device::evaluator`] builds it. Requests in one batch may belong to
//! different robots: each carries its own dynamics model. [`blocks::BlockEvaluator`] plans the
//! robots that look several horizons ahead on top of any of them, and [`ensemble::ModelEnsemble`]
//! judges every path with several perception models.

pub mod blocks;
pub mod cpu;
pub mod device;
pub mod ensemble;
pub mod fallback;
pub mod gpu;
pub mod packed;
pub mod rescored;
pub mod views;

pub use packed::{PackError, PackedDynamics, PackedPerception};

use crate::plan::{DevicePlanner, Plan, PlanRequest};
use crate::reward::Reward;

/// One camera observation as the robot sends it: `[54][96][3]` RGB bytes (row-major, channel
/// last), plus the previous frame when the perception model stacks frames.
#[derive(Clone, Copy, Debug)]
pub struct ImageInput<'a> {
    /// Current frame.
    pub current: &'a [u8],
    /// Previous frame (required iff the model stacks frames).
    pub previous: Option<&'a [u8]>,
}

/// What the sampled sequences are.
#[derive(Clone, Copy, Debug)]
pub enum Samples<'a> {
    /// Action sequences `[K][H][A]` (raw units): rolled out through the dynamics model.
    Actions(&'a [f32]),
    /// Pose-change sequences `[K][H][3]`, scored by perception alone (hierarchy baseline, first
    /// stage).
    PoseChanges(&'a [f32]),
}

impl<'a> Samples<'a> {
    /// The action sequences, or nothing for pose-change samples (as [`rescore`] takes them).
    pub fn actions(&self) -> &'a [f32] {
        match *self {
            Samples::Actions(a) => a,
            Samples::PoseChanges(_) => &[],
        }
    }

    fn len(&self) -> usize {
        match self {
            Samples::Actions(a) | Samples::PoseChanges(a) => a.len(),
        }
    }
}

/// One request of an evaluation batch.
#[derive(Clone, Copy, Debug)]
pub struct EvalRequest<'a> {
    /// Image embedding from [`Evaluator::encode`] (`h0 ++ c0`); unused if the reward needs no
    /// perception.
    pub embedding: &'a [f32],
    /// The robot's dynamics model (unused for [`Samples::PoseChanges`]).
    pub dynamics: &'a PackedDynamics,
    /// The robot's state now.
    pub state: &'a [f32],
    /// The K sampled sequences.
    pub samples: Samples<'a>,
    /// How to score them.
    pub reward: &'a Reward,
    /// Which of the evaluator's views judge this request's collisions ([`views`]): those it
    /// judges and these name, the image as taken always; [`views::Views::ALL`] for all of
    /// them. The embedding holds every view of the evaluator either way. The service asks
    /// for each robot's tuned views ([`crate::models::RobotModel::views`]).
    pub views: views::Views,
}

impl<'a> EvalRequest<'a> {
    /// The evaluation of `samples` under `reward` for the robot of plan request `r`.
    pub fn of(r: &PlanRequest<'a>, samples: Samples<'a>, reward: &'a Reward) -> Self {
        Self {
            embedding: r.embedding,
            dynamics: r.dynamics,
            state: r.state,
            samples,
            reward,
            views: r.views,
        }
    }
}

/// Results for one request: per sample, pose changes, collision probabilities and reward.
#[derive(Clone, Debug, Default)]
pub struct EvalOutput {
    /// `[K][H][3]` predicted pose changes (x left, y forward, yaw right; relative to now).
    pub pose_changes: Vec<f32>,
    /// `[K][H]` collision probabilities (0 where the reward did not need perception).
    pub collision: Vec<f32>,
    /// `[K]` rewards.
    pub reward: Vec<f32>,
}

impl EvalOutput {
    /// Sizes the buffers for `k` samples (reusing their allocations).
    pub fn resize(&mut self, k: usize, horizon: usize) {
        self.pose_changes.resize(k * horizon * 3, 0.0);
        self.collision.resize(k * horizon, 0.0);
        self.reward.resize(k, 0.0);
    }
}

/// An evaluation that cannot run: the request does not fit the models.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// A request does not fit the models (named field).
    #[error("{0}")]
    Invalid(String),
    /// The backend failed (e.g. a GPU was lost).
    #[error("evaluator backend failed: {0}")]
    Backend(String),
}

/// Scores sampled sequences with the integrated model.
pub trait Evaluator: Send + Sync {
    /// Backend name: `cpu`, or the GPU adapter's name.
    fn backend(&self) -> String;

    /// The perception model this evaluator runs.
    fn perception(&self) -> &PackedPerception;

    /// Values of one request's image embedding as [`Evaluator::encode`] returns it (`h0 ++ c0`,
    /// `2 * hidden`; that once per view of an ensemble, [`views`]).
    fn embedding_len(&self) -> usize {
        self.perception().embedding_len()
    }

    /// Encodes one image per request into `h0 ++ c0` (`2 * hidden` floats each).
    ///
    /// # Errors
    /// [`EvalError::Invalid`] if an image has the wrong size or lacks its previous frame.
    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError>;

    /// [`Evaluator::encode`] for requests that are judged in `judged[i]` only
    /// ([`EvalRequest::views`]): an evaluator with several views may skip the views a request is
    /// not judged in, their part of its embedding then zeros that its evaluation does not read.
    /// So a view one robot's profile asks for costs the other robots' requests nothing. By default
    /// every view is encoded.
    ///
    /// # Errors
    /// As [`Evaluator::encode`]; `judged` not one per image.
    fn encode_judged(
        &self,
        images: &[ImageInput<'_>],
        judged: &[views::Views],
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        check_judged(images, judged)?;
        self.encode(images)
    }

    /// Evaluates every request of the batch; `out[i]` receives request `i`'s results.
    ///
    /// # Errors
    /// [`EvalError::Invalid`] naming what does not fit (state or sample length, embedding).
    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError>;

    /// Pose changes `[K][H][3]` of the action sequences `actions` (`[K][H][A]`) through
    /// `dynamics`, sample `i` from its own state `states[i]` (`[K][state_dim]`): the blocks after
    /// the first of a robot planned past its model's horizon ([`blocks`]). The default asks
    /// [`Evaluator::evaluate`] once per sample; the CPU evaluator runs them as one batch.
    ///
    /// # Errors
    /// [`EvalError::Invalid`] if the lengths do not fit `dynamics` or each other.
    fn pose_changes(
        &self,
        dynamics: &PackedDynamics,
        states: &[f32],
        actions: &[f32],
    ) -> Result<Vec<f32>, EvalError> {
        let (k, per) = check_states(dynamics, states, actions)?;
        let reward = Reward { collision: 0.0, ..Reward::default() };
        let requests: Vec<EvalRequest<'_>> = (0..k)
            .map(|i| EvalRequest {
                embedding: &[],
                dynamics,
                state: &states[i * dynamics.state_dim..(i + 1) * dynamics.state_dim],
                samples: Samples::Actions(&actions[i * per..(i + 1) * per]),
                reward: &reward,
                views: views::Views::ONE,
            })
            .collect();
        let mut out = vec![EvalOutput::default(); k];
        self.evaluate(&requests, &mut out)?;
        Ok(out.into_iter().flat_map(|o| o.pose_changes).collect())
    }

    /// Runs a whole HInt plan on the device — sampling, rollouts, rewards, the MPPI or CEM
    /// update of every iteration and the chosen plan's rollout — reading back one result per
    /// request. `None`: this evaluator cannot, and the planner drives [`Evaluator::evaluate`]
    /// itself (the CPU evaluator, where that costs nothing extra).
    fn plan_on_device(
        &self,
        _planner: DevicePlanner<'_>,
        _requests: &[PlanRequest<'_>],
    ) -> Option<Result<Vec<Plan>, EvalError>> {
        None
    }
}

/// Checks that an evaluate call has one output per request.
///
/// # Errors
/// [`EvalError::Invalid`] with both counts.
pub fn check_outputs(batch: &[EvalRequest<'_>], out: &[EvalOutput]) -> Result<(), EvalError> {
    if out.len() != batch.len() {
        return Err(EvalError::Invalid(format!(
            "{} outputs for {} requests",
            out.len(),
            batch.len()
        )));
    }
    Ok(())
}

/// Checks an [`Evaluator::pose_changes`] call: returns K and the values of one sample's
/// actions.
///
/// # Errors
/// [`EvalError::Invalid`] naming the lengths that do not fit.
pub fn check_states(
    d: &PackedDynamics,
    states: &[f32],
    actions: &[f32],
) -> Result<(usize, usize), EvalError> {
    let per = d.horizon * d.action_dim;
    if actions.is_empty() || !actions.len().is_multiple_of(per) {
        return Err(EvalError::Invalid(format!(
            "actions have {} values, expected a positive multiple of {} steps x {}",
            actions.len(),
            d.horizon,
            d.action_dim
        )));
    }
    let k = actions.len() / per;
    if states.len() != k * d.state_dim {
        return Err(EvalError::Invalid(format!(
            "states have {} values, expected {k} samples x {}",
            states.len(),
            d.state_dim
        )));
    }
    Ok((k, per))
}

/// `judged` holds one set of views per image ([`Evaluator::encode_judged`]).
fn check_judged(images: &[ImageInput<'_>], judged: &[views::Views]) -> Result<(), EvalError> {
    if judged.len() != images.len() {
        return Err(EvalError::Invalid(format!(
            "{} images but views for {}: one set of views per image",
            images.len(),
            judged.len()
        )));
    }
    Ok(())
}

/// Checks the images of an encode call against the perception model.
///
/// # Errors
/// [`EvalError::Invalid`] naming the image.
pub fn check_images(p: &PackedPerception, images: &[ImageInput<'_>]) -> Result<(), EvalError> {
    let frame = p.frame_bytes();
    let [rows, cols] = p.image_hw;
    for (i, im) in images.iter().enumerate() {
        if im.current.len() != frame {
            return Err(EvalError::Invalid(format!(
                "image {i} has {} bytes, expected {rows} x {cols} x 3 = {frame} (the perception \
                 model's image size)",
                im.current.len()
            )));
        }
        match (p.in_channels == 6, im.previous) {
            (true, None) => {
                return Err(EvalError::Invalid(format!(
                    "image {i}: the perception model stacks frames and needs the previous frame"
                )));
            }
            (true, Some(prev)) if prev.len() != frame => {
                return Err(EvalError::Invalid(format!(
                    "previous image {i} has {} bytes, expected {frame}",
                    prev.len()
                )));
            }
            _ => {}
        }
    }
    Ok(())
}

/// Checks a request against the models (an embedding of `embedding_len` values,
/// [`Evaluator::embedding_len`]); returns K.
///
/// # Errors
/// [`EvalError::Invalid`] naming the field.
pub fn check_request(
    p: &PackedPerception,
    embedding_len: usize,
    r: &EvalRequest<'_>,
) -> Result<usize, EvalError> {
    let h = p.horizon;
    let d = r.dynamics;
    let invalid = |m: String| Err(EvalError::Invalid(m));
    if r.reward.needs_perception() && r.embedding.len() != embedding_len {
        return invalid(format!(
            "embedding has {} values, expected {embedding_len}",
            r.embedding.len(),
        ));
    }
    r.reward.check(h).map_err(EvalError::Invalid)?;
    let per = match r.samples {
        Samples::Actions(_) => {
            if d.horizon != h {
                return invalid(format!(
                    "dynamics horizon {} differs from perception horizon {h}",
                    d.horizon
                ));
            }
            if r.state.len() != d.state_dim {
                return invalid(format!(
                    "state has {} values, the dynamics model takes {}",
                    r.state.len(),
                    d.state_dim
                ));
            }
            h * d.action_dim
        }
        Samples::PoseChanges(_) => h * 3,
    };
    if !r.samples.len().is_multiple_of(per) || r.samples.len() == 0 {
        return invalid(format!(
            "samples have {} values, expected a positive multiple of {per}",
            r.samples.len()
        ));
    }
    Ok(r.samples.len() / per)
}

/// Each sample's task reward (into `rewards`, `[K]`) from its pose changes `dp` (`[K][H][3]`),
/// collision probabilities (`[K][H]`) and actions (`[K][H][A]`, or empty when the samples were
/// pose changes): for evaluators composed on others that replace or add to the learned collision
/// probabilities ([`blocks`], the benchmarks' oracle, stride and memory experiments), for a robot
/// that turns at `turning` at most ([`PackedDynamics::turning`]).
pub fn rescore(
    reward: &Reward,
    turning: [f32; 2],
    actions: &[f32],
    dp: &[f32],
    collision: &[f32],
    h: usize,
    rewards: &mut [f32],
) {
    use rayon::prelude::*;
    let k = rewards.len();
    let a = if actions.is_empty() { 0 } else { actions.len() / k };
    // Over the cores: a sample's reward takes an arctangent a step (K = 4,096 over 20 steps is
    // about 1.6 ms on one core).
    rewards.par_iter_mut().enumerate().with_min_len(128).for_each(|(i, out)| {
        let seq = if a == 0 { &[][..] } else { &actions[i * a..(i + 1) * a] };
        *out = cpu::rollout::task_reward(
            reward,
            turning,
            &dp[i * h * 3..(i + 1) * h * 3],
            &collision[i * h..(i + 1) * h],
            seq,
        );
    });
}

/// The learned collision probabilities `[K][H]` of the pose-change sequences `dp` (`[K][H][3]`)
/// on `r`'s image and views: for evaluators that supply their own pose changes.
pub fn learned_collisions(
    inner: &dyn Evaluator,
    r: &EvalRequest<'_>,
    dp: &[f32],
) -> Result<Vec<f32>, EvalError> {
    let rw = Reward { collision: 1.0, ..Reward::default() };
    let mut tmp = [EvalOutput::default()];
    let req = EvalRequest { samples: Samples::PoseChanges(dp), reward: &rw, ..*r };
    inner.evaluate(&[req], &mut tmp)?;
    Ok(std::mem::take(&mut tmp[0].collision))
}
