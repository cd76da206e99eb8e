//! What a fleet run reports: `hint-robot --json` writes a [`FleetReport`] and `hint-bench paper`
//! reads it back, typed on both sides (a renamed field is a compile error, not a silent NaN);
//! and the one [`percentile`] every latency table uses.

use serde::{Deserialize, Serialize};

/// `hint-robot --json`: what one fleet run through a server gave.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FleetReport {
    /// The server's URL.
    pub server: String,
    /// The evaluator that served, with every view it holds (`cpu+mirror+zoom`; each robot's
    /// plans name theirs in [`RobotReport::backends`]).
    pub backend: String,
    /// One entry per fleet member, in `--fleet` order.
    pub robots: Vec<RobotReport>,
}

/// One fleet member's episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotReport {
    /// Robot name.
    pub robot: String,
    /// Environment name.
    pub env: String,
    /// Planner name (`hint-mppi`, `hint-cem`, `hierarchy`).
    pub planner: String,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that reached the goal without a collision.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// Episodes that ended in a collision.
    pub collisions: usize,
    /// Median plan round trip, milliseconds.
    pub p50_ms: f64,
    /// 99th percentile plan round trip, milliseconds.
    pub p99_ms: f64,
    /// Control steps over all episodes.
    pub steps: usize,
    /// Index into `runs` of the median episode.
    pub median_run: usize,
    /// The backends that answered this robot's plans, as the responses named them (the
    /// evaluator and the views that judged them, e.g. `cpu+mirror`; two after a GPU fallback).
    #[serde(default)]
    pub backends: Vec<String>,
    /// Every episode.
    pub runs: Vec<RunReport>,
}

/// One episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// Start pose index (with its goal).
    pub start: usize,
    /// Trial of that start (another plan seed).
    pub trial: usize,
    /// Reached the goal without a collision.
    pub success: bool,
    /// Ended in a collision.
    pub collided: bool,
    /// Control steps.
    pub steps: usize,
    /// Distance to the goal at the end, metres.
    pub final_distance: f32,
}

/// The `q` quantile of `sorted` (nearest rank); NaN when empty.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=101).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 51.0);
        assert_eq!(percentile(&v, 0.99), 100.0);
        assert_eq!(percentile(&v, 1.0), 101.0);
        assert!(percentile(&[], 0.5).is_nan());
    }

    #[test]
    fn a_report_round_trips_through_json() {
        let r = FleetReport {
            server: "http://x".into(),
            backend: "cpu".into(),
            robots: vec![RobotReport {
                robot: "car".into(),
                env: "room".into(),
                planner: "hint-mppi".into(),
                episodes: 1,
                successes: 1,
                success_rate: 1.0,
                collisions: 0,
                p50_ms: 2.0,
                p99_ms: 3.0,
                steps: 40,
                median_run: 0,
                backends: vec!["cpu+mirror".into()],
                runs: vec![RunReport {
                    start: 0,
                    trial: 0,
                    success: true,
                    collided: false,
                    steps: 40,
                    final_distance: 0.5,
                }],
            }],
        };
        let back: FleetReport = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(back, r);
    }
}
