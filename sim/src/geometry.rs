//! Planar geometry shared by the world, the robots and the dataset: vectors, poses and the
//! frame conventions every other module relies on.
//!
//! # Frames
//! The world frame has `x` pointing to the left of a robot at yaw 0 and `y` straight ahead of
//! it; yaw is measured so that a positive yaw rate is a turn to the robot's *right*. This is the
//! frame in which the paper's car equations (docs/ARCHITECTURE.md) (`x -= dt * v * sin(yaw)`, `y += dt * v * cos(yaw)`)
//! make the right-turn-only variant (`a` in `(0, 2pi/3)`) turn right. The maths is the ordinary
//! rotation `R(yaw) = [[cos, -sin], [sin, cos]]`; only the picture differs: top-down maps draw
//! `x` growing to the left, so that what looks right in the map is right for the robot.
//!
//! A robot frame has the same handedness: its `y` is the robot's forward axis and its `x` points
//! to the robot's left.

use serde::{Deserialize, Serialize};

/// A 2-D vector in metres.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vec2 {
    /// Lateral coordinate (left of a yaw-0 robot).
    pub x: f32,
    /// Longitudinal coordinate (ahead of a yaw-0 robot).
    pub y: f32,
}

impl Vec2 {
    /// Builds a vector.
    pub const fn new(x: f32, y: f32) -> Self {
        Self { x, y }
    }

    /// Unit vector a robot with this yaw faces: `(-sin yaw, cos yaw)`.
    pub fn heading(yaw: f32) -> Self {
        let (s, c) = yaw.sin_cos();
        Self::new(-s, c)
    }

    /// Dot product.
    pub fn dot(self, o: Self) -> f32 {
        self.x * o.x + self.y * o.y
    }

    /// Euclidean length.
    pub fn norm(self) -> f32 {
        self.dot(self).sqrt()
    }

    /// Rotates by `angle` with the matrix `[[cos, -sin], [sin, cos]]`.
    pub fn rotate(self, angle: f32) -> Self {
        let (s, c) = angle.sin_cos();
        Self::new(c * self.x - s * self.y, s * self.x + c * self.y)
    }
}

impl std::ops::Add for Vec2 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y)
    }
}

impl std::ops::Sub for Vec2 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y)
    }
}

impl std::ops::Mul<f32> for Vec2 {
    type Output = Self;
    fn mul(self, k: f32) -> Self {
        Self::new(self.x * k, self.y * k)
    }
}

/// A planar pose: position in metres and yaw in radians (see the module docs for the frame).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Lateral position.
    pub x: f32,
    /// Longitudinal position.
    pub y: f32,
    /// Heading; positive yaw rate turns right.
    pub yaw: f32,
}

impl Pose {
    /// Builds a pose.
    pub const fn new(x: f32, y: f32, yaw: f32) -> Self {
        Self { x, y, yaw }
    }

    /// Position part.
    pub fn position(self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }

    /// `other` expressed in this pose's frame: `(dx, dy, dyaw)` with `dy` forward, `dx` to the
    /// left, `dyaw` wrapped to `(-pi, pi]`. This is the pose change the dataset stores.
    pub fn relative(self, other: Pose) -> Pose {
        let d = (other.position() - self.position()).rotate(-self.yaw);
        Pose::new(d.x, d.y, wrap_angle(other.yaw - self.yaw))
    }

    /// Composes a relative pose (as returned by [`Pose::relative`]) onto this one.
    pub fn compose(self, delta: Pose) -> Pose {
        let d = Vec2::new(delta.x, delta.y).rotate(self.yaw);
        Pose::new(self.x + d.x, self.y + d.y, wrap_angle(self.yaw + delta.yaw))
    }
}

/// Pose-change sequences, flat `[..][3]` (x left, y forward, yaw; as the models predict them,
/// relative to the start), turned about the start by `angle` (positive: further to the right,
/// the way a positive yaw turns): the same path set off `angle` off the original heading.
pub fn turned(dp: &[f32], angle: f32) -> Vec<f32> {
    let (s, c) = angle.sin_cos();
    dp.chunks_exact(3)
        .flat_map(|p| [p[0] * c - p[1] * s, p[0] * s + p[1] * c, p[2] + angle])
        .collect()
}

/// Wraps an angle to `(-pi, pi]`.
pub fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let mut w = a.rem_euclid(TAU);
    if w > PI {
        w -= TAU;
    }
    w
}

#[cfg(test)]
mod tests {
    #[test]
    fn turned_paths_are_the_poses_of_a_turned_start() {
        let dp = [0.0, 1.0, 0.0, 0.5, 2.0, 0.3];
        let t = turned(&dp, 0.2);
        // Composing each pose after a start turned by 0.2 gives the same world poses.
        let start = Pose::new(0.0, 0.0, 0.2);
        for (p, q) in dp.chunks(3).zip(t.chunks(3)) {
            let a = start.compose(Pose::new(p[0], p[1], p[2]));
            assert!((a.x - q[0]).abs() < 1e-5 && (a.y - q[1]).abs() < 1e-5, "{a:?} {q:?}");
            assert!((a.yaw - q[2]).abs() < 1e-5);
        }
        assert_eq!(turned(&dp, 0.0), dp.to_vec());
    }

    use super::*;

    #[test]
    fn relative_then_compose_round_trips() {
        let a = Pose::new(1.0, -2.0, 0.7);
        let b = Pose::new(-0.5, 3.0, -2.9);
        let back = a.compose(a.relative(b));
        assert!((back.x - b.x).abs() < 1e-5 && (back.y - b.y).abs() < 1e-5);
        assert!(wrap_angle(back.yaw - b.yaw).abs() < 1e-5);
    }

    #[test]
    fn forward_motion_is_positive_dy() {
        let a = Pose::new(3.0, 1.0, 1.1);
        let ahead = a.position() + Vec2::heading(a.yaw) * 2.0;
        let rel = a.relative(Pose::new(ahead.x, ahead.y, a.yaw));
        assert!(rel.x.abs() < 1e-5 && (rel.y - 2.0).abs() < 1e-5);
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0f32, -3.2, -1.0, 0.0, 3.1, 3.2, 7.0, 100.0] {
            let w = wrap_angle(a);
            assert!(w > -std::f32::consts::PI - 1e-6 && w <= std::f32::consts::PI + 1e-6);
            assert!((w.sin() - a.sin()).abs() < 1e-4 && (w.cos() - a.cos()).abs() < 1e-4);
        }
    }
}
