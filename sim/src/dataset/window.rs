//! Training windows. A window starting at step `t` with horizon `H` holds
//!
//! - `image` `o_t` and `prev_image` `o_{t-1}` (`o_t` again at an episode's first step),
//! - `state` `s_t`,
//! - `actions` `a_{t..t+H}` (`H * action_dim`, zeros where masked),
//! - `pose_changes` `dp_h` for `h = 0..H`: the pose at `t+h+1` in the robot frame at `t`
//!   (`H * 3` as `dx, dy, dyaw`; held at the last valid value where masked). `dyaw` is the
//!   *unwrapped* heading change (the sum of the per-step changes), so a robot that turns more
//!   than half a circle within the horizon has a continuous target,
//! - `collisions` `c_h`: 1 if the robot has collided at or before `t+h+1` (cumulative),
//! - `mask` `m_h`: 1 while step `t+h+1` belongs to the same episode, 0 after it ended.
//!
//! Episodes end at a collision (the robot is reset), so the collision step is the last one
//! with `mask = 1`. Rewards are `r_h = -c_h`.

use super::reader::Dataset;
use crate::geometry::wrap_angle;

/// One training window (see the module docs for the layout).
#[derive(Clone, Debug, PartialEq)]
pub struct Window<'a> {
    /// Start step `t`.
    pub t: usize,
    /// `o_t`.
    pub image: &'a [u8],
    /// `o_{t-1}`, or `o_t` at an episode's first step.
    pub prev_image: &'a [u8],
    /// `s_t`.
    pub state: &'a [f32],
    /// `a_{t..t+H}`, `H * action_dim`.
    pub actions: Vec<f32>,
    /// `dp_{t..t+H}`, `H * 3`.
    pub pose_changes: Vec<f32>,
    /// Cumulative collision labels, `H`.
    pub collisions: Vec<f32>,
    /// Validity mask, `H`.
    pub mask: Vec<f32>,
}

impl Window<'_> {
    /// Whether any valid step of the window is a collision (for 50:50 rebalancing).
    pub fn has_collision(&self) -> bool {
        self.collisions.iter().zip(&self.mask).any(|(&c, &m)| c > 0.0 && m > 0.0)
    }
}

impl Dataset {
    /// Steps that can start a window: every step from which an action was executed.
    pub fn window_starts(&self) -> Vec<usize> {
        (0..self.len()).filter(|&t| self.is_start(t)).collect()
    }

    fn is_start(&self, t: usize) -> bool {
        !self.done[t] && t + 1 < self.len() && self.episodes[t + 1] == self.episodes[t]
    }

    /// Whether the window at `t` with horizon `h` would contain a collision, without
    /// building it (cheap: used to split starts for collision rebalancing).
    pub fn window_has_collision(&self, t: usize, horizon: usize) -> bool {
        (1..=horizon)
            .take_while(|&k| t + k < self.len() && self.episodes[t + k] == self.episodes[t])
            .any(|k| self.collisions[t + k])
    }

    /// The camera frame `back` steps before step `t` in `t`'s episode (its first frame if the
    /// episode began later): the previous frame of a window time-stretched by `back`
    /// ([`Dataset::path`]), where one control step covers `back` of the data's.
    pub fn image_before(&self, t: usize, back: usize) -> &[u8] {
        let mut i = t;
        while i > 0 && t - i < back && self.episodes[i - 1] == self.episodes[t] {
            i -= 1;
        }
        self.image(i)
    }

    /// The window starting at `t` with horizon `horizon`.
    ///
    /// # Panics
    /// When `t` is not one of [`Dataset::window_starts`].
    pub fn window(&self, t: usize, horizon: usize) -> Window<'_> {
        assert!(self.is_start(t), "step {t} cannot start a window");
        let a_dim = self.meta().action_names.len();
        let prev = if t > 0 && self.episodes[t - 1] == self.episodes[t] { t - 1 } else { t };
        let path = self.path(t, horizon, 1);
        let mut actions = vec![0.0; horizon * a_dim];
        for h in 0..horizon {
            if path.mask[h] > 0.0 {
                actions[h * a_dim..(h + 1) * a_dim].copy_from_slice(self.action(t + h));
            }
        }
        Window {
            t,
            image: self.image(t),
            prev_image: self.image(prev),
            state: self.state(t),
            actions,
            pose_changes: path.pose_changes,
            collisions: path.collisions,
            mask: path.mask,
        }
    }

    /// The path the robot drove from `t`, sampled every `stride` steps: `horizon` poses (in
    /// the robot frame at `t`), cumulative collision labels and the mask, laid out as in a
    /// [`Window`]. With `stride` 1 these are the window's own; with `stride` `s > 1` pose `h`
    /// is the one at `t + (h + 1) s`, the same path driven `s` times as fast. Whether a path
    /// through a static world collides does not depend on how fast it is driven, so these are
    /// labels the robot experienced, only for a faster robot (time-stretch augmentation for
    /// perception, whose input is the pose changes alone). When the episode ends at a
    /// collision inside a block of `s` steps, that block's pose is the collision pose (label
    /// 1, the last valid step); when it ends without one, the block is masked.
    ///
    /// # Panics
    /// When `t` is not one of [`Dataset::window_starts`] or `stride` is 0.
    pub fn path(&self, t: usize, horizon: usize, stride: usize) -> Path {
        self.path_from(t, 0, horizon, stride)
    }

    /// Whether the robot drove on from step `t` to `t + offset` within the episode and can
    /// start a window there (so no collision on the way): an offset window
    /// ([`Dataset::path_from`]) exists.
    pub fn can_offset(&self, t: usize, offset: usize) -> bool {
        t + offset < self.len()
            && self.episodes[t + offset] == self.episodes[t]
            && self.is_start(t + offset)
    }

    /// The path the robot drove from step `t + offset` on, in the robot frame at `t` (where
    /// the window's image was taken), sampled every `stride` steps, with the labels of those
    /// steps: what an image taken `offset` steps before the path starts says about it. Pose
    /// `h` is the one at `t + offset + (h + 1) stride`; `dyaw` is unwrapped from `t`. With
    /// `offset` 0 this is [`Dataset::path`]. Such windows teach the perception model to judge
    /// paths that do not start at the camera, so that older images can judge the paths
    /// planned now (perception memory): the space beside the robot now was in view then.
    ///
    /// # Panics
    /// When [`Dataset::can_offset`] is false for `t` and `offset`, or `stride` is 0.
    pub fn path_from(&self, t: usize, offset: usize, horizon: usize, stride: usize) -> Path {
        assert!(self.is_start(t), "step {t} cannot start a window");
        assert!(
            self.can_offset(t, offset),
            "the episode does not go on from {t} to {t} + {offset}"
        );
        assert!(stride > 0, "stride must be positive");
        let origin = self.poses[t];
        // The yaw change from t to t + offset (unwrapped), the path's own starting heading.
        let mut yaw = 0.0f32;
        for k in t + 1..=t + offset {
            yaw += wrap_angle(self.poses[k].yaw - self.poses[k - 1].yaw);
        }
        let t0 = t + offset;
        // The original steps 1..=n after t0 that belong to the episode: pose and
        // collided-by-then.
        let mut steps: Vec<([f32; 3], bool)> = Vec::with_capacity(horizon * stride);
        let mut collided = false;
        for k in 0..horizon * stride {
            let next = t0 + k + 1;
            if !(next < self.len()
                && self.episodes[next] == self.episodes[t0]
                && !self.done[t0 + k])
            {
                break;
            }
            let d = origin.relative(self.poses[next]);
            yaw += wrap_angle(self.poses[next].yaw - self.poses[next - 1].yaw);
            collided |= self.collisions[next];
            steps.push(([d.x, d.y, yaw], collided));
        }
        let n = steps.len();
        let mut p = Path {
            pose_changes: vec![0.0; horizon * 3],
            collisions: vec![0.0; horizon],
            mask: vec![0.0; horizon],
        };
        for h in 0..horizon {
            let k = (h + 1) * stride;
            let (valid, (pose, c)) = if k <= n {
                (true, steps[k - 1])
            } else {
                let last = steps.last().copied().unwrap_or(([0.0; 3], false));
                // Cut short by the episode's end: kept only when that end was a collision
                // inside this block (the pose is then where the robot hit).
                (last.1 && n > h * stride, last)
            };
            p.pose_changes[h * 3..h * 3 + 3].copy_from_slice(&pose);
            p.collisions[h] = if c { 1.0 } else { 0.0 };
            p.mask[h] = if valid { 1.0 } else { 0.0 };
        }
        p
    }
}

/// A window's path: pose changes, cumulative collision labels and mask (see [`Dataset::path`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Path {
    /// `H * 3` pose changes.
    pub pose_changes: Vec<f32>,
    /// Cumulative collision labels, `H`.
    pub collisions: Vec<f32>,
    /// Validity mask, `H`.
    pub mask: Vec<f32>,
}
