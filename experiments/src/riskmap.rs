//! An experiment for `hint-bench navigate --risk-map FRAMES`: a **risk map** of what earlier
//! plans judged. The camera sees only ahead, so a manoeuvre that swings the robot round (the
//! right-only car's loop to go left, the lagged car's late turns) takes it through space the
//! current image does not show, where the model can only give the prior its data taught it.
//! Every plan of the last `FRAMES` steps judged thousands of paths from its own image, in the
//! setting the model was trained for (paths that start at the camera). [`RiskMapEvaluator`]
//! keeps those judgements: each predicted pose that lay in that plan's field of view is put in a
//! grid cell of the odometry frame, and the cell remembers the smallest collision probability
//! any path reaching it was given (the path least burdened by what came before it, so nearly
//! the risk of the cell itself). A pose the current camera does not look at, in a cell an
//! earlier plan saw, takes the newest such plan's value instead of the current prior (never
//! below the path's probability at the step before, as the labels are cumulative). No extra
//! network work: it costs a hash lookup per pose. Not served: a stateless server would need the
//! map in each request.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use hint_engine::eval::{EvalError, EvalOutput, EvalRequest, Evaluator};
use hint_sim::Pose;

use crate::memory::looked_at;
use hint_engine::eval::rescored::{CollisionTerm, Rescored};

/// A grid cell of the odometry frame.
type Cell = (i32, i32);

/// What a cell remembers of a plan's judgements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum CellValue {
    /// The smallest cumulative probability any path reaching the cell was given; a pose there
    /// takes it (never below its path's probability at the step before).
    Min,
    /// The mean hazard of the paths' steps into the cell (the probability of colliding on that
    /// step given none before, from the cumulative probabilities); a pose there compounds it
    /// onto its path's probability at the step before.
    Hazard,
}

#[derive(Default)]
struct MapState {
    /// The odometry pose now.
    now: Pose,
    /// What this step's plan has judged so far (cell -> smallest probability, or summed
    /// hazard and count).
    pending: HashMap<Cell, (f32, f32)>,
    /// The maps of earlier plans (cell -> value), newest first.
    plans: VecDeque<HashMap<Cell, f32>>,
}

/// The risk map of earlier plans (module docs): the collision term of [`RiskMapEvaluator`].
pub struct RiskMap {
    frames: usize,
    half_fov: f32,
    cell: f32,
    value: CellValue,
    state: Mutex<MapState>,
}

/// The probability of colliding on a step given none before, from the cumulative
/// probabilities before it and at it.
fn hazard(before: f32, at: f32) -> f32 {
    ((at - before).max(0.0) / (1.0 - before).max(1e-6)).min(1.0)
}

/// Wraps an evaluator with a risk map of earlier plans (module docs).
pub type RiskMapEvaluator = Rescored<RiskMap>;

/// `inner` keeping the judgements of the last `frames` plans (each > 0) in cells of `cell`
/// metres, for a camera of half field of view `half_fov` (radians).
pub fn risk_map_evaluator(
    inner: Arc<dyn Evaluator>,
    frames: usize,
    half_fov: f32,
    cell: f32,
    value: CellValue,
) -> RiskMapEvaluator {
    let state = Mutex::new(MapState::default());
    Rescored::new(inner, RiskMap { frames, half_fov, cell, value, state })
}

impl RiskMap {
    /// Starts a planning step at odometry pose `now`; `first` starts a new episode (the map is
    /// emptied). The step before's judgements join the map.
    pub fn begin_step(&self, now: Pose, first: bool) {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        if first {
            s.plans.clear();
            s.pending.clear();
        } else {
            let done = std::mem::take(&mut s.pending);
            if !done.is_empty() {
                let value = self.value;
                let done = done
                    .into_iter()
                    .map(|(k, (v, n))| (k, if value == CellValue::Min { v } else { v / n }))
                    .collect();
                s.plans.push_front(done);
                s.plans.truncate(self.frames);
            }
        }
        s.now = now;
    }

    fn cell_of(&self, now: Pose, p: &[f32]) -> Cell {
        let w = now.compose(Pose::new(p[0], p[1], p[2]));
        ((w.x / self.cell).floor() as i32, (w.y / self.cell).floor() as i32)
    }
}

impl CollisionTerm for RiskMap {
    fn values(
        &self,
        _inner: &dyn Evaluator,
        _r: &EvalRequest<'_>,
        o: &EvalOutput,
        h: usize,
    ) -> Result<Option<Vec<f32>>, EvalError> {
        let mut c = o.collision.clone();
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let now = s.now;
        for (dp, c) in o.pose_changes.chunks(3 * h).zip(c.chunks_mut(h)) {
            let mut before = 0.0f32;
            for (p, ch) in dp.chunks(3).zip(c.iter_mut()) {
                let key = self.cell_of(now, p);
                if looked_at(p[0], p[1], self.half_fov) {
                    match self.value {
                        CellValue::Min => {
                            let e = s.pending.entry(key).or_insert((f32::INFINITY, 1.0));
                            e.0 = e.0.min(*ch);
                        }
                        CellValue::Hazard => {
                            let hz = hazard(before, *ch);
                            let e = s.pending.entry(key).or_insert((0.0, 0.0));
                            *e = (e.0 + hz, e.1 + 1.0);
                        }
                    }
                } else if let Some(&m) = s.plans.iter().find_map(|m| m.get(&key)) {
                    *ch = match self.value {
                        CellValue::Min => m.max(before),
                        CellValue::Hazard => 1.0 - (1.0 - before) * (1.0 - m),
                    };
                }
                before = *ch;
            }
        }
        Ok(Some(c))
    }

    fn are_probabilities(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::{self, Room, Shipped};
    use hint_engine::eval::views::Views;
    use hint_engine::reward::{Reward, RewardKind};

    #[test]
    fn earlier_plans_judge_the_cells_the_camera_no_longer_sees() {
        let shipped = Shipped::load();
        let inner = shipped.cpu.clone();
        let room = Room::new(1_000_003);
        let then = room.free_pose(9);
        let d = shipped.car();
        let actions = testkit::actions(d, 256, |i| ((i / 5) % 9) as f32 * 0.5 - 2.0);
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let half = 45f32.to_radians();
        let map = risk_map_evaluator(inner.clone(), 4, half, 0.2, CellValue::Min);
        let run = |e: &dyn Evaluator, emb: &[f32]| {
            testkit::evaluate(e, testkit::request(emb, d, &actions, &reward, Views::ALL))
        };
        let emb_then = testkit::encode(&*inner, &room.image(then));
        map.term().begin_step(then, true);
        // The first plan has no map: the inner answer exactly.
        let first = run(&map, &emb_then);
        let plain_first = run(&*inner, &emb_then);
        assert_eq!(first.collision, plain_first.collision);
        assert_eq!(first.reward, plain_first.reward);
        // Turned 90 degrees right on the spot: much of what was ahead is now to the left.
        let now = then.compose(Pose::new(0.0, 0.0, std::f32::consts::FRAC_PI_2));
        let emb = testkit::encode(&*inner, &room.image(now));
        map.term().begin_step(now, false);
        let with = run(&map, &emb);
        let plain = run(&*inner, &emb);
        assert_eq!(with.pose_changes, plain.pose_changes);
        // The cells the first plan saw, with their smallest probability.
        let mut seen: HashMap<Cell, f32> = HashMap::new();
        for (p, c) in first.pose_changes.chunks(3).zip(&first.collision) {
            if looked_at(p[0], p[1], half) {
                let e = seen.entry(map.term().cell_of(then, p)).or_insert(f32::INFINITY);
                *e = e.min(*c);
            }
        }
        let h = d.horizon;
        let mut replaced = 0;
        for (k, (dp, c)) in
            plain.pose_changes.chunks(3 * h).zip(plain.collision.chunks(h)).enumerate()
        {
            let mut before = 0.0f32;
            for (i, (p, &pc)) in dp.chunks(3).zip(c).enumerate() {
                let got = with.collision[k * h + i];
                let want = match seen.get(&map.term().cell_of(now, p)) {
                    Some(&m) if !looked_at(p[0], p[1], half) => {
                        replaced += 1;
                        m.max(before)
                    }
                    _ => pc,
                };
                assert!((got - want).abs() < 1e-6, "sample {k} step {i}: {got} vs {want}");
                before = got;
            }
        }
        assert!(replaced > 0, "some poses fall in cells the first plan saw");
        assert_ne!(with.reward, plain.reward, "the reward follows the probabilities");
        // A new episode forgets.
        map.term().begin_step(now, true);
        assert_eq!(run(&map, &emb).collision, plain.collision);
    }
}
