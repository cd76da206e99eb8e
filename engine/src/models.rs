//! A model repository loaded for planning: the perception model and every robot's dynamics
//! model in the packed layout, with the manifests that say what they are.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hint_format::repo::{ModelError, ModelManifest, RepositoryFiles};

use crate::eval::{PackError, PackedDynamics, PackedPerception};

/// A robot's dynamics model, ready to plan with.
#[derive(Debug)]
pub struct RobotModel {
    /// Robot name (the directory under `dynamics/`).
    pub robot: String,
    /// Its manifest (version, dt, action and state layout).
    pub manifest: ModelManifest,
    /// Packed weights.
    pub dynamics: Arc<PackedDynamics>,
}

/// Every model of a repository, packed.
#[derive(Debug)]
pub struct PlanModels {
    /// The directory loaded.
    pub dir: PathBuf,
    /// The perception model's manifest.
    pub perception_manifest: ModelManifest,
    /// Packed perception model.
    pub perception: Arc<PackedPerception>,
    /// Dynamics models by robot name.
    pub robots: BTreeMap<String, Arc<RobotModel>>,
}

/// Loading a repository for planning failed.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// A model file is missing or wrong.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A model does not fit the packed layout.
    #[error(transparent)]
    Pack(#[from] PackError),
}

impl PlanModels {
    /// Loads, checks and packs the repository in `dir` (`perception/`, `dynamics/<robot>/`).
    ///
    /// # Errors
    /// [`LoadError`] naming the file or model that is wrong; nothing is half loaded.
    pub fn load(dir: &Path) -> Result<Self, LoadError> {
        Self::from_files(RepositoryFiles::read(dir)?)
    }

    /// Packs a repository already read and checked ([`RepositoryFiles::read`] has checked,
    /// among the rest, that every model plans the perception model's horizon).
    ///
    /// # Errors
    /// [`LoadError`] naming the model that does not fit.
    pub fn from_files(repo: RepositoryFiles) -> Result<Self, LoadError> {
        let pname = repo.perception.dir.display().to_string();
        let perception =
            PackedPerception::pack(&pname, &repo.perception.config, &repo.perception.tensors)?;
        let mut robots = BTreeMap::new();
        for (robot, m) in repo.dynamics {
            let name = m.dir.display().to_string();
            let dynamics = PackedDynamics::pack(&name, &m.config, &m.tensors)?;
            robots.insert(
                robot.clone(),
                Arc::new(RobotModel { robot, manifest: m.manifest, dynamics: Arc::new(dynamics) }),
            );
        }
        Ok(Self {
            dir: repo.dir,
            perception_manifest: repo.perception.manifest,
            perception: Arc::new(perception),
            robots,
        })
    }

    /// The model of `robot`.
    ///
    /// # Errors
    /// A message listing the robots served.
    pub fn robot(&self, robot: &str) -> Result<&Arc<RobotModel>, String> {
        self.robots.get(robot).ok_or_else(|| {
            format!(
                "no dynamics model for robot '{robot}'; served: {}",
                self.robots.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })
    }
}

/// The shipped default repository: `$HINT_MODELS` if set, else `assets/models/default` of the
/// source tree this was built from, else `assets/models/default` under the working directory
/// (binaries copied to another machine and run from a checkout).
pub fn default_repository() -> PathBuf {
    if let Some(dir) = std::env::var_os("HINT_MODELS") {
        return dir.into();
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/models/default");
    if built.exists() { built } else { PathBuf::from("assets/models/default") }
}
