//! Small models for the tests of the crates that read and serve them: manifests that pass the
//! readers' checks and tensors of the right shapes with deterministic values. Not for models
//! anyone plans with.

use crate::config::{DynamicsConfig, PerceptionConfig, Shapes};
use crate::repo::{ModelKind, ModelManifest};
use crate::weights::NamedTensor;

/// Tensors of `shapes` holding small values that differ from tensor to tensor position.
pub fn tensors_of(shapes: &Shapes) -> Vec<NamedTensor> {
    shapes
        .iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let data = (0..n).map(|i| ((i * 37 % 101) as f32 - 50.0) * 1e-3).collect();
            NamedTensor { name: name.clone(), shape: shape.clone(), data }
        })
        .collect()
}

/// A perception manifest that agrees with `config` (named `test`, version `1`).
pub fn perception_manifest(config: &PerceptionConfig) -> ModelManifest {
    ModelManifest {
        image_shape: Some([config.image_hw[0], config.image_hw[1], 3]),
        stack_previous: Some(config.stack_previous),
        ..ModelManifest::new("test".into(), "1".into(), ModelKind::Perception, config.horizon)
    }
}

/// A two-action, two-state dynamics config of horizon 4 (a Jackal's layout) and its manifest.
pub fn dynamics_parts() -> (DynamicsConfig, ModelManifest) {
    let config = DynamicsConfig::new(4, 2, 2, vec![0.0, -1.0], vec![1.0, 1.0])
        .with_state_scale(vec![1.0, 2.0]);
    let manifest = ModelManifest {
        kind: ModelKind::Dynamics,
        horizon: 4,
        robot: Some("jackal".into()),
        dt: Some(0.25),
        action_names: vec!["v".into(), "w".into()],
        action_low: vec![0.0, -1.0],
        action_high: vec![1.0, 1.0],
        state_names: vec!["v".into(), "w".into()],
        image_shape: None,
        stack_previous: None,
        ..perception_manifest(&PerceptionConfig::new())
    };
    (config, manifest)
}
