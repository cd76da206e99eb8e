//! An experiment for `hint-bench navigate --cost-to-go W`: **a cost-to-go that knows which way
//! the robot can turn**. The served reward judges a path by its own ten steps (collisions, the
//! heading error to the goal, progress), so for a car that can only turn right a goal on its
//! left looks no further away after a right turn than after driving on, though the one leads
//! into the 270-degree loop it needs and the other past the goal towards a wall (the failure
//! pictures of the right-only car, docs/RESULTS.md). [`CostToGoEvaluator`] adds to each
//! sample's reward `-W` times the length of the shortest forward path, free of obstacles, from
//! the path's last pose to the goal region for a car of the robot's turning radius that turns
//! only the ways the robot can: a turn at the tightest radius, then straight (the two
//! Dubins-like words a goal region admits). The turning radius and the directions come from the
//! robot's own dynamics model, read off the sampled paths of the request (their tightest right
//! and left curvature), so nothing is told to it per robot. A sample that reaches the goal
//! region within the horizon gets 0. Not served.

use std::f32::consts::{PI, TAU};
use std::sync::Arc;

use hint_engine::eval::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception,
};

/// Curvatures below this (1/m) are no turn (a 20 m radius).
const STRAIGHT: f32 = 0.05;

/// A turning direction is usable when its tightest curvature is at least this share of the
/// other direction's (the right-only car's learned dynamics drifts a little left).
const USABLE: f32 = 0.25;

/// Wraps an evaluator, adding the cost-to-go term (module docs).
pub struct CostToGoEvaluator {
    inner: Arc<dyn Evaluator>,
    weight: f32,
}

impl CostToGoEvaluator {
    /// `inner` with `weight` x the cost-to-go (metres) taken from every reward.
    ///
    /// # Errors
    /// A weight that is not positive.
    pub fn new(inner: Arc<dyn Evaluator>, weight: f32) -> Result<Self, String> {
        if weight.is_nan() || weight <= 0.0 {
            return Err(format!("--cost-to-go {weight}: must be positive"));
        }
        Ok(Self { inner, weight })
    }
}

/// The robot's tightest curvatures `(right, left)` (1/m) over the sampled paths `dp`
/// (`[K][H][3]`, x left, y forward, yaw right): the 98th percentile of each direction's
/// per-step curvature, 0 where it does not turn that way.
pub fn curvatures(dp: &[f32], h: usize) -> (f32, f32) {
    let (mut right, mut left) = (Vec::new(), Vec::new());
    for path in dp.chunks_exact(h * 3) {
        let mut prev = [0.0f32; 3];
        for step in path.chunks_exact(3) {
            let ds = ((step[0] - prev[0]).powi(2) + (step[1] - prev[1]).powi(2)).sqrt();
            if ds > 0.01 {
                let k = (step[2] - prev[2]) / ds;
                if k > 0.0 { right.push(k) } else { left.push(-k) }
            }
            prev = [step[0], step[1], step[2]];
        }
    }
    let p98 = |mut v: Vec<f32>| {
        if v.is_empty() {
            return 0.0;
        }
        let i = ((v.len() - 1) as f32 * 0.98) as usize;
        *v.select_nth_unstable_by(i, f32::total_cmp).1
    };
    (p98(right), p98(left))
}

/// The length of the shortest forward path to within `radius` of a goal at `forward`, `left`
/// metres (in the frame of the pose it starts from) for a car turning right at curvature
/// `kappa` at most: a right turn until the goal is dead ahead, then straight. A goal inside the
/// turning circle costs a full circle more (the car must first get away from it).
pub fn right_turn_length(forward: f32, left: f32, kappa: f32, radius: f32) -> f32 {
    let direct = (forward * forward + left * left).sqrt();
    if kappa < STRAIGHT {
        // Straight only: reachable when ahead within the radius, else as a detour.
        let lateral = left.abs();
        return if forward > 0.0 && lateral <= radius {
            (forward - radius).max(0.0)
        } else {
            direct + TAU / STRAIGHT
        };
    }
    let r = 1.0 / kappa;
    // The centre of the right turn is r to the right: (forward 0, left -r).
    let (vx, vy) = (forward, left + r);
    let d = (vx * vx + vy * vy).sqrt();
    if d < r {
        return TAU * r + direct;
    }
    // Clockwise along the circle from the start point (angle pi/2 about the centre) to the
    // tangent point whose heading points at the goal.
    let alpha = vy.atan2(vx) + (r / d).acos();
    let swept = (PI / 2.0 - alpha).rem_euclid(TAU);
    (r * swept + (d * d - r * r).max(0.0).sqrt() - radius).max(0.0)
}

/// The cost-to-go of one path's last pose `(x, y, yaw)` to `goal` (both in the frame of now),
/// with the robot's curvatures `(right, left)`.
pub fn cost_to_go(end: [f32; 3], goal: [f32; 2], radius: f32, k: (f32, f32)) -> f32 {
    let (dx, dy) = (goal[0] - end[0], goal[1] - end[1]);
    let (s, c) = end[2].sin_cos();
    // The end pose's forward is (-sin yaw, cos yaw) and its left (cos yaw, sin yaw).
    let forward = -dx * s + dy * c;
    let left = dx * c + dy * s;
    let (kr, kl) = k;
    let right_ok = kr >= STRAIGHT && kr >= USABLE * kl;
    let left_ok = kl >= STRAIGHT && kl >= USABLE * kr;
    let mut best = right_turn_length(forward, left, if right_ok { kr } else { 0.0 }, radius);
    if left_ok {
        best = best.min(right_turn_length(forward, -left, kl, radius));
    }
    best
}

impl Evaluator for CostToGoEvaluator {
    fn backend(&self) -> String {
        self.inner.backend()
    }

    fn perception(&self) -> &PackedPerception {
        self.inner.perception()
    }

    fn embedding_len(&self) -> usize {
        self.inner.embedding_len()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        self.inner.encode(images)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        self.inner.evaluate(batch, out)?;
        for (r, o) in batch.iter().zip(out.iter_mut()) {
            let rw = r.reward;
            let k = o.reward.len();
            if k == 0 || rw.goal_radius <= 0.0 || rw.track != 0.0 {
                continue;
            }
            let h = o.pose_changes.len() / (3 * k);
            let kappa = curvatures(&o.pose_changes, h);
            let r2 = rw.goal_radius * rw.goal_radius;
            for (path, reward) in o.pose_changes.chunks_exact(h * 3).zip(o.reward.iter_mut()) {
                let arrived = path
                    .chunks_exact(3)
                    .any(|p| (rw.goal[0] - p[0]).powi(2) + (rw.goal[1] - p[1]).powi(2) <= r2);
                if !arrived {
                    let end = [path[h * 3 - 3], path[h * 3 - 2], path[h * 3 - 1]];
                    *reward -= self.weight * cost_to_go(end, rw.goal, rw.goal_radius, kappa);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_goal_ahead_costs_its_distance_and_one_behind_a_turn() {
        let k = (0.5, 0.5); // a 2 m radius either way
        assert!((cost_to_go([0.0; 3], [0.0, 10.0], 1.0, k) - 9.0).abs() < 1e-3);
        // Straight behind: half a turn (2 pi) and then about the distance back.
        let behind = cost_to_go([0.0; 3], [0.0, -10.0], 1.0, k);
        assert!(behind > 2.0 * PI + 8.0 && behind < 2.0 * PI + 11.0, "{behind}");
    }

    #[test]
    fn a_right_only_car_pays_the_loop_for_a_goal_on_its_left() {
        let both = (0.5, 0.5);
        let right_only = (0.5, 0.01);
        let goal_left = [6.0, 0.0]; // x is left
        let goal_right = [-6.0, 0.0];
        let l_both = cost_to_go([0.0; 3], goal_left, 1.0, both);
        let l_right = cost_to_go([0.0; 3], goal_left, 1.0, right_only);
        let r_right = cost_to_go([0.0; 3], goal_right, 1.0, right_only);
        assert!((l_both - r_right).abs() < 1e-3, "mirror images: {l_both} {r_right}");
        // The loop is three quarters of a circle of radius 2 instead of one quarter.
        assert!(l_right > l_both + 2.0 * PI, "{l_right} vs {l_both}");
    }

    #[test]
    fn the_end_pose_frame_is_the_rotated_one() {
        // Facing right (yaw +90 degrees, right positive), a goal to the right of now is ahead.
        let k = (0.5, 0.5);
        let ahead = cost_to_go([0.0, 0.0, PI / 2.0], [-10.0, 0.0], 1.0, k);
        assert!((ahead - 9.0).abs() < 1e-3, "{ahead}");
    }

    #[test]
    fn curvatures_come_from_the_paths() {
        // Two 3-step paths: one straight, one turning right 0.5 rad per 1 m step.
        let h = 3;
        let mut dp = vec![0.0f32; 2 * h * 3];
        let (mut x, mut y, mut yaw) = (0.0f32, 0.0f32, 0.0f32);
        for t in 0..h {
            dp[t * 3 + 1] = (t + 1) as f32;
            yaw += 0.5;
            x -= yaw.sin();
            y += yaw.cos();
            dp[(h + t) * 3..(h + t) * 3 + 3].copy_from_slice(&[x, y, yaw]);
        }
        let (kr, kl) = curvatures(&dp, h);
        assert!((kr - 0.5).abs() < 0.01, "{kr}");
        assert_eq!(kl, 0.0);
    }
}
