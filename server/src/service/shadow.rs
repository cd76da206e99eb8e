//! Shadow evaluation (`hint-server --capture DIR --shadow REPO`): a candidate model repository
//! is judged against what the fleet experienced. It is loaded beside the served models but
//! never plans for a robot.
//!
//! Each captured episode that the capture writer joins ([`super::capture`]) is handed here
//! through a bounded queue. When the queue is full the episode is dropped and counted, never
//! waited for. A worker thread at the lowest OS priority takes each step the robot executed.
//! For the sequence of actions it really executed from there, it asks both the served and the
//! candidate models for their collision probabilities, step by step over the horizon. It
//! compares them with what the robot reported: bumped within `h + 1` steps or not, as BADGR
//! labels. For a share of the steps (`--shadow-plan-fraction`) it also plans the captured
//! request with both, with the same seed and no warm start, and counts how often the
//! candidate's first action differs.
//!
//! [`Shadow::report`] gives, per model version, the AUC and Brier score of those predictions
//! and a calibration table. The same figures are on /metrics (`hint_shadow_*`).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use arc_swap::ArcSwap;
use hint_engine::eval::{EvalOutput, EvalRequest, ImageInput, Samples};
use hint_proto::v1 as pb;

pub use super::capture::Joined;

use super::batcher::{Planned, plan_batch};
use super::config::ServerConfig;
use super::{Served, convert};

/// Predictions and outcomes of one model version.
#[derive(Default)]
struct Tally {
    /// `(predicted probability, collided)` per valid step of each window.
    pairs: Vec<(f32, bool)>,
    windows: u64,
}

/// Most (prediction, outcome) pairs kept per version.
const MAX_PAIRS: usize = 2_000_000;

#[derive(Default)]
struct Stats {
    served: BTreeMap<String, Tally>,
    candidate: BTreeMap<String, Tally>,
    episodes: u64,
    plans_compared: u64,
    first_action_differs: u64,
}

/// The shadow side of a running server.
pub struct Shadow {
    /// Where the candidate was loaded from.
    pub repository: PathBuf,
    candidate: ArcSwap<Option<Arc<Served>>>,
    tx: Mutex<Option<SyncSender<Joined>>>,
    stats: Arc<Mutex<Stats>>,
    dropped: AtomicU64,
    worker: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Shadow {
    /// Starts the worker judging `candidate` (loaded from `repository`) against the snapshot
    /// `served` holds at each moment.
    ///
    /// # Errors
    /// The worker thread could not start.
    pub fn start(
        repository: PathBuf,
        candidate: Served,
        served: Arc<ArcSwap<Served>>,
        config: ServerConfig,
        plan_fraction: f64,
    ) -> std::io::Result<Arc<Self>> {
        let (tx, rx) = std::sync::mpsc::sync_channel(64);
        let shadow = Arc::new(Self {
            repository,
            candidate: ArcSwap::from_pointee(Some(Arc::new(candidate))),
            tx: Mutex::new(Some(tx)),
            stats: Arc::default(),
            dropped: AtomicU64::new(0),
            worker: Mutex::new(None),
        });
        let s = shadow.clone();
        let worker = std::thread::Builder::new().name("hint-shadow".into()).spawn(move || {
            super::threads::lowest_priority();
            // One thread of its own at the lowest priority: the evaluator's parallel loops run
            // here, not on the serving pool.
            match rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .start_handler(|_| super::threads::lowest_priority())
                .build()
            {
                Ok(pool) => pool.install(|| s.run(rx, &served, &config, plan_fraction)),
                Err(e) => tracing::error!("shadow evaluation not started: {e}"),
            }
        })?;
        *shadow.worker.lock().unwrap_or_else(|e| e.into_inner()) = Some(worker);
        Ok(shadow)
    }

    /// The candidate snapshot, if one is loaded (none after it was promoted).
    pub fn candidate(&self) -> Option<Arc<Served>> {
        self.candidate.load().as_ref().clone()
    }

    /// Stops judging a candidate (it was promoted).
    pub fn clear(&self) {
        self.candidate.store(Arc::new(None));
    }

    /// Hands a joined episode over unless the queue is full (then it is dropped, counted).
    pub fn send(&self, j: Joined) {
        let tx = self.tx.lock().unwrap_or_else(|e| e.into_inner());
        match tx.as_ref().map(|t| t.try_send(j)) {
            Some(Ok(())) => {}
            Some(Err(TrySendError::Full(_) | TrySendError::Disconnected(_))) | None => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                metrics::counter!("hint_shadow_dropped_total").increment(1);
            }
        }
    }

    /// Ends the worker after the episodes it has.
    pub fn shutdown(&self) {
        self.tx.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(w) = self.worker.lock().unwrap_or_else(|e| e.into_inner()).take() {
            let _ = w.join();
        }
    }

    fn run(
        &self,
        rx: Receiver<Joined>,
        served: &ArcSwap<Served>,
        config: &ServerConfig,
        plan_fraction: f64,
    ) {
        let mut seen = 0u64;
        // Every 1/fraction-th step is planned by both (deterministic, so reruns agree).
        let every = (1.0 / plan_fraction.max(1e-9)).round().max(1.0) as u64;
        while let Ok(j) = rx.recv() {
            let now = served.load_full();
            let candidate = self.candidate();
            let mut fresh = Stats::default();
            let steps = j.rows.len().saturating_sub(1);
            for t in 0..steps {
                if let Some((version, tally)) = judge(&now, &j, t, config) {
                    merge(fresh.served.entry(version).or_default(), tally);
                }
                if let Some(c) = &candidate
                    && let Some((version, tally)) = judge(c, &j, t, config)
                {
                    merge(fresh.candidate.entry(version).or_default(), tally);
                }
                seen += 1;
                if let Some(c) = &candidate
                    && plan_fraction > 0.0
                    && seen.is_multiple_of(every)
                    && let Some(differs) = first_actions_differ(&now, c, &j, t, config)
                {
                    fresh.plans_compared += 1;
                    fresh.first_action_differs += u64::from(differs);
                }
            }
            let mut s = self.stats.lock().unwrap_or_else(|e| e.into_inner());
            s.episodes += 1;
            s.plans_compared += fresh.plans_compared;
            s.first_action_differs += fresh.first_action_differs;
            let Stats { served: mine_s, candidate: mine_c, .. } = &mut *s;
            for (mine, theirs) in [(mine_s, fresh.served), (mine_c, fresh.candidate)] {
                for (v, t) in theirs {
                    merge(mine.entry(v).or_default(), t);
                }
            }
            publish(&s);
        }
    }

    /// The figures so far, per model version.
    pub fn report(&self) -> pb::ShadowReport {
        let s = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        let mut models = Vec::new();
        for (role, map) in [("served", &s.served), ("candidate", &s.candidate)] {
            for (version, t) in map {
                models.push(model_report(role, version, t));
            }
        }
        pb::ShadowReport {
            models,
            episodes: s.episodes,
            plans_compared: s.plans_compared,
            first_action_differs: s.first_action_differs,
            candidate_repository: self.repository.display().to_string(),
            dropped: self.dropped.load(Ordering::Relaxed),
            candidate_loaded: self.candidate().is_some(),
        }
    }
}

fn merge(into: &mut Tally, from: Tally) {
    into.windows += from.windows;
    let room = MAX_PAIRS.saturating_sub(into.pairs.len());
    into.pairs.extend(from.pairs.into_iter().take(room));
}

/// The captured request of row `t` as a plan request to snapshot `s` (its robot's served
/// defaults; the previous frame when `s`'s perception model stacks frames, the image itself at
/// an episode's first row).
fn request_of(s: &Served, j: &Joined, t: usize) -> pb::PlanRequest {
    let [h, w] = s.models.perception.image_hw;
    let image = |row: usize| pb::Image {
        height: h as u32,
        width: w as u32,
        channels: 3,
        data: j.rows[row].step.image.clone(),
    };
    let r = &j.rows[t];
    pb::PlanRequest {
        robot: j.robot.clone(),
        image: Some(image(t)),
        previous_image: (s.models.perception.in_channels == 6).then(|| image(t.saturating_sub(1))),
        state: r.step.state.clone(),
        goal: Some(pb::Goal { x: r.goal[0], y: r.goal[1], radius: r.goal[2] }),
        ..Default::default()
    }
}

/// One model's predictions for the sequence executed from row `t`, with the outcomes.
fn judge(s: &Arc<Served>, j: &Joined, t: usize, config: &ServerConfig) -> Option<(String, Tally)> {
    let v = convert::validate(request_of(s, j, t), s, config).ok()?;
    let dynamics = v.robot.planned(v.in_blocks);
    let (h, a) = (dynamics.horizon, dynamics.action_dim);
    let last = j.rows.len() - 1; // the `done` row
    let mut actions = vec![0.0; h * a];
    let mut labels = Vec::with_capacity(h);
    for k in 0..h {
        if t + k < last && j.rows[t + k].step.action.len() == a {
            actions[k * a..(k + 1) * a].copy_from_slice(&j.rows[t + k].step.action);
        }
        // Step t + k + 1 is in the episode; only its last row can hold the bump.
        if t + k < last {
            labels.push(t + k + 1 == last && j.rows[last].step.collision);
        }
    }
    let evaluator = s.evaluator_for(v.in_blocks);
    let image = ImageInput { current: &v.image, previous: v.previous.as_deref() };
    let views = v.views();
    let embedding = evaluator.encode_judged(&[image], &[views]).ok()?.pop()?;
    let request = EvalRequest {
        embedding: &embedding,
        dynamics,
        state: &v.state,
        samples: Samples::Actions(&actions),
        reward: &v.reward,
        views,
    };
    let mut out = [EvalOutput::default()];
    evaluator.evaluate(&[request], &mut out).ok()?;
    let p = &out[0].collision;
    if p.len() < labels.len() {
        return None;
    }
    let pairs = labels.iter().enumerate().map(|(k, &y)| (p[k].clamp(0.0, 1.0), y)).collect();
    let version = s.perception_version_for(v.in_blocks).to_string();
    Some((version, Tally { pairs, windows: 1 }))
}

/// Whether `candidate` would have moved differently from `served` at row `t`: both plan the
/// captured request with the same seed and no warm start, and a first action differs by more
/// than a tenth of its range.
fn first_actions_differ(
    served: &Arc<Served>,
    candidate: &Arc<Served>,
    j: &Joined,
    t: usize,
    config: &ServerConfig,
) -> Option<bool> {
    let first = |s: &Arc<Served>| -> Option<(Vec<f32>, Vec<f32>)> {
        let req = pb::PlanRequest { seed: 7 + t as u64, ..request_of(s, j, t) };
        let v = convert::validate(req, s, config).ok()?;
        let range: Vec<f32> = v
            .robot
            .dynamics
            .action_high
            .iter()
            .zip(&v.robot.dynamics.action_low)
            .map(|(h, l)| h - l)
            .collect();
        let planned = Planned { request: &v, settings: &v.planner, admitted: Instant::now() };
        let reply = plan_batch(&[planned], 1).pop()?.ok()?;
        Some((reply.first_action, range))
    };
    let (a, range) = first(served)?;
    let (b, _) = first(candidate)?;
    Some(a.iter().zip(&b).zip(&range).any(|((x, y), r)| (x - y).abs() > 0.1 * r))
}

/// Area under the ROC curve of `pairs` (the probability a collided step is ranked above a free
/// one, ties half); `None` without both classes.
fn auc(pairs: &[(f32, bool)]) -> Option<f64> {
    let mut v: Vec<(f32, bool)> = pairs.to_vec();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let positives = v.iter().filter(|p| p.1).count() as f64;
    let negatives = v.len() as f64 - positives;
    if positives == 0.0 || negatives == 0.0 {
        return None;
    }
    // Rank sum of the positives, average ranks over ties.
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < v.len() {
        let mut k = i;
        while k + 1 < v.len() && v[k + 1].0 == v[i].0 {
            k += 1;
        }
        let rank = (i + k) as f64 / 2.0 + 1.0;
        rank_sum += rank * v[i..=k].iter().filter(|p| p.1).count() as f64;
        i = k + 1;
    }
    Some((rank_sum - positives * (positives + 1.0) / 2.0) / (positives * negatives))
}

fn brier(pairs: &[(f32, bool)]) -> f64 {
    let n = pairs.len().max(1) as f64;
    pairs.iter().map(|&(p, y)| (f64::from(p) - f64::from(u8::from(y))).powi(2)).sum::<f64>() / n
}

/// Ten equal-width bins of predicted probability: how many, the mean prediction and the rate
/// of collisions observed in each.
fn calibration(pairs: &[(f32, bool)]) -> Vec<pb::CalibrationBin> {
    (0..10)
        .map(|b| {
            let (lo, hi) = (b as f32 / 10.0, (b + 1) as f32 / 10.0);
            let inside: Vec<&(f32, bool)> =
                pairs.iter().filter(|p| p.0 >= lo && (p.0 < hi || (b == 9 && p.0 <= hi))).collect();
            let n = inside.len() as f64;
            pb::CalibrationBin {
                low: lo,
                high: hi,
                count: inside.len() as u64,
                mean_predicted: inside.iter().map(|p| f64::from(p.0)).sum::<f64>() / n.max(1.0),
                observed: inside.iter().filter(|p| p.1).count() as f64 / n.max(1.0),
            }
        })
        .collect()
}

fn model_report(role: &str, version: &str, t: &Tally) -> pb::ShadowModel {
    pb::ShadowModel {
        role: role.into(),
        perception_version: version.into(),
        windows: t.windows,
        steps: t.pairs.len() as u64,
        collisions: t.pairs.iter().filter(|p| p.1).count() as u64,
        auc: auc(&t.pairs).unwrap_or(f64::NAN),
        brier: brier(&t.pairs),
        calibration: calibration(&t.pairs),
    }
}

fn publish(s: &Stats) {
    for (role, map) in [("served", &s.served), ("candidate", &s.candidate)] {
        for (version, t) in map {
            let labels = [("role", role.to_string()), ("version", version.clone())];
            if let Some(a) = auc(&t.pairs) {
                metrics::gauge!("hint_shadow_auc", &labels).set(a);
            }
            metrics::gauge!("hint_shadow_brier", &labels).set(brier(&t.pairs));
            metrics::gauge!("hint_shadow_windows", &labels).set(t.windows as f64);
        }
    }
    metrics::gauge!("hint_shadow_plans_compared").set(s.plans_compared as f64);
    metrics::gauge!("hint_shadow_first_action_differs").set(s.first_action_differs as f64);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auc_ranks_and_ties_and_brier() {
        let perfect = [(0.9, true), (0.8, true), (0.2, false), (0.1, false)];
        assert_eq!(auc(&perfect), Some(1.0));
        let reversed = [(0.1, true), (0.9, false)];
        assert_eq!(auc(&reversed), Some(0.0));
        let tied = [(0.5, true), (0.5, false)];
        assert_eq!(auc(&tied), Some(0.5));
        assert_eq!(auc(&[(0.5, true)]), None);
        assert!((brier(&[(1.0, true), (0.0, false)])).abs() < 1e-12);
        assert!((brier(&[(0.5, true), (0.5, false)]) - 0.25).abs() < 1e-12);
        let bins = calibration(&[(0.05, false), (0.95, true), (1.0, true)]);
        assert_eq!((bins[0].count, bins[9].count), (1, 2));
        assert_eq!(bins[9].observed, 1.0);
    }
}
