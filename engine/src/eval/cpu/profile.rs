//! Where the CPU evaluator's time goes, part by part (`hint-bench plan --profile`). Off unless
//! [`enable`]d: then each block of [`super::rollout`] times its stages into its thread's
//! [`Laps`] and adds them to process-wide totals once per block, so the counters cost one
//! relaxed load per block when off and a few clock reads per stage and step when on (about 1 %
//! of a K = 4,096 plan, measured by the benchmark beside the plain run).
//!
//! Times are thread time summed over the threads that ran the blocks, in nanoseconds: on two
//! cores a 20 ms plan holds about 40 ms of them. The benchmark reports each part's share of the
//! sum and scales it to the plan's wall time.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

/// A stage of the rollout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// The dynamics MLP (actions -> pose changes).
    Dynamics,
    /// The pose-change embedding of every step.
    PoseEmbed,
    /// Spatial attention's logits over the cells.
    AttentionLogits,
    /// Spatial attention's softmax.
    Softmax,
    /// Spatial attention's weighted features.
    AttentionFeatures,
    /// The LSTM gates' matrix product.
    Gates,
    /// The LSTM cell's element-wise update.
    Cell,
    /// The output MLP (hidden layer and logit).
    Output,
    /// A further view's path transform and the per-step maximum over views.
    Views,
    /// The task reward of every sample.
    Reward,
}

impl Part {
    /// Every part, in rollout order.
    pub const ALL: [Part; 10] = [
        Part::Dynamics,
        Part::PoseEmbed,
        Part::AttentionLogits,
        Part::Softmax,
        Part::AttentionFeatures,
        Part::Gates,
        Part::Cell,
        Part::Output,
        Part::Views,
        Part::Reward,
    ];

    /// Name in the benchmark's table and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Part::Dynamics => "dynamics MLP",
            Part::PoseEmbed => "pose embedding",
            Part::AttentionLogits => "attention logits",
            Part::Softmax => "attention softmax",
            Part::AttentionFeatures => "attention features",
            Part::Gates => "LSTM gates",
            Part::Cell => "LSTM cell",
            Part::Output => "output layer",
            Part::Views => "view transforms",
            Part::Reward => "reward",
        }
    }
}

static ON: AtomicBool = AtomicBool::new(false);
static TOTALS: [AtomicU64; Part::ALL.len()] = [const { AtomicU64::new(0) }; Part::ALL.len()];

/// Turns the counters on or off for the whole process.
pub fn enable(on: bool) {
    ON.store(on, Ordering::Relaxed);
}

/// Whether the counters are on.
pub fn enabled() -> bool {
    ON.load(Ordering::Relaxed)
}

/// Zeroes the totals.
pub fn reset() {
    TOTALS.iter().for_each(|t| t.store(0, Ordering::Relaxed));
}

/// Thread nanoseconds per part since the last [`reset`], in [`Part::ALL`]'s order.
pub fn totals() -> Vec<(Part, u64)> {
    Part::ALL.iter().zip(&TOTALS).map(|(&p, t)| (p, t.load(Ordering::Relaxed))).collect()
}

/// One thread's stage clock within a block: [`Laps::lap`] charges the time since the previous
/// lap to a part.
#[derive(Default)]
pub struct Laps {
    last: Option<Instant>,
    ns: [u64; Part::ALL.len()],
}

impl Laps {
    /// Starts timing a block (nothing when the counters are off).
    #[inline(always)]
    pub fn start(&mut self) {
        self.last = enabled().then(Instant::now);
    }

    /// Charges the time since the previous lap to `part`.
    #[inline(always)]
    pub fn lap(&mut self, part: Part) {
        if let Some(t) = self.last {
            let now = Instant::now();
            self.ns[part as usize] += now.duration_since(t).as_nanos() as u64;
            self.last = Some(now);
        }
    }

    /// Adds the block's laps to the totals and stops timing.
    #[inline(always)]
    pub fn finish(&mut self) {
        if self.last.take().is_some() {
            for (total, ns) in TOTALS.iter().zip(&mut self.ns) {
                total.fetch_add(std::mem::take(ns), Ordering::Relaxed);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laps_reach_the_totals_only_when_enabled() {
        let mut laps = Laps::default();
        laps.start();
        laps.lap(Part::Gates);
        laps.finish();
        assert!(laps.ns.iter().all(|&n| n == 0), "off: nothing is counted");
        enable(true);
        laps.start();
        std::thread::sleep(std::time::Duration::from_millis(2));
        laps.lap(Part::Reward);
        laps.finish();
        enable(false);
        let reward = totals().into_iter().find(|(p, _)| *p == Part::Reward).unwrap().1;
        assert!(reward >= 2_000_000, "the sleep is charged to the reward: {reward} ns");
    }
}
