//! Choosing the evaluator from `--device`: `auto` takes a hardware GPU adapter when there is one
//! and the CPU evaluator otherwise; `gpu` insists on a GPU and accepts a software adapter
//! (llvmpipe) when that is all there is; `cpu` is the fused CPU evaluator.

use std::sync::Arc;

use super::cpu::CpuEvaluator;
use super::fallback::FallbackEvaluator;
use super::gpu::{AdapterPolicy, GpuContext, GpuEvaluator};
use super::{Evaluator, PackedPerception};

/// Which evaluator serves plans (`--device`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceChoice {
    /// A hardware GPU when there is one, else the CPU evaluator.
    Auto,
    /// The fused CPU evaluator.
    Cpu,
    /// The GPU evaluator on the best adapter, a software one (llvmpipe) included; fails if there
    /// is none.
    Gpu,
}

/// The device a choice resolved to: a GPU context, or none for the CPU.
#[derive(Clone, Debug)]
pub struct Device {
    /// The GPU, if one serves.
    pub gpu: Option<Arc<GpuContext>>,
    /// What was chosen and why, for the start-up log.
    pub reason: String,
}

impl Device {
    /// Resolves `choice`.
    ///
    /// # Errors
    /// `--device gpu` with no usable adapter: the message says what wgpu found.
    pub fn open(choice: DeviceChoice) -> Result<Self, String> {
        match choice {
            DeviceChoice::Cpu => {
                Ok(Self { gpu: None, reason: "cpu evaluator (--device cpu)".into() })
            }
            DeviceChoice::Gpu => {
                let gpu = GpuContext::open(AdapterPolicy::AllowSoftware)
                    .map_err(|e| format!("--device gpu: {e}"))?;
                let reason = format!(
                    "gpu evaluator on {}{}",
                    gpu.name(),
                    if gpu.is_software() {
                        " (a software adapter: for testing, not speed)"
                    } else {
                        ""
                    }
                );
                Ok(Self { gpu: Some(gpu), reason })
            }
            DeviceChoice::Auto => match GpuContext::open(AdapterPolicy::Hardware) {
                Ok(gpu) => {
                    let reason = format!("gpu evaluator on {} (--device auto)", gpu.name());
                    Ok(Self { gpu: Some(gpu), reason })
                }
                Err(why) => {
                    Ok(Self { gpu: None, reason: format!("cpu evaluator (--device auto: {why})") })
                }
            },
        }
    }

    /// An evaluator of `perception` on this device: the GPU one with the CPU behind it, or the CPU
    /// one (also when the GPU was lost before, or the model does not fit the shaders).
    pub fn evaluator(&self, perception: Arc<PackedPerception>) -> Arc<dyn Evaluator> {
        match &self.gpu {
            Some(ctx) if !ctx.is_lost() => match GpuEvaluator::new(ctx.clone(), perception.clone())
            {
                Ok(gpu) => Arc::new(FallbackEvaluator::new(gpu, perception)),
                Err(e) => {
                    tracing::error!(gpu = %ctx.name(), error = %e, "GPU evaluator unavailable; serving on the CPU");
                    metrics::counter!("hint_gpu_fallbacks_total").increment(1);
                    Arc::new(CpuEvaluator::new(perception))
                }
            },
            _ => Arc::new(CpuEvaluator::new(perception)),
        }
    }
}
