//! The simulated robots: each kind's dynamics, action and state layout, footprint and camera
//! mount. The learner never sees these equations, only the samples that `collect` records.
//!
//! Every kind advances in [`RobotSim::step`], which returns the motion as a list of sub-step
//! poses so that the world can check the footprint along the way (no tunnelling through thin
//! obstacles at 0.4 m per step).

use std::f32::consts::PI;
use std::fmt;
use std::str::FromStr;

use rand::RngExt;
use serde::{Deserialize, Serialize};

use crate::geometry::{Pose, Vec2, wrap_angle};

/// Constant forward speed of the simulated cars, in m/s (docs/ARCHITECTURE.md section 1).
pub const CAR_SPEED: f32 = 1.5;

/// Every robot the simulator knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RobotKind {
    /// The paper's single-integrator car: constant speed, yaw-rate action in (-2pi/3, 2pi/3).
    Car,
    /// The car with its yaw rate limited to (-pi/3, pi/3).
    CarLimited,
    /// The car that can only turn right: yaw rate in (0, 2pi/3).
    CarRightOnly,
    /// The car that executes the action commanded three steps earlier.
    CarLag,
    /// Differential drive (linear, angular velocity) with acceleration limits.
    Jackal,
    /// The Jackal with its angular velocity limited to 40% of the range.
    JackalLimited,
    /// Slow indoor differential drive, dt 0.4 s.
    Kobuki,
    /// Drone at low constant forward speed; yaw-rate command with a short first-order lag.
    DroneSlow,
    /// Drone at high forward speed; long lag on the turn rate, so it turns much wider.
    DroneFast,
    /// A walking person with a hand-held camera: bobbing camera and a noisy IMU-like pose.
    Person,
}

impl RobotKind {
    /// All kinds, in the order `--help` lists them.
    pub const ALL: [RobotKind; 10] = [
        Self::Car,
        Self::CarLimited,
        Self::CarRightOnly,
        Self::CarLag,
        Self::Jackal,
        Self::JackalLimited,
        Self::Kobuki,
        Self::DroneSlow,
        Self::DroneFast,
        Self::Person,
    ];

    /// Kebab-case name used on the command line and in datasets.
    pub fn name(self) -> &'static str {
        match self {
            Self::Car => "car",
            Self::CarLimited => "car-limited",
            Self::CarRightOnly => "car-right-only",
            Self::CarLag => "car-lag",
            Self::Jackal => "jackal",
            Self::JackalLimited => "jackal-limited",
            Self::Kobuki => "kobuki",
            Self::DroneSlow => "drone-slow",
            Self::DroneFast => "drone-fast",
            Self::Person => "person",
        }
    }

    /// The layout and constants of this kind.
    pub fn spec(self) -> RobotSpec {
        let car = |low: f32, high: f32, state: &'static [&'static str]| RobotSpec {
            kind: self,
            dt: 0.25,
            action_names: &["yaw_rate"],
            action_low: vec![low],
            action_high: vec![high],
            state_names: state,
            footprint_radius: 0.25,
            camera: CameraMount { height: 0.3, hfov_deg: 90.0, pitch_deg: 0.0, bob_amplitude: 0.0 },
            collides_above: 0.0,
            deployable: true,
        };
        let diff = |dt: f32, v: (f32, f32), w: f32, radius: f32, camera: CameraMount| RobotSpec {
            kind: self,
            dt,
            action_names: &["linear_velocity", "angular_velocity"],
            action_low: vec![v.0, -w],
            action_high: vec![v.1, w],
            state_names: &["linear_velocity", "angular_velocity"],
            footprint_radius: radius,
            camera,
            collides_above: 0.0,
            deployable: true,
        };
        let drone = |camera: CameraMount| RobotSpec {
            kind: self,
            dt: 0.25,
            action_names: &["yaw_rate"],
            action_low: vec![-1.5],
            action_high: vec![1.5],
            state_names: &["yaw_rate"],
            footprint_radius: 0.25,
            camera,
            collides_above: DRONE_ALTITUDE - 0.2,
            deployable: true,
        };
        let jackal_cam =
            CameraMount { height: 0.45, hfov_deg: 100.0, pitch_deg: -3.0, bob_amplitude: 0.0 };
        let drone_cam = CameraMount {
            height: DRONE_ALTITUDE,
            hfov_deg: 100.0,
            pitch_deg: -8.0,
            bob_amplitude: 0.0,
        };
        match self {
            Self::Car => car(-2.0 * PI / 3.0, 2.0 * PI / 3.0, &[]),
            Self::CarLimited => car(-PI / 3.0, PI / 3.0, &[]),
            Self::CarRightOnly => car(0.0, 2.0 * PI / 3.0, &[]),
            Self::CarLag => car(
                -2.0 * PI / 3.0,
                2.0 * PI / 3.0,
                &["yaw_rate_t-3", "yaw_rate_t-2", "yaw_rate_t-1"],
            ),
            Self::Jackal => diff(0.25, (0.0, JACKAL_V), JACKAL_W, 0.3, jackal_cam),
            Self::JackalLimited => diff(0.25, (0.0, JACKAL_V), 0.4 * JACKAL_W, 0.3, jackal_cam),
            Self::Kobuki => diff(
                0.4,
                (0.0, 0.5),
                1.5,
                0.18,
                CameraMount { height: 0.35, hfov_deg: 80.0, pitch_deg: 0.0, bob_amplitude: 0.0 },
            ),
            Self::DroneSlow | Self::DroneFast => drone(drone_cam),
            Self::Person => RobotSpec {
                deployable: false,
                ..diff(
                    0.33,
                    (0.6, 1.6),
                    1.0,
                    0.25,
                    CameraMount {
                        height: 1.2,
                        hfov_deg: 85.0,
                        pitch_deg: -12.0,
                        bob_amplitude: 0.03,
                    },
                )
            },
        }
    }
}

const JACKAL_V: f32 = 1.2;
const JACKAL_W: f32 = 1.6;
/// Flight height of the drones, in metres; they only collide with obstacles taller than
/// `DRONE_ALTITUDE - 0.2`.
pub const DRONE_ALTITUDE: f32 = 1.0;

impl fmt::Display for RobotKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Error for a robot or environment name the simulator does not know; lists the valid ones.
#[derive(Debug, thiserror::Error)]
#[error("unknown {what} '{got}'; valid {what}s: {valid}")]
pub struct UnknownName {
    /// "robot" or "environment".
    pub what: &'static str,
    /// The name given.
    pub got: String,
    /// Comma-separated valid names.
    pub valid: String,
}

impl FromStr for RobotKind {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| UnknownName {
            what: "robot",
            got: s.to_string(),
            valid: Self::ALL.map(Self::name).join(", "),
        })
    }
}

/// Where the camera sits on a robot.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraMount {
    /// Height of the optical centre above the floor, metres.
    pub height: f32,
    /// Horizontal field of view, degrees (the vertical one follows from the 54 x 96 aspect).
    pub hfov_deg: f32,
    /// Downward tilt is negative, degrees.
    pub pitch_deg: f32,
    /// Vertical bobbing amplitude, metres (the walking person).
    pub bob_amplitude: f32,
}

/// Constants and layouts of one robot kind.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RobotSpec {
    /// Which kind.
    pub kind: RobotKind,
    /// Control period, seconds.
    pub dt: f32,
    /// Names of the action components, in order.
    pub action_names: &'static [&'static str],
    /// Lower action bounds (inclusive), one per component.
    pub action_low: Vec<f32>,
    /// Upper action bounds (inclusive), one per component.
    pub action_high: Vec<f32>,
    /// Names of the state components, in order (may be empty).
    pub state_names: &'static [&'static str],
    /// Radius of the circular footprint used for collisions, metres.
    pub footprint_radius: f32,
    /// Camera placement.
    pub camera: CameraMount,
    /// Obstacles no taller than this are passed over (drones); 0 for ground robots.
    pub collides_above: f32,
    /// Whether a planner may drive it (the person is a data source only).
    pub deployable: bool,
}

impl RobotSpec {
    /// Number of action components.
    pub fn action_dim(&self) -> usize {
        self.action_names.len()
    }

    /// Number of state components.
    pub fn state_dim(&self) -> usize {
        self.state_names.len()
    }

    /// Clips an action to the bounds, component by component; NaN becomes the range's middle.
    pub fn clip_action(&self, action: &[f32]) -> Vec<f32> {
        (0..self.action_dim())
            .map(|i| {
                let (lo, hi) = (self.action_low[i], self.action_high[i]);
                let a = action.get(i).copied().unwrap_or(0.5 * (lo + hi));
                if a.is_nan() { 0.5 * (lo + hi) } else { a.clamp(lo, hi) }
            })
            .collect()
    }
}

/// Per-kind constants of the motion models that are not part of the public layout.
struct Motion {
    /// Linear and angular acceleration limits (differential drives), m/s^2 and rad/s^2.
    accel: (f32, f32),
    /// Forward speed of the drones, m/s.
    drone_speed: f32,
    /// First-order time constant of the drone's turn rate, seconds.
    drone_tau: f32,
}

fn motion(kind: RobotKind) -> Motion {
    let m = |accel, drone_speed, drone_tau| Motion { accel, drone_speed, drone_tau };
    match kind {
        RobotKind::Jackal | RobotKind::JackalLimited => m((2.0, 6.0), 0.0, 0.0),
        RobotKind::Kobuki => m((1.0, 4.0), 0.0, 0.0),
        RobotKind::Person => m((1.5, 3.0), 0.0, 0.0),
        RobotKind::DroneSlow => m((0.0, 0.0), 1.0, 0.1),
        RobotKind::DroneFast => m((0.0, 0.0), 2.6, 0.8),
        _ => m((0.0, 0.0), 0.0, 0.0),
    }
}

/// One simulated robot: its true pose, its internal state and, for the person, the drifting
/// pose estimate that the dataset records instead of the truth.
#[derive(Clone, Debug)]
pub struct RobotSim {
    spec: RobotSpec,
    /// Ground-truth pose, used for rendering and collisions.
    pub pose: Pose,
    /// Pose as the robot's own odometry reports it (equal to `pose` except for the person).
    pub measured: Pose,
    /// Internal state: velocities (diff drive), turn rate (drones) or the lag buffer (car-lag).
    internal: [f32; 3],
    /// Walking phase for the camera bob, radians.
    bob_phase: f32,
    /// Record the true pose even for the person ([`RobotSim::set_exact_odometry`]).
    exact_odometry: bool,
}

impl RobotSim {
    /// A robot of `kind` at rest at `pose`.
    pub fn new(kind: RobotKind, pose: Pose) -> Self {
        Self {
            spec: kind.spec(),
            pose,
            measured: pose,
            internal: [0.0; 3],
            bob_phase: 0.0,
            exact_odometry: false,
        }
    }

    /// Diagnosis only: the person's recorded pose follows the truth. Its IMU-like noise is
    /// still drawn, so that everything else random (actions, gait, restarts) stays the same and
    /// a dataset differs from the noisy one only in its poses and pose changes.
    pub fn set_exact_odometry(&mut self, exact: bool) {
        self.exact_odometry = exact;
    }

    /// A robot of `kind` at `pose` with internal state `state` (the layout of
    /// [`RobotSpec::state_names`]; missing values are 0). The oracle dynamics of
    /// `hint-bench navigate` roll sampled actions out through this.
    pub fn with_state(kind: RobotKind, pose: Pose, state: &[f32]) -> Self {
        let mut sim = Self::new(kind, pose);
        let n = sim.spec.state_dim().min(state.len());
        sim.internal[..n].copy_from_slice(&state[..n]);
        sim
    }

    /// The kind's constants.
    pub fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    /// Puts the robot at rest at `pose` (used after a collision).
    pub fn reset(&mut self, pose: Pose) {
        let exact = self.exact_odometry;
        *self = Self::new(self.spec.kind, pose);
        self.exact_odometry = exact;
    }

    /// The state vector `s_t` in the layout of [`RobotSpec::state_names`].
    pub fn state(&self) -> Vec<f32> {
        self.internal[..self.spec.state_dim()].to_vec()
    }

    /// Camera height now (the person's camera bobs with its gait).
    pub fn camera_height(&self) -> f32 {
        self.spec.camera.height + self.spec.camera.bob_amplitude * self.bob_phase.sin()
    }

    /// Moves the robot back along its last path to `pose` (where a collision stopped it); the
    /// odometry estimate moves by the same correction.
    pub fn stop_at(&mut self, pose: Pose) {
        self.measured = self.measured.compose(self.pose.relative(pose));
        self.pose = pose;
    }

    /// Applies one action for one control period and returns the path as sub-step poses
    /// (ending at the new pose), spaced at most 0.1 m apart so that collisions along the way
    /// are found. `rng` drives the person's gait and odometry noise; other kinds ignore it.
    pub fn step(&mut self, action: &[f32], rng: &mut impl rand::Rng) -> Vec<Pose> {
        let a = self.spec.clip_action(action);
        let dt = self.spec.dt;
        let start = self.pose;
        let path = match self.spec.kind {
            RobotKind::Car | RobotKind::CarLimited | RobotKind::CarRightOnly => {
                car_step(start, a[0], dt)
            }
            RobotKind::CarLag => {
                let executed = self.internal[0];
                self.internal = [self.internal[1], self.internal[2], a[0]];
                car_step(start, executed, dt)
            }
            RobotKind::Jackal
            | RobotKind::JackalLimited
            | RobotKind::Kobuki
            | RobotKind::Person => {
                let m = motion(self.spec.kind);
                let [v, w, _] = &mut self.internal;
                *v += (a[0] - *v).clamp(-m.accel.0 * dt, m.accel.0 * dt);
                *w += (a[1] - *w).clamp(-m.accel.1 * dt, m.accel.1 * dt);
                arc_path(start, *v, *w, dt)
            }
            RobotKind::DroneSlow | RobotKind::DroneFast => {
                let m = motion(self.spec.kind);
                let w = &mut self.internal[0];
                *w += (1.0 - (-dt / m.drone_tau).exp()) * (a[0] - *w);
                arc_path(start, m.drone_speed, *w, dt)
            }
        };
        let end = *path.last().expect("paths have at least one pose");
        let truth_delta = start.relative(end);
        self.pose = end;
        if self.spec.kind == RobotKind::Person {
            self.bob_phase = (self.bob_phase + 2.0 * PI * 1.8 * dt).rem_euclid(2.0 * PI);
            // IMU-like estimate: integrate the true increment with noise, so the recorded
            // pose drifts away from the truth as a real visual-inertial estimate would.
            let noisy = Pose::new(
                truth_delta.x + 0.02 * gauss(rng),
                truth_delta.y * (1.0 + 0.03 * gauss(rng)),
                truth_delta.yaw + 0.01 * gauss(rng),
            );
            self.measured =
                self.measured.compose(if self.exact_odometry { truth_delta } else { noisy });
        } else {
            self.measured = end;
        }
        path
    }
}

/// The paper's car (docs/ARCHITECTURE.md section 1): `yaw += dt*a; x -= dt*v*sin(yaw); y += dt*v*cos(yaw)`, as sub-steps along
/// the straight segment it drives.
fn car_step(start: Pose, yaw_rate: f32, dt: f32) -> Vec<Pose> {
    let yaw = start.yaw + dt * yaw_rate;
    let end = Pose::new(
        start.x - dt * CAR_SPEED * yaw.sin(),
        start.y + dt * CAR_SPEED * yaw.cos(),
        wrap_angle(yaw),
    );
    let n = substeps(dt * CAR_SPEED);
    (1..=n)
        .map(|i| {
            let f = i as f32 / n as f32;
            Pose::new(start.x + f * (end.x - start.x), start.y + f * (end.y - start.y), end.yaw)
        })
        .collect()
}

/// Constant-velocity arc (unicycle), integrated exactly in sub-steps.
fn arc_path(start: Pose, v: f32, w: f32, dt: f32) -> Vec<Pose> {
    let n = substeps(v.abs() * dt);
    let h = dt / n as f32;
    let mut p = start;
    (0..n)
        .map(|_| {
            let d = if w.abs() < 1e-6 {
                Vec2::new(0.0, v * h)
            } else {
                // Chord of the arc in the frame at the sub-step's start.
                let r = v / w;
                Vec2::new(-r * (1.0 - (w * h).cos()), r * (w * h).sin())
            };
            let dw = d.rotate(p.yaw);
            p = Pose::new(p.x + dw.x, p.y + dw.y, wrap_angle(p.yaw + w * h));
            p
        })
        .collect()
}

fn substeps(distance: f32) -> usize {
    ((distance / 0.1).ceil() as usize).max(1)
}

/// A standard normal sample (Box-Muller).
pub fn gauss(rng: &mut impl rand::Rng) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn rng() -> rand_pcg::Pcg64 {
        rand_pcg::Pcg64::seed_from_u64(1)
    }

    /// The paper's equations (docs/ARCHITECTURE.md section 1), written out independently of `car_step`.
    fn design_car(p: Pose, a: f32) -> Pose {
        let dt = 0.25;
        let yaw = p.yaw + dt * a;
        Pose::new(p.x + dt * CAR_SPEED * -yaw.sin(), p.y + dt * CAR_SPEED * yaw.cos(), yaw)
    }

    fn close(a: Pose, b: Pose) -> bool {
        (a.x - b.x).abs() < 1e-5
            && (a.y - b.y).abs() < 1e-5
            && wrap_angle(a.yaw - b.yaw).abs() < 1e-5
    }

    #[test]
    fn with_state_continues_a_robot_from_its_state() {
        for kind in [RobotKind::CarLag, RobotKind::Jackal, RobotKind::DroneFast] {
            let spec = kind.spec();
            let mut a = RobotSim::new(kind, Pose::default());
            let action: Vec<f32> = spec.action_high.clone();
            for _ in 0..3 {
                a.step(&action, &mut rng());
            }
            let mut b = RobotSim::with_state(kind, a.pose, &a.state());
            assert_eq!(b.state(), a.state());
            let (pa, pb) = (a.step(&action, &mut rng()), b.step(&action, &mut rng()));
            assert!(close(*pa.last().unwrap(), *pb.last().unwrap()), "{kind}");
        }
    }

    #[test]
    fn car_variants_follow_design_equations() {
        let mut r = rng();
        for (kind, lo, hi) in [
            (RobotKind::Car, -2.0 * PI / 3.0, 2.0 * PI / 3.0),
            (RobotKind::CarLimited, -PI / 3.0, PI / 3.0),
            (RobotKind::CarRightOnly, 0.0, 2.0 * PI / 3.0),
        ] {
            let spec = kind.spec();
            assert_eq!((spec.dt, spec.action_low[0], spec.action_high[0]), (0.25, lo, hi));
            let mut sim = RobotSim::new(kind, Pose::new(0.3, -1.0, 0.2));
            let mut expect = sim.pose;
            for a in [1.5f32, -2.5, 0.1, 2.5, -0.7, 0.0] {
                sim.step(&[a], &mut r);
                expect = design_car(expect, a.clamp(lo, hi));
                assert!(close(sim.pose, expect), "{kind}: {:?} vs {expect:?}", sim.pose);
                assert!(sim.state().is_empty());
            }
        }
    }

    #[test]
    fn car_lag_executes_action_three_steps_back() {
        let mut r = rng();
        let mut sim = RobotSim::new(RobotKind::CarLag, Pose::default());
        let actions = [1.0f32, -1.0, 2.0, 0.5, -0.3, 1.2, 0.0];
        let mut expect = sim.pose;
        for (t, &a) in actions.iter().enumerate() {
            let executed = if t >= 3 { actions[t - 3] } else { 0.0 };
            sim.step(&[a], &mut r);
            expect = design_car(expect, executed);
            assert!(close(sim.pose, expect), "step {t}");
            // The state holds the last three commanded actions, oldest first.
            let want: Vec<f32> =
                (0..3).map(|k| (t + k + 1).checked_sub(3).map_or(0.0, |i| actions[i])).collect();
            assert_eq!(sim.state(), want);
        }
    }

    #[test]
    fn positive_yaw_rate_turns_right() {
        // Right of a yaw-0 robot is -x in this frame (see geometry's module docs).
        let mut sim = RobotSim::new(RobotKind::CarRightOnly, Pose::default());
        for _ in 0..4 {
            sim.step(&[2.0], &mut rng());
        }
        assert!(sim.pose.x < -0.1, "{:?}", sim.pose);
    }

    #[test]
    fn jackal_respects_acceleration_limits() {
        let mut sim = RobotSim::new(RobotKind::Jackal, Pose::default());
        sim.step(&[10.0, 10.0], &mut rng());
        let s = sim.state();
        assert!((s[0] - 0.5).abs() < 1e-6, "v after one step: {}", s[0]);
        assert!((s[1] - 1.5).abs() < 1e-6, "w after one step: {}", s[1]);
        let limited = RobotKind::JackalLimited.spec();
        assert!(
            (limited.action_high[1] - 0.4 * RobotKind::Jackal.spec().action_high[1]).abs() < 1e-6
        );
    }

    #[test]
    fn fast_drone_turns_wider_than_slow() {
        // Full turn command from straight flight: how far sideways is the drone once it has
        // turned 90 degrees? That offset is about the turning radius.
        let offset_at_quarter_turn = |kind| {
            let mut sim = RobotSim::new(kind, Pose::default());
            let mut r = rng();
            for _ in 0..200 {
                sim.step(&[1.5], &mut r);
                if sim.pose.yaw >= PI / 2.0 {
                    return sim.pose.x.abs();
                }
            }
            panic!("{kind} never turned 90 degrees");
        };
        let (slow, fast) = (
            offset_at_quarter_turn(RobotKind::DroneSlow),
            offset_at_quarter_turn(RobotKind::DroneFast),
        );
        assert!(fast > 2.0 * slow, "slow {slow:.2} m, fast {fast:.2} m");
    }

    #[test]
    fn unknown_robot_lists_valid_names() {
        let e = "tank".parse::<RobotKind>().unwrap_err().to_string();
        assert!(e.contains("tank") && e.contains("car-right-only") && e.contains("person"), "{e}");
    }

    #[test]
    fn clip_handles_nan_and_bounds() {
        let spec = RobotKind::CarRightOnly.spec();
        assert_eq!(spec.clip_action(&[-1.0]), vec![0.0]);
        assert_eq!(spec.clip_action(&[f32::NAN]), vec![PI / 3.0]);
    }
}
