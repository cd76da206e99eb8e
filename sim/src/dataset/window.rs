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

    /// The window starting at `t` with horizon `horizon`.
    ///
    /// # Panics
    /// When `t` is not one of [`Dataset::window_starts`].
    pub fn window(&self, t: usize, horizon: usize) -> Window<'_> {
        assert!(self.is_start(t), "step {t} cannot start a window");
        let a_dim = self.meta().action_names.len();
        let origin = self.poses[t];
        let prev = if t > 0 && self.episodes[t - 1] == self.episodes[t] { t - 1 } else { t };
        let mut w = Window {
            t,
            image: self.image(t),
            prev_image: self.image(prev),
            state: self.state(t),
            actions: vec![0.0; horizon * a_dim],
            pose_changes: vec![0.0; horizon * 3],
            collisions: vec![0.0; horizon],
            mask: vec![0.0; horizon],
        };
        let mut collided = false;
        let mut last = [0.0f32; 3];
        let mut yaw = 0.0f32;
        for h in 0..horizon {
            let next = t + h + 1;
            let valid =
                next < self.len() && self.episodes[next] == self.episodes[t] && !self.done[t + h];
            if valid {
                w.actions[h * a_dim..(h + 1) * a_dim].copy_from_slice(self.action(t + h));
                let d = origin.relative(self.poses[next]);
                yaw += wrap_angle(self.poses[next].yaw - self.poses[next - 1].yaw);
                last = [d.x, d.y, yaw];
                collided |= self.collisions[next];
                w.mask[h] = 1.0;
            }
            w.pose_changes[h * 3..h * 3 + 3].copy_from_slice(&last);
            w.collisions[h] = if collided { 1.0 } else { 0.0 };
        }
        w
    }
}
