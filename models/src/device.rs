//! Choosing burn's device for training from a command-line flag ([`TrainDevice`]; the planning
//! engine has its own `DeviceChoice` for serving).

use burn::prelude::*;
use burn::tensor::DeviceKind;

/// Where to train or evaluate.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum TrainDevice {
    /// burn's flex backend on the CPU (all cores).
    Cpu,
    /// burn-wgpu on the best adapter wgpu finds (a software adapter such as llvmpipe counts).
    Gpu,
}

impl TrainDevice {
    /// The burn device.
    pub fn device(self) -> Device {
        match self {
            Self::Cpu => Device::flex(),
            Self::Gpu => Device::wgpu(DeviceKind::DefaultDevice),
        }
    }

    /// Short description for manifests and logs.
    pub fn describe(self) -> String {
        match self {
            Self::Cpu => "cpu (burn flex)".to_string(),
            Self::Gpu => "gpu (burn wgpu, default adapter)".to_string(),
        }
    }
}
