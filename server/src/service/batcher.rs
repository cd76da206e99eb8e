//! Dynamic batching: admitted requests wait in a bounded queue; one worker thread takes the first,
//! gathers whoever else arrives within `max_queue_delay` (up to `max_batch`, and only while
//! requests keep arriving less than `batch_gap` apart), encodes all their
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

use hint_engine::eval::ImageInput;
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
}

/// Runs until every sender is dropped, then answers what is left and returns.
pub fn run(
    rx: Receiver<Job>,
    max_batch: usize,
    delay: Duration,
    gap: Duration,
    stats: Arc<BatchStats>,
) {
    while let Ok(first) = rx.recv() {
        let mut jobs = vec![first];
        let until = Instant::now() + delay;
        while jobs.len() < max_batch {
            let now = Instant::now();
            if now >= until {
                break;
            }
            // Wait for the next request only while requests keep coming: a quiet gap ends the
            // batch early, so fewer robots than `max_batch` do not pay the whole window.
            match rx.recv_timeout((until - now).min(gap)) {
                Ok(j) => jobs.push(j),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        let t0 = Instant::now();
        let typical = Duration::from_micros(stats.compute_us.load(Ordering::Relaxed));
        run_batch(jobs, typical);
        let us = t0.elapsed().as_micros() as u64;
        let old = stats.compute_us.load(Ordering::Relaxed);
        stats.compute_us.store(if old == 0 { us } else { (old * 7 + us) / 8 }, Ordering::Relaxed);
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
    let evaluator = &*jobs[0].0.served.evaluator;
    let batch_start = Instant::now();
    let images: Vec<ImageInput<'_>> = jobs
        .iter()
        .map(|(r, _)| ImageInput { current: &r.image, previous: r.previous.as_deref() })
        .collect();
    let embeddings = match evaluator.encode(&images) {
        Ok(e) => e,
        Err(e) => {
            tracing::error!(error = %e, requests = jobs.len(), "encoding a batch failed");
            return vec![Err(convert::backend_status(&e)); jobs.len()];
        }
    };
    let encode_us = batch_start.elapsed().as_micros() as u64;
    let mut out: Vec<Option<Result<pb::PlanResponse, Status>>> =
        (0..jobs.len()).map(|_| None).collect();
    // Group requests that share planner settings: each group is one batched plan.
    let mut groups: Vec<(PlannerSettings, Vec<usize>)> = Vec::new();
    for (i, (r, _)) in jobs.iter().enumerate() {
        match groups.iter_mut().find(|(p, _)| *p == r.planner) {
            Some((_, members)) => members.push(i),
            None => groups.push((r.planner.clone(), vec![i])),
        }
    }
    for (settings, members) in groups {
        let planner = planner::build(&settings);
        let requests: Vec<PlanRequest<'_>> = members
            .iter()
            .map(|&i| {
                let r = jobs[i].0;
                PlanRequest {
                    embedding: &embeddings[i],
                    dynamics: &r.robot.dynamics,
                    state: &r.state,
                    reward: &r.reward,
                    warm_start: r.warm_start.as_deref(),
                    seed: r.seed,
                }
            })
            .collect();
        let t0 = Instant::now();
        let plans = planner.plan(evaluator, &requests);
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
