//! An experiment for `hint-bench navigate --memory AGES`: **perception memory**. The camera
//! sees only ahead, so a manoeuvre that swings the robot round (the right-only car's loop, the
//! fast drone's wide turns) takes it through space the current image does not show. An image
//! taken a few steps ago did show it: [`MemoryEvaluator`] also judges every sampled path with the
//! perception model on the images of `AGES` steps ago, the path re-expressed in the frame the
//! old image was taken from (by the robot's own odometry, not the true pose), and a step's
//! collision probability is the largest of all views' ([`Combine::Max`], or only for the poses
//! the current camera does not look at, [`Combine::Unseen`]), or the probability of the newest
//! view whose camera looked at that pose, where the current one did not ([`Combine::Seen`]).
//! The reward is then recomputed from the pose changes and those probabilities. Not served: the
//! stateless server would need the old images and their relative poses in each request.

use std::sync::{Arc, Mutex};

use hint_engine::eval::rescored::{CollisionTerm, Rescored};
use hint_engine::eval::{EvalError, EvalOutput, EvalRequest, Evaluator, learned_collisions};
use hint_sim::Pose;

/// The views of one planning step: embeddings of past images and where they were taken.
#[derive(Default)]
struct Memory {
    /// (embedding, odometry pose) of every step of the episode so far, oldest first.
    history: Vec<(Vec<f32>, Pose)>,
    /// The odometry pose now.
    now: Pose,
}

/// How the old views' collision probabilities are combined with the current one's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Combine {
    /// Every step: the largest of all views'.
    Max,
    /// Steps outside this half-angle (radians) of the current camera's forward axis: the
    /// largest of all views'; inside it, the current view's alone.
    Unseen(f32),
    /// Steps outside this half-angle of the current camera's axis that lie inside the same
    /// half-angle of an old camera's axis (ahead of it, beyond [`MIN_SEEN_RANGE`]): the
    /// newest such view's probability replaces the current one; every other step keeps the
    /// current view's (its prior for what no image showed).
    Seen(f32),
}

/// Poses nearer than this (metres, along an old camera's axis) count as unseen by it: the
/// footprint would be cut by the image's edge.
pub const MIN_SEEN_RANGE: f32 = 0.3;

/// Perception memory as the collision term (module docs): the old views and how they combine.
pub struct PerceptionMemory {
    ages: Vec<usize>,
    combine: Combine,
    memory: Mutex<Memory>,
}

/// Wraps an evaluator with perception memory (module docs).
pub type MemoryEvaluator = Rescored<PerceptionMemory>;

/// Memory of the images `ages` steps back (each > 0) on top of `inner`, combined by `combine`.
pub fn memory_evaluator(
    inner: Arc<dyn Evaluator>,
    mut ages: Vec<usize>,
    combine: Combine,
) -> MemoryEvaluator {
    // Newest first: under Combine::Seen the newest view that saw a pose judges it.
    ages.sort_unstable();
    ages.dedup();
    Rescored::new(inner, PerceptionMemory { ages, combine, memory: Mutex::new(Memory::default()) })
}

/// Whether a camera at the origin looking along +y with half field of view `half` (radians)
/// looks at the pose `(x, y)` (x left, y forward).
fn in_view(x: f32, y: f32, half: f32) -> bool {
    x.atan2(y).abs() <= half
}

/// Whether such a camera looked at the pose: in its view and ahead of it, beyond
/// [`MIN_SEEN_RANGE`].
pub fn looked_at(x: f32, y: f32, half: f32) -> bool {
    y > MIN_SEEN_RANGE && in_view(x, y, half)
}

/// Pose changes `[..][3]` relative to now, re-expressed in the frame an old image was taken
/// from (`offset`: the pose now in that frame).
fn in_frame(offset: Pose, pose_changes: &[f32]) -> Vec<f32> {
    pose_changes
        .chunks(3)
        .flat_map(|p| {
            let q = offset.compose(Pose::new(p[0], p[1], p[2]));
            [q.x, q.y, q.yaw]
        })
        .collect()
}

impl PerceptionMemory {
    /// Starts a planning step at odometry pose `now`; `first` starts a new episode (the
    /// memory is emptied).
    pub fn begin_step(&self, now: Pose, first: bool) {
        let mut m = self.memory.lock().unwrap_or_else(|p| p.into_inner());
        if first {
            m.history.clear();
        }
        m.now = now;
    }

    /// The past views of this step: (embedding, the pose now relative to where it was taken).
    fn views(&self) -> Vec<(Vec<f32>, Pose)> {
        let m = self.memory.lock().unwrap_or_else(|p| p.into_inner());
        // The newest entry is this step's image (encode ran first).
        let n = m.history.len();
        self.ages
            .iter()
            .filter(|&&a| a < n)
            .map(|&a| {
                let (emb, then) = &m.history[n - 1 - a];
                (emb.clone(), then.relative(m.now))
            })
            .collect()
    }
}

impl CollisionTerm for PerceptionMemory {
    fn backend(&self, inner: String) -> String {
        format!("{inner} (memory {:?})", self.ages)
    }

    fn encoded(&self, embeddings: &[Vec<f32>]) {
        if let Some(e) = embeddings.first() {
            let mut m = self.memory.lock().unwrap_or_else(|p| p.into_inner());
            let now = m.now;
            m.history.push((e.clone(), now));
        }
    }

    fn are_probabilities(&self) -> bool {
        true
    }

    fn values(
        &self,
        inner: &dyn Evaluator,
        r: &EvalRequest<'_>,
        o: &EvalOutput,
        _h: usize,
    ) -> Result<Option<Vec<f32>>, EvalError> {
        let views = self.views();
        if views.is_empty() {
            return Ok(None);
        }
        let mut collision = o.collision.clone();
        // Where the old views may judge: every step, or those the camera does not look at
        // now (x left, y forward: the bearing from the camera's axis).
        let judged: Vec<bool> = o
            .pose_changes
            .chunks(3)
            .map(|p| match self.combine {
                Combine::Max => true,
                Combine::Unseen(half) | Combine::Seen(half) => !in_view(p[0], p[1], half),
            })
            .collect();
        // Under Combine::Seen: whether a newer old view already judged the step.
        let mut taken = vec![false; judged.len()];
        for (emb, offset) in &views {
            let moved = in_frame(*offset, &o.pose_changes);
            let old = EvalRequest { embedding: emb, ..*r };
            let seen = learned_collisions(inner, &old, &moved)?;
            match self.combine {
                Combine::Max | Combine::Unseen(_) => {
                    for ((c, s), &j) in collision.iter_mut().zip(&seen).zip(&judged) {
                        if j {
                            *c = c.max(*s);
                        }
                    }
                }
                Combine::Seen(half) => {
                    for (i, q) in moved.chunks(3).enumerate() {
                        let looked = looked_at(q[0], q[1], half);
                        if judged[i] && !taken[i] && looked {
                            collision[i] = seen[i];
                            taken[i] = true;
                        }
                    }
                }
            }
        }
        Ok(Some(collision))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::{self, Room, Shipped};
    use hint_engine::eval::views::Views;
    use hint_engine::reward::{Reward, RewardKind};

    #[test]
    fn old_views_only_add_caution_and_the_reward_follows() {
        let shipped = Shipped::load();
        let inner = shipped.cpu.clone();
        let mem = memory_evaluator(inner.clone(), vec![1], Combine::Max);
        let room = Room::new(1_000_001);
        let then = room.free_pose(3);
        let now = then.compose(Pose::new(0.0, 0.6, 0.8));
        let d = shipped.car();
        let actions = testkit::actions(d, 64, |i| {
            if i % d.action_dim == 0 { ((i / 7) % 5) as f32 * 0.2 - 0.4 } else { 0.5 }
        });
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let run = |e: &dyn Evaluator, emb: &[f32]| {
            testkit::evaluate(e, testkit::request(emb, d, &actions, &reward, Views::ALL))
        };
        mem.term().begin_step(then, true);
        let first = testkit::encode(&mem, &room.image(then));
        // No image one step back yet: exactly the inner evaluator's answer.
        let plain_then = run(&*inner, &first);
        let mem_then = run(&mem, &first);
        assert_eq!(mem_then.collision, plain_then.collision);
        assert_eq!(mem_then.reward, plain_then.reward);
        mem.term().begin_step(now, false);
        let emb = testkit::encode(&mem, &room.image(now));
        let plain = run(&*inner, &emb);
        let with = run(&mem, &emb);
        assert_eq!(with.pose_changes, plain.pose_changes);
        assert!(with.collision.iter().zip(&plain.collision).all(|(w, p)| w >= p));
        assert!(
            with.collision.iter().zip(&plain.collision).any(|(w, p)| w - p > 1e-3),
            "the old view changes some probability"
        );
        // The reward is recomputed from the larger probabilities: never higher.
        assert!(with.reward.iter().zip(&plain.reward).all(|(w, p)| w <= &(p + 1e-4)));
        assert!(with.reward.iter().zip(&plain.reward).any(|(w, p)| p - w > 1e-3));
        // Gated to poses outside a half-angle of 180 degrees: none is, so the plain answer.
        let gated = memory_evaluator(inner.clone(), vec![1], Combine::Unseen(std::f32::consts::PI));
        gated.term().begin_step(then, true);
        testkit::encode(&gated, &room.image(then));
        gated.term().begin_step(now, false);
        let e2 = testkit::encode(&gated, &room.image(now));
        assert_eq!(run(&gated, &e2).collision, plain.collision);
        // A new episode forgets.
        mem.term().begin_step(now, true);
        let emb = testkit::encode(&mem, &room.image(now));
        assert_eq!(run(&mem, &emb).collision, plain.collision);
    }

    #[test]
    fn under_seen_the_newest_view_that_looked_judges_what_the_camera_does_not_see() {
        let shipped = Shipped::load();
        let inner = shipped.cpu.clone();
        let room = Room::new(1_000_002);
        let then = room.free_pose(5);
        // A metre on and turned a little right since: the paths ahead now lie ahead of the old
        // camera too, some outside the current view's edges and inside the old one's.
        let offset = Pose::new(0.0, 1.0, 0.2);
        let now = then.compose(offset);
        let d = shipped.car();
        let actions = testkit::actions(d, 64, |i| ((i / 3) % 7) as f32 * 0.3 - 0.9);
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        // A narrow view (20 degrees each side) leaves many poses to the old view.
        let half = 20f32.to_radians();
        let mem = memory_evaluator(inner.clone(), vec![1], Combine::Seen(half));
        mem.term().begin_step(then, true);
        let old = testkit::encode(&mem, &room.image(then));
        mem.term().begin_step(now, false);
        let emb = testkit::encode(&mem, &room.image(now));
        let r = testkit::request(&emb, d, &actions, &reward, Views::ALL);
        let plain = testkit::evaluate(&*inner, r);
        let with = testkit::evaluate(&mem, r);
        let moved = in_frame(offset, &plain.pose_changes);
        let old_req = EvalRequest { embedding: &old, ..r };
        let seen = learned_collisions(&*inner, &old_req, &moved).unwrap();
        let (mut replaced, mut kept) = (0, 0);
        for (i, (p, q)) in plain.pose_changes.chunks(3).zip(moved.chunks(3)).enumerate() {
            let current_looks = in_view(p[0], p[1], half);
            let old_looked = looked_at(q[0], q[1], half);
            if !current_looks && old_looked {
                let (w, s) = (with.collision[i], seen[i]);
                assert!((w - s).abs() < 1e-5, "step {i}: the old view judges: {w} vs {s}");
                replaced += 1;
            } else {
                let (w, p) = (with.collision[i], plain.collision[i]);
                assert!((w - p).abs() < 1e-5, "step {i}: kept: {w} vs {p}");
                kept += 1;
            }
        }
        assert!(replaced > 0 && kept > 0, "both kinds of step occur: {replaced} / {kept}");
        assert!(
            with.collision.iter().zip(&plain.collision).any(|(w, p)| (w - p).abs() > 1e-4),
            "the old view changes some probability"
        );
        // The reward follows the probabilities used.
        assert_ne!(with.reward, plain.reward);
    }

    #[test]
    fn an_old_view_sees_the_path_where_it_now_lies() {
        // Taken 2 m behind and facing the same way: a pose 1 m ahead now is 3 m ahead then.
        let then = Pose::new(0.0, 0.0, 0.0);
        let now = Pose::new(0.0, 2.0, 0.0);
        let q = then.relative(now).compose(Pose::new(0.0, 1.0, 0.0));
        assert!((q.y - 3.0).abs() < 1e-5 && q.x.abs() < 1e-5);
        // Turned 90 degrees right since (yaw positive right): ahead now is to the right then.
        let now = Pose::new(0.0, 0.0, std::f32::consts::FRAC_PI_2);
        let q = then.relative(now).compose(Pose::new(0.0, 1.0, 0.0));
        assert!((q.x + 1.0).abs() < 1e-5 && q.y.abs() < 1e-5, "{q:?}");
    }
}
