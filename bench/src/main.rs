//! `hint-bench`: benchmarks of the planner, and the experiments of `hint-experiments` as
//! subcommands.
//!
//! The benchmarks (this crate): `plan` times whole plans (encode the image, roll out every sample
//! through the dynamics model and the perception head, score, update) on the shipped models with
//! the CPU evaluator, and runs the same plan in PyTorch and JAX with the same weights in the same
//! invocation (through `$HINT_PYTHON bench/torch_plan.py` and `jax_plan.py`, when that
//! interpreter has them) so they are compared side by side, or (`--profile`) where the time
//! goes; `throughput` and `load` measure a real server; `precision` compares the bf16
//! evaluator's plans with the float32 ones; `abuse` attacks a server; `shadow` reads a server's shadow evaluation. The experiments
//! (`hint_experiments`): `navigate`, `paper`, `tune`, `turning`, `rank`, `closed-loop`.

mod attack;
mod load;
mod plan;
mod precision;
mod profile;
mod shadow;
mod throughput;

use clap::{Parser, Subcommand};
use hint_experiments::{closed_loop, flywheel, navigate, paper, rank, tune, turning};

/// Benchmarks of the HInt planner.
#[derive(Parser)]
#[command(version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Time full plans (encode + rollout + update) on the shipped models, one view of each image
    /// (no ensemble); PyTorch side by side.
    Plan(plan::PlanArgs),
    /// Drive simulated robots in-process (no server) from fixed start poses to goal regions.
    ClosedLoop(closed_loop::ClosedLoopArgs),
    /// The navigation benchmark: robots x environments x many dev or test worlds, success with
    /// its 95% interval, collisions, timeouts, SPL, time to goal, plan latency; --decompose adds
    /// the oracle rows (ground-truth perception, true dynamics, both).
    Navigate(navigate::NavigateArgs),
    /// Plans per second through a real server, batching off and on, side by side.
    Throughput(throughput::ThroughputArgs),
    /// The paper's experiments (dynamics variants, new platforms, data sources) through a real
    /// server and hint-robot clients; tables beside the paper's numbers, median-episode plots.
    Paper(paper::PaperArgs),
    /// A fleet of simulated robots sending plans at a fixed rate (open loop) to one server:
    /// achieved rate, latency percentiles, misses; --search finds the largest fleet under a p99.
    Load(load::LoadArgs),
    /// The bf16 evaluator's first actions against float32's on many observations (same seeds),
    /// as a distribution, with the float32 plan's own spread across seeds beside it.
    Precision(precision::PrecisionArgs),
    /// Hostile clients against a server (or one started here): half-open and silent
    /// connections, MAX_CONCURRENT_STREAMS, an overflowing grpc-timeout, oversized messages,
    /// extreme weights, long names, a flood of cancelled requests, heavy neighbours; a table of
    /// what held and the figure each measured.
    Abuse(attack::AbuseArgs),
    /// The dev-world tuner: candidate serving profiles for one robot against a baseline on
    /// paired dev episodes (screen on one half, confirm the best on the others, adopt by a rule
    /// given before the run); writes the profile, the evidence (JSON) and a plot.
    Tune(tune::TuneArgs),
    /// A server's shadow evaluation: its candidate's and its served models' collision
    /// predictions against what the fleet then experienced (AUC, Brier, calibration), and the
    /// promotion rule's verdict (`--promote-if-better` acts on it).
    Shadow(shadow::ShadowArgs),
    /// The fleet teaches the server, end to end: drive with capture and reports, train a
    /// candidate from the captures, shadow it on further drives, promote it by a rule fixed
    /// beforehand, and compare dev-world success before and after (paired).
    Flywheel(flywheel::FlywheelArgs),
    /// Measure how tightly each robot turns each way and (--write) cache it in its serving
    /// profile, for the reward's cost-to-go.
    Turning(turning::TurningArgs),
    /// How well the perception model ranks the sampled paths of one image against the
    /// simulator's ground truth (within-image AUC, the collision rate of its safest tenth):
    /// the question the planner asks, which the pooled held-out AUC does not.
    Rank(rank::RankArgs),
}

pub(crate) use hint_sim::report::percentile;

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Plan(args) => plan::run(args),
        Command::ClosedLoop(args) => closed_loop::run(args),
        Command::Navigate(args) => navigate::run(args),
        Command::Throughput(args) => throughput::run(args),
        Command::Paper(args) => paper::run(args),
        Command::Load(args) => load::run(args),
        Command::Precision(args) => precision::run(args),
        Command::Rank(args) => rank::run(args),
        Command::Abuse(args) => attack::run(args),
        Command::Turning(args) => turning::run(args),
        Command::Tune(args) => tune::run(args),
        Command::Shadow(args) => shadow::run(args),
        Command::Flywheel(args) => flywheel::run(args),
    }
}
