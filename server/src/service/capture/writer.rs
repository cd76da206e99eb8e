//! The capture writer thread: joins reports to captured plans into episodes, and writes them
//! as Parquet shards through `object_store`.
//!
//! An episode is a robot's run of captured plans. It is joined when every plan has its report,
//! when a report says the robot bumped or stopped (`episode_end`), or when nothing has arrived
//! for it for a while. Its
//! rows are the plans that have reports, in order, up to the first one without. Each row holds
//! the plan's image and state and the reported action and pose change. The poses are integrated
//! from the odometry. A last row (`done`) holds where the robot ended up and whether it bumped.
//! Rows collect per robot and are written as a shard every `shard_rows` rows or `shard_age`,
//! whole, under a `.partial` name renamed when complete. Beyond the size cap the oldest shards
//! are deleted. A write that fails stops capture for good: it is logged once, and every later
//! event is counted as dropped. Planning never notices.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use hint_sim::dataset::capture::{
    CapturedStep, MARKER, PARTIAL_SUFFIX, SHARD_SUFFIX, encode_shard,
};
use hint_sim::dataset::{DatasetMeta, Step};
use hint_sim::geometry::Pose;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use tokio_stream::StreamExt;

use super::{CaptureConfig, CapturedPlan, Event, Outcome};

/// An episode is joined this long after its last event even if reports are missing.
const EPISODE_TIMEOUT: Duration = Duration::from_secs(10);

/// What the writer has written (read by tests and the closing log line).
#[derive(Default)]
pub struct Written {
    /// Rows in shards written.
    pub rows: AtomicU64,
    /// Shards written.
    pub shards: AtomicU64,
    /// Shards deleted at the size cap.
    pub deleted: AtomicU64,
    /// Names of the shards written, oldest first (kept for tests; capped).
    pub names: Mutex<Vec<String>>,
}

/// Where shards go: an object store and the prefix inside it.
pub struct Store {
    store: Arc<dyn ObjectStore>,
    shown: String,
    runtime: tokio::runtime::Runtime,
}

impl Store {
    /// Opens `dir`: a local directory (created if needed), `file:///path` or
    /// `s3://bucket/prefix` (see `s3`). A store that cannot be written is refused, naming it.
    ///
    /// # Errors
    /// `dir` and why it cannot be used.
    pub fn open(dir: &str) -> Result<Self, String> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| format!("capture runtime: {e}"))?;
        let store: Arc<dyn ObjectStore> = if let Some(rest) = dir.strip_prefix("s3://") {
            s3(dir, rest)?
        } else if dir.contains("://") && !dir.starts_with("file://") {
            return Err(format!(
                "--capture {dir}: unsupported scheme (a directory, file:///path or s3://bucket/prefix)"
            ));
        } else {
            let path = std::path::Path::new(dir.strip_prefix("file://").unwrap_or(dir));
            std::fs::create_dir_all(path)
                .map_err(|e| format!("--capture {dir}: cannot create the directory: {e}"))?;
            let local = object_store::local::LocalFileSystem::new_with_prefix(path)
                .map_err(|e| format!("--capture {dir}: {e}"))?;
            Arc::new(local)
        };
        let s = Self { store, shown: dir.to_string(), runtime };
        // Refuse at start-up what could not be written later.
        let probe = ObjectPath::from(".hint-capture-probe");
        s.block(s.store.put(&probe, PutPayload::from_static(b"probe")))
            .and_then(|_| s.block(s.store.delete(&probe)))
            .map_err(|e| format!("--capture {dir}: cannot be written: {e}"))?;
        let marker = ObjectPath::from(MARKER);
        if s.block(s.store.head(&marker)).is_err() {
            let text = format!(
                "{{\"format\": \"hint-capture\", \"version\": 1, \"created_by\": \"hint-server {}\"}}\n",
                env!("CARGO_PKG_VERSION")
            );
            s.block(s.store.put(&marker, PutPayload::from(text.into_bytes())))
                .map_err(|e| format!("--capture {dir}: cannot be written: {e}"))?;
        }
        Ok(s)
    }

    fn block<T>(
        &self,
        f: impl Future<Output = object_store::Result<T>>,
    ) -> object_store::Result<T> {
        self.runtime.block_on(f)
    }

    /// The shards there now, `(name, bytes)` oldest first; half-written ones (`.partial`,
    /// left by a killed server) are deleted.
    fn existing(&self) -> object_store::Result<Vec<(ObjectPath, u64)>> {
        let listed: Vec<_> = self.block(async {
            let mut out = Vec::new();
            let mut s = self.store.list(None);
            while let Some(m) = s.next().await {
                out.push(m?);
            }
            Ok(out)
        })?;
        let mut shards = Vec::new();
        for m in listed {
            let name = m.location.as_ref();
            if name.ends_with(PARTIAL_SUFFIX) {
                tracing::info!(shard = name, "deleting a shard a stopped server left half-written");
                self.block(self.store.delete(&m.location))?;
            } else if name.ends_with(SHARD_SUFFIX) {
                shards.push((m.location, m.size));
            }
        }
        // Shard names start with their time: oldest first across robots.
        shards.sort_by(|a, b| file_name(&a.0).cmp(file_name(&b.0)));
        Ok(shards)
    }
}

fn file_name(p: &ObjectPath) -> &str {
    p.as_ref().rsplit('/').next().unwrap_or_default()
}

/// `s3://bucket/prefix`: an S3 bucket or any S3-compatible store, configured as the AWS tools
/// are, from the environment (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_SESSION_TOKEN`,
/// `AWS_REGION`; `AWS_ENDPOINT` for MinIO and the like, with `AWS_ALLOW_HTTP=true` for a plain
/// HTTP endpoint). Replicas capturing to one prefix never collide: shard names carry a
/// per-process salt.
fn s3(dir: &str, rest: &str) -> Result<Arc<dyn ObjectStore>, String> {
    let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
    if bucket.is_empty() {
        return Err(format!("--capture {dir}: no bucket (s3://bucket/prefix)"));
    }
    // The HTTPS client's rustls is built with ring alone; make it the process's provider
    // (a provider installed earlier stays). Deprecated since rustls 0.23.48 for lacking
    // post-quantum key exchange, which only aws-lc-rs has: the second provider decision 035
    // explains we do not build. tonic's `tls-ring` uses the same.
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
    let store = object_store::aws::AmazonS3Builder::from_env()
        .with_bucket_name(bucket)
        .build()
        .map_err(|e| format!("--capture {dir}: {e}"))?;
    let prefix = prefix.trim_matches('/');
    Ok(if prefix.is_empty() {
        Arc::new(store)
    } else {
        Arc::new(object_store::prefix::PrefixStore::new(store, prefix))
    })
}

/// One robot's episode being captured.
struct Episode {
    meta: Arc<DatasetMeta>,
    segment: usize,
    plans: Vec<(CapturedPlan, Option<Outcome>)>,
    last_event: Instant,
    /// A report said it bumped or stopped: nothing after that plan belongs to it.
    ended_at: Option<usize>,
    /// A newer episode of the robot has started: no more plans come to this one.
    closed: bool,
}

impl Episode {
    fn new(p: &CapturedPlan) -> Self {
        Self {
            meta: p.meta.clone(),
            segment: p.segment,
            plans: Vec::new(),
            last_event: Instant::now(),
            ended_at: None,
            closed: false,
        }
    }

    /// Every plan it will have is in and reported.
    fn complete(&self) -> bool {
        let reported = |n: usize| self.plans.iter().take(n).all(|(_, o)| o.is_some());
        match self.ended_at {
            Some(i) => reported(i + 1),
            None => (self.closed || self.plans.len() >= self.segment) && reported(self.plans.len()),
        }
    }

    /// Its rows: the reported prefix, and the last row where the robot ended up.
    fn rows(self) -> Vec<CapturedStep> {
        let n = match self.ended_at {
            Some(i) => i + 1,
            None => self.plans.iter().take_while(|(_, o)| o.is_some()).count(),
        };
        let mut rows = Vec::with_capacity(n + 1);
        let mut pose = Pose::default();
        let mut bumped = false;
        for (i, (p, o)) in self.plans.into_iter().take(n).enumerate() {
            let o = o.expect("the prefix is reported");
            let change = Pose::new(o.pose_change[0], o.pose_change[1], o.pose_change[2]);
            rows.push(CapturedStep {
                step: Step {
                    episode: 0,
                    step: i as u32,
                    image: p.image,
                    state: p.state,
                    action: o.action,
                    pose,
                    pose_change: change,
                    collision: false,
                    done: false,
                },
                plan_id: p.plan_id,
                goal: p.goal,
                planned_actions: p.actions,
                predicted_collision: p.collision,
                perception_version: p.perception_version,
                dynamics_version: p.dynamics_version,
                reported: true,
            });
            pose = pose.compose(change);
            bumped = o.collision;
        }
        if let Some(l) = rows.last() {
            // Where it ended: the image is the last plan's (a `done` row starts no window).
            let end = CapturedStep {
                step: Step {
                    episode: 0,
                    step: n as u32,
                    image: l.step.image.clone(),
                    state: l.step.state.clone(),
                    action: vec![0.0; self.meta.action_names.len()],
                    pose,
                    pose_change: Pose::default(),
                    collision: bumped,
                    done: true,
                },
                plan_id: String::new(),
                goal: l.goal,
                planned_actions: Vec::new(),
                predicted_collision: Vec::new(),
                perception_version: l.perception_version.clone(),
                dynamics_version: l.dynamics_version.clone(),
                reported: false,
            };
            rows.push(end);
        }
        rows
    }
}

/// Rows of one robot waiting for their shard.
struct Pending {
    meta: Arc<DatasetMeta>,
    rows: Vec<CapturedStep>,
    episodes: u32,
    since: Instant,
}

struct Writer {
    store: Store,
    config: CaptureConfig,
    failed: Arc<AtomicBool>,
    written: Arc<Written>,
    /// Episodes being captured, by id.
    episodes: HashMap<u64, Episode>,
    /// Each robot's (identity, robot id) episode that takes its next captured plans.
    current: HashMap<(String, String), u64>,
    next_episode: u64,
    /// Which episode a captured plan id is in.
    plan_episode: HashMap<String, u64>,
    pending: HashMap<String, Pending>,
    shards: VecDeque<(ObjectPath, u64)>,
    bytes: u64,
    sequence: u64,
    salt: u32,
    on_join: Option<super::OnJoin>,
}

/// Starts the writer on its own thread: it opens the store (`dir`) there, since the store's
/// calls block on a runtime of their own, and hands back whether that worked.
pub(super) fn spawn(
    dir: String,
    rx: Receiver<Event>,
    config: CaptureConfig,
    failed: Arc<AtomicBool>,
    written: Arc<Written>,
    on_join: Option<super::OnJoin>,
) -> Result<std::thread::JoinHandle<()>, String> {
    let (ready_tx, ready) = std::sync::mpsc::channel::<Result<(), String>>();
    let handle = std::thread::Builder::new()
        .name("hint-capture".into())
        .spawn(move || {
            let opened = Store::open(&dir).and_then(|store| {
                let shards = store
                    .existing()
                    .map_err(|e| format!("--capture {dir}: listing its shards: {e}"))?;
                Ok((store, shards))
            });
            let (store, shards) = match opened {
                Ok(x) => x,
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            let _ = ready_tx.send(Ok(()));
            let bytes = shards.iter().map(|s| s.1).sum();
            let salt =
                SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().subsec_nanos()
                    ^ std::process::id();
            let mut w = Writer {
                store,
                config,
                failed,
                written,
                episodes: HashMap::new(),
                current: HashMap::new(),
                next_episode: 0,
                plan_episode: HashMap::new(),
                pending: HashMap::new(),
                shards: shards.into(),
                bytes,
                sequence: 0,
                salt,
                on_join,
            };
            w.run(rx);
        })
        .map_err(|e| format!("starting the capture writer: {e}"))?;
    match ready.recv() {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(e)
        }
        Err(_) => Err("the capture writer ended while starting".into()),
    }
}

impl Writer {
    fn run(&mut self, rx: Receiver<Event>) {
        loop {
            match rx.recv_timeout(Duration::from_millis(500)) {
                Ok(Event::Plan(p)) => self.plan(*p),
                Ok(Event::Report(o)) => self.report(o),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            self.tick(false);
        }
        self.tick(true);
    }

    fn plan(&mut self, p: CapturedPlan) {
        let key = (p.owner.clone(), p.meta.robot.clone());
        // A sampled robot starts a new episode; so does one whose episode ended (a bump, or it
        // stopped) while its run of captured plans went on. The old one waits for its last
        // reports.
        let open = self.current.get(&key).copied().filter(|id| {
            self.episodes.get(id).is_some_and(|e| e.ended_at.is_none() && !p.starts_episode)
        });
        let id = match open {
            Some(id) => id,
            None => {
                if let Some(old) = self.current.get(&key).and_then(|id| self.episodes.get_mut(id)) {
                    old.closed = true;
                }
                let id = self.next_episode;
                self.next_episode += 1;
                self.episodes.insert(id, Episode::new(&p));
                self.current.insert(key, id);
                id
            }
        };
        let e = self.episodes.get_mut(&id).expect("inserted above");
        e.last_event = Instant::now();
        self.plan_episode.insert(p.plan_id.clone(), id);
        e.plans.push((p, None));
    }

    fn report(&mut self, o: Outcome) {
        let Some(&id) = self.plan_episode.get(&o.plan_id) else { return };
        let Some(e) = self.episodes.get_mut(&id) else { return };
        let Some(i) = e.plans.iter().position(|(p, _)| p.plan_id == o.plan_id) else { return };
        e.last_event = Instant::now();
        let ends = (o.collision || o.episode_end) && e.ended_at.is_none_or(|j| i < j);
        e.plans[i].1 = Some(o);
        if ends {
            e.ended_at = Some(i);
            // Plans made after the step that ended it start the robot's next episode.
            let rest: Vec<_> = e.plans.drain(i + 1..).collect();
            if let Some((first, _)) = rest.first() {
                let key = (first.owner.clone(), first.meta.robot.clone());
                let mut next = Episode::new(first);
                next.plans = rest;
                let new_id = self.next_episode;
                self.next_episode += 1;
                for (p, _) in &next.plans {
                    self.plan_episode.insert(p.plan_id.clone(), new_id);
                }
                if self.current.get(&key) == Some(&id) {
                    self.current.insert(key, new_id);
                } else {
                    next.closed = true;
                }
                self.episodes.insert(new_id, next);
            }
        }
    }

    /// Joins the episodes that are complete or stale (all of them at the end) and writes the
    /// shards that are full or old (all of them at the end).
    fn tick(&mut self, last: bool) {
        let ready: Vec<_> = self
            .episodes
            .iter()
            .filter(|(_, e)| last || e.complete() || e.last_event.elapsed() > EPISODE_TIMEOUT)
            .map(|(k, _)| *k)
            .collect();
        for k in ready {
            if let Some(e) = self.episodes.remove(&k) {
                self.current.retain(|_, id| *id != k);
                self.join(e);
            }
        }
        let due: Vec<String> = self
            .pending
            .iter()
            .filter(|(_, p)| {
                !p.rows.is_empty()
                    && (last
                        || p.rows.len() >= self.config.shard_rows
                        || p.since.elapsed() >= self.config.shard_age)
            })
            .map(|(r, _)| r.clone())
            .collect();
        for robot in due {
            self.write(&robot);
        }
    }

    fn join(&mut self, e: Episode) {
        for (p, _) in &e.plans {
            self.plan_episode.remove(&p.plan_id);
        }
        let meta = e.meta.clone();
        let rows = e.rows();
        if rows.len() < 2 {
            return; // no step was reported
        }
        let robot = meta.robot.clone();
        if let Some(hook) = &self.on_join {
            hook(super::Joined { robot: robot.clone(), rows: rows.clone() });
        }
        if self.pending.get(&robot).is_some_and(|p| p.meta != meta) {
            // The robot's model changed (a reload): its rows go to a shard of their own.
            self.write(&robot);
            self.pending.remove(&robot);
        }
        self.pending.entry(robot.clone()).or_insert_with(|| Pending {
            meta,
            rows: Vec::new(),
            episodes: 0,
            since: Instant::now(),
        });
        self.add(&robot, rows);
    }

    fn add(&mut self, robot: &str, mut rows: Vec<CapturedStep>) {
        let p = self.pending.get_mut(robot).expect("created by join");
        if p.rows.is_empty() {
            p.since = Instant::now();
        }
        for r in &mut rows {
            r.step.episode = p.episodes;
        }
        p.episodes += 1;
        p.rows.append(&mut rows);
    }

    fn write(&mut self, robot: &str) {
        let Some(p) = self.pending.get_mut(robot) else { return };
        let rows = std::mem::take(&mut p.rows);
        p.episodes = 0;
        if rows.is_empty() || self.failed.load(Ordering::Relaxed) {
            return;
        }
        let meta = p.meta.clone();
        let bytes = match encode_shard(&meta, &rows, 1) {
            Ok(b) => b,
            Err(e) => {
                // A row that does not fit is a bug upstream; lose the shard, keep capturing.
                tracing::error!(robot, "capture shard not encoded, its rows are lost: {e}");
                metrics::counter!("hint_capture_dropped_total", "reason" => "encode")
                    .increment(rows.len() as u64);
                return;
            }
        };
        let ms = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().as_millis();
        self.sequence += 1;
        let name = format!("{ms:013}-{:08x}-{:06}", self.salt, self.sequence);
        let final_path = ObjectPath::from(format!("{robot}/{name}{SHARD_SUFFIX}"));
        let partial = ObjectPath::from(format!("{robot}/{name}{PARTIAL_SUFFIX}"));
        let size = bytes.len() as u64;
        let result = self
            .store
            .block(self.store.store.put(&partial, PutPayload::from(bytes)))
            .and_then(|_| self.store.block(self.store.store.rename(&partial, &final_path)));
        if let Err(e) = result {
            self.failed.store(true, Ordering::Relaxed);
            tracing::error!(
                dir = %self.store.shown,
                "capture stopped: writing a shard failed ({e}); planning goes on, later captures \
                 are counted in hint_capture_dropped_total"
            );
            let _ = self.store.block(self.store.store.delete(&partial));
            metrics::counter!("hint_capture_dropped_total", "reason" => "failed")
                .increment(rows.len() as u64);
            return;
        }
        self.written.rows.fetch_add(rows.len() as u64, Ordering::Relaxed);
        self.written.shards.fetch_add(1, Ordering::Relaxed);
        {
            let mut names = self.written.names.lock().unwrap_or_else(|e| e.into_inner());
            if names.len() < 10_000 {
                names.push(final_path.to_string());
            }
        }
        metrics::counter!("hint_capture_rows_total", "robot" => robot.to_string())
            .increment(rows.len() as u64);
        metrics::counter!("hint_capture_shards_total").increment(1);
        self.shards.push_back((final_path, size));
        self.bytes += size;
        while self.bytes > self.config.max_bytes && self.shards.len() > 1 {
            let (old, size) = self.shards.pop_front().expect("more than one");
            match self.store.block(self.store.store.delete(&old)) {
                Ok(()) => {
                    self.bytes -= size;
                    self.written.deleted.fetch_add(1, Ordering::Relaxed);
                    metrics::counter!("hint_capture_deleted_total").increment(1);
                }
                Err(e) => {
                    tracing::warn!(shard = %old, "could not delete a shard at the size cap: {e}");
                    self.bytes -= size;
                }
            }
        }
        metrics::gauge!("hint_capture_bytes").set(self.bytes as f64);
    }
}
