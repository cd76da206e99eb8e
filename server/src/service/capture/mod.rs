//! Plan-time capture and outcome reports (`hint-server --capture DIR`): what the fleet drives
//! becomes training data.
//!
//! On the request path only bookkeeping happens. Every answered plan gets a `plan_id`, bound to
//! the identity that asked for it (the registry). A sampled share of plans is captured: a robot
//! that is sampled has its next `segment` plans captured in a row ([`Capture::select`]), so that
//! they join into an episode of consecutive steps, as training windows need. A captured plan
//! (image, state, goal, the chosen sequence and its predicted collisions, model versions) and
//! each report on it go to the writer through a bounded queue ([`Capture::send`]): when the
//! queue is full the event is dropped and counted (`hint_capture_dropped_total`), never waited
//! for.
//!
//! The writer thread (`writer.rs`) joins reports to captured plans into dataset rows, writes them
//! as Parquet shards through `object_store`, rotates them by size and age, and deletes the
//! oldest beyond the size cap. See `hint_sim::dataset::capture` for the layout.

mod writer;

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use hint_proto::v1 as pb;
use hint_sim::dataset::DatasetMeta;
use hint_sim::dataset::capture::CapturedStep;

pub use writer::Store;

/// Called with every episode the writer joins (the shadow evaluation's input).
pub type OnJoin = Box<dyn Fn(Joined) + Send>;

/// A joined episode of one robot, as the capture writer hands it over.
pub struct Joined {
    /// The robot id.
    pub robot: String,
    /// Its rows in order; the last is `done`.
    pub rows: Vec<CapturedStep>,
}

/// How the server captures (the `--capture*` flags).
#[derive(Clone, Debug)]
pub struct CaptureConfig {
    /// Where shards go: a local directory or `file:///path`.
    pub dir: String,
    /// Share of plans captured, 0 to 1.
    pub fraction: f64,
    /// Size cap of the shards kept, bytes; the oldest are deleted beyond it.
    pub max_bytes: u64,
    /// Consecutive plans of a robot captured once it is sampled (an episode).
    pub segment: usize,
    /// Rows per shard.
    pub shard_rows: usize,
    /// A shard is written at the latest this long after its first row.
    pub shard_age: Duration,
    /// Events (plans, reports) waiting for the writer at most; more are dropped.
    pub queue: usize,
    /// How long a plan id takes reports; later ones count as unknown.
    pub plan_ttl: Duration,
}

impl CaptureConfig {
    /// The defaults for `dir`: 10 % of plans, 10 GB, episodes of 32 plans, shards of 512 rows
    /// or 60 s, a queue of 4,096 events, plan ids valid for 120 s.
    pub fn new(dir: impl Into<String>) -> Self {
        Self {
            dir: dir.into(),
            fraction: 0.1,
            max_bytes: 10_000_000_000,
            segment: 32,
            shard_rows: 512,
            shard_age: Duration::from_secs(60),
            queue: 4096,
            plan_ttl: Duration::from_secs(120),
        }
    }

    /// Refuses settings that cannot work, naming the flag.
    ///
    /// # Errors
    /// The flag and why.
    pub fn check(&self) -> Result<(), String> {
        if !(self.fraction.is_finite() && (0.0..=1.0).contains(&self.fraction)) {
            return Err(format!("--capture-fraction must be in 0..1, got {}", self.fraction));
        }
        if self.max_bytes == 0 {
            return Err("--capture-max-gb must be more than 0".into());
        }
        if self.segment == 0 || self.shard_rows == 0 || self.queue == 0 {
            return Err("--capture-segment, the shard rows and the queue must be at least 1".into());
        }
        if self.shard_age.is_zero() || self.plan_ttl.is_zero() {
            return Err("the shard age and the plan lifetime must be longer than zero".into());
        }
        Ok(())
    }
}

/// A captured plan, as the writer receives it.
pub struct CapturedPlan {
    /// Its id.
    pub plan_id: String,
    /// Who asked (the identity's key).
    pub owner: String,
    /// The dataset the robot's rows belong to.
    pub meta: Arc<DatasetMeta>,
    /// Whether it starts a new episode (the robot was just sampled).
    pub starts_episode: bool,
    /// Plans the episode is to have.
    pub segment: usize,
    /// The request's image, state and goal `[x, y, radius]`.
    pub image: Vec<u8>,
    /// State.
    pub state: Vec<f32>,
    /// Goal.
    pub goal: [f32; 3],
    /// The chosen sequence.
    pub actions: Vec<f32>,
    /// Its predicted collision probabilities.
    pub collision: Vec<f32>,
    /// Model versions.
    pub perception_version: String,
    /// Dynamics model version.
    pub dynamics_version: String,
}

/// A checked report on a captured plan.
pub struct Outcome {
    /// The plan it executed.
    pub plan_id: String,
    /// Action executed.
    pub action: Vec<f32>,
    /// Odometry pose change `[dx, dy, dyaw]`.
    pub pose_change: [f32; 3],
    /// The bump sensor fired.
    pub collision: bool,
    /// The robot stopped after this step (the next plan starts elsewhere).
    pub episode_end: bool,
}

/// What the writer is sent.
pub enum Event {
    /// A captured plan.
    Plan(Box<CapturedPlan>),
    /// A report on one.
    Report(Outcome),
}

/// A plan id's record.
struct Issued {
    owner: String,
    captured: bool,
    action_dim: usize,
    reported: bool,
}

/// Plan ids issued and not yet expired, with who owns them.
#[derive(Default)]
struct Registry {
    ids: HashMap<String, Issued>,
    order: VecDeque<(Instant, String)>,
}

/// Most plan ids remembered at once (a fleet of 100 robots at 10 Hz for 120 s is 120,000).
const MAX_IDS: usize = 1_000_000;

impl Registry {
    fn expire(&mut self, ttl: Duration) {
        let now = Instant::now();
        while let Some((t, _)) = self.order.front() {
            if now.duration_since(*t) <= ttl && self.order.len() <= MAX_IDS {
                break;
            }
            let (_, id) = self.order.pop_front().expect("front exists");
            self.ids.remove(&id);
        }
    }
}

/// What a report came to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReportOutcome {
    /// Joined to a captured plan.
    Accepted,
    /// The caller's plan, not captured.
    Uncaptured,
    /// No such plan id here (or it expired).
    Unknown,
    /// Malformed, or a second report on the same plan.
    Invalid,
    /// Another identity's plan.
    Denied,
}

impl ReportOutcome {
    fn label(self) -> &'static str {
        match self {
            Self::Accepted => "accepted",
            Self::Uncaptured => "uncaptured",
            Self::Unknown => "unknown",
            Self::Invalid => "invalid",
            Self::Denied => "denied",
        }
    }
}

/// The capture side of a running server.
pub struct Capture {
    config: CaptureConfig,
    tx: Mutex<Option<SyncSender<Event>>>,
    registry: Mutex<Registry>,
    /// Plans still to capture per (identity, robot) in its current episode.
    selected: Mutex<HashMap<(String, String), usize>>,
    salt: u64,
    counter: AtomicU64,
    /// Set when a write failed: capture has stopped (planning goes on).
    failed: Arc<AtomicBool>,
    worker: Mutex<Option<std::thread::JoinHandle<()>>>,
    /// Rows and shards written (for tests and the closing log line).
    pub written: Arc<writer::Written>,
    /// Events dropped on the request path (queue full, capture stopped).
    dropped: AtomicU64,
}

impl Capture {
    /// Opens the capture directory (refusing one that cannot be written, naming it) and starts
    /// the writer thread.
    ///
    /// # Errors
    /// The directory and why it cannot be used.
    pub fn start(config: CaptureConfig, on_join: Option<OnJoin>) -> Result<Self, String> {
        config.check()?;
        let failed = Arc::new(AtomicBool::new(false));
        let written = Arc::new(writer::Written::default());
        let (tx, rx) = std::sync::mpsc::sync_channel(config.queue);
        let worker = writer::spawn(
            config.dir.clone(),
            rx,
            config.clone(),
            failed.clone(),
            written.clone(),
            on_join,
        )?;
        // Plan ids differ between processes (replicas may share one bucket).
        let salt = {
            use sha2::Digest;
            let mut h = sha2::Sha256::new();
            h.update(std::process::id().to_le_bytes());
            h.update(format!("{:?}", std::time::SystemTime::now()).as_bytes());
            h.update(format!("{:p}", &config).as_bytes());
            u64::from_le_bytes(h.finalize()[..8].try_into().expect("8 bytes"))
        };
        tracing::info!(dir = %config.dir, fraction = config.fraction, "capturing plans");
        Ok(Self {
            config,
            tx: Mutex::new(Some(tx)),
            registry: Mutex::default(),
            selected: Mutex::default(),
            salt,
            counter: AtomicU64::new(0),
            failed,
            worker: Mutex::new(Some(worker)),
            written,
            dropped: AtomicU64::new(0),
        })
    }

    /// The settings.
    pub fn config(&self) -> &CaptureConfig {
        &self.config
    }

    /// Whether `owner`'s next plan for `robot` is captured, and whether it starts an episode.
    /// A robot not in a run starts one with probability `p` per plan, and a run captures
    /// `segment` plans in a row. A cycle is then a geometric wait of mean `(1 - p) / p` plans
    /// and a run of `segment`, so the captured share is `s p / (s p + 1 - p)`; `p = f / (s (1 -
    /// f) + f)` makes it `fraction` (`start_probability`).
    pub fn select(&self, owner: &str, robot: &str) -> Option<bool> {
        if self.config.fraction <= 0.0 {
            return None;
        }
        let chosen = self.choose(owner, robot)?;
        if self.failed.load(Ordering::Relaxed) {
            // Capture stopped after a failed write: what it would have kept is counted.
            self.drop_one("failed");
            return None;
        }
        Some(chosen)
    }

    fn choose(&self, owner: &str, robot: &str) -> Option<bool> {
        let mut selected = self.selected.lock().unwrap_or_else(|e| e.into_inner());
        let key = (owner.to_string(), robot.to_string());
        if let Some(left) = selected.get_mut(&key)
            && *left > 0
        {
            *left -= 1;
            return Some(false);
        }
        let n = self.counter.load(Ordering::Relaxed);
        let u = unit(self.salt ^ n.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ hash(&key.0, &key.1));
        if u < start_probability(self.config.fraction, self.config.segment)
            || self.config.fraction >= 1.0
        {
            if selected.len() > 100_000 {
                selected.retain(|_, left| *left > 0);
            }
            selected.insert(key, self.config.segment - 1);
            return Some(true);
        }
        None
    }

    /// A new plan id for `owner`, remembered with whether its plan is captured.
    pub fn issue(&self, owner: &str, captured: bool, action_dim: usize) -> String {
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        let id = format!("{:016x}-{n:x}", self.salt);
        let mut r = self.registry.lock().unwrap_or_else(|e| e.into_inner());
        r.expire(self.config.plan_ttl);
        r.order.push_back((Instant::now(), id.clone()));
        r.ids.insert(
            id.clone(),
            Issued { owner: owner.to_string(), captured, action_dim, reported: false },
        );
        id
    }

    /// Hands an event to the writer unless its queue is full (then it is dropped and counted).
    pub fn send(&self, event: Event) {
        if self.failed.load(Ordering::Relaxed) {
            return self.drop_one("failed");
        }
        let tx = self.tx.lock().unwrap_or_else(|e| e.into_inner());
        match tx.as_ref().map(|t| t.try_send(event)) {
            Some(Ok(())) => {}
            Some(Err(TrySendError::Full(_))) => self.drop_one("queue_full"),
            Some(Err(TrySendError::Disconnected(_))) | None => self.drop_one("stopped"),
        }
    }

    fn drop_one(&self, reason: &'static str) {
        self.dropped.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("hint_capture_dropped_total", "reason" => reason).increment(1);
    }

    /// Plans and reports dropped on the request path so far (queue full, capture stopped);
    /// `hint_capture_dropped_total` counts these and the rows of shards that failed.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Checks one report of `owner` and passes it on when it is on a captured plan.
    pub fn report(&self, owner: &str, r: pb::StepReport) -> ReportOutcome {
        let outcome = self.check_report(owner, &r);
        metrics::counter!("hint_reports_total", "outcome" => outcome.label()).increment(1);
        if outcome == ReportOutcome::Accepted {
            self.send(Event::Report(Outcome {
                plan_id: r.plan_id,
                action: r.action,
                pose_change: [r.dx, r.dy, r.dyaw],
                collision: r.collision,
                episode_end: r.episode_end,
            }));
        }
        outcome
    }

    fn check_report(&self, owner: &str, r: &pb::StepReport) -> ReportOutcome {
        let mut reg = self.registry.lock().unwrap_or_else(|e| e.into_inner());
        reg.expire(self.config.plan_ttl);
        let Some(issued) = reg.ids.get_mut(&r.plan_id) else { return ReportOutcome::Unknown };
        if issued.owner != owner {
            return ReportOutcome::Denied;
        }
        let finite = r.action.iter().chain(&[r.dx, r.dy, r.dyaw]).all(|v| v.is_finite());
        if r.action.len() != issued.action_dim || !finite || issued.reported {
            return ReportOutcome::Invalid;
        }
        issued.reported = true;
        if issued.captured { ReportOutcome::Accepted } else { ReportOutcome::Uncaptured }
    }

    /// Stops capturing: the writer joins what it has, writes every shard and ends (waiting at
    /// most `deadline` for it).
    pub fn shutdown(&self, deadline: Duration) {
        self.tx.lock().unwrap_or_else(|e| e.into_inner()).take();
        let Some(worker) = self.worker.lock().unwrap_or_else(|e| e.into_inner()).take() else {
            return;
        };
        let start = Instant::now();
        while !worker.is_finished() && start.elapsed() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        if worker.is_finished() {
            let _ = worker.join();
            let w = &self.written;
            tracing::info!(
                rows = w.rows.load(Ordering::Relaxed),
                shards = w.shards.load(Ordering::Relaxed),
                "capture written"
            );
        } else {
            tracing::warn!(
                "the capture writer did not finish in {deadline:?}; its open shards are lost"
            );
        }
    }
}

/// The probability that a plan outside a run starts one, so that runs of `segment` plans make
/// up `fraction` of a robot's plans in the long run (see [`Capture::select`]).
fn start_probability(fraction: f64, segment: usize) -> f64 {
    let s = segment.max(1) as f64;
    fraction / (s * (1.0 - fraction) + fraction)
}

fn hash(a: &str, b: &str) -> u64 {
    // FNV-1a: only spreads the sampling between robots.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for byte in a.bytes().chain([0]).chain(b.bytes()) {
        h ^= u64::from(byte);
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// A uniform number in [0, 1) from `x` (splitmix64's finaliser).
fn unit(mut x: u64) -> f64 {
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^= x >> 31;
    (x >> 11) as f64 / (1u64 << 53) as f64
}

/// The dataset metadata of `robot`'s captured rows.
pub fn robot_meta(r: &hint_engine::models::RobotModel, image_shape: [usize; 3]) -> DatasetMeta {
    let m = &r.manifest;
    DatasetMeta {
        schema_version: hint_sim::dataset::SCHEMA_VERSION,
        robot: r.robot.clone(),
        env: "fleet".into(),
        dt: m.dt.unwrap_or(0.25),
        image_shape,
        action_names: m.action_names.clone(),
        action_low: r.dynamics.action_low.clone(),
        action_high: r.dynamics.action_high.clone(),
        state_names: m.state_names.clone(),
        policy: "hint-server capture".into(),
        seed: None,
        worlds: None,
        created_by: format!("hint-server {}", env!("CARGO_PKG_VERSION")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn capture(dir: &std::path::Path, fraction: f64) -> Capture {
        let mut c = CaptureConfig::new(dir.to_str().unwrap());
        c.fraction = fraction;
        c.segment = 4;
        Capture::start(c, None).unwrap()
    }

    #[test]
    fn about_the_fraction_is_selected_in_runs_of_a_segment() {
        let dir = tempfile::tempdir().unwrap();
        let c = capture(dir.path(), 0.25);
        let mut picked = 0;
        let mut starts = 0;
        let n = 20_000;
        for _ in 0..n {
            let s = c.select("robot-a", "jackal");
            c.issue("robot-a", s.is_some(), 2);
            picked += usize::from(s.is_some());
            starts += usize::from(s == Some(true));
        }
        let share = picked as f64 / n as f64;
        // About 1,250 runs: the share's standard deviation is about 0.006.
        assert!((0.225..0.275).contains(&share), "{share}");
        assert!(picked >= 4 * starts - 4 && picked <= 4 * starts, "{picked} {starts}");
        c.shutdown(Duration::from_secs(5));
    }

    #[test]
    fn the_start_probability_makes_the_share_the_fraction() {
        for (f, s) in [(0.1, 8), (0.25, 4), (0.5, 1), (0.9, 16)] {
            let p = start_probability(f, s);
            let s = s as f64;
            let share = s * p / (s * p + 1.0 - p);
            assert!((share - f).abs() < 1e-12, "{f} {s} {share}");
        }
    }

    #[test]
    fn reports_are_bound_to_their_identity_and_counted() {
        let dir = tempfile::tempdir().unwrap();
        let c = capture(dir.path(), 1.0);
        let mine = c.issue("a", true, 2);
        let other = c.issue("b", false, 2);
        let report = |id: &str, action: Vec<f32>| pb::StepReport {
            plan_id: id.into(),
            action,
            dy: 0.1,
            ..Default::default()
        };
        assert_eq!(c.report("a", report(&other, vec![0.0, 0.0])), ReportOutcome::Denied);
        assert_eq!(c.report("a", report("nope", vec![0.0, 0.0])), ReportOutcome::Unknown);
        assert_eq!(c.report("a", report(&mine, vec![0.0])), ReportOutcome::Invalid);
        assert_eq!(c.report("a", report(&mine, vec![0.0, f32::NAN])), ReportOutcome::Invalid);
        assert_eq!(c.report("a", report(&mine, vec![0.0, 0.5])), ReportOutcome::Accepted);
        assert_eq!(c.report("a", report(&mine, vec![0.0, 0.5])), ReportOutcome::Invalid);
        assert_eq!(c.report("b", report(&other, vec![0.0, 0.5])), ReportOutcome::Uncaptured);
        c.shutdown(Duration::from_secs(5));
    }

    #[test]
    fn an_unwritable_directory_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a-file");
        std::fs::write(&file, b"x").unwrap();
        let bad = file.join("capture");
        let e = Capture::start(CaptureConfig::new(bad.to_str().unwrap()), None).err().unwrap();
        assert!(e.contains(bad.to_str().unwrap()), "{e}");
        let mut c = CaptureConfig::new(dir.path().to_str().unwrap());
        c.fraction = 2.0;
        assert!(Capture::start(c, None).err().unwrap().contains("--capture-fraction"));
    }
}
