//! A model repository loaded for planning: the perception model and every robot's dynamics
//! model in the packed layout, with the manifests that say what they are, each robot's serving
//! profile (`dynamics/<robot>/serving.toml`: its reward, views, horizon and planner defaults,
//! [`hint_format::profile`]), and the long perception model (`perception-long/`) that judges the
//! robots whose profile plans them in blocks ([`crate::eval::blocks`]). Loading also measures
//! how tightly each robot turns each way ([`PackedDynamics::turning`], [`measure_turning`]),
//! which the cost-to-go term of the reward assumes ([`crate::reward::cost_to_go`]), unless the
//! profile caches it for the dynamics model's version.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hint_format::profile::{PlannerProfile, RewardPreset, ServingProfile};
use hint_format::repo::{ModelError, ModelManifest, RepositoryFiles};

use crate::eval::blocks::BlockRobot;
use crate::eval::cpu::CpuEvaluator;
use crate::eval::views::Views;
use crate::eval::{EvalRequest, Evaluator, PackError, PackedDynamics, PackedPerception, Samples};
use crate::plan::{ActionSpace, MppiConfig, PlannerKind};
use crate::planner::Problem;
use crate::planner::mppi::Mppi;
use crate::reward::{Reward, RewardKind, turning_of};

/// A robot's dynamics model, ready to plan with.
#[derive(Debug)]
pub struct RobotModel {
    /// Robot name (the directory under `dynamics/`).
    pub robot: String,
    /// Its manifest (version, dt, action and state layout).
    pub manifest: ModelManifest,
    /// Packed weights.
    pub dynamics: Arc<PackedDynamics>,
    /// When the robot's HInt plans look several horizons ahead ([`crate::eval::blocks`], its
    /// profile's `[horizon]`): how.
    pub blocks: Option<BlockRobot>,
    /// Its serving profile (the default one when its directory has no `serving.toml`).
    pub profile: ServingProfile,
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
            views: Views::ALL,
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

    /// Whether `planner`'s plans for this robot are made in blocks: HInt's, when its profile
    /// plans it so. The conventional hierarchy plans one horizon: its pose plan over several,
    /// which the robot then cannot track, fell from 76 to 2 % on dev worlds (docs/decisions/).
    pub fn in_blocks(&self, planner: PlannerKind) -> bool {
        self.blocks.is_some() && planner != PlannerKind::Hierarchy
    }

    /// The reward preset its requests are scored with when they name none.
    pub fn reward_kind(&self) -> RewardKind {
        reward_kind(self.profile.reward.preset)
    }

    /// Its served default reward towards `goal`: its profile's preset with its weights.
    ///
    /// # Errors
    /// A weight the reward refuses (a profile's are checked at load, so none).
    pub fn default_reward(&self, goal: [f32; 2]) -> Result<Reward, String> {
        let mut r = Reward::preset(self.reward_kind(), goal);
        for (name, v) in self.profile.reward.weights() {
            r.set_weight(name, v)?;
        }
        Ok(r)
    }

    /// The views its profile has judge its plans (under `--ensemble tuned`).
    pub fn views(&self) -> Views {
        Views { mirror: self.profile.views.mirror, zoom: self.profile.views.zoom }
    }

    /// Its MPPI defaults: its profile's planner settings over BADGR's.
    pub fn mppi(&self) -> MppiConfig {
        mppi_config(&self.profile.planner)
    }

    /// The horizon of `planner`'s plans for this robot.
    pub fn horizon(&self, planner: PlannerKind) -> usize {
        self.planned(self.in_blocks(planner)).horizon
    }
}

/// The MPPI settings a profile's `[planner]` gives: its settings over BADGR's.
pub fn mppi_config(p: &PlannerProfile) -> MppiConfig {
    let d = MppiConfig::default();
    MppiConfig {
        samples: p.samples.unwrap_or(d.samples),
        iterations: p.iterations.unwrap_or(d.iterations),
        noise: p.noise.unwrap_or(d.noise),
        temperature: p.temperature.unwrap_or(d.temperature),
        smoothing: p.smoothing.unwrap_or(d.smoothing),
    }
}

/// The reward a profile's preset names.
pub fn reward_kind(preset: RewardPreset) -> RewardKind {
    match preset {
        RewardPreset::GoalHeading => RewardKind::GoalHeading,
        RewardPreset::GoalAngle => RewardKind::GoalAngle,
        RewardPreset::NoGoal => RewardKind::NoGoal,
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

impl PlanModels {
    /// Every view some robot's profile has: what a `--ensemble tuned` evaluator encodes.
    pub fn tuned_views(&self) -> Views {
        self.robots.values().fold(Views::ONE, |v, r| {
            let w = r.views();
            Views { mirror: v.mirror || w.mirror, zoom: v.zoom || w.zoom }
        })
    }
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
        let mut profiles = repo.profiles;
        for (robot, m) in repo.dynamics {
            let name = m.dir.display().to_string();
            let profile = profiles.remove(&robot).unwrap_or_default();
            let mut packed = PackedDynamics::pack(&name, &m.config, &m.tensors)?;
            packed.turning = match &profile.turning {
                // Cached for this very model: no rollout at load.
                Some(t) if t.dynamics_version == m.manifest.version => [t.right, t.left],
                _ => measure_turning(&packed, &perception).map_err(|e| {
                    LoadError::Turning(format!("{name}: measuring its turning: {e}"))
                })?,
            };
            let dynamics = Arc::new(packed);
            // The repository has checked that a profile's block perception model is there and
            // spans its blocks.
            let blocks = match (&long_perception, profile.block_perception()) {
                (Some((_, long)), Some(_)) => {
                    let blocks = profile.horizon.blocks;
                    let dt = m.manifest.dt.unwrap_or_default();
                    let b = BlockRobot::new(dynamics.clone(), blocks, &m.manifest.state_names, dt)
                        .and_then(|b| b.following(&profile.horizon))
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
                Arc::new(RobotModel { robot, manifest: m.manifest, dynamics, blocks, profile }),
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

    #[test]
    fn a_profile_s_cached_turning_is_what_measuring_gives() {
        // To float rounding: the kernels' summation order differs between CPUs (AVX-512 and AVX2
        // measured 1.4243821 and 1.4243797 for the car), a stale cache by far more.
        let m = shipped();
        for (name, r) in &m.robots {
            let measured = super::measure_turning(&r.dynamics, &m.perception).unwrap();
            if r.profile.turning.is_some() {
                for (cached, now) in r.dynamics.turning.iter().zip(measured) {
                    assert!(
                        (cached - now).abs() <= 1e-4 * now.abs().max(1.0),
                        "{name}: the cache is stale: {:?} cached, {measured:?} measured",
                        r.dynamics.turning
                    );
                }
            }
        }
    }
}
