//! Model directories with their burn modules. [`hint_format::repo`] reads and checks the files
//! (everything a directory must pass); this builds the networks from the checked tensors, for
//! training's `--init`, `hint-train eval` and the equivalence tests.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::prelude::*;
pub use hint_format::repo::{
    CONFIG, DatasetRef, FORMAT, FORMAT_VERSION, MANIFEST, ModelError, ModelKind, ModelManifest,
    TrainingSummary, WEIGHTS, read_manifest, read_perception, save_model,
};
use hint_format::repo::{DynamicsFiles, ModelFiles, PerceptionFiles, RepositoryFiles};

use crate::dynamics::{DynamicsConfig, DynamicsModel};
use crate::perception::{PerceptionConfig, PerceptionModel};
use crate::weights::{self, TensorMap};

/// A loaded perception model with what it was loaded from.
#[derive(Debug)]
pub struct LoadedPerception {
    /// The directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: ModelManifest,
    /// Its config.
    pub config: PerceptionConfig,
    /// Raw tensors in the documented layout.
    pub tensors: TensorMap,
    /// The burn module.
    pub model: PerceptionModel,
}

/// A loaded dynamics model.
#[derive(Debug)]
pub struct LoadedDynamics {
    /// The directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: ModelManifest,
    /// Its config.
    pub config: DynamicsConfig,
    /// Raw tensors in the documented layout.
    pub tensors: TensorMap,
    /// The burn module.
    pub model: DynamicsModel,
}

/// Either kind of model.
#[derive(Debug)]
pub enum LoadedModel {
    /// A perception model.
    Perception(Box<LoadedPerception>),
    /// A dynamics model.
    Dynamics(Box<LoadedDynamics>),
}

fn build_perception(f: PerceptionFiles, device: &Device) -> Result<LoadedPerception, ModelError> {
    let model = weights::perception_from(&f.config, &f.tensors, device)
        .map_err(|m| ModelError::invalid(&f.dir.join(WEIGHTS), m))?;
    Ok(LoadedPerception {
        dir: f.dir,
        manifest: f.manifest,
        config: f.config,
        tensors: f.tensors,
        model,
    })
}

fn build_dynamics(f: DynamicsFiles, device: &Device) -> Result<LoadedDynamics, ModelError> {
    let model = weights::dynamics_from(&f.config, &f.tensors, device)
        .map_err(|m| ModelError::invalid(&f.dir.join(WEIGHTS), m))?;
    Ok(LoadedDynamics {
        dir: f.dir,
        manifest: f.manifest,
        config: f.config,
        tensors: f.tensors,
        model,
    })
}

/// Loads whichever kind of model `dir` holds.
///
/// # Errors
/// [`ModelError`] naming the file and what is wrong.
pub fn load_model(dir: &Path, device: &Device) -> Result<LoadedModel, ModelError> {
    Ok(match hint_format::repo::read_model(dir)? {
        ModelFiles::Perception(f) => {
            LoadedModel::Perception(Box::new(build_perception(*f, device)?))
        }
        ModelFiles::Dynamics(f) => LoadedModel::Dynamics(Box::new(build_dynamics(*f, device)?)),
    })
}

/// Loads a perception model.
///
/// # Errors
/// [`ModelError`] naming the file and what is wrong.
pub fn load_perception(dir: &Path, device: &Device) -> Result<LoadedPerception, ModelError> {
    build_perception(read_perception(dir)?, device)
}

/// Loads a dynamics model.
///
/// # Errors
/// [`ModelError`] naming the file and what is wrong.
pub fn load_dynamics(dir: &Path, device: &Device) -> Result<LoadedDynamics, ModelError> {
    build_dynamics(hint_format::repo::read_dynamics(dir)?, device)
}

/// A repository with its burn modules: the shared perception model and every robot's dynamics
/// model.
#[derive(Debug)]
pub struct ModelRepository {
    /// Where it was loaded from.
    pub dir: PathBuf,
    /// `perception/`.
    pub perception: LoadedPerception,
    /// `dynamics/<robot>/`, by robot name.
    pub dynamics: BTreeMap<String, LoadedDynamics>,
}

impl ModelRepository {
    /// Loads and checks every model of the repository in `dir`.
    ///
    /// # Errors
    /// [`ModelError`] naming the first file that is wrong; nothing is partially loaded.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let files = RepositoryFiles::read(dir)?;
        let perception = build_perception(files.perception, device)?;
        let dynamics = files
            .dynamics
            .into_iter()
            .map(|(robot, f)| Ok((robot, build_dynamics(f, device)?)))
            .collect::<Result<_, ModelError>>()?;
        Ok(Self { dir: files.dir, perception, dynamics })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::{dynamics_tensors, perception_tensors, values};
    use hint_format::testkit::{dynamics_parts, perception_manifest};

    fn inputs(device: &Device, horizon: usize, channels: usize) -> (Tensor<4>, Tensor<3>) {
        let n = 2 * channels * 54 * 96;
        let img: Vec<f32> = (0..n).map(|i| ((i * 7919) % 255) as f32 / 127.5 - 1.0).collect();
        let dp: Vec<f32> = (0..2 * horizon * 3).map(|i| (i as f32 * 0.37).sin()).collect();
        (
            Tensor::from_data(TensorData::new(img, [2, channels, 54, 96]), device),
            Tensor::from_data(TensorData::new(dp, [2, horizon, 3]), device),
        )
    }

    #[test]
    fn perception_save_load_gives_identical_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let device = Device::flex();
        for stack in [false, true] {
            let config = PerceptionConfig::new().with_horizon(5).with_stack_previous(stack);
            let model = PerceptionModel::init(&config, &device);
            let path = dir.path().join(format!("p{stack}"));
            save_model(&path, perception_manifest(&config), &config, &perception_tensors(&model))
                .unwrap();
            let loaded = load_perception(&path, &device).unwrap();
            assert_eq!(loaded.config, config);
            let (img, dp) = inputs(&device, 5, config.in_channels());
            let a = values(model.forward(img.clone(), dp.clone()));
            let b = values(loaded.model.forward(img, dp));
            assert_eq!(a, b);
        }
    }

    #[test]
    fn dynamics_save_load_gives_identical_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let device = Device::flex();
        let (config, manifest) = dynamics_parts();
        for arch in [crate::dynamics::DynamicsArch::Mlp, crate::dynamics::DynamicsArch::Lstm] {
            let config = config.clone().with_arch(arch).with_hidden(
                if arch == crate::dynamics::DynamicsArch::Mlp { vec![16, 16] } else { vec![8] },
            );
            let model = DynamicsModel::init(&config, &device);
            let path = dir.path().join(format!("{arch:?}"));
            save_model(&path, manifest.clone(), &config, &dynamics_tensors(&model)).unwrap();
            let loaded = load_dynamics(&path, &device).unwrap();
            let s = Tensor::<2>::from_data(
                TensorData::new(vec![0.3f32, -0.2, 0.9, 0.1], [2, 2]),
                &device,
            );
            let a = Tensor::<3>::from_data(
                TensorData::new(
                    (0..16).map(|i| (i as f32 * 0.3).cos()).collect::<Vec<f32>>(),
                    [2, 4, 2],
                ),
                &device,
            );
            assert_eq!(
                values(model.forward(s.clone(), a.clone())),
                values(loaded.model.forward(s, a))
            );
        }
    }
}
