//! A robot's serving profile: `dynamics/<robot>/serving.toml`, beside its dynamics model. It
//! holds everything that makes the server plan for one robot differently from another, so that
//! a team brings its own robot with a directory and a Reload, and no code names a robot:
//!
//! ```toml
//! # How hint-server plans for this robot (hint-bench tune writes it; hint-format checks it).
//! [reward]
//! preset = "goal-angle"    # goal-heading (the cars), goal-angle, no-goal
//! collision = 3.0          # weights replacing the preset's (any of collision, heading, angle,
//! progress = 3.0           # progress, action, pose, cost_to_go; each in [0, 1000])
//!
//! [views]                  # test-time views that judge its paths besides the image as taken
//! mirror = false
//! zoom = false
//!
//! [horizon]
//! blocks = 2                       # plan this many horizons of its dynamics model (1: one)
//! perception = "perception-long"   # the repository's perception model that judges them
//! continued = 0.25                 # the share of samples judged past the first block (1: all)
//! first_steps = 5                  # the steps of every sample judged to rank them (a block)
//!
//! [planner]                # MPPI defaults for its requests (a request's own fields win)
//! samples = 4096
//!
//! [turning]                # measured from the dynamics model at load, cached for its version
//! right = 1.40
//! left = 0.01
//! dynamics_version = "1"
//! ```
//!
//! Every section and key is optional; a robot without the file gets [`ServingProfile::default`]
//! (the goal-angle preset with collision weight 3, one view, one horizon, BADGR's MPPI with 1,024
//! samples). Unknown
//! keys and out-of-range values are refused naming the file and the key; a profile that names a
//! perception model the repository lacks is refused when the repository is read
//! ([`crate::repo::RepositoryFiles::read`]), so a Reload with it is refused as a whole.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// File name of a robot's serving profile, in its dynamics model's directory.
pub const PROFILE: &str = "serving.toml";

/// Largest reward weight a profile may give (the engine's bound too).
pub const MAX_WEIGHT: f32 = 1000.0;

/// Most samples per round a profile may ask for by default.
pub const MAX_SAMPLES: usize = 65_536;

/// The paper's task rewards ([`ServingProfile::reward`]'s `preset`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardPreset {
    /// Heading towards the goal (the sim car).
    GoalHeading,
    /// Angle to the goal and action magnitude (the Jackal).
    #[default]
    GoalAngle,
    /// No goal, pose-change magnitude (the drone without a goal).
    NoGoal,
}

/// `[reward]`: the preset and the weights that replace its own.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardProfile {
    /// The preset.
    #[serde(default)]
    pub preset: RewardPreset,
    /// Weight of the predicted collision probabilities.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collision: Option<f32>,
    /// Weight of the heading error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<f32>,
    /// Weight of the angle to the goal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle: Option<f32>,
    /// Weight of the progress towards the goal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub progress: Option<f32>,
    /// Weight of the action magnitude.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<f32>,
    /// Weight of the pose-change magnitude.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<f32>,
    /// Weight of the turning-aware distance left to the goal region.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cost_to_go: Option<f32>,
}

/// The names of the reward weights a profile may set (those `Reward::set_weight` takes).
pub const WEIGHT_NAMES: [&str; 7] =
    ["collision", "heading", "angle", "progress", "action", "pose", "cost_to_go"];

impl RewardProfile {
    /// Sets the weight called `name` (one of [`WEIGHT_NAMES`]); false for a name that is not a
    /// weight.
    pub fn set(&mut self, name: &str, value: f32) -> bool {
        let slot = match name {
            "collision" => &mut self.collision,
            "heading" => &mut self.heading,
            "angle" => &mut self.angle,
            "progress" => &mut self.progress,
            "action" => &mut self.action,
            "pose" => &mut self.pose,
            "cost_to_go" => &mut self.cost_to_go,
            _ => return false,
        };
        *slot = Some(value);
        true
    }

    /// The weights the profile sets, by name (the names `Reward::set_weight` takes).
    pub fn weights(&self) -> Vec<(&'static str, f32)> {
        [
            ("collision", self.collision),
            ("heading", self.heading),
            ("angle", self.angle),
            ("progress", self.progress),
            ("action", self.action),
            ("pose", self.pose),
            ("cost_to_go", self.cost_to_go),
        ]
        .into_iter()
        .filter_map(|(n, v)| v.map(|v| (n, v)))
        .collect()
    }
}

/// `[views]`: the test-time views that judge the robot's paths besides the image as taken.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewsProfile {
    /// The image and each path mirrored left-right.
    #[serde(default)]
    pub mirror: bool,
    /// The image zoomed 1.5x, each path squeezed to match, from the 5th step on.
    #[serde(default)]
    pub zoom: bool,
}

/// `[horizon]`: how many horizons of its dynamics model the robot's HInt plans look ahead.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HorizonProfile {
    /// Horizons of the dynamics model rolled out block after block (1: one horizon).
    #[serde(default = "one")]
    pub blocks: usize,
    /// The repository's perception model (a directory beside `perception/`) that judges a plan
    /// of more than one block; its horizon must be `blocks` times the dynamics model's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perception: Option<String>,
    /// The share of a plan's samples judged over every block, in (0, 1]: every sample's first
    /// block is judged, and only the best share by that judgement the whole way (the engine's
    /// `eval::blocks`). Absent: all of them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continued: Option<f32>,
    /// With `continued`: how many first steps of every sample are judged to rank them, at most
    /// one horizon of the dynamics model (checked when the repository is loaded). Absent: one
    /// horizon.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_steps: Option<usize>,
}

fn one() -> usize {
    1
}

impl Default for HorizonProfile {
    fn default() -> Self {
        Self { blocks: 1, perception: None, continued: None, first_steps: None }
    }
}

/// `[planner]`: MPPI settings its requests take when they leave them unset (0).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerProfile {
    /// Sequences sampled per iteration.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<usize>,
    /// Iterations per plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iterations: Option<usize>,
    /// Sampling noise, as a fraction of half the action range.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<f32>,
    /// Softmax temperature of the update.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temperature: Option<f32>,
    /// Temporal smoothing of the samples, in (0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub smoothing: Option<f32>,
}

/// `[turning]`: the tightest curvature the robot turns at each way, measured from its dynamics
/// model, and the model version it was measured on (re-measured at load when that differs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TurningCache {
    /// To the right, 1/m.
    pub right: f32,
    /// To the left, 1/m.
    pub left: f32,
    /// The dynamics model's `version` it was measured on.
    pub dynamics_version: String,
}

/// A robot's serving profile (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServingProfile {
    /// How its plans are scored.
    #[serde(default)]
    pub reward: RewardProfile,
    /// Which views judge them.
    #[serde(default)]
    pub views: ViewsProfile,
    /// How far ahead they look.
    #[serde(default)]
    pub horizon: HorizonProfile,
    /// Planner defaults.
    #[serde(default)]
    pub planner: PlannerProfile,
    /// Cached turning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turning: Option<TurningCache>,
}

/// Collision weight of a robot without a profile (the paper's 1, raised to 3 on dev worlds for
/// every shipped robot but one: docs/decisions/).
pub const GENERIC_COLLISION_WEIGHT: f32 = 3.0;

/// MPPI samples per plan of a robot without a profile: 1,024, warm-started from the previous
/// plan as robots do, did as well as BADGR's 4,096 on three dev halves (docs/decisions/).
pub const GENERIC_SAMPLES: usize = 1024;

impl Default for ServingProfile {
    /// The generic profile of a robot with no `serving.toml`: the goal-angle preset with the
    /// generic collision weight, one view, one horizon, BADGR's MPPI at 1,024 samples.
    fn default() -> Self {
        Self {
            reward: RewardProfile {
                collision: Some(GENERIC_COLLISION_WEIGHT),
                ..RewardProfile::default()
            },
            views: ViewsProfile::default(),
            horizon: HorizonProfile::default(),
            planner: PlannerProfile { samples: Some(GENERIC_SAMPLES), ..PlannerProfile::default() },
            turning: None,
        }
    }
}

impl ServingProfile {
    /// Parses and checks a profile; `path` names it in errors.
    ///
    /// # Errors
    /// [`ModelError`] naming the file and the key that is unknown or out of range.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ModelError> {
        let p: Self = toml::from_str(text).map_err(|e| {
            ModelError::invalid(path, format!("does not parse as a serving profile: {e}"))
        })?;
        p.check().map_err(|m| ModelError::invalid(path, m))?;
        Ok(p)
    }

    /// Reads `dir/serving.toml`, or the default profile when there is none.
    ///
    /// # Errors
    /// A file that cannot be read, or one [`ServingProfile::parse`] refuses.
    pub fn read(dir: &Path) -> Result<Self, ModelError> {
        let path = dir.join(PROFILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => Self::parse(&text, &path),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Self::default()),
            Err(e) => Err(ModelError::Io { path, source: e }),
        }
    }

    /// The profile as `serving.toml` text.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a profile serializes")
    }

    /// Checks every value's range; the message names the key.
    ///
    /// # Errors
    /// The first key out of range.
    pub fn check(&self) -> Result<(), String> {
        for (name, v) in self.reward.weights() {
            if !(v.is_finite() && (0.0..=MAX_WEIGHT).contains(&v)) {
                return Err(format!("reward.{name} is {v}, outside [0, {MAX_WEIGHT}]"));
            }
        }
        let h = &self.horizon;
        if h.blocks == 0 || h.blocks > 8 {
            return Err(format!("horizon.blocks is {}, must be 1 to 8", h.blocks));
        }
        if h.blocks > 1 && h.perception.is_none() {
            return Err(
                "horizon.perception is missing: a plan of several blocks needs the perception \
                 model that judges it (e.g. \"perception-long\")"
                    .into(),
            );
        }
        if let Some(dir) = &h.perception
            && (dir.is_empty() || dir.contains(['/', '\\']) || dir == "." || dir == "..")
        {
            return Err(format!("horizon.perception is '{dir}': a directory of the repository"));
        }
        if let Some(c) = h.continued
            && !(c > 0.0 && c <= 1.0)
        {
            return Err(format!("horizon.continued is {c}, must be in (0, 1]"));
        }
        if h.continued.is_some() && h.blocks < 2 {
            return Err("horizon.continued is for a plan of several blocks (horizon.blocks)".into());
        }
        if let Some(n) = h.first_steps {
            if h.continued.is_none() {
                return Err("horizon.first_steps ranks the samples of horizon.continued, which \
                            is missing"
                    .into());
            }
            if !(1..=64).contains(&n) {
                return Err(format!("horizon.first_steps is {n}, must be 1 to a horizon"));
            }
        }
        let p = &self.planner;
        if let Some(s) = p.samples
            && !(1..=MAX_SAMPLES).contains(&s)
        {
            return Err(format!("planner.samples is {s}, must be 1 to {MAX_SAMPLES}"));
        }
        if let Some(i) = p.iterations
            && !(1..=16).contains(&i)
        {
            return Err(format!("planner.iterations is {i}, must be 1 to 16"));
        }
        let positive = [("noise", p.noise), ("temperature", p.temperature)];
        for (name, v) in positive {
            if let Some(v) = v
                && !(v.is_finite() && v > 0.0 && v <= 1e4)
            {
                return Err(format!("planner.{name} is {v}, must be in (0, 10000]"));
            }
        }
        if let Some(v) = p.smoothing
            && !(v.is_finite() && v > 0.0 && v <= 1.0)
        {
            return Err(format!("planner.smoothing is {v}, must be in (0, 1]"));
        }
        if let Some(t) = &self.turning
            && !(t.right.is_finite() && t.left.is_finite() && t.right >= 0.0 && t.left >= 0.0)
        {
            return Err(format!(
                "turning is {} / {} 1/m: curvatures are finite and at least 0",
                t.right, t.left
            ));
        }
        Ok(())
    }

    /// The perception model directory that judges this robot's plans in blocks, if any.
    pub fn block_perception(&self) -> Option<&str> {
        (self.horizon.blocks > 1).then_some(self.horizon.perception.as_deref()).flatten()
    }
}

/// Every robot's profile of a repository, by robot name.
pub type Profiles = BTreeMap<String, ServingProfile>;

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<ServingProfile, String> {
        ServingProfile::parse(text, Path::new("dynamics/r/serving.toml")).map_err(|e| e.to_string())
    }

    #[test]
    fn a_full_profile_parses_and_round_trips() {
        let text = r#"
            [reward]
            preset = "goal-heading"
            collision = 3.0
            heading = 0.0
            cost_to_go = 0.2
            [views]
            mirror = true
            [horizon]
            blocks = 2
            perception = "perception-long"
            continued = 0.25
            first_steps = 5
            [planner]
            samples = 2048
            iterations = 2
            [turning]
            right = 1.4
            left = 0.01
            dynamics_version = "1"
        "#;
        let p = parse(text).unwrap();
        assert_eq!(p.reward.preset, RewardPreset::GoalHeading);
        assert_eq!(p.reward.weights(), [("collision", 3.0), ("heading", 0.0), ("cost_to_go", 0.2)]);
        assert_eq!((p.views.mirror, p.views.zoom), (true, false));
        assert_eq!(p.block_perception(), Some("perception-long"));
        assert_eq!((p.horizon.continued, p.horizon.first_steps), (Some(0.25), Some(5)));
        assert_eq!(parse(&p.to_toml()).unwrap(), p, "what it writes it reads");
        assert_eq!(parse("").unwrap().horizon.blocks, 1, "every section is optional");
    }

    #[test]
    fn unknown_keys_and_values_out_of_range_are_refused_by_name() {
        let cases = [
            ("[reward]\ncolision = 3.0", "colision"),
            ("[views]\nfisheye = true", "fisheye"),
            ("[reward]\npreset = \"goal-distance\"", "goal-distance"),
            ("[reward]\ncollision = -3.4e38", "reward.collision"),
            ("[reward]\nprogress = 5000.0", "reward.progress"),
            ("[horizon]\nblocks = 0", "horizon.blocks"),
            ("[horizon]\nblocks = 2", "horizon.perception"),
            ("[horizon]\nblocks = 2\nperception = \"../elsewhere\"", "horizon.perception"),
            ("[horizon]\nblocks = 2\nperception = \"p\"\ncontinued = 0.0", "horizon.continued"),
            ("[horizon]\nblocks = 2\nperception = \"p\"\ncontinued = 1.5", "horizon.continued"),
            ("[horizon]\ncontinued = 0.5", "horizon.continued"),
            ("[horizon]\nblocks = 2\nperception = \"p\"\nfirst_steps = 5", "horizon.first_steps"),
            (
                "[horizon]\nblocks = 2\nperception = \"p\"\ncontinued = 0.5\nfirst_steps = 0",
                "horizon.first_steps",
            ),
            ("[planner]\nsamples = 0", "planner.samples"),
            ("[planner]\nsmoothing = 1.5", "planner.smoothing"),
            ("[walking]\nspeed = 1", "walking"),
        ];
        for (text, key) in cases {
            let e = parse(text).unwrap_err();
            assert!(e.contains("serving.toml") && e.contains(key), "{text}: {e}");
        }
    }
}
