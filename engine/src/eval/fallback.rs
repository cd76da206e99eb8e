//! [`FallbackEvaluator`]: serves on the GPU evaluator and, the first time the GPU fails (a lost
//! device, a driver error: [`EvalError::Backend`]), logs it, counts it in the metric
//! `hint_gpu_fallbacks_total`, switches to the CPU evaluator for good and answers the same
//! call there. Requests go on; only the `backend` they report changes.
//!
//! [`FallbackEvaluator::checked`] first makes the GPU prove itself: one plan on a fixed
//! observation on both evaluators ([`self_check`]); an adapter whose answer differs from the
//! CPU's (a driver that miscompiles a shader, or silently stops long loops as lavapipe once
//! did) is refused, logged and counted (`hint_gpu_refused_total`), and the CPU serves.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use super::cpu::CpuEvaluator;
use super::gpu::GpuEvaluator;
use super::views::Views;
use super::{EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception};
use crate::plan::{DevicePlanner, Plan, PlanRequest};

/// The GPU evaluator with the CPU evaluator behind it (see the module docs).
#[derive(Debug)]
pub struct FallbackEvaluator {
    gpu: GpuEvaluator,
    cpu: CpuEvaluator,
    failed: AtomicBool,
}

impl FallbackEvaluator {
    /// Serves on `gpu`, falling back to a float32 CPU evaluator of the same perception model.
    pub fn new(gpu: GpuEvaluator, perception: Arc<PackedPerception>) -> Self {
        Self::with_cpu(gpu, CpuEvaluator::new(perception))
    }

    /// Serves on `gpu`, falling back to `cpu` (which must hold the same perception model); the
    /// CPU evaluator takes the GPU's ensemble, so an embedding made on one fits the other.
    pub fn with_cpu(gpu: GpuEvaluator, cpu: CpuEvaluator) -> Self {
        let cpu = cpu.with_views(gpu.views());
        Self { gpu, cpu, failed: AtomicBool::new(false) }
    }

    /// Whether the GPU has failed and the CPU serves.
    pub fn fell_back(&self) -> bool {
        self.failed.load(Ordering::SeqCst)
    }

    /// The GPU evaluator (tests lose its device on purpose).
    pub fn gpu(&self) -> &GpuEvaluator {
        &self.gpu
    }

    fn on_gpu(&self) -> bool {
        !self.failed.load(Ordering::SeqCst)
    }

    /// `Some(result)` unless the GPU failed, in which case the switch is made and `None` says
    /// "run it on the CPU".
    fn settle<T>(&self, result: Result<T, EvalError>) -> Option<Result<T, EvalError>> {
        match result {
            Err(EvalError::Backend(message)) => {
                if !self.failed.swap(true, Ordering::SeqCst) {
                    tracing::error!(
                        gpu = %self.gpu.context().name(),
                        %message,
                        "GPU evaluator failed; serving on the CPU evaluator from now on"
                    );
                    metrics::counter!("hint_gpu_fallbacks_total").increment(1);
                }
                None
            }
            other => Some(other),
        }
    }
}

/// How far a self-check's first action may differ between the evaluators, as a fraction of each
/// action's range (the equivalence tests hold GPU and CPU plans to 0.002 absolute).
pub const SELF_CHECK_ACTION_TOLERANCE: f32 = 0.02;

/// How far a self-check's collision probabilities may differ.
pub const SELF_CHECK_PROBABILITY_TOLERANCE: f32 = 0.01;

/// Compares one MPPI plan of `dynamics`' robot on a fixed observation (a patterned image, zero
/// state, a goal ahead and to the left) between `gpu` and `cpu`, each encoding the image itself.
///
/// # Errors
/// What differs beyond [`SELF_CHECK_ACTION_TOLERANCE`] or
/// [`SELF_CHECK_PROBABILITY_TOLERANCE`], or why either evaluator failed.
pub fn self_check(
    gpu: &dyn Evaluator,
    cpu: &dyn Evaluator,
    dynamics: &crate::eval::PackedDynamics,
) -> Result<(), String> {
    use crate::planner::{Mppi, MppiConfig, Planner};
    use crate::reward::{Reward, RewardKind};
    let p = cpu.perception();
    let image: Vec<u8> = (0..p.frame_bytes()).map(|i| ((i * 31 + 7) % 251) as u8).collect();
    let previous = (p.in_channels == 6).then(|| image.clone());
    let input = [ImageInput { current: &image, previous: previous.as_deref() }];
    let fail = |what: &'static str| move |e: EvalError| format!("{what}: {e}");
    let g_emb = gpu.encode(&input).map_err(fail("the GPU's encode"))?.remove(0);
    let c_emb = cpu.encode(&input).map_err(fail("the CPU's encode"))?.remove(0);
    let state = vec![0.0; dynamics.state_dim];
    let reward = Reward::preset(RewardKind::GoalAngle, [1.0, 4.0]);
    let request = |embedding| PlanRequest {
        embedding,
        dynamics,
        state: &state,
        reward: &reward,
        warm_start: None,
        seed: 7,
        views: Views::ALL,
    };
    let mppi = Mppi::new(MppiConfig { samples: 256, iterations: 1, ..MppiConfig::default() });
    let g = mppi.plan(gpu, &[request(&g_emb)]).map_err(fail("the GPU's plan"))?.remove(0);
    let c = mppi.plan(cpu, &[request(&c_emb)]).map_err(fail("the CPU's plan"))?.remove(0);
    for (i, (a, b)) in g.first_action.iter().zip(&c.first_action).enumerate() {
        let range = dynamics.action_high[i] - dynamics.action_low[i];
        // Written so that a NaN on either side fails the check.
        let close = (a - b).abs() <= SELF_CHECK_ACTION_TOLERANCE * range;
        if !close {
            return Err(format!(
                "first action {i}: GPU {a}, CPU {b} (more than {SELF_CHECK_ACTION_TOLERANCE} of \
                 its range apart)"
            ));
        }
    }
    for (t, (a, b)) in g.collision.iter().zip(&c.collision).enumerate() {
        let close = (a - b).abs() <= SELF_CHECK_PROBABILITY_TOLERANCE;
        if !close {
            return Err(format!("collision probability at step {t}: GPU {a}, CPU {b}"));
        }
    }
    Ok(())
}

impl FallbackEvaluator {
    /// [`FallbackEvaluator::with_cpu`] once the GPU has passed [`self_check`] with `probe` (a
    /// robot's dynamics model); otherwise the error, logged and counted, and the caller serves
    /// on the CPU.
    ///
    /// # Errors
    /// Why the GPU was refused.
    pub fn checked(
        gpu: GpuEvaluator,
        cpu: CpuEvaluator,
        probe: &crate::eval::PackedDynamics,
    ) -> Result<Self, (String, CpuEvaluator)> {
        let cpu = cpu.with_views(gpu.views());
        match self_check(&gpu, &cpu, probe) {
            Ok(()) => Ok(Self { gpu, cpu, failed: AtomicBool::new(false) }),
            Err(e) => {
                tracing::error!(
                    gpu = %gpu.context().name(),
                    error = %e,
                    "the GPU's self-check plan differs from the CPU's: GPU refused, serving on the CPU"
                );
                metrics::counter!("hint_gpu_refused_total").increment(1);
                Err((e, cpu))
            }
        }
    }
}

impl Evaluator for FallbackEvaluator {
    fn backend(&self) -> String {
        if self.on_gpu() { self.gpu.backend() } else { self.cpu.backend() }
    }

    fn perception(&self) -> &PackedPerception {
        self.cpu.perception()
    }

    fn embedding_len(&self) -> usize {
        self.cpu.embedding_len()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        self.encode_judged(images, &vec![Views::ALL; images.len()])
    }

    fn encode_judged(
        &self,
        images: &[ImageInput<'_>],
        judged: &[Views],
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        if self.on_gpu()
            && let Some(r) = self.settle(self.gpu.encode_judged(images, judged))
        {
            return r;
        }
        self.cpu.encode_judged(images, judged)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        if self.on_gpu()
            && let Some(r) = self.settle(self.gpu.evaluate(batch, out))
        {
            return r;
        }
        self.cpu.evaluate(batch, out)
    }

    fn plan_on_device(
        &self,
        planner: DevicePlanner<'_>,
        requests: &[PlanRequest<'_>],
    ) -> Option<Result<Vec<Plan>, EvalError>> {
        if !self.on_gpu() {
            return None;
        }
        // None from settle: the GPU just failed, and the planner runs on `evaluate` (the CPU).
        self.settle(self.gpu.plan_on_device(planner, requests)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::tests::shipped;

    #[test]
    fn the_self_check_passes_equal_evaluators_and_refuses_one_that_differs() {
        let m = shipped();
        let probe = &m.robot("jackal").unwrap().dynamics;
        let cpu = CpuEvaluator::new(m.perception.clone());
        assert_eq!(self_check(&cpu, &cpu.clone(), probe), Ok(()));
        // A "device" whose head computes something else: every weight a little off, as a
        // miscompiled shader's arithmetic would be.
        let mut wrong = (*m.perception).clone();
        wrong
            .buffer
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v += if i % 2 == 0 { 0.05 } else { -0.05 });
        let wrong = CpuEvaluator::new(Arc::new(wrong));
        let e = self_check(&wrong, &cpu, probe).unwrap_err();
        assert!(e.contains("GPU") && e.contains("CPU"), "{e}");
    }
}
