//! Admission: what a request costs, which lane plans it, and whether it is admitted.
//!
//! **Cost** is counted in the units the evaluator spends: sampled sequences over the whole plan
//! (MPPI iterations, CEM rounds, the hierarchy's stages) x steps judged (a robot planned in
//! blocks judges twice the horizon) x views that judge them, plus the image encodes, in
//! **reference plans** ([`super::cost::REFERENCE_SAMPLE_STEPS`]: one 4,096-sample, 10-step plan judged by one
//! view). A default request costs about 1; the largest the defaults allow
//! (`--max-request-cost`) 17.
//!
//! Every check that can refuse a request does so here, before it costs compute: the per-request
//! cost cap, the deadline (its budget against the lane's measured time per unit, at the
//! fewest samples it may be planned with), the identity's rate, its share of the queue (in
//! requests and in cost) and the queue's bound (in requests and in cost).
//!
//! **Lanes.** Requests costing more than `--bulk-cost` wait in the bulk lane, planned by their
//! own batcher on worker threads at the lowest OS priority, so that a heavy request never holds
//! up a robot's ordinary plan: the interactive lane takes the CPU whenever it has work.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{SyncSender, TrySendError};
use std::time::{Duration, Instant};

use hint_proto::v1 as pb;
use tokio::sync::oneshot;
use tonic::Status;

use super::auth::Identity;
use super::batcher::{Job, fixed_cost};
use super::capture::{self, CapturedPlan, Event};
use super::convert::{self, shown};
use super::cost::{Lane, LaneStats, cost, samples_of, scaled};
use super::{Shared, metrics};

/// Longest deadline honoured: a `grpc-timeout` above it is clamped, so that no arithmetic on a
/// client's duration can overflow (`99999999999999999H` once panicked the handler).
pub const MAX_TIMEOUT: Duration = Duration::from_secs(3600);

/// The queues the lanes' batchers drain.
pub struct Queues {
    /// The interactive lane's channel (`None` once the server shuts down).
    pub interactive: Option<SyncSender<Job>>,
    /// The bulk lane's channel.
    pub bulk: Option<SyncSender<Job>>,
}

impl Shared {
    /// The lane statistics of `lane`.
    pub(super) fn lane(&self, lane: Lane) -> &Arc<LaneStats> {
        match lane {
            Lane::Interactive => &self.interactive,
            Lane::Bulk => &self.bulk,
        }
    }

    /// Validates, admits and waits for one request of `identity`.
    pub(super) async fn plan(
        &self,
        identity: &Identity,
        req: pb::PlanRequest,
        timeout: Option<Duration>,
    ) -> Result<pb::PlanResponse, Status> {
        let reply = self.plan_inner(identity, req, timeout).await;
        metrics::request(
            &identity.name,
            reply.as_ref().map_or_else(Status::code, |_| tonic::Code::Ok),
        );
        reply
    }

    async fn plan_inner(
        &self,
        identity: &Identity,
        req: pb::PlanRequest,
        timeout: Option<Duration>,
    ) -> Result<pb::PlanResponse, Status> {
        let admitted = Instant::now();
        let exact = req.exact_samples;
        let goal = req.goal.as_ref().map_or([0.0; 3], |g| [g.x, g.y, g.radius]);
        let served = self.served.load_full();
        let request = convert::validate(req, &served, &self.config).inspect_err(|s| {
            metrics::rejected(if s.code() == tonic::Code::NotFound {
                "not_found"
            } else {
                "invalid"
            });
        })?;
        let span = tracing::info_span!("plan", robot = %shown(&request.robot.robot), request_id = %shown(&request.request_id));
        let _enter = span.enter();
        let c = &self.config;
        let cost = cost(&request, &request.planner);
        if cost > c.max_request_cost {
            metrics::rejected("request_cost");
            return Err(Status::resource_exhausted(format!(
                "the request costs {cost:.1} reference plans ({} sequences x {} steps x {} views), \
                 above --max-request-cost {}",
                request.planner.samples_per_plan(),
                request.robot.planned(request.in_blocks).horizon,
                request.views().and(served.views).count(),
                c.max_request_cost
            )));
        }
        let lane = if cost > c.bulk_cost { Lane::Bulk } else { Lane::Interactive };
        let stats = self.lane(lane).clone();
        // Clamped, so the deadline arithmetic cannot overflow; a margin before the transport's
        // own timeout fires.
        let timeout = timeout.map(|t| t.min(MAX_TIMEOUT));
        let deadline = timeout.map(|t| admitted + t.saturating_sub(Duration::from_micros(500)));
        if let Some(t) = timeout {
            // The least this request can be planned in: at the floor of samples unless it asked
            // for exactly its own.
            let least = if exact {
                cost
            } else {
                cost.min(self::cost(&request, &scaled(&request.planner, 0.0, c.min_samples)))
            };
            let need = stats.estimate(least);
            if t < need {
                metrics::rejected("deadline");
                return Err(Status::deadline_exceeded(format!(
                    "the deadline ({} µs) is shorter than this request takes here (~{} µs at \
                     {} samples{})",
                    t.as_micros(),
                    need.as_micros(),
                    if exact {
                        samples_of(&request.planner)
                    } else {
                        c.min_samples.min(samples_of(&request.planner))
                    },
                    if exact { ", exact_samples" } else { ", the fewest it may be planned with" }
                )));
            }
        }
        let rate = c.max_rate_per_identity;
        if rate > 0.0 && !self.rates.try_take(&identity.key, rate) {
            metrics::rejected("identity_rate");
            return Err(Status::resource_exhausted(format!(
                "'{}' asks for more than {rate} plans per second (--max-rate-per-identity)",
                shown(&identity.name)
            )));
        }
        // This identity's share of the queue, in requests and in cost: held by the job until it
        // is answered or dropped, so that a cancelled request keeps counting until the batcher
        // has thrown it away.
        let Some(share) = self.shares.try_take(
            &identity.key,
            c.max_queued_per_identity,
            cost,
            c.max_queued_cost_per_identity,
        ) else {
            metrics::rejected("identity_overload");
            return Err(Status::resource_exhausted(format!(
                "'{}' already has {} requests ({:.1} reference plans of cost) waiting \
                 (--max-queued-per-identity {}, --max-queued-cost-per-identity {}); wait for \
                 their answers",
                shown(&identity.name),
                self.shares.held(&identity.key),
                self.shares.held_cost(&identity.key),
                c.max_queued_per_identity,
                c.max_queued_cost_per_identity
            )));
        };
        // Capture: the image and state of a sampled plan are kept for the writer.
        let kept = self.capture.as_ref().and_then(|c| {
            let starts = c.select(&identity.key, &request.robot.robot)?;
            Some((starts, request.image.clone(), request.state.clone(), request.robot.clone()))
        });
        let (tx, rx) = oneshot::channel();
        let fixed_cost = fixed_cost(&request, cost, exact);
        let job = Job {
            request,
            deadline,
            admitted,
            owner: identity.key.clone(),
            cost,
            fixed_cost,
            exact,
            reply: tx,
            _share: share,
        };
        self.enqueue(lane, &stats, job)?;
        drop(_enter);
        let mut reply = match rx.await {
            Ok(r) => r?,
            Err(_) => return Err(Status::internal("the planner dropped the request")),
        };
        if let Some(c) = &self.capture {
            let dim = reply.action_dim as usize;
            reply.plan_id = c.issue(&identity.key, kept.is_some(), dim);
            if let Some((starts_episode, image, state, robot)) = kept {
                let hw = served.models.perception.image_hw;
                c.send(Event::Plan(Box::new(CapturedPlan {
                    plan_id: reply.plan_id.clone(),
                    owner: identity.key.clone(),
                    meta: Arc::new(capture::robot_meta(&robot, [hw[0], hw[1], 3])),
                    starts_episode,
                    segment: c.config().segment,
                    image,
                    state,
                    goal,
                    actions: reply.actions.clone(),
                    collision: reply.collision_probabilities.clone(),
                    perception_version: reply.perception_version.clone(),
                    dynamics_version: reply.dynamics_version.clone(),
                })));
            }
        }
        Ok(reply)
    }

    /// Puts an admitted job on its lane's queue, unless the queue is full (in requests or cost).
    fn enqueue(&self, lane: Lane, stats: &LaneStats, job: Job) -> Result<(), Status> {
        let c = &self.config;
        let queues = self.queues.lock().map_err(|_| Status::internal("queue lock poisoned"))?;
        let queue = match lane {
            Lane::Interactive => queues.interactive.as_ref(),
            Lane::Bulk => queues.bulk.as_ref(),
        };
        let Some(queue) = queue else {
            return Err(Status::unavailable("the server is shutting down"));
        };
        let waiting = self.interactive.waiting.load(Ordering::Relaxed)
            + self.bulk.waiting.load(Ordering::Relaxed);
        let waiting_cost = self.interactive.waiting_cost() + self.bulk.waiting_cost();
        let cost_micro = (job.cost * 1e6) as u64;
        let full = waiting >= c.max_queue || waiting_cost + job.cost > c.max_queue_cost;
        // The batcher drains the channel into its fair queue, so the channel alone does not
        // bound what waits: count it.
        stats.waiting.fetch_add(1, Ordering::Relaxed);
        stats.waiting_cost_micro.fetch_add(cost_micro, Ordering::Relaxed);
        let sent = if full { Err(TrySendError::Full(job)) } else { queue.try_send(job) };
        if sent.is_err() {
            stats.waiting.fetch_sub(1, Ordering::Relaxed);
            stats.waiting_cost_micro.fetch_sub(cost_micro, Ordering::Relaxed);
        }
        match sent {
            Ok(()) => {
                stats.admitted.fetch_add(1, Ordering::Relaxed);
                Ok(())
            }
            Err(TrySendError::Full(_)) => {
                metrics::rejected("overload");
                Err(Status::resource_exhausted(format!(
                    "the planning queue is full ({waiting} requests, {waiting_cost:.1} reference \
                     plans of cost; --max-queue {}, --max-queue-cost {}); try again shortly",
                    c.max_queue, c.max_queue_cost
                )))
            }
            Err(TrySendError::Disconnected(_)) => {
                Err(Status::unavailable("the planner is not running"))
            }
        }
    }
}
