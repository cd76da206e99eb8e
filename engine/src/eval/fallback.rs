//! [`FallbackEvaluator`]: serves on the GPU evaluator and, the first time the GPU fails (a lost
//! device, a driver error: [`EvalError::Backend`]), logs it, counts it in the metric
//! `hint_gpu_fallbacks_total`, switches to the CPU evaluator for good and answers the same
//! call there. Requests go on; only the `backend` they report changes.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use super::cpu::CpuEvaluator;
use super::gpu::GpuEvaluator;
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
        if self.on_gpu()
            && let Some(r) = self.settle(self.gpu.encode(images))
        {
            return r;
        }
        self.cpu.encode(images)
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
