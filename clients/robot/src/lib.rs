//! The adapter between the simulator's closed loop and a `hint-server`: [`GrpcPlanner`] is a
//! [`PlanSource`] that answers each observation with a Plan request through a `hint-client`
//! [`Client`] (one server or several replicas). `hint-robot` drives its fleet with it, and the
//! end-to-end tests drive theirs with the same code.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use hint_client::{Client, image, pb};
use hint_sim::closed_loop::{Observation, PlanReply, PlanSource};

/// Plans over gRPC for one robot.
pub struct GrpcPlanner {
    /// The connection (to one server, or replicas with failover).
    pub client: Client,
    /// The runtime the client's calls are driven on (from this thread, with `block_on`).
    pub runtime: tokio::runtime::Handle,
    /// The robot id the server plans for (its dynamics model and serving profile).
    pub robot: String,
    /// The planner asked for.
    pub planner: pb::PlannerKind,
    /// Samples per plan (0: the robot's served default).
    pub samples: u32,
    /// Whether the perception model takes the previous frame too.
    pub stack_previous: bool,
    /// Every backend that answered (the evaluator and the views that judged the plans; two
    /// after a GPU fallback), in the order first seen.
    pub backends: Vec<String>,
    /// Plans answered so far (shared, so that others can watch a fleet's progress).
    pub plans: Arc<AtomicUsize>,
}

impl GrpcPlanner {
    /// A planner for `robot` with MPPI at `samples` (0: the served default), single frames.
    pub fn new(client: Client, runtime: tokio::runtime::Handle, robot: &str, samples: u32) -> Self {
        Self {
            client,
            runtime,
            robot: robot.to_string(),
            planner: pb::PlannerKind::HintMppi,
            samples,
            stack_previous: false,
            backends: Vec::new(),
            plans: Arc::default(),
        }
    }
}

impl PlanSource for GrpcPlanner {
    fn plan(&mut self, obs: &Observation<'_>) -> Result<PlanReply, String> {
        let req = pb::PlanRequest {
            robot: self.robot.clone(),
            image: Some(image(obs.image.to_vec())),
            previous_image: self.stack_previous.then(|| image(obs.previous.to_vec())),
            state: obs.state.to_vec(),
            goal: Some(pb::Goal { x: obs.goal[0], y: obs.goal[1], radius: obs.goal_radius }),
            planner: self.planner as i32,
            mppi: Some(pb::MppiParams { samples: self.samples, ..Default::default() }),
            warm_start: obs.warm_start.map(<[f32]>::to_vec).unwrap_or_default(),
            seed: obs.seed,
            ..Default::default()
        };
        let reply = self
            .runtime
            .block_on(self.client.plan(req))
            .map_err(|e| format!("plan for {}: {e}", self.robot))?;
        self.plans.fetch_add(1, Ordering::SeqCst);
        if !self.backends.contains(&reply.backend) {
            self.backends.push(reply.backend.clone());
        }
        Ok(PlanReply { first_action: reply.first_action, plan: reply.actions })
    }
}
