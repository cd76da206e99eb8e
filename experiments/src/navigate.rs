//! `hint-bench navigate`: the navigation benchmark, the yardstick of plan quality. A matrix of
//! cells (robot x environment x planner x oracle mode), each driven over many worlds of one
//! split ([`WorldSplit`]: tune on `dev`, report on `test`) with the planner code the server runs
//! (in-process, [`LocalPlanner`]). Per cell: success rate with its 95 % Wilson interval,
//! collisions, timeouts, SPL (success weighted by path length, Anderson et al. 2018), mean time
//! to goal over the successes, plan latency p50/p99, and a top-down picture of the median
//! episode. `--decompose` adds the oracle rows ([`crate::oracle`]): ground-truth perception,
//! true dynamics, both, to say which part a failure comes from.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::local::LocalPlanner;
use anyhow::{Context, bail};
use clap::Args;
use hint_engine::eval::blocks::{self, BlockEvaluator, BlockRobot};
use hint_engine::eval::cpu::{CpuEvaluator, Precision};
use hint_engine::eval::device::Ensemble;
use hint_engine::eval::ensemble::ModelEnsemble;
use hint_engine::eval::{Evaluator, PackedPerception};
use hint_engine::models::{PlanModels, default_repository};
use hint_engine::planner::{self, PlannerKind, PlannerSettings};
use hint_sim::closed_loop::{
    Episode, Observation, PlanReply, PlanSource, Scenario, draw_episode, median_episode,
    run_episode,
};
use hint_sim::{EnvKind, RobotKind, WorldSplit};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::margin::margin_evaluator;
use crate::memory::{Combine, MemoryEvaluator, memory_evaluator};
use crate::oracle::{OracleEvaluator, OracleMode, Sight};
use crate::percentile;
use crate::reshape::reshape_evaluator;
use crate::riskmap::{CellValue, RiskMapEvaluator, risk_map_evaluator};
use crate::stride::StrideEvaluator;

/// The cells of the paper's first two tables.
pub(crate) const DEFAULT_CELLS: &str = "car:room,car-limited:room,car-right-only:room,car-lag:room,\
jackal:urban,jackal-limited:urban,drone-slow:urban,drone-fast:urban";

/// Arguments of `hint-bench navigate`.
#[derive(Args)]
pub struct NavigateArgs {
    /// Cells as ROBOT:ENV, comma-separated (default: the paper's dynamics-variant and
    /// new-platform cells).
    #[arg(long, value_delimiter = ',', default_value = DEFAULT_CELLS)]
    cells: Vec<String>,
    /// Planners, comma-separated: hint-mppi, hint-cem, hierarchy.
    #[arg(long, value_delimiter = ',', default_value = "hint-mppi,hierarchy")]
    planners: Vec<String>,
    /// World split: dev (every tuning decision) or test (reported results only).
    #[arg(long, default_value = "dev")]
    split: WorldSplit,
    /// Worlds per cell (the split's first ones after --first-world).
    #[arg(long, default_value_t = 5)]
    worlds: u64,
    /// Index of the first world in the split.
    #[arg(long, default_value_t = 0)]
    first_world: u64,
    /// Start poses (each with its goal) per world.
    #[arg(long, default_value_t = 5)]
    starts: usize,
    /// Trials per start pose (other plan seeds).
    #[arg(long, default_value_t = 1)]
    trials: usize,
    /// Oracle rows as well: learned, oracle perception, oracle dynamics, both (four rows per
    /// robot, environment and planner). Diagnosis only.
    #[arg(long)]
    decompose: bool,
    /// Oracle modes to run, comma-separated (overridden by --decompose).
    #[arg(long, value_delimiter = ',', default_value = "learned")]
    oracle: Vec<OracleMode>,
    /// For `--oracle oracle-seen`: the field of view, degrees, of the camera whose sight
    /// bounds what the oracle knows (default: each robot's own camera).
    #[arg(long)]
    seen_fov: Option<f32>,
    /// For `--oracle oracle-seen`: earlier plans of the episode whose views count too.
    #[arg(long, default_value_t = 0)]
    seen_frames: usize,
    /// Plan for a point goal (goal radius 0 in the reward): the reward before arrival was
    /// added, for comparison. The episode's goal region is unchanged.
    #[arg(long)]
    no_arrival: bool,
    /// Plan every step cold, around the middle of the action space, instead of from the
    /// previous plan shifted a step (as the robots and BADGR do): with `--samples`, what warm
    /// starting buys at each sample count.
    #[arg(long)]
    no_warm_start: bool,
    /// Samples per plan (0: the robot's served default, its serving profile's; CEM's default
    /// otherwise).
    #[arg(long, default_value_t = 0)]
    samples: usize,
    /// Reward weight replacing the robot's default (its preset with the served default weights,
    /// its serving profile's `[reward]`), NAME=VALUE (collision, heading, angle,
    /// progress, action, pose, cost_to_go); repeatable. For tuning on dev worlds.
    #[arg(long = "weight", value_name = "NAME=VALUE")]
    weights: Vec<String>,
    /// MPPI setting replacing its default (BADGR's), NAME=VALUE (samples, iterations, noise,
    /// temperature, smoothing); repeatable; applies to hint-mppi and to both stages of the
    /// hierarchy. For tuning on dev worlds.
    #[arg(long = "mppi", value_name = "NAME=VALUE")]
    mppi: Vec<String>,
    /// Model repository (default: the shipped one).
    #[arg(long)]
    models: Option<PathBuf>,
    /// The CPU evaluator's arithmetic: fp32 (the reference), bf16 (needs avx512_bf16) or auto.
    /// Episodes are seeded, so two runs that differ only here are paired episode by episode.
    #[arg(long, value_enum, default_value = "fp32")]
    precision: Precision,
    /// Test-time ensemble, with hint-server's default: the views of each image that judge every
    /// sampled path, a step's collision probability being the largest of the views' (the backend
    /// reads e.g. `cpu+mirror`; docs/RESULTS.md, section 2).
    #[arg(long, value_enum, default_value = "tuned")]
    ensemble: Ensemble,
    /// An experiment, not served: perception memory. Each sampled path is also judged on the
    /// images of these many steps ago (comma-separated, e.g. 4,8), re-expressed in the frame
    /// the robot's odometry says each was taken from; a step's collision probability is the
    /// largest of all views' (learned rows only).
    #[arg(long, value_delimiter = ',')]
    memory: Vec<usize>,
    /// With --memory: the old images judge only the poses outside the current camera's field
    /// of view (the robot's camera, half-angle from its spec), where the image as taken cannot
    /// see; inside it, the current views alone.
    #[arg(long, requires = "memory", conflicts_with = "memory_seen")]
    memory_unseen: bool,
    /// With --memory: a pose the current camera does not look at is judged by the newest old
    /// image whose camera looked at it (in its field of view, ahead of it), that view's
    /// probability replacing the current one; poses no image looked at keep the current view's.
    #[arg(long, requires = "memory")]
    memory_seen: bool,
    /// An experiment, not served: a risk map of the last FRAMES plans (experiments/src/riskmap.rs).
    /// A pose the current camera does not look at, in a cell of the odometry frame an earlier
    /// plan's camera did, takes the smallest collision probability that plan gave the cell
    /// (learned rows only; no extra network work).
    #[arg(long, conflicts_with = "memory")]
    risk_map: Option<usize>,
    /// With --risk-map: the cell size, metres.
    #[arg(long, default_value_t = 0.2, requires = "risk_map")]
    risk_cell: f32,
    /// With --risk-map: what a cell remembers (min: the smallest cumulative probability;
    /// hazard: the mean per-step hazard, compounded onto the path).
    #[arg(long, value_enum, default_value = "min", requires = "risk_map")]
    risk_value: CellValue,
    /// An experiment, not served: a longer horizon. Each of a sample's actions is held for this
    /// many control steps, the path rolled out that many horizons through the robot's dynamics
    /// model and judged on every N-th pose (the cars only; 1: off; learned rows only).
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// A longer horizon with every step planned ([`blocks`]): the planner samples this many
    /// horizons of actions for every robot, rolled out through its dynamics model block after
    /// block, and a long perception model judges the whole path (1: every robot plans one
    /// horizon). Default: as served, the robots whose profile has `[horizon] blocks` in the blocks of the
    /// repository's `perception-long/` (when it has one), the others one horizon. Learned
    /// rows only.
    #[arg(long, value_name = "B")]
    horizon_blocks: Option<usize>,
    /// With --horizon-blocks: the perception model directory that judges the long paths, or
    /// `unrolled` for the repository's `perception/` unrolled over them; default: the
    /// repository's `perception-long/` when its horizon is B horizons, else `unrolled`.
    #[arg(long, value_name = "DIR|unrolled")]
    long_perception: Option<PathBuf>,
    /// For the robots planned in blocks: the share of each plan's samples judged past the first
    /// block, the best by their first block's judgement (`[horizon] continued` of a serving
    /// profile, in (0, 1]; 1 judges all of them whole). Default: as each robot's profile says.
    #[arg(long, value_name = "SHARE")]
    continued: Option<f32>,
    /// For the robots planned in blocks that continue a share: how many first steps of every
    /// sample are judged to rank them (`[horizon] first_steps`; 1 to a horizon). Default: as
    /// each robot's profile says, else one horizon.
    #[arg(long, value_name = "N")]
    first_steps: Option<usize>,
    /// An experiment, not served: a committee of perception models
    /// ([`hint_engine::eval::ensemble`]). Every path is judged by the repository's perception
    /// model and by this one too (a model directory, or `long` for the repository's
    /// `perception-long/` unrolled over the plain horizon), each in the --ensemble's views; a
    /// step's collision probability is the larger. Robots planned in blocks keep the long model
    /// alone.
    #[arg(long, value_name = "DIR|long")]
    second_opinion: Option<PathBuf>,
    /// An experiment, not served: the reward scores step t's collision probability p as
    /// p^G (`crate::reshape`; 1: as served). Learned rows only.
    #[arg(long, value_name = "G", default_value_t = 1.0)]
    collision_power: f32,
    /// An experiment, not served: the reward weighs step t's collision probability
    /// 1 + A t / (H - 1) times (the last step 1 + A times; 0: as served). Learned rows only.
    #[arg(long, value_name = "A", default_value_t = 0.0)]
    far_collision: f32,
    /// An experiment, not served: each path is judged also rotated about its start by +E and
    /// -E degrees, each step's collision probability the largest of the three
    /// (`crate::margin`; 0: as served). Learned rows only.
    #[arg(long, value_name = "E", default_value_t = 0.0)]
    margin_deg: f32,
    /// Folder for navigate.json and the median-episode pictures.
    #[arg(long)]
    out: Option<PathBuf>,
    /// With --out, also draw every failed episode (ROBOT-ENV-PLANNER-MODE-fail-wWORLD-sSTART-tTRIAL.png),
    /// for diagnosis.
    #[arg(long, requires = "out")]
    failures: bool,
    /// Print the JSON on stdout (the table goes to stderr).
    #[arg(long)]
    json: bool,
}

/// One episode, as the JSON lists it.
#[derive(Clone, Debug, Serialize)]
pub struct Run {
    /// World seed.
    pub world: u64,
    /// Start index within the world.
    pub start: usize,
    /// Trial index.
    pub trial: usize,
    /// Reached the goal region without collision.
    pub success: bool,
    /// Hit something.
    pub collided: bool,
    /// Control steps.
    pub steps: usize,
    /// Metres to the goal centre at the end.
    pub final_distance: f32,
    /// Metres driven.
    pub path_length: f32,
    /// Geodesic metres from the start to the goal region.
    pub shortest: f32,
    /// Simulated seconds.
    pub sim_time_s: f32,
}

/// One cell's figures.
#[derive(Clone, Debug, Serialize)]
pub struct CellResult {
    /// Robot.
    pub robot: String,
    /// Environment family.
    pub env: String,
    /// Planner.
    pub planner: String,
    /// What was ground truth.
    pub oracle: OracleMode,
    /// Episodes run.
    pub episodes: usize,
    /// Successful ones.
    pub successes: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// 95 % Wilson score interval of the success rate.
    pub wilson95: [f64; 2],
    /// Episodes ended by a collision.
    pub collisions: usize,
    /// Episodes that ran out of steps.
    pub timeouts: usize,
    /// Success weighted by path length: mean of S * shortest / max(shortest, driven).
    pub spl: f64,
    /// Mean simulated seconds to the goal over the successes (NaN without one).
    pub mean_time_to_goal_s: f64,
    /// Steps each plan looked ahead (20 for a robot planned in two blocks).
    pub horizon: usize,
    /// Plan latency percentiles, milliseconds.
    pub plan_p50_ms: f64,
    /// 99th percentile.
    pub plan_p99_ms: f64,
    /// Picture of the median episode, if --out was given.
    pub median_png: Option<PathBuf>,
    /// Every episode.
    pub runs: Vec<Run>,
}

/// The 95 % Wilson score interval of `k` successes in `n` trials.
pub fn wilson95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (z, n, p) = (1.959_964f64, n as f64, k as f64 / n as f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// SPL of one episode: S * l / max(l, p) (0 on failure).
pub fn spl(success: bool, shortest: f32, driven: f32) -> f64 {
    if !success {
        return 0.0;
    }
    let (l, p) = (shortest as f64, driven as f64);
    if l <= 0.0 { 1.0 } else { l / l.max(p) }
}

/// Plans in-process and, for an oracle, tells it the robot's true pose first.
struct Source {
    local: LocalPlanner,
    oracle: Option<Arc<OracleEvaluator>>,
    memory: Option<Arc<MemoryEvaluator>>,
    risk: Option<Arc<RiskMapEvaluator>>,
    no_arrival: bool,
}

impl PlanSource for Source {
    fn plan(&mut self, obs: &Observation<'_>) -> Result<PlanReply, String> {
        if let Some(o) = &self.oracle {
            o.set_pose(obs.pose, obs.warm_start.is_none());
        }
        if let Some(m) = &self.memory {
            // The first step of an episode has no warm start.
            m.term().begin_step(obs.odometry, obs.warm_start.is_none());
        }
        if let Some(m) = &self.risk {
            m.term().begin_step(obs.odometry, obs.warm_start.is_none());
        }
        if self.no_arrival {
            return self.local.plan(&Observation { goal_radius: 0.0, ..*obs });
        }
        self.local.plan(obs)
    }
}

/// Summarises the episodes of one cell.
pub fn summarize(
    (robot, env, planner, oracle): (RobotKind, EnvKind, PlannerKind, OracleMode),
    horizon: usize,
    scenarios: &[(u64, usize, Scenario)],
    episodes: &[(usize, usize, Episode)],
) -> CellResult {
    let n = episodes.len();
    let successes = episodes.iter().filter(|e| e.2.success).count();
    let collisions = episodes.iter().filter(|e| e.2.collided).count();
    let mut ms: Vec<f64> = episodes.iter().flat_map(|e| e.2.plan_ms.iter().copied()).collect();
    ms.sort_by(f64::total_cmp);
    let runs: Vec<Run> = episodes
        .iter()
        .map(|(si, trial, e)| {
            let (world, start, s) = &scenarios[*si];
            Run {
                world: *world,
                start: *start,
                trial: *trial,
                success: e.success,
                collided: e.collided,
                steps: e.steps,
                final_distance: e.final_distance,
                path_length: e.path_length,
                shortest: s.shortest,
                sim_time_s: e.sim_time_s,
            }
        })
        .collect();
    let spl_sum: f64 = runs.iter().map(|r| spl(r.success, r.shortest, r.path_length)).sum();
    let times: Vec<f64> = runs.iter().filter(|r| r.success).map(|r| r.sim_time_s as f64).collect();
    CellResult {
        robot: robot.name().into(),
        env: env.name().into(),
        planner: planner.name().into(),
        oracle,
        episodes: n,
        successes,
        success_rate: successes as f64 / n.max(1) as f64,
        wilson95: wilson95(successes, n),
        collisions,
        timeouts: n - successes - collisions,
        spl: spl_sum / n.max(1) as f64,
        mean_time_to_goal_s: if times.is_empty() {
            f64::NAN
        } else {
            times.iter().sum::<f64>() / times.len() as f64
        },
        horizon,
        plan_p50_ms: percentile(&ms, 0.5),
        plan_p99_ms: percentile(&ms, 0.99),
        median_png: None,
        runs,
    }
}

pub(crate) fn parse_cell(c: &str) -> anyhow::Result<(RobotKind, EnvKind)> {
    let (r, e) = c
        .split_once(':')
        .with_context(|| format!("--cells: '{c}' is not ROBOT:ENV (e.g. jackal:urban)"))?;
    let robot: RobotKind = r.parse().map_err(|e| anyhow::anyhow!("--cells '{c}': {e}"))?;
    let env: EnvKind = e.parse().map_err(|e| anyhow::anyhow!("--cells '{c}': {e}"))?;
    Ok((robot, env))
}

/// Runs the matrix.
///
/// # Errors
/// Unknown names, unreadable models, a robot without a dynamics model, a failing plan.
pub fn run(args: NavigateArgs) -> anyhow::Result<()> {
    let cells: Vec<(RobotKind, EnvKind)> =
        args.cells.iter().map(|c| parse_cell(c)).collect::<anyhow::Result<_>>()?;
    let planners: Vec<PlannerKind> = args
        .planners
        .iter()
        .map(|p| p.parse().map_err(|e| anyhow::anyhow!("--planners: {e}")))
        .collect::<anyhow::Result<_>>()?;
    let modes: Vec<OracleMode> =
        if args.decompose { OracleMode::ALL.to_vec() } else { args.oracle.clone() };
    if let Some(f) = args.seen_fov
        && !(f > 0.0 && f <= 360.0)
    {
        bail!("--seen-fov {f}: must be in (0, 360] degrees");
    }
    if args.worlds == 0 || args.starts == 0 || args.trials == 0 {
        bail!("--worlds, --starts and --trials must be at least 1");
    }
    args.split
        .check_indices(args.first_world, args.worlds)
        .map_err(|e| anyhow::anyhow!("--first-world / --worlds: {e}"))?;
    if args.stride == 0 {
        bail!("--stride: each action is held for at least 1 step");
    }
    if args.horizon_blocks == Some(0) {
        bail!("--horizon-blocks: at least 1 (1 is the plain planner)");
    }
    if args.long_perception.is_some() && args.horizon_blocks.is_none_or(|b| b < 2) {
        bail!("--long-perception judges the paths of --horizon-blocks (2 or more)");
    }
    let one_horizon = args.stride > 1 || !args.memory.is_empty() || args.risk_map.is_some();
    if args.horizon_blocks.is_some_and(|b| b > 1) && one_horizon {
        bail!("--horizon-blocks does not combine with --stride, --memory or --risk-map");
    }
    // --stride, --memory and --risk-map plan every robot one horizon of their own.
    let horizon_blocks = if one_horizon { Some(1) } else { args.horizon_blocks };
    if let Some(c) = args.continued {
        if !(c > 0.0 && c <= 1.0) {
            bail!("--continued: a share in (0, 1], got {c}");
        }
        if horizon_blocks == Some(1) {
            bail!("--continued is for plans of several blocks (--horizon-blocks 2 or more)");
        }
    }
    if args.first_steps == Some(0) {
        bail!("--first-steps: at least 1");
    }
    if args.risk_map == Some(0) {
        bail!("--risk-map: at least 1 earlier plan");
    }
    if !(args.risk_cell > 0.0 && args.risk_cell.is_finite()) {
        bail!("--risk-cell: a positive size in metres, got {}", args.risk_cell);
    }
    if args.memory.contains(&0) {
        bail!("--memory: ages are steps back, each at least 1");
    }
    let weights: Vec<(String, f32)> = args
        .weights
        .iter()
        .map(|w| {
            let (name, v) = w
                .split_once('=')
                .with_context(|| format!("--weight '{w}' is not NAME=VALUE (e.g. collision=2)"))?;
            let v: f32 = v.parse().with_context(|| format!("--weight '{w}': not a number"))?;
            hint_engine::reward::Reward::default()
                .set_weight(name, v)
                .map_err(|e| anyhow::anyhow!("--weight '{w}': {e}"))?;
            Ok((name.to_string(), v))
        })
        .collect::<anyhow::Result<_>>()?;
    let mut mppi_overrides = Vec::new();
    for m in &args.mppi {
        let (name, v) = m
            .split_once('=')
            .with_context(|| format!("--mppi '{m}' is not NAME=VALUE (e.g. iterations=2)"))?;
        let v: f32 = v.parse().with_context(|| format!("--mppi '{m}': not a number"))?;
        let mut probe = planner::MppiConfig::default();
        probe.set(name, v).map_err(|e| anyhow::anyhow!("--mppi '{m}': {e}"))?;
        probe.check().map_err(|e| anyhow::anyhow!("--mppi '{m}': {e}"))?;
        mppi_overrides.push((name.to_string(), v));
    }
    // A robot's planner as the server plans for it: its profile's MPPI defaults (the served
    // samples), then --samples and --mppi.
    let settings_of =
        |kind: PlannerKind, robot: &hint_engine::models::RobotModel| -> PlannerSettings {
            let mut s = PlannerSettings::of(kind, args.samples);
            if let PlannerSettings::Mppi(c) | PlannerSettings::Hierarchy(c) = &mut s {
                let served = robot.mppi();
                *c = planner::MppiConfig {
                    samples: if args.samples > 0 { args.samples } else { served.samples },
                    ..served
                };
                for (name, v) in &mppi_overrides {
                    c.set(name, *v).expect("checked above");
                }
            }
            s
        };
    let dir = args.models.clone().unwrap_or_else(default_repository);
    let models =
        PlanModels::load(&dir).with_context(|| format!("loading models from {}", dir.display()))?;
    for (robot, _) in &cells {
        models.robot(robot.name()).map_err(anyhow::Error::msg)?;
    }
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    }
    // The CPU evaluator of a perception model at --precision, judging the --ensemble's views.
    let cpu_of = |p: Arc<PackedPerception>| -> anyhow::Result<Arc<dyn Evaluator>> {
        Ok(Arc::new(
            CpuEvaluator::with_precision(p, args.precision)
                .map_err(anyhow::Error::msg)?
                .with_views(args.ensemble.views(models.tuned_views())),
        ))
    };
    let cpu = match &args.second_opinion {
        None => cpu_of(models.perception.clone())?,
        Some(d) => {
            let second = second_opinion_for(d, &models)?;
            Arc::new(
                ModelEnsemble::new(vec![cpu_of(models.perception.clone())?, cpu_of(second)?])
                    .map_err(|e| anyhow::anyhow!("--second-opinion {}: {e}", d.display()))?,
            )
        }
    };
    let cpu: Arc<dyn Evaluator> = if args.collision_power != 1.0 || args.far_collision != 0.0 {
        Arc::new(
            reshape_evaluator(cpu, args.collision_power, args.far_collision)
                .map_err(anyhow::Error::msg)?,
        )
    } else {
        cpu
    };
    let cpu: Arc<dyn Evaluator> = if args.margin_deg != 0.0 {
        Arc::new(margin_evaluator(cpu, args.margin_deg).map_err(anyhow::Error::msg)?)
    } else {
        cpu
    };
    // The perception model that judges the paths of robots planned in blocks.
    let long_cpu: Option<Arc<dyn Evaluator>> = match horizon_blocks {
        Some(1) => None,
        Some(b) => Some(cpu_of(Arc::new(long_perception_for(&args, &models, b)?))?),
        None => models.long_perception.as_ref().map(|(_, p)| cpu_of(p.clone())).transpose()?,
    };
    let worlds: Vec<u64> =
        (args.first_world..args.first_world + args.worlds).map(|i| args.split.seed(i)).collect();
    let per_cell = worlds.len() * args.starts * args.trials;
    let total = per_cell * cells.len() * planners.len() * modes.len();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:40} [{bar:30}] {pos}/{len} episodes, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    eprintln!(
        "navigate: {} cell(s) x {} planner(s) x {} mode(s), {per_cell} episodes each, {} worlds \
         {}..={} ({} split), models {}",
        cells.len(),
        planners.len(),
        modes.len(),
        args.split,
        worlds[0],
        worlds[worlds.len() - 1],
        args.split,
        dir.display()
    );
    let mut results = Vec::new();
    for &(robot, env) in &cells {
        let rm = models.robot(robot.name()).map_err(anyhow::Error::msg)?;
        let block_robot = match (horizon_blocks, &long_cpu) {
            (_, None) | (Some(1), _) => None,
            (Some(b), Some(_)) => Some(
                BlockRobot::new(rm.dynamics.clone(), b, &rm.manifest.state_names, robot.spec().dt)
                    .map_err(|e| anyhow::anyhow!("--horizon-blocks: {robot}: {e}"))?,
            ),
            (None, Some(_)) => rm.blocks.clone(),
        };
        let block_robot = match (block_robot, args.continued) {
            (Some(b), Some(share)) => {
                Some(b.continuing(share).map_err(|e| anyhow::anyhow!("--continued: {e}"))?)
            }
            (b, _) => b,
        };
        let block_robot = match (block_robot, args.first_steps) {
            (Some(b), Some(n)) => {
                Some(b.ranked_on(n).map_err(|e| anyhow::anyhow!("--first-steps: {e}"))?)
            }
            (b, _) => b,
        };
        // The long model over the first steps alone, for a plan that ranks its samples on them
        // and continues a share past them (a profile's first_steps, or --first-steps).
        let first_cpu = match (&long_cpu, &block_robot) {
            (Some(long), Some(b)) => {
                blocks::ranking_perception(long.perception(), std::slice::from_ref(b))
                    .map(|f| cpu_of(Arc::new(f)))
                    .transpose()?
            }
            _ => None,
        };
        let scenarios: Vec<(u64, usize, Scenario)> = worlds
            .iter()
            .flat_map(|&w| {
                Scenario::fixed(env, w, robot, args.starts)
                    .into_iter()
                    .enumerate()
                    .map(move |(i, s)| (w, i, s))
            })
            .collect();
        for &planner in &planners {
            for &mode in &modes {
                bar.set_message(format!("{robot} {env} {} {}", planner.name(), mode.name()));
                // As served, the hierarchy plans one horizon (RobotModel::in_blocks).
                let block_robot = match horizon_blocks {
                    None if !rm.in_blocks(planner) => None,
                    _ => block_robot.clone(),
                };
                let mut episodes = Vec::with_capacity(per_cell);
                for (si, (w, start, s)) in scenarios.iter().enumerate() {
                    let oracle = (mode != OracleMode::Learned).then(|| {
                        let half_fov =
                            args.seen_fov.unwrap_or(robot.spec().camera.hfov_deg).to_radians()
                                * 0.5;
                        let sight = Sight { half_fov, frames: args.seen_frames };
                        Arc::new(
                            OracleEvaluator::new(cpu.clone(), s.world.clone(), robot, mode)
                                .with_sight(sight),
                        )
                    });
                    let memory = (oracle.is_none() && !args.memory.is_empty()).then(|| {
                        let half_fov = robot.spec().camera.hfov_deg.to_radians() * 0.5;
                        let combine = if args.memory_seen {
                            Combine::Seen(half_fov)
                        } else if args.memory_unseen {
                            Combine::Unseen(half_fov)
                        } else {
                            Combine::Max
                        };
                        Arc::new(memory_evaluator(cpu.clone(), args.memory.clone(), combine))
                    });
                    let risk = args.risk_map.filter(|_| oracle.is_none()).map(|frames| {
                        let half_fov = robot.spec().camera.hfov_deg.to_radians() * 0.5;
                        Arc::new(risk_map_evaluator(
                            cpu.clone(),
                            frames,
                            half_fov,
                            args.risk_cell,
                            args.risk_value,
                        ))
                    });
                    let evaluator: Arc<dyn Evaluator> = match (&oracle, &memory) {
                        (Some(o), _) => o.clone(),
                        (None, Some(m)) => m.clone(),
                        (None, None) if risk.is_some() => risk.clone().expect("checked"),
                        (None, None) if args.stride > 1 => Arc::new(
                            StrideEvaluator::new(cpu.clone(), args.stride, robot)
                                .map_err(anyhow::Error::msg)?,
                        ),
                        (None, None) => match (&long_cpu, &block_robot) {
                            (Some(long), Some(b)) => Arc::new(
                                BlockEvaluator::new(
                                    cpu.clone(),
                                    long.clone(),
                                    first_cpu.clone(),
                                    vec![b.clone()],
                                )
                                .map_err(|e| anyhow::anyhow!("--horizon-blocks: {e}"))?,
                            ),
                            _ => cpu.clone(),
                        },
                    };
                    let dynamics = match (&oracle, &memory, &block_robot) {
                        (None, None, Some(b)) => b.planned.clone(),
                        _ => rm.dynamics.clone(),
                    };
                    let mut source = Source {
                        local: LocalPlanner {
                            evaluator,
                            dynamics,
                            planner: planner::build(&settings_of(planner, rm)),
                            reward: rm.reward_kind(),
                            weights: crate::local::profile_weights(&rm.profile.reward)
                                .into_iter()
                                .chain(weights.iter().cloned())
                                .collect(),
                            views: args.ensemble.views_for(rm.views()),
                            warm_start: !args.no_warm_start,
                        },
                        oracle,
                        memory,
                        risk,
                        no_arrival: args.no_arrival,
                    };
                    for t in 0..args.trials {
                        let seed = w.wrapping_mul(1000).wrapping_add((*start * 10 + t) as u64);
                        let e = run_episode(s, &mut source, seed).map_err(anyhow::Error::msg)?;
                        episodes.push((si, t, e));
                        bar.inc(1);
                    }
                }
                let horizon = match (mode, &block_robot) {
                    (OracleMode::Learned, Some(b)) => b.planned.horizon,
                    _ => rm.dynamics.horizon,
                };
                let mut cell =
                    summarize((robot, env, planner, mode), horizon, &scenarios, &episodes);
                if let Some(out) = &args.out {
                    let stem = format!(
                        "{}-{}-{}-{}",
                        robot.name(),
                        env.name(),
                        planner.name(),
                        mode.name()
                    );
                    let k = median_episode(episodes.iter().map(|e| &e.2));
                    let png = out.join(format!("{stem}-median.png"));
                    draw_episode(&scenarios[episodes[k].0].2, &episodes[k].2).save_png(&png)?;
                    cell.median_png = Some(png);
                    if args.failures {
                        let failed = cell.runs.iter().zip(&episodes).filter(|(r, _)| !r.success);
                        for (run, (si, _, e)) in failed {
                            let (w, st, t) = (run.world, run.start, run.trial);
                            let png = out.join(format!("{stem}-fail-w{w}-s{st}-t{t}.png"));
                            draw_episode(&scenarios[*si].2, e).save_png(&png)?;
                        }
                    }
                }
                bar.suspend(|| eprintln!("{}", line(&cell)));
                results.push(cell);
            }
        }
    }
    bar.finish_and_clear();
    let out = serde_json::json!({
        "split": args.split,
        "worlds": worlds,
        "starts_per_world": args.starts,
        "trials": args.trials,
        "samples": args.samples,
        "warm_start": !args.no_warm_start,
        "mppi": mppi_overrides.iter().cloned().collect::<std::collections::BTreeMap<_, _>>(),
        "arrival": !args.no_arrival,
        "weights": weights.iter().map(|(n, v)| (n.clone(), *v)).collect::<std::collections::BTreeMap<_, _>>(),
        "models": dir,
        "backend": cpu.backend(),
        "ensemble": args.ensemble.name(),
        // The views that judged each robot (the backend's, less those the ensemble does not
        // give it).
        "views": cells
            .iter()
            .map(|(robot, _)| {
                let judged = models
                    .robot(robot.name())
                    .map_or(hint_engine::eval::views::Views::ONE, |r| args.ensemble.views_for(r.views()));
                let encoded = args.ensemble.views(models.tuned_views());
                (robot.name(), encoded.backend_judging(&cpu.backend(), judged))
            })
            .collect::<std::collections::BTreeMap<_, _>>(),
        "memory": args.memory,
        "memory_unseen": args.memory_unseen,
        "memory_seen": args.memory_seen,
        "risk_map": args.risk_map,
        "risk_cell": args.risk_map.map(|_| args.risk_cell),
        "risk_value": args.risk_map.map(|_| format!("{:?}", args.risk_value).to_lowercase()),
        "stride": args.stride,
        "seen_fov": args.seen_fov,
        "seen_frames": args.seen_frames,
        "horizon_blocks": horizon_blocks,
        "long_perception": args.long_perception,
        "continued": args.continued,
        "first_steps": args.first_steps,
        "second_opinion": args.second_opinion,
        "collision_power": args.collision_power,
        "far_collision": args.far_collision,
        "margin_deg": args.margin_deg,
        "cells": results,
    });
    if let Some(dir) = &args.out {
        let path = dir.join("navigate.json");
        std::fs::write(&path, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("writing {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("{}", header());
        for c in &results {
            println!("{}", line(c));
        }
    }
    Ok(())
}

fn header() -> String {
    format!(
        "{:<15} {:<10} {:<10} {:<17} {:>5} {:>14} {:>5} {:>5} {:>5} {:>7} {:>7}",
        "robot",
        "env",
        "planner",
        "oracle",
        "eps",
        "success (95%)",
        "coll",
        "tout",
        "spl",
        "p50 ms",
        "p99 ms"
    )
}

fn line(c: &CellResult) -> String {
    format!(
        "{:<15} {:<10} {:<10} {:<17} {:>5} {:>4.0}% ({:>2.0}-{:>3.0}) {:>5} {:>5} {:>5.2} {:>7.1} {:>7.1}",
        c.robot,
        c.env,
        c.planner,
        c.oracle.name(),
        c.episodes,
        100.0 * c.success_rate,
        100.0 * c.wilson95[0],
        100.0 * c.wilson95[1],
        c.collisions,
        c.timeouts,
        c.spl,
        c.plan_p50_ms,
        c.plan_p99_ms
    )
}

/// The second perception model of `--second-opinion` (its docs), over the repository's horizon.
pub(crate) fn second_opinion_for(
    d: &Path,
    models: &PlanModels,
) -> anyhow::Result<Arc<PackedPerception>> {
    let h = models.perception.horizon;
    if d.as_os_str() == "long" {
        let Some((_, p)) = &models.long_perception else {
            bail!("--second-opinion long: the repository has no perception-long/");
        };
        return Ok(Arc::new(blocks::long_perception(p, h)));
    }
    let p = read_packed(d).with_context(|| format!("--second-opinion {}", d.display()))?;
    check_camera(&p, models).with_context(|| format!("--second-opinion {}", d.display()))?;
    Ok(Arc::new(blocks::long_perception(&p, h)))
}

/// A perception model directory, packed for the evaluators.
fn read_packed(d: &Path) -> anyhow::Result<PackedPerception> {
    let f = hint_models::repo::read_perception(d)?;
    PackedPerception::pack(&d.display().to_string(), &f.config, &f.tensors)
        .map_err(anyhow::Error::msg)
}

/// Checks that a perception model takes the repository's images.
fn check_camera(p: &PackedPerception, models: &PlanModels) -> anyhow::Result<()> {
    if p.image_hw != models.perception.image_hw || p.in_channels != models.perception.in_channels {
        bail!(
            "it takes {:?} images with {} channels, the repository's model {:?} with {}",
            p.image_hw,
            p.in_channels,
            models.perception.image_hw,
            models.perception.in_channels
        );
    }
    Ok(())
}

/// The perception model that judges the paths of `blocks` horizons under `--horizon-blocks`
/// (its docs): `--long-perception DIR` (checked against the repository's camera), `unrolled`,
/// or by default the repository's `perception-long/` when it spans them.
fn long_perception_for(
    args: &NavigateArgs,
    models: &PlanModels,
    blocks: usize,
) -> anyhow::Result<PackedPerception> {
    let h = models.perception.horizon * blocks;
    let unrolled = || blocks::long_perception(&models.perception, h);
    let Some(d) = &args.long_perception else {
        return Ok(match &models.long_perception {
            Some((_, p)) if p.horizon == h => (**p).clone(),
            _ => unrolled(),
        });
    };
    if d.as_os_str() == "unrolled" {
        return Ok(unrolled());
    }
    let p = read_packed(d).with_context(|| format!("--long-perception {}", d.display()))?;
    check_camera(&p, models).with_context(|| format!("--long-perception {}", d.display()))?;
    Ok(blocks::long_perception(&p, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_the_formula_and_spl_its_definition() {
        // 17/25: 0.484-0.828 (Wilson, z = 1.96).
        let [lo, hi] = wilson95(17, 25);
        assert!((lo - 0.4841).abs() < 1e-3 && (hi - 0.8279).abs() < 1e-3, "{lo} {hi}");
        let [lo, hi] = wilson95(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-3, "{hi}");
        assert_eq!(spl(false, 5.0, 5.0), 0.0);
        assert_eq!(spl(true, 5.0, 10.0), 0.5);
        assert_eq!(spl(true, 5.0, 4.0), 1.0);
    }
}
