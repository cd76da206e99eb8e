//! Dynamic batching: admitted requests wait in a bounded queue; one worker thread takes the first,
//! gathers whoever else arrives within `max_queue_delay` (up to `max_batch`, and only while
//! requests keep arriving less than `batch_gap` apart), and fills the batch **round-robin over
//! identities** (one request of each robot identity in turn, oldest first), so a robot that
//! floods the queue waits behind its own requests, not in front of everyone else's. It encodes
//! all their
//! images in one call and plans every group of requests with the same planner settings in one
//! evaluator pass — robots of different kinds together, each request with its own dynamics
//! model. Requests whose deadline passes before a batch could finish are answered
//! DEADLINE_EXCEEDED without running. Each request is planned with the model snapshot it was
//! validated against (a reload meanwhile splits the batch by snapshot); a backend failure is
//! logged once per batch and answered UNAVAILABLE or INTERNAL ([`convert::backend_status`]).

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use hint_engine::eval::{Evaluator, ImageInput};
use hint_engine::planner::{self, PlanRequest, PlannerSettings};
use hint_proto::v1 as pb;
use tokio::sync::oneshot;
use tonic::Status;

use super::convert::{self, Timings, ValidRequest};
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
    /// Where the answer goes.
    pub reply: oneshot::Sender<Result<pb::PlanResponse, Status>>,
}

/// Statistics the service reads for admission.
#[derive(Default)]
pub struct BatchStats {
    /// Running mean of a batch's compute time, microseconds.
    pub compute_us: AtomicU64,
    /// Requests admitted to the queue since the server started.
    pub admitted: AtomicU64,
    /// Requests admitted and not yet taken into a batch (admission refuses beyond
    /// `max_queue`).
    pub waiting: std::sync::atomic::AtomicUsize,
}

/// Admitted requests by owner, served round-robin.
struct Fair<T> {
    queues: std::collections::HashMap<String, std::collections::VecDeque<T>>,
    /// Owners with waiting requests, next first.
    order: std::collections::VecDeque<String>,
    len: usize,
}

impl<T> Default for Fair<T> {
    fn default() -> Self {
        Self { queues: Default::default(), order: Default::default(), len: 0 }
    }
}

impl Fair<Job> {
    fn push(&mut self, j: Job) {
        let owner = j.owner.clone();
        self.push_for(owner, j);
    }
}

impl<T> Fair<T> {
    fn push_for(&mut self, owner: String, j: T) {
        let q = self.queues.entry(owner.clone()).or_default();
        if q.is_empty() {
            self.order.push_back(owner);
        }
        q.push_back(j);
        self.len += 1;
    }

    /// Up to `n` requests, one per owner in turn.
    fn take(&mut self, n: usize) -> Vec<T> {
        let mut out = Vec::new();
        while out.len() < n {
            let Some(owner) = self.order.pop_front() else { break };
            let Some(q) = self.queues.get_mut(&owner) else { continue };
            if let Some(j) = q.pop_front() {
                out.push(j);
                self.len -= 1;
            }
            if q.is_empty() {
                self.queues.remove(&owner);
            } else {
                self.order.push_back(owner);
            }
        }
        out
    }
}

/// Runs until every sender is dropped, then answers what is left and returns.
pub fn run(
    rx: Receiver<Job>,
    max_batch: usize,
    delay: Duration,
    gap: Duration,
    stats: Arc<BatchStats>,
) {
    let mut fair = Fair::default();
    let mut open = true;
    loop {
        if fair.len == 0 {
            match rx.recv() {
                Ok(j) => fair.push(j),
                Err(_) => break,
            }
        }
        let until = Instant::now() + delay;
        // Everything already queued, then whoever arrives within the window.
        while open {
            match rx.try_recv() {
                Ok(j) => fair.push(j),
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => open = false,
            }
        }
        while open && fair.len < max_batch {
            let now = Instant::now();
            if now >= until {
                break;
            }
            // Wait for the next request only while requests keep coming: a quiet gap ends the
            // batch early, so fewer robots than `max_batch` do not pay the whole window.
            match rx.recv_timeout((until - now).min(gap)) {
                Ok(j) => fair.push(j),
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => open = false,
            }
        }
        let jobs = fair.take(max_batch);
        stats.waiting.fetch_sub(jobs.len(), Ordering::Relaxed);
        let t0 = Instant::now();
        let typical = Duration::from_micros(stats.compute_us.load(Ordering::Relaxed));
        run_batch(jobs, typical);
        let us = t0.elapsed().as_micros() as u64;
        let old = stats.compute_us.load(Ordering::Relaxed);
        stats.compute_us.store(if old == 0 { us } else { (old * 7 + us) / 8 }, Ordering::Relaxed);
        if !open && fair.len == 0 {
            break;
        }
    }
}

/// Runs a batch; requests that cannot finish before their deadline (it passes within the
/// `typical` time of a batch) are answered DEADLINE_EXCEEDED without running, so that an
/// overloaded server spends its time on requests that can still be answered in time instead of
/// on answers nobody waits for.
fn run_batch(jobs: Vec<Job>, typical: Duration) {
    let now = Instant::now();
    let (live, late): (Vec<Job>, Vec<Job>) =
        jobs.into_iter().partition(|j| j.deadline.is_none_or(|d| d > now + typical));
    for j in late {
        m::rejected("deadline");
        let waited = now.duration_since(j.admitted).as_millis();
        let _ = j.reply.send(Err(Status::deadline_exceeded(format!(
            "the deadline cannot be met: the request waited {waited} ms in the queue and a batch takes ~{} ms",
            typical.as_millis()
        ))));
    }
    if live.is_empty() {
        return;
    }
    m::batch_size(live.len());
    let batch = live.len();
    // Requests validated against different snapshots (a reload in between) are planned apart.
    let mut snapshots: Vec<Vec<Job>> = Vec::new();
    for j in live {
        match snapshots.iter_mut().find(|g| Arc::ptr_eq(&g[0].request.served, &j.request.served)) {
            Some(g) => g.push(j),
            None => snapshots.push(vec![j]),
        }
    }
    for jobs in snapshots {
        let requests: Vec<(&ValidRequest, Instant)> =
            jobs.iter().map(|j| (&j.request, j.admitted)).collect();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| plan_batch(&requests, batch)));
        let replies = match result {
            Ok(replies) => replies,
            Err(_) => {
                tracing::error!(
                    requests = jobs.len(),
                    "a batch panicked; its requests are answered INTERNAL and the server goes on"
                );
                vec![Err(Status::internal("the planner failed on this batch")); jobs.len()]
            }
        };
        for (j, r) in jobs.into_iter().zip(replies) {
            let _ = j.reply.send(r);
        }
    }
}

/// Plans validated requests of one snapshot (each with the instant it was admitted), as the
/// batcher does: one encode call, one batched plan per group of equal settings; `batch` is
/// the size reported back. Public for the fuzz tests, which drive decode, validation and
/// planning without a socket.
///
/// # Panics
/// When `jobs` is empty or mixes snapshots (the batcher never does either).
pub fn plan_batch(
    jobs: &[(&ValidRequest, Instant)],
    batch: usize,
) -> Vec<Result<pb::PlanResponse, Status>> {
    assert!(
        jobs.iter().all(|(r, _)| Arc::ptr_eq(&r.served, &jobs[0].0.served)),
        "one snapshot per call"
    );
    let served = &jobs[0].0.served;
    let batch_start = Instant::now();
    // Each request's images are encoded by the evaluator that plans it: the robots planned in
    // blocks have their own perception model.
    let evaluators: Vec<&Arc<dyn Evaluator>> =
        jobs.iter().map(|(r, _)| served.evaluator_for(r.in_blocks)).collect();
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
                let r = jobs[i].0;
                ImageInput { current: &r.image, previous: r.previous.as_deref() }
            })
            .collect();
        match e.encode(&images) {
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
    let mut groups: Vec<(PlannerSettings, &Arc<dyn Evaluator>, Vec<usize>)> = Vec::new();
    for (i, (r, _)) in jobs.iter().enumerate() {
        let e = evaluators[i];
        match groups.iter_mut().find(|(p, g, _)| *p == r.planner && Arc::ptr_eq(g, e)) {
            Some((_, _, members)) => members.push(i),
            None => groups.push((r.planner.clone(), e, vec![i])),
        }
    }
    for (settings, evaluator, members) in groups {
        let planner = planner::build(&settings);
        let requests: Vec<PlanRequest<'_>> = members
            .iter()
            .map(|&i| {
                let r = jobs[i].0;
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
                    let (r, admitted) = jobs[i];
                    out[i] = Some(Ok(convert::response(r, plan, admitted, timings, batch)));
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
    use super::Fair;

    #[test]
    fn batches_take_one_request_per_owner_in_turn() {
        let mut f = Fair::default();
        for k in 0..6 {
            f.push_for("flooder".into(), format!("f{k}"));
        }
        f.push_for("robot-a".into(), "a0".to_string());
        f.push_for("robot-b".into(), "b0".to_string());
        assert_eq!(f.take(3), ["f0", "a0", "b0"], "the flooder's backlog does not go first");
        f.push_for("robot-a".into(), "a1".to_string());
        assert_eq!(f.take(2), ["f1", "a1"]);
        assert_eq!(f.take(10), ["f2", "f3", "f4", "f5"]);
        assert_eq!(f.len, 0);
        assert!(f.take(1).is_empty());
    }
}
