//! burn's CPU (flex) and wgpu forwards of the same perception and dynamics weights agree. Runs
//! on whatever adapter wgpu finds (lavapipe in CI); skips, saying so, where there is none.

use burn::prelude::*;
use burn::tensor::DeviceKind;
use hint_models::dynamics::{DynamicsConfig, DynamicsModel};
use hint_models::perception::{PerceptionConfig, PerceptionModel};
use hint_models::weights::{self, values};

/// The wgpu device, or `None` (with the reason printed) when no adapter can run a kernel.
fn wgpu_device() -> Option<Device> {
    let device = Device::wgpu(DeviceKind::DefaultDevice);
    let probe = std::panic::catch_unwind(|| values(Tensor::<1>::ones([4], &device) * 2.0));
    match probe {
        Ok(v) if v == vec![2.0; 4] => Some(device),
        Ok(v) => panic!("wgpu adapter computes 2 * 1 = {v:?}"),
        Err(_) => {
            eprintln!("SKIPPED: no wgpu adapter (install mesa-vulkan-drivers for lavapipe)");
            None
        }
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn cpu_and_wgpu_forwards_agree() {
    let Some(gpu) = wgpu_device() else { return };
    let cpu = Device::flex();

    let pconfig = PerceptionConfig::new().with_horizon(6);
    let pmodel = PerceptionModel::init(&pconfig, &cpu);
    let tensors =
        weights::perception_tensors(&pmodel).into_iter().map(|t| (t.name.clone(), t)).collect();
    let gmodel = weights::perception_from(&pconfig, &tensors, &gpu).unwrap();
    let img: Vec<f32> =
        (0..3 * 3 * 54 * 96).map(|i| ((i * 7919) % 255) as f32 / 127.5 - 1.0).collect();
    let dp: Vec<f32> = (0..3 * 6 * 3).map(|i| (i as f32 * 0.37).sin()).collect();
    let run = |m: &PerceptionModel, d: &Device| {
        let i = Tensor::<4>::from_data(TensorData::new(img.clone(), [3, 3, 54, 96]), d);
        let p = Tensor::<3>::from_data(TensorData::new(dp.clone(), [3, 6, 3]), d);
        values(m.forward(i, p))
    };
    let (a, b) = (run(&pmodel, &cpu), run(&gmodel, &gpu));
    let diff = max_abs_diff(&a, &b);
    assert!(diff < 1e-3, "perception logits differ by {diff}: cpu {a:?} gpu {b:?}");

    let dconfig =
        DynamicsConfig::new(6, 3, 1, vec![-2.0], vec![2.0]).with_state_scale(vec![1.0; 3]);
    let dmodel = DynamicsModel::init(&dconfig, &cpu);
    let tensors =
        weights::dynamics_tensors(&dmodel).into_iter().map(|t| (t.name.clone(), t)).collect();
    let gd = weights::dynamics_from(&dconfig, &tensors, &gpu).unwrap();
    let s: Vec<f32> = vec![0.1, -0.5, 1.0, 0.3, 0.2, -0.1];
    let act: Vec<f32> = (0..12).map(|i| (i as f32 * 0.7).sin() * 2.0).collect();
    let run = |m: &DynamicsModel, d: &Device| {
        let st = Tensor::<2>::from_data(TensorData::new(s.clone(), [2, 3]), d);
        let ac = Tensor::<3>::from_data(TensorData::new(act.clone(), [2, 6, 1]), d);
        values(m.forward(st, ac))
    };
    let ddiff = max_abs_diff(&run(&dmodel, &cpu), &run(&gd, &gpu));
    assert!(ddiff < 1e-4, "dynamics outputs differ by {ddiff}");
    eprintln!("cpu and wgpu agree: max |diff| perception {diff:e}, dynamics {ddiff:e}");
}
