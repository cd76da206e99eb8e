//! Choosing the evaluator from `--device`: `auto` takes a hardware GPU adapter when there is one
//! and the CPU evaluator otherwise; `gpu` insists on a GPU and accepts a software adapter
//! (llvmpipe) when that is all there is; `cpu` is the fused CPU evaluator. The CPU evaluator's
//! arithmetic comes from `--precision` ([`Precision`]), resolved here once, and the test-time
//! ensemble of either from `--ensemble` ([`Ensemble`]).

use std::sync::Arc;

use super::cpu::{CpuEvaluator, Precision};
use super::fallback::FallbackEvaluator;
use super::gpu::{AdapterPolicy, GpuContext, GpuEvaluator};
use super::views::Views;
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

/// Which views of each image the perception model judges (`--ensemble`; [`super::views`]); a
/// step's collision probability is the largest of the views'. The head's work grows with the
/// number of views.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Ensemble {
    /// The image as taken.
    None,
    /// The image and its left-right mirror, with each sample's pose changes mirrored for the
    /// second. Twice the perception head's work.
    Mirror,
    /// The mirror's two views and both zoomed 1.5x about the centre, the zoomed ones judging
    /// each sample's path squeezed along the optical axis to match, from its 5th step on (far
    /// steps judged as nearer ones). Four times the head's work.
    MirrorZoom,
    /// Each robot's views as its serving profile gives them (`[views]` of
    /// `dynamics/<robot>/serving.toml`; since perception version 4, a student distilled from
    /// version 3's mirror ensemble, the image as taken for the shipped robots but the lagged car,
    /// which version 5 judges in its mirror too). The evaluator holds only the views some robot
    /// uses, and encodes each request in its robot's alone ([`super::Evaluator::encode_judged`]).
    #[default]
    Tuned,
}

impl Ensemble {
    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Mirror => "mirror",
            Self::MirrorZoom => "mirror-zoom",
            Self::Tuned => "tuned",
        }
    }

    /// The views its evaluators encode (every view any robot is judged in), `tuned` being
    /// every view some robot's profile has (the repository's
    /// [`crate::models::PlanModels::tuned_views`]).
    pub fn views(self, tuned: Views) -> Views {
        match self {
            Self::None => Views::ONE,
            Self::Mirror => Views { mirror: true, zoom: false },
            Self::MirrorZoom => Views::ALL,
            Self::Tuned => tuned,
        }
    }

    /// The views that judge a robot whose profile has `profile` ([`super::EvalRequest::views`]),
    /// always among those its evaluators encode.
    pub fn views_for(self, profile: Views) -> Views {
        self.views(profile)
    }
}

/// The device a choice resolved to: a GPU context, or none for the CPU.
#[derive(Clone, Debug)]
pub struct Device {
    /// The GPU, if one serves.
    pub gpu: Option<Arc<GpuContext>>,
    /// What was chosen and why, for the start-up log.
    pub reason: String,
    /// The CPU evaluator's arithmetic, resolved ([`Precision::Fp32`] or [`Precision::Bf16`]).
    pub precision: Precision,
    /// The test-time ensemble of every evaluator made here ([`Device::with_ensemble`]; none
    /// unless set).
    pub ensemble: Ensemble,
}

impl Device {
    /// Resolves `choice`, with the CPU evaluator in float32.
    ///
    /// # Errors
    /// `--device gpu` with no usable adapter: the message says what wgpu found.
    pub fn open(choice: DeviceChoice) -> Result<Self, String> {
        Self::open_with(choice, Precision::Fp32)
    }

    /// Resolves `choice` and the CPU evaluator's `precision`.
    ///
    /// # Errors
    /// `--device gpu` with no usable adapter (the message says what wgpu found), or
    /// `--precision bf16` on a CPU without `avx512_bf16`.
    pub fn open_with(choice: DeviceChoice, precision: Precision) -> Result<Self, String> {
        let precision = precision.resolve()?;
        let (gpu, mut reason) = Self::open_device(choice)?;
        match precision {
            Precision::Bf16 => reason.push_str(&format!(
                ", CPU products in bf16 ({} kernel)",
                super::cpu::bf16::kernel().name()
            )),
            _ => reason.push_str(", CPU products in fp32"),
        }
        Ok(Self { gpu, reason, precision, ensemble: Ensemble::None })
    }

    /// The same device with evaluators judging `ensemble`'s views (said in the reason).
    pub fn with_ensemble(mut self, ensemble: Ensemble) -> Self {
        if ensemble != self.ensemble && ensemble != Ensemble::None {
            self.reason.push_str(&format!(", {} ensemble", ensemble.name()));
        }
        self.ensemble = ensemble;
        self
    }

    /// The GPU `choice` resolves to (none for the CPU) and why.
    fn open_device(choice: DeviceChoice) -> Result<(Option<Arc<GpuContext>>, String), String> {
        match choice {
            DeviceChoice::Cpu => Ok((None, "cpu evaluator (--device cpu)".into())),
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
                Ok((Some(gpu), reason))
            }
            DeviceChoice::Auto => match GpuContext::open(AdapterPolicy::Hardware) {
                Ok(gpu) => {
                    let reason = format!("gpu evaluator on {} (--device auto)", gpu.name());
                    Ok((Some(gpu), reason))
                }
                Err(why) => Ok((None, format!("cpu evaluator (--device auto: {why})"))),
            },
        }
    }

    /// An evaluator of `perception` encoding `views` on this device: the GPU one with the CPU
    /// behind it, or the CPU one (also when the GPU was lost before, or the model does not fit
    /// the shaders).
    pub fn evaluator(&self, perception: Arc<PackedPerception>, views: Views) -> Arc<dyn Evaluator> {
        self.evaluator_checked(perception, views, None)
    }

    /// [`Device::evaluator`], the GPU admitted only once its plan for `probe` (a robot's
    /// dynamics model) agrees with the CPU's ([`super::fallback::self_check`]); a GPU that
    /// disagrees is refused, logged and counted, and the CPU evaluator is returned.
    pub fn evaluator_checked(
        &self,
        perception: Arc<PackedPerception>,
        views: Views,
        probe: Option<&super::PackedDynamics>,
    ) -> Arc<dyn Evaluator> {
        let Some(ctx) = self.gpu.as_ref().filter(|c| !c.is_lost()) else {
            return Arc::new(self.cpu(perception, views));
        };
        let gpu = match GpuEvaluator::build(ctx.clone(), perception.clone(), views) {
            Ok(gpu) => gpu,
            Err(e) => {
                tracing::error!(gpu = %ctx.name(), error = %e, "GPU evaluator unavailable; serving on the CPU");
                metrics::counter!("hint_gpu_fallbacks_total").increment(1);
                return Arc::new(self.cpu(perception, views));
            }
        };
        let cpu = self.cpu(perception, views);
        match probe {
            None => Arc::new(FallbackEvaluator::with_cpu(gpu, cpu)),
            Some(d) => match FallbackEvaluator::checked(gpu, cpu, d) {
                Ok(f) => Arc::new(f),
                Err((_, cpu)) => Arc::new(cpu),
            },
        }
    }

    /// The CPU evaluator at this device's precision, encoding `views`.
    pub fn cpu(&self, perception: Arc<PackedPerception>, views: Views) -> CpuEvaluator {
        // `precision` was resolved on this CPU in `open_with`, so this cannot fail.
        CpuEvaluator::with_precision(perception.clone(), self.precision)
            .unwrap_or_else(|_| CpuEvaluator::new(perception))
            .with_views(views)
    }
}
