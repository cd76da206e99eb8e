//! What the unit tests of the benchmark's evaluator wrappers (margin, memory, reshape, risk map,
//! stride) share: the shipped models behind the CPU evaluator, the car's camera in a generated
//! room, action sequences inside the car's bounds, and one image encoded or one request
//! evaluated. Test code only.

use std::sync::Arc;

use hint_engine::eval::cpu::CpuEvaluator;
use hint_engine::eval::{
    EvalOutput, EvalRequest, Evaluator, ImageInput, PackedDynamics, Samples, views::Views,
};
use hint_engine::models::{PlanModels, default_repository};
use hint_engine::reward::Reward;
use hint_sim::{Camera, EnvKind, Pose, RobotKind, RobotSpec, World};

/// The shipped models and a CPU evaluator of their perception model.
pub struct Shipped {
    pub models: PlanModels,
    pub cpu: Arc<dyn Evaluator>,
}

impl Shipped {
    pub fn load() -> Self {
        let models = PlanModels::load(&default_repository()).expect("shipped models");
        let cpu: Arc<dyn Evaluator> = Arc::new(CpuEvaluator::new(models.perception.clone()));
        Shipped { models, cpu }
    }

    /// The car's dynamics model.
    pub fn car(&self) -> &PackedDynamics {
        &self.models.robot("car").expect("the shipped car").dynamics
    }
}

/// The car's camera in a generated room.
pub struct Room {
    pub world: World,
    spec: RobotSpec,
}

impl Room {
    pub fn new(seed: u64) -> Self {
        Room { world: World::generate(EnvKind::Room, seed), spec: RobotKind::Car.spec() }
    }

    /// A pose where the car's footprint is free, drawn with this seed.
    pub fn free_pose(&self, seed: u64) -> Pose {
        let mut rng = <rand_pcg::Pcg64 as rand::SeedableRng>::seed_from_u64(seed);
        self.world.random_free_pose(self.spec.footprint_radius, 0.0, &mut rng)
    }

    /// The car camera's image from `pose`.
    pub fn image(&self, pose: Pose) -> Vec<u8> {
        let mut im = vec![0u8; hint_sim::IMAGE_BYTES];
        Camera::new(self.spec.camera).render(&self.world, pose, self.spec.camera.height, &mut im);
        im
    }
}

/// `n` action sequences of `d`'s horizon, element `i` of the flat array `value(i)` clamped to
/// the first action dimension's bounds.
pub fn actions(d: &PackedDynamics, n: usize, value: impl Fn(usize) -> f32) -> Vec<f32> {
    (0..n * d.horizon * d.action_dim)
        .map(|i| value(i).clamp(d.action_low[0], d.action_high[0]))
        .collect()
}

/// One image (no previous one) encoded by `e`.
pub fn encode(e: &dyn Evaluator, image: &[u8]) -> Vec<f32> {
    e.encode(&[ImageInput { current: image, previous: None }]).expect("encode").remove(0)
}

/// A request of a robot whose dynamics take no state (the car's).
pub fn request<'a>(
    embedding: &'a [f32],
    dynamics: &'a PackedDynamics,
    actions: &'a [f32],
    reward: &'a Reward,
    views: Views,
) -> EvalRequest<'a> {
    EvalRequest {
        views,
        embedding,
        dynamics,
        state: &[],
        samples: Samples::Actions(actions),
        reward,
    }
}

/// One request evaluated by `e`.
pub fn evaluate(e: &dyn Evaluator, req: EvalRequest) -> EvalOutput {
    let mut out = [EvalOutput::default()];
    e.evaluate(&[req], &mut out).expect("evaluate");
    out.into_iter().next().unwrap()
}
