//! The adapter between the simulator's closed loop and a `hint-server`: [`GrpcPlanner`] is a
//! [`PlanSource`] that answers each observation with a Plan request through a `hint-client`
//! [`Client`] (one server or several replicas). `hint-robot` drives its fleet with it, and the
//! end-to-end tests drive theirs with the same code. [`OutcomeReporter`] turns the rows of a
//! recorded drive into outcome reports (the Report RPC), as a real robot reports from its bump
//! sensor and odometry.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use hint_client::{Client, ClientError, Reporter, image, pb};
use hint_sim::closed_loop::{Observation, PlanReply, PlanSource};
use hint_sim::dataset::Step;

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
    /// Where each answered plan's id goes, in order (for the robot's outcome reports).
    pub plan_ids: Option<std::sync::mpsc::Sender<String>>,
    /// Every perception model version that answered, in the order first seen.
    pub versions: Vec<String>,
    /// Answers the server planned with fewer samples than asked (`degraded`: it was loaded).
    pub degraded: usize,
    /// The samples each answer was planned with (`round_samples`), in order.
    pub samples_used: Vec<u32>,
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
            plan_ids: None,
            versions: Vec::new(),
            degraded: 0,
            samples_used: Vec::new(),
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
        self.degraded += usize::from(reply.degraded);
        self.samples_used.push(reply.round_samples);
        if let Some(ids) = &self.plan_ids {
            let _ = ids.send(reply.plan_id.clone());
        }
        if !self.versions.contains(&reply.perception_version) {
            self.versions.push(reply.perception_version.clone());
        }
        if !self.backends.contains(&reply.backend) {
            self.backends.push(reply.backend.clone());
        }
        Ok(PlanReply { first_action: reply.first_action, plan: reply.actions })
    }
}

/// Reports each executed step of a drive: feed it every recorded row of the episode
/// ([`hint_sim::closed_loop::run_episode_recorded`]); it pairs each row with the id of the plan
/// it executed and reports it once the next row says whether the step ended in a bump.
pub struct OutcomeReporter {
    reporter: Reporter,
    runtime: tokio::runtime::Handle,
    ids: std::sync::mpsc::Receiver<String>,
    pending: Option<pb::StepReport>,
}

impl OutcomeReporter {
    /// Reports the plans `planner` makes from now on.
    pub fn new(planner: &mut GrpcPlanner) -> Self {
        let (tx, ids) = std::sync::mpsc::channel();
        planner.plan_ids = Some(tx);
        let reporter = planner.client.reporter();
        Self { reporter, runtime: planner.runtime.clone(), ids, pending: None }
    }

    /// Takes the next recorded row (blocking on the runtime while a report is sent).
    ///
    /// # Errors
    /// The report stream's status (PERMISSION_DENIED, or FAILED_PRECONDITION from a server
    /// that does not capture).
    pub fn row(&mut self, row: &Step) -> Result<(), ClientError> {
        if let Some(mut p) = self.pending.take() {
            p.collision = row.done && row.collision;
            // The simulator starts its next episode elsewhere.
            p.episode_end = row.done;
            self.runtime.block_on(self.reporter.send(p))?;
        }
        if !row.done {
            self.pending = Some(pb::StepReport {
                plan_id: self.ids.try_recv().unwrap_or_default(),
                action: row.action.clone(),
                dx: row.pose_change.x,
                dy: row.pose_change.y,
                dyaw: row.pose_change.yaw,
                collision: false,
                episode_end: false,
            });
        }
        Ok(())
    }

    /// Closes the reports and returns the server's tally.
    ///
    /// # Errors
    /// The stream's status.
    pub fn finish(self) -> Result<pb::ReportSummary, ClientError> {
        self.runtime.block_on(self.reporter.finish())
    }
}
