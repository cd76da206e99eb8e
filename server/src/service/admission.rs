//! Admission: what a request costs, which lane plans it, and whether it is admitted.
//!
//! **Cost** is counted in the units the evaluator spends: sampled sequences over the whole plan
//! (MPPI iterations, CEM rounds, the hierarchy's stages) x steps judged (a robot planned in
//! blocks judges twice the horizon) x views that judge them, plus the image encodes, in
//! **reference plans** ([`REFERENCE_SAMPLE_STEPS`]: one 4,096-sample, 10-step plan judged by one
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
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::time::{Duration, Instant};

use hint_engine::planner::PlannerSettings;
use hint_proto::v1 as pb;
use tokio::sync::oneshot;
use tonic::Status;

use super::auth::Identity;
use super::batcher::Job;
use super::convert::{self, ValidRequest};
use super::{Shared, metrics};

/// Sample-steps of a reference plan: 4,096 sequences judged over 10 steps by one view.
pub const REFERENCE_SAMPLE_STEPS: f64 = 4096.0 * 10.0;

/// Cost of encoding one view of an image, in reference plans (about 0.5 ms against a 10 ms
/// reference plan on the 2-core machine).
pub const ENCODE_COST: f64 = 0.05;

/// Longest deadline honoured: a `grpc-timeout` above it is clamped, so that no arithmetic on a
/// client's duration can overflow (`99999999999999999H` once panicked the handler).
pub const MAX_TIMEOUT: Duration = Duration::from_secs(3600);

/// The requests' two lanes (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lane {
    /// Ordinary plans, at normal priority.
    Interactive,
    /// Requests costing more than `--bulk-cost`, at the lowest priority.
    Bulk,
}

impl Lane {
    /// Name in logs and metrics.
    pub fn name(self) -> &'static str {
        match self {
            Lane::Interactive => "interactive",
            Lane::Bulk => "bulk",
        }
    }
}

/// A lane's statistics, read by admission and written by its batcher.
#[derive(Default)]
pub struct LaneStats {
    /// Running mean of the compute time per reference plan of cost, nanoseconds (0 before the
    /// first batch).
    pub ns_per_unit: AtomicU64,
    /// Requests admitted and not yet taken into a batch.
    pub waiting: AtomicUsize,
    /// Their cost, in millionths of a reference plan.
    pub waiting_cost_micro: AtomicU64,
    /// Requests admitted since the server started.
    pub admitted: AtomicU64,
    /// Running mean of a batch's compute time, nanoseconds.
    pub batch_ns: AtomicU64,
    /// Requests planned since the server started.
    pub planned: AtomicU64,
    /// Requests dropped unplanned because their caller had gone.
    pub cancelled: AtomicU64,
}

impl LaneStats {
    /// The measured compute time of `cost` reference plans (zero before the first batch).
    pub fn estimate(&self, cost: f64) -> Duration {
        Duration::from_nanos((self.ns_per_unit.load(Ordering::Relaxed) as f64 * cost) as u64)
    }

    /// Folds a batch of `cost` that took `took` into the running mean.
    pub fn record(&self, cost: f64, took: Duration) {
        if cost <= 0.0 {
            return;
        }
        let mean = |slot: &AtomicU64, ns: u64| {
            let old = slot.load(Ordering::Relaxed);
            slot.store(if old == 0 { ns } else { (old * 7 + ns) / 8 }, Ordering::Relaxed);
        };
        mean(&self.ns_per_unit, (took.as_nanos() as f64 / cost) as u64);
        mean(&self.batch_ns, took.as_nanos() as u64);
    }

    /// Cost waiting now, reference plans.
    pub fn waiting_cost(&self) -> f64 {
        self.waiting_cost_micro.load(Ordering::Relaxed) as f64 * 1e-6
    }
}

/// A request's cost in reference plans (module docs) under its planner `settings`.
pub fn cost(r: &ValidRequest, settings: &PlannerSettings) -> f64 {
    let views = r.views().and(r.served.views).count() as f64;
    let encoded = r.served.views.count() as f64;
    let horizon = r.robot.planned(r.in_blocks).horizon as f64;
    let sample_steps = settings.samples_per_plan() as f64 * horizon * views;
    sample_steps / REFERENCE_SAMPLE_STEPS + ENCODE_COST * encoded
}

/// The samples per round of `settings` (MPPI's samples; CEM's later rounds).
pub fn samples_of(settings: &PlannerSettings) -> usize {
    match settings {
        PlannerSettings::Mppi(c) | PlannerSettings::Hierarchy(c) => c.samples,
        PlannerSettings::Cem(c) => c.samples,
    }
}

/// `settings` with its samples scaled by `factor` (rounded down to a multiple of 64, at least
/// `floor`, never more than they were): the anytime plan of an overloaded server.
pub fn scaled(settings: &PlannerSettings, factor: f64, floor: usize) -> PlannerSettings {
    let scale = |n: usize| -> usize {
        let want = ((n as f64 * factor) as usize / 64) * 64;
        want.max(floor).min(n)
    };
    match settings {
        PlannerSettings::Mppi(c) => PlannerSettings::Mppi(hint_engine::planner::MppiConfig {
            samples: scale(c.samples),
            ..c.clone()
        }),
        PlannerSettings::Hierarchy(c) => {
            PlannerSettings::Hierarchy(hint_engine::planner::MppiConfig {
                samples: scale(c.samples),
                ..c.clone()
            })
        }
        PlannerSettings::Cem(c) => {
            let samples = scale(c.samples);
            PlannerSettings::Cem(hint_engine::planner::CemConfig {
                first_samples: scale(c.first_samples).max(samples),
                samples,
                elites: c.elites.min(samples / 2).max(2),
                ..c.clone()
            })
        }
    }
}

/// `name` cut to 64 characters for a message (a 100 KB robot name was once echoed whole).
pub fn shown(name: &str) -> String {
    const MAX: usize = 64;
    match name.char_indices().nth(MAX) {
        Some((end, _)) => format!("{}... ({} bytes)", &name[..end], name.len()),
        None => name.to_string(),
    }
}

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
        let (tx, rx) = oneshot::channel();
        let job = Job {
            request,
            deadline,
            admitted,
            owner: identity.key.clone(),
            cost,
            exact,
            reply: tx,
            _share: share,
        };
        self.enqueue(lane, &stats, job)?;
        drop(_enter);
        match rx.await {
            Ok(r) => r,
            Err(_) => Err(Status::internal("the planner dropped the request")),
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaled_samples_keep_the_floor_and_never_grow() {
        let s = PlannerSettings::of(hint_engine::planner::PlannerKind::HintMppi, 4096);
        assert_eq!(samples_of(&scaled(&s, 0.5, 256)), 2048);
        assert_eq!(samples_of(&scaled(&s, 0.01, 256)), 256, "the floor");
        assert_eq!(samples_of(&scaled(&s, 3.0, 256)), 4096, "never more than asked");
        let small = PlannerSettings::of(hint_engine::planner::PlannerKind::HintMppi, 128);
        assert_eq!(samples_of(&scaled(&small, 0.5, 256)), 128, "below the floor already: kept");
        let cem = PlannerSettings::of(hint_engine::planner::PlannerKind::HintCem, 4096);
        let PlannerSettings::Cem(c) = scaled(&cem, 0.25, 256) else { panic!("a CEM plan") };
        assert_eq!((c.first_samples, c.samples), (2048, 1024));
        assert!(c.elites <= c.samples / 2);
    }

    #[test]
    fn long_names_are_cut_in_messages() {
        let long = "r".repeat(100_000);
        let s = shown(&long);
        assert!(s.len() < 100, "{s}");
        assert!(s.ends_with("(100000 bytes)"));
        assert_eq!(shown("jackal"), "jackal");
    }

    #[test]
    fn lane_estimates_are_per_unit_of_cost() {
        let l = LaneStats::default();
        assert_eq!(l.estimate(10.0), Duration::ZERO, "nothing measured yet");
        l.record(4.0, Duration::from_millis(40));
        assert_eq!(l.estimate(1.0), Duration::from_millis(10));
        assert_eq!(l.estimate(0.25), Duration::from_micros(2500));
    }
}
