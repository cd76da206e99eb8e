//! A model repository loaded for planning: the perception model and every robot's dynamics
//! model in the packed layout, with the manifests that say what they are, and the long
//! perception model (`perception-long/`) with the robots planned in blocks over its horizon
//! ([`crate::eval::blocks`], [`crate::defaults::LONG_HORIZON_ROBOTS`]). Loading also measures
//! how tightly each robot turns each way ([`PackedDynamics::turning`], [`measure_turning`]),
//! which the cost-to-go term of the reward assumes ([`crate::reward::cost_to_go`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hint_format::repo::{ModelError, ModelManifest, RepositoryFiles};

use crate::defaults::{LONG_HORIZON_ROBOTS, plans_long_horizon};
use crate::eval::blocks::BlockRobot;
use crate::eval::cpu::CpuEvaluator;
use crate::eval::{EvalRequest, Evaluator, PackError, PackedDynamics, PackedPerception, Samples};
use crate::plan::{ActionSpace, MppiConfig, PlannerKind};
use crate::planner::Problem;
use crate::planner::mppi::Mppi;
use crate::reward::{Reward, turning_of};

/// A robot's dynamics model, ready to plan with.
#[derive(Debug)]
pub struct RobotModel {
    /// Robot name (the directory under `dynamics/`).
    pub robot: String,
    /// Its manifest (version, dt, action and state layout).
    pub manifest: ModelManifest,
    /// Packed weights.
    pub dynamics: Arc<PackedDynamics>,
    /// When the robot's HInt plans look several horizons ahead ([`crate::eval::blocks`],
    /// [`crate::defaults::plans_long_horizon`]): how.
    pub blocks: Option<BlockRobot>,
}

/// Measures [`PackedDynamics::turning`]: [`turning_of`] the paths `dynamics` predicts, from a
/// zero state, for the first MPPI iteration's samples of a plan without a warm start (the served
/// default settings, a fixed seed). `perception` is not run: the reward weighs no collisions.
///
/// # Errors
/// The evaluator's, which a packed model does not give.
pub fn measure_turning(
    dynamics: &PackedDynamics,
    perception: &Arc<PackedPerception>,
) -> Result<[f32; 2], crate::eval::EvalError> {
    let cpu = CpuEvaluator::new(perception.clone());
    let reward = Reward { collision: 0.0, ..Reward::default() };
    let state = vec![0.0; dynamics.state_dim];
    let problem = Problem { space: ActionSpace::of(dynamics), warm_start: None, seed: 0x7475_726e };
    let mut paths = Vec::new();
    Mppi::new(MppiConfig::default()).optimize(&[problem], &mut |samples, out| {
        let req = EvalRequest {
            embedding: &[],
            dynamics,
            state: &state,
            samples: Samples::Actions(samples[0]),
            reward: &reward,
            views: crate::eval::views::Views::ALL,
        };
        cpu.evaluate(&[req], out)?;
        paths = std::mem::take(&mut out[0].pose_changes);
        Ok(())
    })?;
    Ok(turning_of(&paths, dynamics.horizon))
}

impl RobotModel {
    /// The dynamics model the planner samples for and requests name: [`BlockRobot::planned`]
    /// when it plans `in_blocks` and the robot has blocks, else the model as trained.
    pub fn planned(&self, in_blocks: bool) -> &Arc<PackedDynamics> {
        match &self.blocks {
            Some(b) if in_blocks => &b.planned,
            _ => &self.dynamics,
        }
    }

    /// Whether `planner`'s plans for this robot are made in blocks.
    pub fn in_blocks(&self, planner: PlannerKind) -> bool {
        self.blocks.is_some() && plans_long_horizon(&self.robot, planner)
    }

    /// The horizon of `planner`'s plans for this robot.
    pub fn horizon(&self, planner: PlannerKind) -> usize {
        self.planned(self.in_blocks(planner)).horizon
    }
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
    /// The long perception model (`perception-long/`) and its manifest, when the repository
    /// has one: it judges the robots planned in blocks.
    pub long_perception: Option<(ModelManifest, Arc<PackedPerception>)>,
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
    /// A robot cannot be planned in blocks.
    #[error("{0}")]
    Blocks(String),
    /// A robot's dynamics model could not be rolled out to measure its turning.
    #[error("{0}")]
    Turning(String),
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
        let perception = Arc::new(PackedPerception::pack(
            &pname,
            &repo.perception.config,
            &repo.perception.tensors,
        )?);
        let long_perception = match &repo.long_perception {
            Some(f) => {
                let name = f.dir.display().to_string();
                let p = PackedPerception::pack(&name, &f.config, &f.tensors)?;
                Some((f.manifest.clone(), Arc::new(p)))
            }
            None => None,
        };
        let mut robots = BTreeMap::new();
        for (robot, m) in repo.dynamics {
            let name = m.dir.display().to_string();
            let mut packed = PackedDynamics::pack(&name, &m.config, &m.tensors)?;
            packed.turning = measure_turning(&packed, &perception)
                .map_err(|e| LoadError::Turning(format!("{name}: measuring its turning: {e}")))?;
            let dynamics = Arc::new(packed);
            let blocks = match &long_perception {
                Some((_, long)) if LONG_HORIZON_ROBOTS.contains(&robot.as_str()) => {
                    let blocks = long.horizon / dynamics.horizon;
                    let dt = m.manifest.dt.unwrap_or_default();
                    let b = BlockRobot::new(dynamics.clone(), blocks, &m.manifest.state_names, dt)
                        .map_err(|e| {
                            LoadError::Blocks(format!(
                                "{name}: planned over the {}-step horizon of perception-long/: {e}",
                                long.horizon
                            ))
                        })?;
                    Some(b)
                }
                _ => None,
            };
            robots.insert(
                robot.clone(),
                Arc::new(RobotModel { robot, manifest: m.manifest, dynamics, blocks }),
            );
        }
        Ok(Self {
            dir: repo.dir,
            perception_manifest: repo.perception.manifest,
            perception,
            long_perception,
            robots,
        })
    }

    /// The robots planned in blocks, as [`crate::eval::blocks::BlockEvaluator::new`] takes them.
    pub fn block_robots(&self) -> Vec<BlockRobot> {
        self.robots.values().filter_map(|r| r.blocks.clone()).collect()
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

#[cfg(test)]
mod tests {
    use crate::planner::tests::shipped;
    use crate::reward::USABLE;

    #[test]
    fn loading_measures_which_way_each_robot_turns() {
        let m = shipped();
        for (name, r) in &m.robots {
            eprintln!(
                "{name}: tightest curvature right {:.3}, left {:.3} (1/m)",
                r.dynamics.turning[0], r.dynamics.turning[1]
            );
        }
        let [right, left] = m.robot("car-right-only").unwrap().dynamics.turning;
        assert!(right > 0.3 && left < USABLE * right, "right-only car: {right} {left}");
        let [right, left] = m.robot("car").unwrap().dynamics.turning;
        assert!(
            right > 0.3 && left > 0.3 && (right / left - 1.0).abs() < 0.5,
            "car: {right} {left}"
        );
        let [lr, ll] = m.robot("car-limited").unwrap().dynamics.turning;
        assert!(lr < 0.8 * right && ll < 0.8 * left, "the limited car turns wider: {lr} {ll}");
    }
}
