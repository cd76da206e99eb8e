//! Dynamic batching, one batcher per lane ([`super::cost::Lane`]): admitted requests wait in
//! a bounded queue; the lane's worker thread takes the first, gathers whoever else arrives
//! within `max_queue_delay` (up to `max_batch`, and only while requests keep arriving less than
//! `batch_gap` apart; a first request that came after the lane sat idle for longer than a gap
//! is planned at once with whatever is queued), and fills the batch **fairly by cost over
//! identities**: one request of each identity in turn, a heavy one only once its identity has
//! waited as many turns as it costs reference plans, so a robot that floods the queue waits
//! behind its own requests and a heavy identity gets no more compute per turn than a light one.
//! It encodes all their images in one call and plans every group of requests with the same
//! planner settings in one evaluator pass: robots of different kinds together, each request
//! with its own dynamics model.
//!
//! Before planning, requests whose caller has gone (cancelled, disconnected, timed out) are
//! dropped without costing compute, and the batch is fitted to its deadlines: when the lane's
//! measured time per unit of cost says the batch would finish after a request's deadline, or
//! that the requests still queued behind it would finish after theirs, the requests that may be
//! degraded are planned with fewer samples (down to `--min-samples`; the queue's cut is shared
//! with the batch, so an overloaded lane degrades every plan a little before the queue's last
//! ones are lost), and those of the batch that cannot be met even so (or asked for
//! `exact_samples`) are answered DEADLINE_EXCEEDED. A degraded plan says so in its response (`degraded`,
//! `requested_samples`). Each request is planned with the model snapshot it was validated
//! against (a reload meanwhile splits the batch by snapshot); a backend failure is logged once
//! per batch and answered UNAVAILABLE or INTERNAL ([`convert::backend_status`]).

use std::collections::{HashMap, VecDeque};
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError};
use std::time::{Duration, Instant};

use hint_engine::eval::{Evaluator, ImageInput};
use hint_engine::planner::{self, PlanRequest, PlannerSettings};
use hint_proto::v1 as pb;
use tokio::sync::oneshot;
use tonic::Status;

use super::auth::Share;
use super::convert::{self, Timings, ValidRequest};
use super::cost::{self, Lane, LaneStats};
use super::metrics as m;

/// One admitted request.
pub struct Job {
    /// The validated request.
    pub request: ValidRequest,
    /// Answer it by then or not at all.
    pub deadline: Option<Instant>,
    /// When it was admitted.
    pub admitted: Instant,
    /// Whose it is (the fairness key of [`super::auth::Identity`]).
    pub owner: String,
    /// Its cost, reference plans ([`cost::cost`]).
    pub cost: f64,
    /// The part of `cost` that does not shrink with its samples: its encodes, or all of it
    /// with `exact` ([`fixed_cost`]).
    pub fixed_cost: f64,
    /// Planned with exactly its samples or not at all (`exact_samples`).
    pub exact: bool,
    /// Where the answer goes.
    pub reply: oneshot::Sender<Result<pb::PlanResponse, Status>>,
    /// Its identity's share of the queue, given back when the job is dropped.
    pub _share: Share,
}

impl Job {
    /// Whether nobody waits for the answer any more.
    fn cancelled(&self) -> bool {
        self.reply.is_closed()
    }

    /// Answers the job, its identity's share given back first: a robot that sends its next
    /// request the moment this answer arrives finds its share free.
    fn answer(self, r: Result<pb::PlanResponse, Status>) {
        let Job { reply, _share, .. } = self;
        drop(_share);
        let _ = reply.send(r);
    }
}

/// A lane's batching settings.
#[derive(Clone, Copy, Debug)]
pub struct Batching {
    /// Most requests in one batch.
    pub max_batch: usize,
    /// Longest a request waits for others to join.
    pub delay: Duration,
    /// A quiet gap this long ends the gathering.
    pub gap: Duration,
    /// Fewest samples a degraded plan is made with.
    pub min_samples: usize,
}

/// Admitted requests by owner, served in turn with a deficit counter per owner (deficit round
/// robin on cost, one request per owner per turn).
struct Fair<T> {
    queues: HashMap<String, VecDeque<T>>,
    /// Owners with waiting requests, next first.
    order: VecDeque<String>,
    /// Turns' worth of cost each owner has waited for its next request.
    deficit: HashMap<String, f64>,
    len: usize,
}

impl<T> Default for Fair<T> {
    fn default() -> Self {
        Self {
            queues: Default::default(),
            order: Default::default(),
            deficit: Default::default(),
            len: 0,
        }
    }
}

/// Cost an owner may take per turn, reference plans.
const QUANTUM: f64 = 1.0;

impl<T> Fair<T> {
    fn push_for(&mut self, owner: String, j: T) {
        let q = self.queues.entry(owner.clone()).or_default();
        if q.is_empty() {
            self.order.push_back(owner);
        }
        q.push_back(j);
        self.len += 1;
    }

    /// Up to `n` requests, one per owner per turn; an owner whose next request costs more than
    /// it has waited for is passed over this turn (its wait counts towards the next).
    fn take(&mut self, n: usize, cost: impl Fn(&T) -> f64) -> Vec<T> {
        let mut out = Vec::new();
        // Every owner is passed over at most `ceil(cost / QUANTUM)` turns, so this ends.
        while out.len() < n {
            let Some(owner) = self.order.pop_front() else { break };
            let Some(q) = self.queues.get_mut(&owner) else { continue };
            let Some(head) = q.front() else {
                self.queues.remove(&owner);
                continue;
            };
            let waited = self.deficit.get(&owner).copied().unwrap_or(0.0) + QUANTUM;
            if cost(head) <= waited {
                let j = q.pop_front().expect("a head");
                self.len -= 1;
                self.deficit.remove(&owner);
                out.push(j);
            } else {
                self.deficit.insert(owner.clone(), waited);
            }
            if q.is_empty() {
                self.queues.remove(&owner);
                self.deficit.remove(&owner);
            } else {
                self.order.push_back(owner);
            }
        }
        out
    }

    /// Removes the entries `gone` says nobody waits for; returns them.
    fn purge(&mut self, gone: impl Fn(&T) -> bool) -> Vec<T> {
        let mut out = Vec::new();
        for q in self.queues.values_mut() {
            let (keep, drop): (VecDeque<T>, VecDeque<T>) = q.drain(..).partition(|j| !gone(j));
            *q = keep;
            out.extend(drop);
        }
        self.len -= out.len();
        self.queues.retain(|_, q| !q.is_empty());
        let queues = &self.queues;
        self.order.retain(|o| queues.contains_key(o));
        out
    }
}

impl Fair<Job> {
    fn push(&mut self, j: Job) {
        let owner = j.owner.clone();
        self.push_for(owner, j);
    }

    /// What still waits ([`Backlog`]).
    fn backlog(&self) -> Backlog {
        self.queues.values().flatten().fold(Backlog::default(), |b, j| Backlog {
            cost: b.cost + j.cost,
            fixed: b.fixed + j.fixed_cost,
            tightest: match (b.tightest, j.deadline) {
                (Some(a), Some(d)) => Some(a.min(d)),
                (a, d) => a.or(d),
            },
        })
    }
}

/// The part of a request's cost that does not shrink with its samples: its encodes, or all of
/// `cost` when it asked for exact samples. Computed once, at admission.
pub fn fixed_cost(request: &ValidRequest, cost: f64, exact: bool) -> f64 {
    if exact { cost } else { cost::cost(request, &cost::scaled(&request.planner, 0.0, 0)) }
}

/// The requests waiting behind a batch when it is planned: their cost at the samples they asked
/// for, the part of it that does not shrink with samples, and their tightest deadline. A batch
/// is degraded for them too (`fit`): when the queue has grown so long that it cannot be planned
/// in full by its own deadlines, this batch and the queue share the cut, instead of this batch
/// planning in full and the requests at the queue's end missing their deadlines even at the
/// floor.
#[derive(Clone, Copy, Debug, Default)]
struct Backlog {
    cost: f64,
    fixed: f64,
    tightest: Option<Instant>,
}

/// Gives a job's place in the lane's waiting count back.
fn left_queue(stats: &LaneStats, j: &Job) {
    stats.waiting.fetch_sub(1, Ordering::Relaxed);
    stats.waiting_cost_micro.fetch_sub((j.cost * 1e6) as u64, Ordering::Relaxed);
}

/// Answers nothing for cancelled jobs: counts them and drops them (their shares go back).
fn drop_cancelled(lane: Lane, stats: &LaneStats, jobs: Vec<Job>) {
    for j in jobs {
        left_queue(stats, &j);
        stats.cancelled.fetch_add(1, Ordering::Relaxed);
        m::cancelled(lane.name());
    }
}

/// Runs `lane`'s batcher until every sender is dropped, then answers what is left and returns.
pub fn run(rx: Receiver<Job>, lane: Lane, b: Batching, stats: Arc<LaneStats>) {
    let mut fair = Fair::default();
    let mut open = true;
    loop {
        // How long the batcher sat idle before this batch's first request came (none when
        // requests were already waiting).
        let mut idle = None;
        if fair.len == 0 {
            let since = Instant::now();
            match rx.recv() {
                Ok(j) => fair.push(j),
                Err(_) => break,
            }
            idle = Some(since.elapsed());
        }
        open = gather(&rx, &b, idle, open, fair.len, |j| {
            fair.push(j);
            fair.len
        });
        drop_cancelled(lane, &stats, fair.purge(Job::cancelled));
        let jobs = fair.take(b.max_batch, |j| j.cost);
        for j in &jobs {
            left_queue(&stats, j);
        }
        let backlog = fair.backlog();
        let t0 = Instant::now();
        let cost = run_batch(jobs, backlog, lane, &b, &stats);
        let took = t0.elapsed();
        stats.record(cost, took);
        m::busy(lane.name(), took);
        if !open && fair.len == 0 {
            break;
        }
    }
}

/// Gathers a batch behind its first request: everything already queued, then whoever arrives
/// within the window (`b.delay`, up to `b.max_batch`) while requests keep coming less than
/// `b.gap` apart. A first request that ended an idle wait longer than the gap (`idle`) came
/// to a lightly loaded lane: nobody arrived for a whole gap before it, so waiting would add
/// the gap to its latency and gather nobody, and it is planned at once with what is queued.
/// `len` requests are gathered already; `push` adds one and returns how many there are then.
/// Returns whether the channel is still open.
fn gather<T>(
    rx: &Receiver<T>,
    b: &Batching,
    idle: Option<Duration>,
    mut open: bool,
    mut len: usize,
    mut push: impl FnMut(T) -> usize,
) -> bool {
    let until = Instant::now() + b.delay;
    while open {
        match rx.try_recv() {
            Ok(j) => len = push(j),
            Err(TryRecvError::Empty) => break,
            Err(TryRecvError::Disconnected) => open = false,
        }
    }
    if idle.is_some_and(|w| w > b.gap) {
        return open;
    }
    while open && len < b.max_batch {
        let now = Instant::now();
        if now >= until {
            break;
        }
        // Wait for the next request only while requests keep coming: a quiet gap ends the
        // batch early, so fewer robots than `max_batch` do not pay the whole window.
        match rx.recv_timeout((until - now).min(b.gap)) {
            Ok(j) => len = push(j),
            Err(RecvTimeoutError::Timeout) => break,
            Err(RecvTimeoutError::Disconnected) => open = false,
        }
    }
    open
}

/// Share of a batch's tightest remaining deadline its estimated compute may fill when it is
/// fitted to it: half, because the time per unit of cost is a running mean over whole batches
/// and a loaded machine's next batch can take half as long again; a missed deadline costs the
/// robot its plan, a few samples fewer only a little of its quality.
const FIT_MARGIN: f64 = 0.5;

/// A job fitted to its deadline: the settings it is planned with.
struct Fitted {
    job: Job,
    settings: PlannerSettings,
    cost: f64,
}

/// Work in reference plans of cost: the part that does not shrink with samples (encodes, exact
/// requests) and the part in proportion to them.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Work {
    fixed: f64,
    scalable: f64,
}

/// The factor the samples of `work`'s scalable part are scaled by so that it fits `budget` (1
/// when it fits as asked); `None` when it would not fit with no samples at all.
fn factor_for(stats: &LaneStats, budget: Duration, work: Work) -> Option<f64> {
    let Work { fixed, scalable } = work;
    if stats.estimate(fixed + scalable) <= budget {
        return Some(1.0);
    }
    let per_unit = stats.estimate(1.0).as_secs_f64().max(1e-9);
    let room = budget.as_secs_f64() / per_unit;
    (scalable > 0.0 && room > fixed).then(|| (room - fixed) / scalable)
}

/// The factor a batch's degradable samples are scaled by (at most 1 meaning as asked; the
/// floor is applied after): the batch must fit `own`, its tightest deadline's budget, and
/// should, with the `behind` queue, fit `queue`, the queue's tightest budget, the cut shared
/// alike. Where even no samples would not save the queue, 0 (this batch at the floor helps it
/// most). `None`: the batch cannot meet its own deadline even with no samples.
fn batch_factor(
    stats: &LaneStats,
    own: Option<Duration>,
    queue: Option<Duration>,
    batch: Work,
    behind: Work,
) -> Option<f64> {
    let own = match own {
        None => 1.0,
        Some(budget) => factor_for(stats, budget, batch)?,
    };
    let all =
        Work { fixed: batch.fixed + behind.fixed, scalable: batch.scalable + behind.scalable };
    let queue = queue.map_or(1.0, |budget| factor_for(stats, budget, all).unwrap_or(0.0));
    Some(own.min(queue))
}

/// Fits a batch to its deadlines (module docs) and to the [`Backlog`] behind it: returns the
/// jobs to plan with their settings, and answers the others DEADLINE_EXCEEDED.
fn fit(
    jobs: Vec<Job>,
    backlog: Backlog,
    lane: Lane,
    b: &Batching,
    stats: &LaneStats,
) -> Vec<Fitted> {
    let now = Instant::now();
    let mut live: Vec<Fitted> = jobs
        .into_iter()
        .map(|job| Fitted { settings: job.request.planner.clone(), cost: job.cost, job })
        .collect();
    // The time per unit of cost is measured on whole batches and a smaller plan pays relatively
    // more overhead: aim below the budgets.
    let budget_until = |d: Instant| d.saturating_duration_since(now).mul_f64(FIT_MARGIN);
    loop {
        let (mut fixed, mut scalable) = (0.0, 0.0);
        for f in &live {
            let at_zero = f.job.fixed_cost;
            fixed += at_zero;
            scalable += f.job.cost - at_zero;
        }
        let own = live.iter().filter_map(|f| f.job.deadline).min().map(budget_until);
        let queue = backlog.tightest.map(budget_until);
        let batch = Work { fixed, scalable };
        let behind = Work { fixed: backlog.fixed, scalable: backlog.cost - backlog.fixed };
        if let Some(factor) = batch_factor(stats, own, queue, batch, behind) {
            if factor >= 1.0 {
                return live;
            }
            // The floor and the rounding to whole blocks of samples can leave it a little
            // over its own budget: a few tries, each a tenth lower.
            let mut factor = factor;
            for _ in 0..4 {
                let fitted: Vec<(PlannerSettings, f64)> = live
                    .iter()
                    .map(|f| {
                        if f.job.exact {
                            (f.settings.clone(), f.cost)
                        } else {
                            let s = cost::scaled(&f.job.request.planner, factor, b.min_samples);
                            let c = cost::cost(&f.job.request, &s);
                            (s, c)
                        }
                    })
                    .collect();
                if own
                    .is_none_or(|budget| stats.estimate(fitted.iter().map(|x| x.1).sum()) <= budget)
                {
                    for (f, (s, c)) in live.iter_mut().zip(fitted) {
                        (f.settings, f.cost) = (s, c);
                    }
                    return live;
                }
                factor *= 0.9;
            }
        }
        // Even at the floor the batch cannot meet its tightest deadline: answer that request
        // now (it could not be met) and fit the rest again.
        let (tightest, _) = live
            .iter()
            .enumerate()
            .filter_map(|(i, f)| f.job.deadline.map(|d| (i, d)))
            .min_by_key(|&(_, d)| d)
            .expect("a deadline set the budget");
        let f = live.remove(tightest);
        m::rejected("deadline");
        let waited = now.duration_since(f.job.admitted).as_millis();
        let least = if f.job.exact {
            f.job.cost
        } else {
            cost::cost(&f.job.request, &cost::scaled(&f.job.request.planner, 0.0, b.min_samples))
        };
        let why = if f.job.exact {
            " at exactly its samples (exact_samples)"
        } else {
            " even at --min-samples"
        };
        f.job.answer(Err(Status::deadline_exceeded(format!(
            "the deadline cannot be met: the request waited {waited} ms in the {} lane and needs \
             ~{} ms{why}",
            lane.name(),
            stats.estimate(least).as_millis(),
        ))));
        if live.is_empty() {
            return live;
        }
    }
}

/// Runs a batch (module docs); returns the cost it planned.
fn run_batch(jobs: Vec<Job>, backlog: Backlog, lane: Lane, b: &Batching, stats: &LaneStats) -> f64 {
    let live = fit(jobs, backlog, lane, b, stats);
    if live.is_empty() {
        return 0.0;
    }
    m::batch_size(live.len());
    let batch = live.len();
    stats.planned.fetch_add(batch as u64, Ordering::Relaxed);
    let cost = live.iter().map(|f| f.cost).sum();
    // Requests validated against different snapshots (a reload in between) are planned apart.
    let mut snapshots: Vec<Vec<Fitted>> = Vec::new();
    for f in live {
        match snapshots
            .iter_mut()
            .find(|g| Arc::ptr_eq(&g[0].job.request.served, &f.job.request.served))
        {
            Some(g) => g.push(f),
            None => snapshots.push(vec![f]),
        }
    }
    for group in snapshots {
        let requests: Vec<Planned<'_>> = group
            .iter()
            .map(|f| Planned {
                request: &f.job.request,
                settings: &f.settings,
                admitted: f.job.admitted,
            })
            .collect();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| plan_batch(&requests, batch)));
        let replies = match result {
            Ok(replies) => replies,
            Err(_) => {
                tracing::error!(
                    requests = group.len(),
                    "a batch panicked; its requests are answered INTERNAL and the server goes on"
                );
                vec![Err(Status::internal("the planner failed on this batch")); group.len()]
            }
        };
        for (f, r) in group.into_iter().zip(replies) {
            f.job.answer(r);
        }
    }
    cost
}

/// A request as planned: its settings may be degraded from what it asked for.
pub struct Planned<'a> {
    /// The validated request.
    pub request: &'a ValidRequest,
    /// The settings it is planned with.
    pub settings: &'a PlannerSettings,
    /// When it was admitted.
    pub admitted: Instant,
}

/// Plans requests of one snapshot, as the batcher does: one encode call, one batched plan per
/// group of equal settings; `batch` is the size reported back. Public for the fuzz tests, which
/// drive decode, validation and planning without a socket.
///
/// # Panics
/// When `jobs` is empty or mixes snapshots (the batcher never does either).
pub fn plan_batch(jobs: &[Planned<'_>], batch: usize) -> Vec<Result<pb::PlanResponse, Status>> {
    assert!(
        jobs.iter().all(|j| Arc::ptr_eq(&j.request.served, &jobs[0].request.served)),
        "one snapshot per call"
    );
    let served = &jobs[0].request.served;
    let batch_start = Instant::now();
    // Each request's images are encoded by the evaluator that plans it (the robots planned in
    // blocks have their own perception model), in the views that judge it.
    let evaluators: Vec<&Arc<dyn Evaluator>> =
        jobs.iter().map(|j| served.evaluator_for(j.request.in_blocks)).collect();
    let mut embeddings: Vec<Vec<f32>> = vec![Vec::new(); jobs.len()];
    let mut encoded: Vec<&Arc<dyn Evaluator>> = Vec::new();
    for &e in &evaluators {
        if encoded.iter().any(|d| Arc::ptr_eq(d, e)) {
            continue;
        }
        encoded.push(e);
        let members: Vec<usize> =
            (0..jobs.len()).filter(|&i| Arc::ptr_eq(evaluators[i], e)).collect();
        let images: Vec<ImageInput<'_>> = members
            .iter()
            .map(|&i| {
                let r = jobs[i].request;
                ImageInput { current: &r.image, previous: r.previous.as_deref() }
            })
            .collect();
        // Only the views that judge each request: a view one robot's profile asks for costs
        // the other robots' requests nothing.
        let judged: Vec<_> = members.iter().map(|&i| jobs[i].request.views()).collect();
        match e.encode_judged(&images, &judged) {
            Ok(out) => {
                for (&i, emb) in members.iter().zip(out) {
                    embeddings[i] = emb;
                }
            }
            Err(e) => {
                tracing::error!(error = %e, requests = jobs.len(), "encoding a batch failed");
                return vec![Err(convert::backend_status(&e)); jobs.len()];
            }
        }
    }
    let encode_us = batch_start.elapsed().as_micros() as u64;
    let mut out: Vec<Option<Result<pb::PlanResponse, Status>>> =
        (0..jobs.len()).map(|_| None).collect();
    // Group requests that share planner settings and evaluator: each group is one batched plan.
    let mut groups: Vec<(&PlannerSettings, &Arc<dyn Evaluator>, Vec<usize>)> = Vec::new();
    for (i, j) in jobs.iter().enumerate() {
        let e = evaluators[i];
        match groups.iter_mut().find(|(p, g, _)| *p == j.settings && Arc::ptr_eq(g, e)) {
            Some((_, _, members)) => members.push(i),
            None => groups.push((j.settings, e, vec![i])),
        }
    }
    for (settings, evaluator, members) in groups {
        let planner = planner::build(settings);
        let requests: Vec<PlanRequest<'_>> = members
            .iter()
            .map(|&i| {
                let r = jobs[i].request;
                PlanRequest {
                    embedding: &embeddings[i],
                    dynamics: r.robot.planned(r.in_blocks),
                    state: &r.state,
                    reward: &r.reward,
                    warm_start: r.warm_start.as_deref(),
                    seed: r.seed,
                    views: r.views(),
                }
            })
            .collect();
        let t0 = Instant::now();
        let plans = planner.plan(&**evaluator, &requests);
        let timings = Timings { encode_us, rollout_us: t0.elapsed().as_micros() as u64 };
        match plans {
            Ok(plans) => {
                for (&i, plan) in members.iter().zip(plans) {
                    let j = &jobs[i];
                    let requested = cost::samples_of(&j.request.planner);
                    let used = cost::samples_of(j.settings);
                    m::samples(used, used < requested);
                    out[i] = Some(Ok(convert::response(
                        j.request,
                        plan,
                        j.admitted,
                        timings,
                        batch,
                        (requested, used),
                    )));
                }
            }
            Err(e) => {
                tracing::error!(error = %e, requests = members.len(), "planning a group failed");
                let status = convert::backend_status(&e);
                for &i in &members {
                    out[i] = Some(Err(status.clone()));
                }
            }
        }
    }
    out.into_iter()
        .map(|r| r.unwrap_or_else(|| Err(Status::internal("request was not planned"))))
        .collect()
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::{Batching, Fair, LaneStats, Work, batch_factor, gather};

    /// Gathers behind a first request with a long window and gap, a second request sent 50 ms
    /// later from another thread: what the batch holds, and how long gathering took.
    fn gathered(idle: Option<Duration>) -> (Vec<u32>, Duration) {
        let b = Batching {
            max_batch: 8,
            delay: Duration::from_secs(20),
            gap: Duration::from_secs(10),
            min_samples: 256,
        };
        let (tx, rx) = std::sync::mpsc::channel();
        tx.send(1).unwrap();
        let sender = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            tx.send(2).unwrap();
        });
        let mut batch = vec![rx.recv().unwrap()];
        let t0 = std::time::Instant::now();
        gather(&rx, &b, idle, true, 1, |j| {
            batch.push(j);
            batch.len()
        });
        let took = t0.elapsed();
        sender.join().unwrap();
        (batch, took)
    }

    #[test]
    fn a_busy_lane_gathers_and_an_idle_one_plans_at_once() {
        // Requests were waiting (or the first came within a gap): the batch waits for the next.
        let (busy, _) = gathered(None);
        assert_eq!(busy, [1, 2]);
        let (close, _) = gathered(Some(Duration::from_secs(1)));
        assert_eq!(close, [1, 2], "an idle wait shorter than the gap still gathers");
        // The first request ended an idle wait longer than the gap: it goes with what is
        // queued, without waiting the gap (10 s) or the 50 ms for the second.
        let (alone, took) = gathered(Some(Duration::from_secs(11)));
        assert_eq!(alone, [1]);
        assert!(took < Duration::from_secs(5), "gathered for {took:?}");
    }

    #[test]
    fn a_batch_is_cut_for_the_queue_behind_it_as_well_as_for_its_own_deadline() {
        // 1 ms per reference plan of cost.
        let stats = LaneStats::default();
        stats.record(10.0, Duration::from_millis(10));
        let ms = Duration::from_millis;
        let batch = Work { fixed: 1.0, scalable: 9.0 };
        let none = Work::default();
        let factor = |own, queue, behind| batch_factor(&stats, own, queue, batch, behind);
        assert_eq!(factor(None, None, none), Some(1.0), "no deadlines: as asked");
        assert_eq!(factor(Some(ms(50)), None, none), Some(1.0), "its own deadline is met");
        // 10 ms of work in 5.5 ms: the 9 scalable units get 4.5 ms.
        let own = factor(Some(ms(5) + Duration::from_micros(500)), None, none).unwrap();
        assert!((own - 0.5).abs() < 1e-9, "{own}");
        assert_eq!(factor(Some(ms(1)), None, none), None, "not even its encodes fit");
        // Its own deadline is far, but 40 more units wait behind it with 30 ms left: batch and
        // queue (2 fixed, 48 scalable) share the cut, (30 - 2) / 48.
        let behind = Work { fixed: 1.0, scalable: 39.0 };
        let shared = factor(Some(ms(50)), Some(ms(30)), behind).unwrap();
        assert!((shared - 28.0 / 48.0).abs() < 1e-9, "{shared}");
        assert_eq!(factor(Some(ms(50)), Some(ms(80)), behind), Some(1.0), "the queue fits");
        // A queue that not even the floor saves puts the batch at the floor; the batch's own
        // deadline still decides whether it is refused.
        assert_eq!(factor(Some(ms(50)), Some(ms(1)), behind), Some(0.0));
        assert_eq!(factor(Some(ms(1)), Some(ms(1)), behind), None);
    }

    #[test]
    fn batches_take_one_request_per_owner_in_turn() {
        let mut f = Fair::default();
        for k in 0..6 {
            f.push_for("flooder".into(), format!("f{k}"));
        }
        f.push_for("robot-a".into(), "a0".to_string());
        f.push_for("robot-b".into(), "b0".to_string());
        let unit = |_: &String| 1.0;
        assert_eq!(f.take(3, unit), ["f0", "a0", "b0"], "the flooder's backlog does not go first");
        f.push_for("robot-a".into(), "a1".to_string());
        assert_eq!(f.take(2, unit), ["f1", "a1"]);
        assert_eq!(f.take(10, unit), ["f2", "f3", "f4", "f5"]);
        assert_eq!(f.len, 0);
        assert!(f.take(1, unit).is_empty());
    }

    #[test]
    fn a_heavy_owner_takes_a_turn_per_unit_of_cost() {
        let mut f = Fair::default();
        for k in 0..3 {
            f.push_for("heavy".into(), format!("h{k}"));
        }
        for k in 0..8 {
            f.push_for("light".into(), format!("l{k}"));
        }
        // Heavy requests cost 4 turns, light ones one.
        let cost = |s: &String| if s.starts_with('h') { 4.0 } else { 1.0 };
        let order = f.take(11, cost);
        let first_heavy = order.iter().position(|s| s.starts_with('h')).unwrap();
        assert_eq!(first_heavy, 3, "the heavy owner waits 4 turns, its fourth takes it: {order:?}");
        let heavy_in_first_eight = order[..8].iter().filter(|s| s.starts_with('h')).count();
        assert!(heavy_in_first_eight <= 2, "{order:?}");
    }

    #[test]
    fn cancelled_entries_are_purged_and_counted() {
        let mut f = Fair::default();
        for k in 0..5 {
            f.push_for(if k % 2 == 0 { "a" } else { "b" }.into(), k);
        }
        let gone = f.purge(|k| *k % 2 == 1);
        assert_eq!(gone, [1, 3]);
        assert_eq!(f.len, 3);
        assert_eq!(f.take(10, |_| 1.0), [0, 2, 4]);
    }
}
