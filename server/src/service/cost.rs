//! What a request costs, in the units the evaluator spends: sampled sequences over the whole plan
//! (MPPI iterations, CEM rounds, the hierarchy's stages) x steps judged (a robot planned in
//! blocks judges several horizons) x views that judge them, plus the image encodes, in
//! **reference plans** ([`REFERENCE_SAMPLE_STEPS`]: one 4,096-sample, 10-step plan judged by one
//! view); the two lanes requests wait in, and their measured time per unit of cost, which
//! admission ([`super::admission`]) and the batchers ([`super::batcher`]) both read.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

use hint_engine::planner::PlannerSettings;

use super::convert::ValidRequest;

/// Sample-steps of a reference plan: 4,096 sequences judged over 10 steps by one view.
pub const REFERENCE_SAMPLE_STEPS: f64 = 4096.0 * 10.0;

/// Cost of encoding one view of an image, in reference plans (about 0.5 ms against a 10 ms
/// reference plan on the 2-core machine).
pub const ENCODE_COST: f64 = 0.05;

/// The requests' two lanes (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lane {
    /// Ordinary plans, at normal priority.
    Interactive,
    /// Requests costing more than `--bulk-cost`, at the lowest priority.
    Bulk,
}

impl Lane {
    /// Name in logs and metrics.
    pub fn name(self) -> &'static str {
        match self {
            Lane::Interactive => "interactive",
            Lane::Bulk => "bulk",
        }
    }
}

/// A lane's statistics, read by admission and written by its batcher.
#[derive(Default)]
pub struct LaneStats {
    /// Running mean of the compute time per reference plan of cost, nanoseconds (0 before the
    /// first batch).
    pub ns_per_unit: AtomicU64,
    /// Requests admitted and not yet taken into a batch.
    pub waiting: AtomicUsize,
    /// Their cost, in millionths of a reference plan.
    pub waiting_cost_micro: AtomicU64,
    /// Requests admitted since the server started.
    pub admitted: AtomicU64,
    /// Running mean of a batch's compute time, nanoseconds.
    pub batch_ns: AtomicU64,
    /// Requests planned since the server started.
    pub planned: AtomicU64,
    /// Requests dropped unplanned because their caller had gone.
    pub cancelled: AtomicU64,
    /// Time spent planning batches since the server started, nanoseconds: its rate is the share
    /// of the time the lane computes (1: no headroom left).
    pub busy_ns: AtomicU64,
}

impl LaneStats {
    /// The measured compute time of `cost` reference plans (zero before the first batch).
    pub fn estimate(&self, cost: f64) -> Duration {
        Duration::from_nanos((self.ns_per_unit.load(Ordering::Relaxed) as f64 * cost) as u64)
    }

    /// Folds a batch of `cost` that took `took` into the running mean and the busy time.
    pub fn record(&self, cost: f64, took: Duration) {
        self.busy_ns.fetch_add(took.as_nanos() as u64, Ordering::Relaxed);
        if cost <= 0.0 {
            return;
        }
        let mean = |slot: &AtomicU64, ns: u64| {
            let old = slot.load(Ordering::Relaxed);
            slot.store(if old == 0 { ns } else { (old * 7 + ns) / 8 }, Ordering::Relaxed);
        };
        mean(&self.ns_per_unit, (took.as_nanos() as f64 / cost) as u64);
        mean(&self.batch_ns, took.as_nanos() as u64);
    }

    /// Cost waiting now, reference plans.
    pub fn waiting_cost(&self) -> f64 {
        self.waiting_cost_micro.load(Ordering::Relaxed) as f64 * 1e-6
    }
}

/// A request's cost in reference plans (module docs) under its planner `settings`.
pub fn cost(r: &ValidRequest, settings: &PlannerSettings) -> f64 {
    let views = r.views().and(r.served.views).count() as f64;
    let encoded = r.served.views.count() as f64;
    let horizon = r.robot.planned(r.in_blocks).horizon as f64;
    let sample_steps = settings.samples_per_plan() as f64 * horizon * views;
    sample_steps / REFERENCE_SAMPLE_STEPS + ENCODE_COST * encoded
}

/// The samples per round of `settings` (MPPI's samples; CEM's later rounds).
pub fn samples_of(settings: &PlannerSettings) -> usize {
    match settings {
        PlannerSettings::Mppi(c) | PlannerSettings::Hierarchy(c) => c.samples,
        PlannerSettings::Cem(c) => c.samples,
    }
}

/// `settings` with its samples scaled by `factor` (rounded down to a multiple of 64, at least
/// `floor`, never more than they were): the anytime plan of an overloaded server.
pub fn scaled(settings: &PlannerSettings, factor: f64, floor: usize) -> PlannerSettings {
    let scale = |n: usize| -> usize {
        let want = ((n as f64 * factor) as usize / 64) * 64;
        want.max(floor).min(n)
    };
    match settings {
        PlannerSettings::Mppi(c) => PlannerSettings::Mppi(hint_engine::planner::MppiConfig {
            samples: scale(c.samples),
            ..c.clone()
        }),
        PlannerSettings::Hierarchy(c) => {
            PlannerSettings::Hierarchy(hint_engine::planner::MppiConfig {
                samples: scale(c.samples),
                ..c.clone()
            })
        }
        PlannerSettings::Cem(c) => {
            let samples = scale(c.samples);
            PlannerSettings::Cem(hint_engine::planner::CemConfig {
                first_samples: scale(c.first_samples).max(samples),
                samples,
                elites: c.elites.min(samples / 2).max(2),
                ..c.clone()
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaled_samples_keep_the_floor_and_never_grow() {
        let s = PlannerSettings::of(hint_engine::planner::PlannerKind::HintMppi, 4096);
        assert_eq!(samples_of(&scaled(&s, 0.5, 256)), 2048);
        assert_eq!(samples_of(&scaled(&s, 0.01, 256)), 256, "the floor");
        assert_eq!(samples_of(&scaled(&s, 3.0, 256)), 4096, "never more than asked");
        let small = PlannerSettings::of(hint_engine::planner::PlannerKind::HintMppi, 128);
        assert_eq!(samples_of(&scaled(&small, 0.5, 256)), 128, "below the floor already: kept");
        let cem = PlannerSettings::of(hint_engine::planner::PlannerKind::HintCem, 4096);
        let PlannerSettings::Cem(c) = scaled(&cem, 0.25, 256) else { panic!("a CEM plan") };
        assert_eq!((c.first_samples, c.samples), (2048, 1024));
        assert!(c.elites <= c.samples / 2);
    }

    #[test]
    fn lane_estimates_are_per_unit_of_cost() {
        let l = LaneStats::default();
        assert_eq!(l.estimate(10.0), Duration::ZERO, "nothing measured yet");
        l.record(4.0, Duration::from_millis(40));
        assert_eq!(l.estimate(1.0), Duration::from_millis(10));
        assert_eq!(l.estimate(0.25), Duration::from_micros(2500));
    }
}
