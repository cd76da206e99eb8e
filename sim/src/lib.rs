//! `hint-sim`: the simulator that stands in for the paper's robots.
//!
//! It generates worlds of four visually distinct families ([`world`]), renders first-person
//! 54 x 96 RGB images by ray casting ([`camera`]), moves ten kinds of robot whose dynamics the
//! learner never sees ([`robot`]), collects random-walk data ([`collect`]) and stores it as
//! chunked Parquet datasets that any robot's converted logs can share ([`dataset`]).
//! [`closed_loop`] drives a robot with any planner, step by step, to a goal region ([`report`]:
//! what a fleet run reports); [`split`]
//! keeps the worlds that data come from apart from those that robots are tuned and judged on.
//!
//! Frames and units are in [`geometry`]: metres, radians, seconds; a positive yaw rate turns
//! right.

pub mod bench;
pub mod camera;
pub mod closed_loop;
pub mod collect;
pub mod dataset;
pub mod geometry;
pub mod nav;
pub mod report;
pub mod robot;
pub mod split;
pub mod texture;
pub mod viz;
pub mod world;

pub use camera::{Camera, IMAGE_BYTES, IMAGE_CHANNELS, IMAGE_HEIGHT, IMAGE_WIDTH};
pub use collect::{CollectConfig, Collector, Policy, RandomWalk};
pub use geometry::{Pose, Vec2, wrap_angle};
pub use robot::{RobotKind, RobotSim, RobotSpec};
pub use split::WorldSplit;
pub use world::{EnvKind, World};
