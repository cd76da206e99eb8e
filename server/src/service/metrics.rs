//! Prometheus metrics: latency histograms (queue, compute, total) by robot, batch sizes,
//! rejections by reason, requests by identity and status code, evaluator fallbacks and which evaluator serves (`hint_evaluator_info`). Recorded with the `metrics` crate; rendered by
//! the exporter's handle on `GET /metrics` of the metrics listener.

use std::sync::OnceLock;

use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};

/// The process-wide recorder (installed once; every server of the process shares it).
pub fn handle() -> &'static PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE.get_or_init(|| {
        let buckets = [0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0];
        let recorder = PrometheusBuilder::new()
            .set_buckets(&buckets)
            .expect("static buckets are valid")
            .build_recorder();
        let handle = recorder.handle();
        // Another recorder may already be installed (an embedding program's); then ours only renders.
        let _ = metrics::set_global_recorder(recorder);
        handle
    })
}

/// Records one answered request's latencies.
pub fn latency(robot: &str, queue_us: u64, compute_us: u64, total_us: u64) {
    let r = robot.to_string();
    metrics::histogram!("hint_plan_queue_seconds", "robot" => r.clone())
        .record(queue_us as f64 * 1e-6);
    metrics::histogram!("hint_plan_compute_seconds", "robot" => r.clone())
        .record(compute_us as f64 * 1e-6);
    metrics::histogram!("hint_plan_total_seconds", "robot" => r).record(total_us as f64 * 1e-6);
    metrics::counter!("hint_plans_total", "robot" => robot.to_string()).increment(1);
}

/// Publishes which evaluator serves: `hint_evaluator_info{backend, precision}` is 1 for the one
/// serving now and 0 for one that served before a reload (a GPU fallback is counted in
/// `hint_gpu_fallbacks_total`; the responses' `backend` says it).
pub fn evaluator(backend: &str, precision: &str) {
    static LAST: std::sync::Mutex<Option<(String, String)>> = std::sync::Mutex::new(None);
    let mut last = LAST.lock().unwrap_or_else(|e| e.into_inner());
    let now = (backend.to_string(), precision.to_string());
    if let Some((b, p)) = last.take().filter(|old| *old != now) {
        metrics::gauge!("hint_evaluator_info", "backend" => b, "precision" => p).set(0.0);
    }
    metrics::gauge!("hint_evaluator_info", "backend" => now.0.clone(), "precision" => now.1.clone())
        .set(1.0);
    *last = Some(now);
}

/// Counts the time `lane` spent planning a batch, in microseconds (the counters are whole
/// numbers): `rate(hint_lane_busy_microseconds_total[1m]) / 1e6` is the share of the time it
/// computes, so a fleet that keeps it near 1 has no headroom left.
pub fn busy(lane: &'static str, took: std::time::Duration) {
    metrics::counter!("hint_lane_busy_microseconds_total", "lane" => lane)
        .increment(took.as_micros() as u64);
}

/// Records a batch's size.
pub fn batch_size(n: usize) {
    metrics::histogram!("hint_batch_size").record(n as f64);
}

/// Counts a refused request (`overload`, `identity_overload`, `deadline`, `invalid`,
/// `not_found`, `unauthenticated`, `permission_denied`).
pub fn rejected(reason: &'static str) {
    metrics::counter!("hint_rejections_total", "reason" => reason).increment(1);
}

/// Counts one planning request of `identity` by its answer's status code.
pub fn request(identity: &str, code: tonic::Code) {
    metrics::counter!(
        "hint_requests_total",
        "identity" => identity.to_string(),
        "code" => format!("{code:?}")
    )
    .increment(1);
}

/// Counts a request dropped unplanned because its caller had gone (cancelled, disconnected or
/// timed out) by lane.
pub fn cancelled(lane: &'static str) {
    metrics::counter!("hint_cancelled_total", "lane" => lane).increment(1);
}

/// Records the samples per round a plan was made with, and counts it when fewer than asked
/// (`hint_degraded_total`: planned in time with fewer samples rather than refused).
pub fn samples(used: usize, degraded: bool) {
    metrics::histogram!("hint_plan_samples").record(used as f64);
    if degraded {
        metrics::counter!("hint_degraded_total").increment(1);
    }
}

/// Counts a connection the server closed, by why (`handshake_timeout`, `idle_timeout`,
/// `drain`, `drain_deadline`).
pub fn connection_closed(why: &'static str) {
    metrics::counter!("hint_connections_closed_total", "reason" => why).increment(1);
}

/// Counts a response stream ended with UNAVAILABLE because the server was draining.
pub fn stream_ended_by_drain() {
    metrics::counter!("hint_streams_ended_by_drain_total").increment(1);
}
