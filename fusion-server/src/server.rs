//! The running server: Zenoh intake, the decode and inference threads, the store and the
//! queryables.
//!
//! Threads: Zenoh's callbacks only copy a sample into its camera's bounded intake queue; one
//! decode thread validates, decodes and preprocesses (off the async reactor); one inference
//! thread polls the synchronizer, runs the networks, appends each step to the store and only
//! then publishes it. Queries run on tokio's blocking pool, reading the store without holding
//! the lock the inference thread appends under.

use std::collections::BTreeMap;
use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use mvsa_domain::DomainSpec;
use mvsa_model::decision::Fused;
use mvsa_model::health::{self, HealthLimits};
use mvsa_model::manifest::Preprocessing;
use mvsa_model::runtime::{self, SessionOptions};
use mvsa_proto::keys::{self, CamPrefix};
use mvsa_proto::{CameraId, ExpertId, Prediction, Step, TrajectoryPage, ViewContribution};
use serde::Serialize;
use zenoh::Wait as _;
use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::Query;
use zenoh::sample::SampleKind;

use crate::engine::{ActionHistory, EncoderMode, Engine, Inference, Input};
use crate::experts::{ExpertSplitter, ExpertsConfig};
use crate::intake::{FreezeWatch, Intake, Raw, Reject, Validator, decode_pixels};
use crate::metrics::{LogLimiter, Metrics, Snapshot};
use crate::query;
use crate::scrub::{PassRecord, Scrub, ScrubConfig, ScrubStatus};
use crate::store::{Durability, Retention, StepStore, StoreConfig};
use crate::sync::{
    ClockChange, ClockReading, ClockWatch, Pacer, ProbeChange, PushError, SilenceChange,
    SyncConfig, SyncSet, Synchronizer,
};

/// Everything the server needs to start.
#[derive(Debug, Clone)]
pub struct Config {
    pub spec: DomainSpec,
    pub models: PathBuf,
    pub data_dir: PathBuf,
    pub cams_prefix: CamPrefix,
    /// Camera feeding each spec view (spec order); `None` or missing = the spec's default.
    pub camera_overrides: Vec<Option<CameraId>>,
    pub sync: SyncConfig,
    /// The rate a camera faster than it is thinned to (see [`Pacer`]): the domain's, the rate
    /// the networks were trained at. `None` keeps every frame (the benchmark's raw-throughput
    /// run); the action window then spans fewer seconds at higher camera rates.
    pub pace_hz: Option<f64>,
    pub intake_queue: usize,
    pub max_clock_skew_ns: u64,
    /// How often every camera host's clock is queried (`<cams>/*/clock`), to tell a clock that
    /// is off from frames slow to arrive; `None`: never.
    pub clock_probe_every: Option<Duration>,
    pub durability: Durability,
    /// How much history the step store keeps per expert (default: all of it).
    pub retention: Retention,
    /// The background read of the store's closed segments (`crate::scrub`); `None`: never.
    pub scrub: Option<ScrubConfig>,
    pub ort_dylib: Option<PathBuf>,
    pub session: SessionOptions,
    pub encoder_mode: EncoderMode,
    /// The detector stage; required by domains with several experts, unused otherwise.
    pub experts: Option<ExpertsConfig>,
    /// Frames the view-health check judges unfit are treated as absent views.
    pub health: HealthLimits,
    /// A camera whose picture has not changed, bit for bit, for this many frames in a row is
    /// frozen: its frames are absent views until it changes (0: never).
    pub frozen_after_frames: u32,
    pub zenoh: zenoh::Config,
}

impl Config {
    /// Defaults for a domain: the spec's cameras, sync derived from its frame rate.
    pub fn new(spec: DomainSpec, models: PathBuf, data_dir: PathBuf, zenoh: zenoh::Config) -> Self {
        Self {
            sync: SyncConfig::for_rate(spec.frame_rate_hz),
            pace_hz: Some(spec.frame_rate_hz),
            models,
            data_dir,
            cams_prefix: CamPrefix::default(),
            camera_overrides: Vec::new(),
            intake_queue: 4,
            max_clock_skew_ns: 5_000_000_000,
            clock_probe_every: Some(CLOCK_PROBE_EVERY),
            durability: Durability::EveryStep,
            retention: Retention::default(),
            scrub: Some(ScrubConfig::default()),
            ort_dylib: None,
            session: SessionOptions::default(),
            encoder_mode: EncoderMode::Cached,
            experts: None,
            health: HealthLimits::default(),
            frozen_after_frames: frozen_after_frames(FROZEN_AFTER_S, spec.frame_rate_hz),
            spec,
            zenoh,
        }
    }
}

/// The default [`Config::clock_probe_every`].
pub const CLOCK_PROBE_EVERY: Duration = Duration::from_secs(5);

/// What a run did, returned at shutdown.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    pub steps: u64,
    pub stored: u64,
    pub sync: crate::sync::SyncCounters,
    pub rejected: BTreeMap<String, u64>,
}

#[derive(Debug, Clone, Default)]
struct CameraState {
    alive: bool,
    /// The camera's liveliness token was withdrawn and not declared again: frames still in the
    /// intake (stragglers sent before it went) do not make it alive again.
    token_gone: bool,
    last_frame: Option<Instant>,
    last_capture_ns: Option<u64>,
    last_seq: Option<u64>,
    /// Measures the camera's rate from its valid frames' stamps and thins it to the domain's.
    pace: Pacer,
    /// A warning that the rate is off the domain's is out (re-armed once it is back).
    rate_warned: bool,
    /// The camera is known to be thinned (logged once each time it starts).
    thinning_logged: bool,
    /// Repeats of one picture, bit for bit (a frozen stream).
    freeze: FreezeWatch,
}

/// How long a camera's picture may stay the same, bit for bit, before it is judged frozen.
pub const FROZEN_AFTER_S: f64 = 1.0;

/// The frames at `frame_rate_hz` in `seconds` (at least 1), or 0 for 0 seconds (off).
pub fn frozen_after_frames(seconds: f64, frame_rate_hz: f64) -> u32 {
    if seconds <= 0.0 {
        return 0;
    }
    (seconds * frame_rate_hz)
        .ceil()
        .clamp(1.0, f64::from(u32::MAX)) as u32
}

/// A camera more than this far below the domain's frame rate (as a ratio) is warned about.
const RATE_WARN_OFF: f64 = 0.25;

/// One camera's frame, ready for inference: per expert (domain order) its preprocessed frame,
/// `None` where the detector did not find that expert (single-expert domains: always `Some`).
#[derive(Debug)]
struct Prepared {
    inputs: Vec<Option<Input>>,
}

struct Shared {
    spec: DomainSpec,
    pace_hz: Option<f64>,
    /// The cameras' capture delays, and whose clock is off the others'.
    clocks: Mutex<ClockWatch>,
    /// The domain's experts, in its order.
    experts: Vec<ExpertId>,
    cameras: Vec<CameraId>,
    views: Vec<String>,
    prefix: CamPrefix,
    preprocessing: Preprocessing,
    health: HealthLimits,
    frozen_after_frames: u32,
    model_id: String,
    model_variant: String,
    intake: Mutex<Intake>,
    intake_ready: Condvar,
    sync: Mutex<Synchronizer<Prepared>>,
    sync_ready: Condvar,
    camera_state: Mutex<Vec<CameraState>>,
    validators: Mutex<Vec<Validator>>,
    store: Mutex<StepStore>,
    /// What the store's scrub has done (`None`: it is off).
    scrub: Option<Scrub>,
    metrics: Metrics,
    log: LogLimiter,
    stop: AtomicBool,
    started: Instant,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Host clock, ns since the Unix epoch.
pub fn unix_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Shared {
    fn reject(&self, camera: &str, reject: &Reject) {
        self.metrics.reject(camera, reject.cause());
        let cause = format!("{camera}/{}", reject.cause());
        if let Some(suppressed) = self.log.check(&cause) {
            tracing::warn!(suppressed, "frame refused: {reject}");
        }
    }

    fn snapshot(&self) -> Snapshot {
        let states = lock(&self.camera_state).clone();
        let clocks = lock(&self.clocks).clone();
        let (silent, sync) = {
            let sync = lock(&self.sync);
            (sync.silent(), sync.counters())
        };
        let store = lock(&self.store);
        Snapshot {
            alive: states.iter().map(|s| s.alive).collect(),
            silent,
            last_frame_age_s: states
                .iter()
                .map(|s| s.last_frame.map(|t| t.elapsed().as_secs_f64()))
                .collect(),
            frame_rate_hz: states.iter().map(|s| s.pace.rate().hz()).collect(),
            capture_delay_s: (0..states.len())
                .map(|i| clocks.delay_ms(i).map(|ms| ms * 1e-3))
                .collect(),
            clock_suspect: (0..states.len()).map(|i| clocks.suspect(i)).collect(),
            clock_left_out: (0..states.len()).map(|i| clocks.left_out(i)).collect(),
            clock_unanswered: (0..states.len()).map(|i| clocks.unanswered(i)).collect(),
            clock_offset_s: (0..states.len())
                .map(|i| clocks.reading(i).map(|r| r.offset_ms * 1e-3))
                .collect(),
            intake_dropped: lock(&self.intake).dropped().to_vec(),
            sync,
            steps_stored: store
                .experts()
                .map(|e| (e.to_owned(), store.len(e)))
                .collect(),
            retired: store.retired(),
            scrub: self.scrub.as_ref().map(Scrub::status),
            store_open: store.recovery().clone(),
            store_time_regressions: store.time_regressions(),
        }
    }
}

/// Starts the server and runs it until `shutdown` resolves.
pub async fn run(config: Config, shutdown: impl Future<Output = ()>) -> Result<Summary> {
    let server = Server::start(config).await?;
    shutdown.await;
    server.stop().await
}

/// A started server; [`Server::stop`] shuts it down cleanly.
pub struct Server {
    shared: Arc<Shared>,
    session: zenoh::Session,
    threads: Vec<std::thread::JoinHandle<()>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl std::fmt::Debug for Server {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server")
            .field("experts", &self.shared.experts)
            .finish()
    }
}

impl Server {
    /// Loads and checks the model, opens the store, connects to Zenoh and starts serving.
    pub async fn start(config: Config) -> Result<Self> {
        let spec = config.spec.clone();
        let multi = spec.n_experts() > 1;
        if multi && config.experts.is_none() {
            return Err(anyhow!(
                "domain {} has {} experts ({}): one masked stream per expert needs a detector; give --detector DIR (a directory written by `mvsa-trainer detector`)",
                spec.name,
                spec.n_experts(),
                spec.experts.names.join(", ")
            ));
        }
        let experts: Vec<ExpertId> = spec
            .experts
            .names
            .iter()
            .map(|n| {
                ExpertId::new(n.clone())
                    .map_err(|e| anyhow!("domain {}: expert name {n:?}: {e}", spec.name))
            })
            .collect::<Result<_>>()?;
        if experts.is_empty() {
            return Err(anyhow!("domain {} names no expert", spec.name));
        }
        let env = runtime::environment(config.ort_dylib.as_deref())?;
        let engine = Engine::load(
            &config.models,
            &spec,
            env,
            config.session,
            config.encoder_mode,
        )
        .with_context(|| format!("models {}", config.models.display()))?;
        let views = engine.views().to_vec();
        let cameras: Vec<CameraId> = views
            .iter()
            .map(|v| {
                let index = spec
                    .view_index(v)
                    .ok_or_else(|| anyhow!("model view {v} is not in the domain spec"))?;
                match config.camera_overrides.get(index).cloned().flatten() {
                    Some(c) => Ok(c),
                    None => CameraId::new(spec.views[index].camera.as_str())
                        .map_err(|e| anyhow!("camera of view {v}: {e}")),
                }
            })
            .collect::<Result<_>>()?;
        // One camera feeding two views would give the second none of its frames (a frame goes
        // to the first view of its camera), silently.
        for (i, c) in cameras.iter().enumerate() {
            if let Some(j) = cameras[..i].iter().position(|d| d == c) {
                return Err(anyhow!(
                    "camera {} feeds both view {} and view {}: each view needs a camera of its \
                     own (--camera VIEW=CAMERA)",
                    c.as_str(),
                    views[j],
                    views[i]
                ));
            }
        }
        let preprocessing = engine.manifest().preprocessing.clone();
        let splitter = match (&config.experts, multi) {
            (Some(experts), true) => Some(
                ExpertSplitter::open(experts, &spec, &views, env, config.session)
                    .with_context(|| format!("detector {}", experts.detector.display()))?,
            ),
            _ => None,
        };
        let mut store_config = StoreConfig::new(config.data_dir.clone());
        store_config.durability = config.durability;
        store_config.retention = config.retention;
        let store = StepStore::open(store_config)
            .with_context(|| format!("data dir {}", config.data_dir.display()))?;
        let recovery = store.recovery().clone();
        let last_scrub = config
            .scrub
            .and_then(|_| PassRecord::load(&config.data_dir));
        tracing::info!(
            steps = recovery.steps,
            truncated_bytes = recovery.truncated_bytes,
            corrupt_segments = recovery.corrupt_segments,
            dir = %config.data_dir.display(),
            "step store opened"
        );
        let n = cameras.len();
        let validators = cameras
            .iter()
            .map(|c| Validator::new(c.as_str(), &preprocessing, config.max_clock_skew_ns))
            .collect();
        if let Some(hz) = config.pace_hz
            && !(hz.is_finite() && hz > 0.0)
        {
            bail!("the pacing rate must be a positive number of frames per second, got {hz}");
        }
        let shared = Arc::new(Shared {
            pace_hz: config.pace_hz,
            clocks: Mutex::new(ClockWatch::new(n, config.sync.tolerance_ns)),
            experts: experts.clone(),
            views: views.clone(),
            prefix: config.cams_prefix.clone(),
            model_id: engine.manifest().model_id.clone(),
            model_variant: format!("{:?}", engine.manifest().variant),
            preprocessing,
            health: config.health,
            frozen_after_frames: config.frozen_after_frames,
            intake: Mutex::new(Intake::new(n, config.intake_queue)),
            intake_ready: Condvar::new(),
            sync: Mutex::new(Synchronizer::new(n, config.sync)),
            sync_ready: Condvar::new(),
            camera_state: Mutex::new(vec![CameraState::default(); n]),
            validators: Mutex::new(validators),
            store: Mutex::new(store),
            scrub: config.scrub.map(|c| Scrub::new(&c, last_scrub.as_ref())),
            metrics: Metrics::new(cameras.iter().map(|c| c.as_str().to_owned()).collect()),
            log: LogLimiter::new(Duration::from_secs(10)),
            stop: AtomicBool::new(false),
            started: Instant::now(),
            cameras,
            spec,
        });

        let session = zenoh::open(config.zenoh.clone())
            .await
            .map_err(|e| anyhow!("zenoh: {e}"))?;
        let mut lives = Vec::with_capacity(experts.len());
        for expert in &experts {
            lives.push(
                session
                    .declare_publisher(keys::state_action(expert))
                    .encoding(Encoding::APPLICATION_JSON)
                    .congestion_control(CongestionControl::Block)
                    .priority(Priority::DataHigh)
                    .await
                    .map_err(|e| anyhow!("zenoh: {e}"))?,
            );
        }

        let mut threads = Vec::new();
        let s = shared.clone();
        threads.push(
            std::thread::Builder::new()
                .name("mvsa-decode".into())
                .spawn(move || decode_loop(&s, splitter))?,
        );
        let s = shared.clone();
        threads.push(
            std::thread::Builder::new()
                .name("mvsa-infer".into())
                .spawn(move || infer_loop(&s, engine, lives))?,
        );
        if let Some(scrub) = config.scrub {
            let (s, dir) = (shared.clone(), config.data_dir.clone());
            threads.push(
                std::thread::Builder::new()
                    .name("mvsa-scrub".into())
                    .spawn(move || {
                        if let Some(state) = &s.scrub {
                            crate::scrub::run(scrub, &dir, last_scrub, &s.store, state, &s.stop);
                        }
                    })?,
            );
        }

        let s = shared.clone();
        let frames = session
            .declare_subscriber(shared.prefix.all())
            .callback(move |sample| on_frame(&s, sample))
            .await
            .map_err(|e| anyhow!("zenoh: {e}"))?;
        let s = shared.clone();
        let alive = session
            .liveliness()
            .declare_subscriber(shared.prefix.all_liveliness())
            .history(true)
            .callback(move |sample| on_liveliness(&s, sample))
            .await
            .map_err(|e| anyhow!("zenoh: {e}"))?;

        let mut tasks = Vec::new();
        // One expert: `mvsa/trajectory` and `mvsa/trajectory/<expert>` serve it. Several:
        // each expert's own key, and `mvsa/trajectory` answers with an error naming them.
        let mut trajectory_keys: Vec<(String, Option<usize>)> = experts
            .iter()
            .enumerate()
            .map(|(k, e)| (keys::trajectory(e), Some(k)))
            .collect();
        trajectory_keys.push((keys::TRAJECTORY.to_owned(), (!multi).then_some(0)));
        for (key, expert) in trajectory_keys {
            tasks.push(
                serve(
                    &session,
                    key.clone(),
                    shared.clone(),
                    move |s, q| match expert {
                        Some(k) => answer_trajectory(s, q, &key, k),
                        None => refuse_ambiguous(s, q, &key),
                    },
                )
                .await?,
            );
        }
        tasks.push(
            serve(&session, keys::STATUS.to_owned(), shared.clone(), |s, q| {
                let body = serde_json::to_vec(&status(s)).unwrap_or_default();
                reply(s, &q, keys::STATUS, body, "application/json");
            })
            .await?,
        );
        tasks.push(
            serve(
                &session,
                keys::METRICS.to_owned(),
                shared.clone(),
                |s, q| {
                    let body = crate::metrics::render(&s.metrics, &s.snapshot()).into_bytes();
                    reply(s, &q, keys::METRICS, body, "text/plain; version=0.0.4");
                },
            )
            .await?,
        );
        if let Some(every) = config.clock_probe_every {
            tasks.push(tokio::spawn(probe_clocks(
                session.clone(),
                shared.clone(),
                every,
            )));
        }
        tracing::info!(
            domain = %shared.spec.name,
            experts = ?experts.iter().map(ExpertId::as_str).collect::<Vec<_>>(),
            model = %shared.model_id,
            cameras = ?shared.cameras.iter().map(CameraId::as_str).collect::<Vec<_>>(),
            stored = recovery.steps,
            "fusion server up"
        );
        Ok(Self {
            shared,
            session,
            threads,
            tasks,
            _subscribers: vec![frames, alive],
        })
    }

    /// Steps stored so far, all experts together.
    pub fn stored(&self) -> u64 {
        total_stored(&self.shared)
    }

    /// Stops intake, lets the threads finish, syncs the store and closes the session.
    pub async fn stop(self) -> Result<Summary> {
        let Self {
            shared,
            session,
            threads,
            tasks,
            _subscribers,
        } = self;
        drop(_subscribers);
        shared.stop.store(true, Ordering::SeqCst);
        shared.intake_ready.notify_all();
        shared.sync_ready.notify_all();
        for t in tasks {
            t.abort();
        }
        tokio::task::spawn_blocking(move || {
            for t in threads {
                let _ = t.join();
            }
        })
        .await
        .map_err(|e| anyhow!("joining the server threads: {e}"))?;
        // Closed, not only synced: the data directory is free for the next server at once,
        // whatever still holds `shared` (an aborted task not yet dropped).
        lock(&shared.store).close()?;
        let stored = total_stored(&shared);
        session.close().await.map_err(|e| anyhow!("zenoh: {e}"))?;
        let rejected = shared.metrics.rejected_by_cause();
        Ok(Summary {
            steps: shared.metrics.steps.load(Ordering::Relaxed),
            stored,
            sync: lock(&shared.sync).counters(),
            rejected,
        })
    }
}

fn total_stored(s: &Shared) -> u64 {
    let store = lock(&s.store);
    s.experts.iter().map(|e| store.len(e.as_str())).sum()
}

async fn serve(
    session: &zenoh::Session,
    key: String,
    shared: Arc<Shared>,
    handle: impl Fn(&Shared, Query) + Send + Sync + 'static,
) -> Result<tokio::task::JoinHandle<()>> {
    let queryable = session
        .declare_queryable(key.as_str())
        .await
        .map_err(|e| anyhow!("zenoh: {e}"))?;
    let handle = Arc::new(handle);
    Ok(tokio::spawn(async move {
        while let Ok(query) = queryable.recv_async().await {
            let (s, h) = (shared.clone(), handle.clone());
            // Store reads and JSON rendering stay off the reactor threads.
            let _ = tokio::task::spawn_blocking(move || h(&s, query)).await;
        }
    }))
}

fn reply(s: &Shared, q: &Query, key: &str, body: Vec<u8>, encoding: &'static str) {
    match q.reply(key, body).encoding(Encoding::from(encoding)).wait() {
        Ok(()) => s.metrics.query(key, "ok"),
        Err(e) => {
            s.metrics.query(key, "reply_failed");
            if let Some(suppressed) = s.log.check("reply") {
                tracing::warn!(suppressed, "reply on {key} failed: {e}");
            }
        }
    }
}

/// `mvsa/trajectory` on a domain with several experts: which one is meant is not said.
fn refuse_ambiguous(s: &Shared, q: Query, key: &str) {
    s.metrics.query(key, "ambiguous_expert");
    let keys: Vec<String> = s.experts.iter().map(keys::trajectory).collect();
    let body = serde_json::json!({
        "error": format!(
            "domain {} has {} experts; query one of {}",
            s.spec.name,
            s.experts.len(),
            keys.join(", ")
        ),
        "cause": "ambiguous_expert",
        "experts": s.experts.iter().map(ExpertId::as_str).collect::<Vec<_>>(),
        "keys": keys,
    });
    let _ = q
        .reply_err(body.to_string())
        .encoding(Encoding::APPLICATION_JSON)
        .wait();
}

fn answer_trajectory(s: &Shared, q: Query, key: &str, expert: usize) {
    let Some(expert) = s.experts.get(expert) else {
        return;
    };
    let parsed = match query::parse(q.parameters().as_str()) {
        Ok(p) => p,
        Err(e) => {
            s.metrics.query(key, e.cause);
            if let Some(suppressed) = s.log.check(&format!("query/{}", e.cause)) {
                tracing::info!(suppressed, "refused query {}: {e}", q.selector());
            }
            let _ = q
                .reply_err(e.to_json())
                .encoding(Encoding::APPLICATION_JSON)
                .wait();
            return;
        }
    };
    let plan = lock(&s.store).plan(expert.as_str(), parsed.range);
    let page = plan.read();
    let faults = page.corrupt.iter().map(|path| {
        (
            path,
            "store/corrupt",
            "a record of this segment does not read; the query got every step around it".to_owned(),
        )
    });
    let faults = faults.chain(page.unreadable.iter().map(|(path, error)| {
        (
            path,
            "store/unreadable",
            format!(
                "this segment cannot be read ({error}); the query got its steps before the \
                 fault and those of the segments after it"
            ),
        )
    }));
    for (path, kind, what) in faults {
        s.metrics
            .store_corrupt_reads
            .fetch_add(1, Ordering::Relaxed);
        if let Some(suppressed) = s.log.check(kind) {
            tracing::error!(suppressed, path = %path.display(), "step store: {what}");
        }
    }
    let page = TrajectoryPage {
        domain: s.spec.name.clone(),
        expert: Some(expert.clone()),
        steps: page.steps,
        truncated: page.truncated,
    };
    match query::render(&s.spec, &page, parsed.format) {
        Ok((body, encoding)) => reply(s, &q, key, body, encoding),
        Err(e) => {
            s.metrics.query(key, "render_error");
            let _ = q.reply_err(e).wait();
        }
    }
}

fn camera_index(s: &Shared, camera: &CameraId) -> Result<usize, Reject> {
    if let Some(i) = s.cameras.iter().position(|c| c == camera) {
        return Ok(i);
    }
    if s.spec.views.iter().any(|v| v.camera == camera.as_str()) {
        return Err(Reject::UnusedCamera {
            camera: camera.as_str().to_owned(),
        });
    }
    Err(Reject::UnknownCamera {
        camera: camera.as_str().to_owned(),
        known: s
            .cameras
            .iter()
            .map(CameraId::as_str)
            .collect::<Vec<_>>()
            .join(", "),
    })
}

fn on_frame(s: &Shared, sample: zenoh::sample::Sample) {
    if sample.kind() != SampleKind::Put {
        return;
    }
    let key = sample.key_expr().as_str();
    let camera = match s.prefix.parse_frame(key) {
        Ok(c) => c,
        // Liveliness and other keys under the prefix are not frames; only `<cam>/rgbd` is.
        Err(_) if !key.ends_with("/rgbd") => return,
        Err(_) => {
            s.reject(
                "-",
                &Reject::BadKey {
                    key: key.to_owned(),
                },
            );
            return;
        }
    };
    let index = match camera_index(s, &camera) {
        Ok(i) => i,
        Err(r) => {
            // Counted under one label: names from the network must not grow the maps.
            s.reject("(unknown)", &r);
            return;
        }
    };
    s.metrics.received[index].fetch_add(1, Ordering::Relaxed);
    let raw = Raw {
        bytes: sample.payload().to_bytes().into_owned(),
        received_ns: unix_now_ns(),
    };
    lock(&s.intake).push(index, raw);
    s.intake_ready.notify_one();
}

fn on_liveliness(s: &Shared, sample: zenoh::sample::Sample) {
    let Ok(camera) = s.prefix.parse_liveliness(sample.key_expr().as_str()) else {
        return;
    };
    let Some(index) = s.cameras.iter().position(|c| *c == camera) else {
        return;
    };
    let alive = sample.kind() == SampleKind::Put;
    tracing::info!(camera = %camera.as_str(), alive, "camera liveliness");
    {
        let mut st = lock(&s.camera_state);
        st[index].alive = alive;
        st[index].token_gone = !alive;
    }
    lock(&s.sync).set_alive(index, alive, unix_now_ns());
    if !alive {
        // A camera that comes back may come back at another resolution.
        if let Some(v) = lock(&s.validators).get_mut(index) {
            v.resolution = None;
        }
    }
    s.sync_ready.notify_one();
}

/// Queries every camera host's clock (`<cams>/*/clock`) every `every`, for the clock watch to
/// tell a clock that is off from frames slow to arrive. A host that does not answer (an older
/// edge agent, a camera publishing on its own) is simply not measured.
async fn probe_clocks(session: zenoh::Session, s: Arc<Shared>, every: Duration) {
    let key = s.prefix.all_clocks();
    let done = s.clone();
    query_clocks(
        session,
        key,
        every,
        move |key, payload, sent_ns, received_ns| {
            on_clock_reading(&s, key, payload, sent_ns, received_ns);
        },
        move |sent_ns| on_clock_query_done(&done, sent_ns, every),
    )
    .await;
}

/// After each clock query: says, once until it answers again, which live camera's host has
/// left the last few unanswered (see [`ClockWatch::query_done`]).
fn on_clock_query_done(s: &Shared, sent_ns: u64, every: Duration) {
    let alive: Vec<bool> = lock(&s.camera_state).iter().map(|c| c.alive).collect();
    let changes = lock(&s.clocks).query_done(sent_ns, every, &alive);
    for change in changes {
        match change {
            ProbeChange::Unanswered { camera, queries } => {
                let id = &s.cameras[camera];
                let camera = id.as_str();
                tracing::warn!(
                    camera,
                    queries,
                    "camera {camera} is up but its host has given no clock reading to the last \
                     {queries} clock queries ({}): its host clock is not checked, so a clock \
                     that is off cannot be told from frames slow to arrive. Its edge agent \
                     answers the query; an agent without it, access control refusing queries, \
                     or answers that are no reading (counted `clock_reading`) leave it \
                     unanswered",
                    s.prefix.clock(id)
                );
            }
            ProbeChange::Answered { camera } => tracing::info!(
                camera = s.cameras[camera].as_str(),
                "the camera's host answers the clock query again"
            ),
        }
    }
}

/// Queries `key` (a camera prefix's `all_clocks`) a second from now and then every `every`,
/// forever, handing each reply to `on_reply` with this host's clock when the query went out and
/// when the reply came back (`key`, payload, sent, received), and `on_done` the time it went
/// out once every host has answered or the query timed out. A failed query is logged, once
/// until one succeeds. Used by the fusion server and `mvsa record`.
pub async fn query_clocks(
    session: zenoh::Session,
    key: String,
    every: Duration,
    mut on_reply: impl FnMut(&str, &[u8], u64, u64) + Send,
    mut on_done: impl FnMut(u64) + Send,
) {
    let first = tokio::time::Instant::now() + Duration::from_secs(1);
    let mut tick = tokio::time::interval_at(first, every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut failing = false;
    loop {
        tick.tick().await;
        let sent_ns = unix_now_ns();
        let replies = match session
            .get(key.as_str())
            .target(zenoh::query::QueryTarget::All)
            // Each reply as it comes: consolidated, the replies are held until the slowest
            // host's is in, and every reading seems that much later.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(every.min(Duration::from_secs(2)))
            .await
        {
            Ok(replies) => replies,
            Err(e) => {
                if !failing {
                    tracing::warn!("querying the camera hosts' clocks ({key}) failed: {e}");
                }
                failing = true;
                continue;
            }
        };
        failing = false;
        while let Ok(reply) = replies.recv_async().await {
            let received_ns = unix_now_ns();
            if let Ok(sample) = reply.result() {
                let payload = sample.payload().to_bytes();
                on_reply(sample.key_expr().as_str(), &payload, sent_ns, received_ns);
            }
        }
        on_done(sent_ns);
    }
}

/// Takes a camera host's answer to the clock query: counted and logged (`clock_reading`,
/// `unknown_camera`) unless it is a reading of a camera of this model.
fn on_clock_reading(s: &Shared, key: &str, payload: &[u8], sent_ns: u64, received_ns: u64) {
    let refuse = |camera: &str, cause: &'static str, why: String| {
        s.metrics.reject(camera, cause);
        if let Some(suppressed) = s.log.check(&format!("{camera}/{cause}")) {
            tracing::warn!(suppressed, "clock reading on {key} refused: {why}");
        }
    };
    let index = match s.prefix.parse_clock(key) {
        Ok(camera) => match camera_index(s, &camera) {
            Ok(index) => index,
            Err(r) => {
                let why = format!("{:?} is no camera of this model's views", camera.as_str());
                return refuse("(unknown)", r.cause(), why);
            }
        },
        Err(e) => return refuse("-", "bad_key", e.to_string()),
    };
    match mvsa_proto::clock::decode_clock_reading(payload) {
        Ok(camera_ns) => {
            let mut clocks = lock(&s.clocks);
            let reading = ClockReading::new(sent_ns, received_ns, camera_ns);
            if let Some(offset_ms) = clocks.probed(index, reading) {
                tracing::warn!("{}", clocks.own_clock_warning(offset_ms));
            }
            // A reading can show a camera judged ahead to agree with the others' clocks (their
            // links are slower), or not.
            leave_out(s, &mut clocks);
        }
        Err(e) => refuse(s.cameras[index].as_str(), "clock_reading", e.to_string()),
    }
}

/// Warns, once until it is back, about a camera slower than the domain's frame rate: the
/// networks' action window is a number of frames, trained at the domain's rate, so at a lower
/// rate it spans a longer stretch of the task. (A faster camera is thinned to the rate, see
/// [`Pacer`]; that is logged once when it starts.)
fn check_rate(s: &Shared, camera: &str, st: &mut CameraState) {
    let expected = s.spec.frame_rate_hz;
    if st.pace.thinning() != st.thinning_logged {
        st.thinning_logged = st.pace.thinning();
        let hz = st.pace.rate().hz().unwrap_or(0.0);
        if st.thinning_logged {
            tracing::info!(
                camera,
                measured_hz = format!("{hz:.1}"),
                domain_hz = expected,
                "camera runs faster than the domain's frame rate: its frames are thinned to \
                 {expected} per second (counted as thinned, not decoded)"
            );
        } else {
            tracing::info!(
                camera,
                measured_hz = format!("{hz:.1}"),
                "camera no longer thinned"
            );
        }
    }
    let Some(off) = st.pace.rate().off_by(expected) else {
        return;
    };
    let slow = st.pace.rate().hz().is_some_and(|hz| hz < expected);
    if slow && off > RATE_WARN_OFF && !st.rate_warned {
        st.rate_warned = true;
        let hz = st.pace.rate().hz().unwrap_or(0.0);
        let window = s.spec.window as f64;
        tracing::warn!(
            camera,
            measured_hz = format!("{hz:.1}"),
            domain_hz = expected,
            "camera is slower than the domain's frame rate: the {}-frame action window spans \
             {:.2} s instead of the {:.2} s it was trained on; set the camera to {expected} FPS",
            s.spec.window,
            window / hz,
            window / expected
        );
    } else if !slow || off < RATE_WARN_OFF / 2.0 {
        st.rate_warned = false;
    }
}

/// Warns once about each camera the valid frame just taken (camera `index`) makes the clock
/// watch judge off the other cameras' (see [`ClockWatch`]), and notes those back in agreement.
fn check_clocks(s: &Shared, index: usize, capture_ns: u64, seq: u64, received_ns: u64) {
    let mut clocks = lock(&s.clocks);
    for change in clocks.observe(index, received_ns, capture_ns, seq) {
        match change {
            ClockChange::Off { camera, off_ms } => tracing::warn!(
                camera = s.cameras[camera].as_str(),
                capture_delay_ms = format!("{:.0}", clocks.delay_ms(camera).unwrap_or(0.0)),
                "{}",
                clocks.warning(camera, off_ms)
            ),
            ClockChange::Back { camera } => tracing::info!(
                camera = s.cameras[camera].as_str(),
                "camera's clock agrees with the others' again"
            ),
        }
    }
    leave_out(s, &mut clocks);
}

/// Tells the synchronizer which cameras' stamps are ahead of the others' (see
/// [`ClockWatch::left_out`]): stamps ahead do not tell the instant a camera's frames show, and
/// such a camera must not set the sets' time (it took every other view out of the steps).
/// Called with the clock watch locked, so that two threads' changes reach the synchronizer in
/// the order they were judged (the lock order is clock watch, then synchronizer; nothing takes
/// the clock watch while holding the synchronizer).
fn leave_out(s: &Shared, clocks: &mut ClockWatch) {
    let changes = clocks.left_out_changes();
    if changes.is_empty() {
        return;
    }
    let mut sync = lock(&s.sync);
    for (camera, out) in changes {
        sync.set_clock_suspect(camera, out);
        let name = s.cameras[camera].as_str();
        if out {
            tracing::warn!(
                camera = name,
                "camera left out of the steps: its stamps are ahead of the other cameras' and \
                 would set every step's time, so theirs would miss it; its view is absent until \
                 its clock agrees with theirs"
            );
        } else {
            tracing::info!(
                camera = name,
                "camera's stamps are taken in the steps again"
            );
        }
    }
}

/// Notes a valid frame of camera `index` (its rate, capture delay, last frame, liveness) and
/// whether it is kept; a frame left out to pace the camera is counted and its sequence number
/// passed on.
fn admit(s: &Shared, index: usize, capture_ns: u64, seq: u64, received_ns: u64) -> bool {
    check_clocks(s, index, capture_ns, seq, received_ns);
    let mut states = lock(&s.camera_state);
    let st = &mut states[index];
    let keep = match s.pace_hz {
        Some(hz) => st.pace.admit(capture_ns, seq, hz),
        None => {
            st.pace.observe(capture_ns, seq);
            true
        }
    };
    check_rate(s, s.cameras[index].as_str(), st);
    if !keep {
        st.last_frame = Some(Instant::now());
        st.last_capture_ns = Some(capture_ns);
        st.last_seq = Some(seq);
        if !st.token_gone {
            st.alive = true;
        }
        s.metrics.thinned[index].fetch_add(1, Ordering::Relaxed);
        lock(&s.sync).skip(index, seq, received_ns);
    }
    keep
}

fn decode_loop(s: &Shared, mut splitter: Option<ExpertSplitter>) {
    let frame_len = s.preprocessing.frame_len();
    loop {
        let next = {
            let mut intake = lock(&s.intake);
            loop {
                if s.stop.load(Ordering::SeqCst) {
                    return;
                }
                if let Some(item) = intake.pop() {
                    break item;
                }
                intake = s
                    .intake_ready
                    .wait_timeout(intake, Duration::from_millis(100))
                    .map_or_else(|p| p.into_inner().0, |(g, _)| g);
            }
        };
        let (index, raw) = next;
        let camera = s.cameras[index].as_str();
        let key = s.prefix.frame(&s.cameras[index]);
        let checked = lock(&s.validators)[index].check(&key, &raw.bytes, raw.received_ns);
        // A camera faster than the domain's rate is thinned before its pixels are decoded.
        if let Ok(frame) = &checked
            && !admit(s, index, frame.capture_ns, frame.seq, raw.received_ns)
        {
            continue;
        }
        let prepared = checked.and_then(|frame| {
            let pixels = decode_pixels(&frame)?;
            let frozen = lock(&s.camera_state)[index]
                .freeze
                .frozen(&pixels.rgb, s.frozen_after_frames);
            if let Some(repeats) = frozen {
                // Frozen: absent for every expert, until the picture changes.
                s.metrics.unfit(camera, "frozen");
                if let Some(suppressed) = s.log.check(&format!("unfit/{camera}")) {
                    tracing::warn!(
                        suppressed,
                        camera,
                        "frame treated as an absent view: its picture is the same, bit for bit, \
                         as the camera's last {repeats} frames (a frozen camera or driver)"
                    );
                }
                return Ok((frame.capture_ns, frame.seq, vec![None; s.experts.len()]));
            }
            let inputs = match splitter.as_mut() {
                Some(splitter) => {
                    let (inputs, error) = splitter.split(index, &pixels, &s.preprocessing);
                    if let Some(e) = error {
                        s.metrics.detector_errors.fetch_add(1, Ordering::Relaxed);
                        if let Some(suppressed) = s.log.check("detector") {
                            tracing::error!(suppressed, camera, "detector failed: {e}");
                        }
                    }
                    inputs
                        .into_iter()
                        .map(|m| m.map(|m| Input::from(m.input)))
                        .collect()
                }
                None => {
                    let mut input = vec![0.0f32; frame_len];
                    s.preprocessing.apply(&pixels, &mut input);
                    vec![Some(Input::from(input))]
                }
            };
            Ok((frame.capture_ns, frame.seq, inputs))
        });
        // A frame that arrived intact but shows nothing usable (blown out, flat) is kept in
        // the stream as an absent view, so the set still goes out with the other views.
        let prepared = prepared.map(|(capture_ns, seq, inputs)| {
            let inputs = inputs
                .into_iter()
                .map(|input| {
                    let input = input?;
                    match health::assess(&input, &s.preprocessing, &s.health) {
                        None => Some(input),
                        Some(unfit) => {
                            s.metrics.unfit(camera, unfit.cause());
                            if let Some(suppressed) = s.log.check(&format!("unfit/{camera}")) {
                                tracing::warn!(
                                    suppressed,
                                    camera,
                                    "frame treated as an absent view: {unfit}"
                                );
                            }
                            None
                        }
                    }
                })
                .collect::<Vec<_>>();
            (capture_ns, seq, inputs)
        });
        let (capture_ns, seq, inputs) = match prepared {
            Ok(p) => p,
            Err(r) => {
                s.reject(camera, &r);
                continue;
            }
        };
        let (pushed, steps) = {
            let mut sync = lock(&s.sync);
            let pushed = sync.push(index, capture_ns, seq, unix_now_ns(), Prepared { inputs });
            (pushed, sync.take_clock_steps())
        };
        // The clock watch saw the step in `admit` and started the camera's judgement over.
        for step in steps {
            tracing::warn!(
                camera,
                back_s = format!("{:.3}", step.back_ns as f64 * 1e-9),
                dropped = step.dropped,
                "camera's capture clock went back (its sequence runs on): its stream starts over \
                 from the new stamps (a clock set back on its host: an NTP step, or one that ran \
                 ahead corrected)"
            );
        }
        match pushed {
            Ok(()) => {
                s.metrics.accepted[index].fetch_add(1, Ordering::Relaxed);
                let mut st = lock(&s.camera_state);
                st[index].last_frame = Some(Instant::now());
                st[index].last_capture_ns = Some(capture_ns);
                st[index].last_seq = Some(seq);
                // Frames make a camera without a token alive (its token may arrive after its
                // first frames); once its token is withdrawn only a new token does: the
                // synchronizer takes the straggler but does not wait for the camera's next.
                let gone = st[index].token_gone;
                if !gone {
                    st[index].alive = true;
                }
                drop(st);
                if gone {
                    lock(&s.sync).set_alive(index, false, unix_now_ns());
                }
                s.sync_ready.notify_one();
            }
            Err(PushError::Late { .. }) => s.reject(
                camera,
                &Reject::Late {
                    camera: camera.to_owned(),
                    capture_ns,
                },
            ),
            Err(PushError::OutOfOrder { .. }) => s.reject(
                camera,
                &Reject::OutOfOrder {
                    camera: camera.to_owned(),
                    capture_ns,
                },
            ),
            Err(PushError::UnknownCamera(_)) => {}
        }
    }
}

fn infer_loop(s: &Shared, mut engine: Engine, lives: Vec<zenoh::pubsub::Publisher<'static>>) {
    let period_ns = s.spec.frame_period_ns();
    let mut histories = vec![ActionHistory::default(); s.experts.len()];
    let mut last_set_ns: Option<u64> = None;
    loop {
        let set = {
            let mut sync = lock(&s.sync);
            loop {
                if s.stop.load(Ordering::SeqCst) {
                    return;
                }
                let set = sync.poll(unix_now_ns());
                for change in sync.take_silence_changes() {
                    report_silence(s, sync.config(), change);
                }
                if let Some(set) = set {
                    break set;
                }
                sync = s
                    .sync_ready
                    .wait_timeout(sync, Duration::from_millis(5))
                    .map_or_else(|p| p.into_inner().0, |(g, _)| g);
            }
        };
        // A gap of more than a window breaks the action's time series: start it afresh.
        if let Some(last) = last_set_ns
            && set.time_ns.saturating_sub(last) > period_ns * (engine.manifest().window as u64 + 1)
        {
            histories.iter_mut().for_each(ActionHistory::clear);
        }
        last_set_ns = Some(set.time_ns);
        for (k, (history, live)) in histories.iter_mut().zip(&lives).enumerate() {
            process_set(s, &mut engine, history, k, live, &set);
        }
    }
}

/// Logs a camera falling silent (its token up, nothing arriving: sets stop waiting for it) or
/// heard from again, each at most every 10 s per camera (a camera sending once a second or
/// less goes silent and back every time).
fn report_silence(s: &Shared, config: &SyncConfig, (index, silent): SilenceChange) {
    let camera = s.cameras[index].as_str();
    let kind = if silent { "silent" } else { "heard" };
    let Some(suppressed) = s.log.check(&format!("{kind}/{camera}")) else {
        return;
    };
    if silent {
        tracing::warn!(
            suppressed,
            camera,
            "nothing arrived from camera {camera} for {:.0} ms while its liveliness token stays \
             (camera unplugged or stalled, edge agent hung, or every frame refused: see \
             `rejected` in mvsa/status); sets go out without waiting for it until it sends again",
            config.silent_after_ns as f64 * 1e-6
        );
    } else {
        tracing::info!(
            suppressed,
            camera,
            "camera {camera} sends again; sets wait for it again"
        );
    }
}

/// Recognises expert `k`'s step in one synchronized set, stores it, then publishes it.
fn process_set(
    s: &Shared,
    engine: &mut Engine,
    history: &mut ActionHistory,
    k: usize,
    live: &zenoh::pubsub::Publisher<'_>,
    set: &SyncSet<Prepared>,
) {
    let started = Instant::now();
    let inputs: Vec<Option<Input>> = set
        .frames
        .iter()
        .map(|f| {
            f.as_ref()
                .and_then(|(_, p)| p.inputs.get(k).cloned().flatten())
        })
        .collect();
    // An expert no view found: every label unknown, as in the paper, and its action window
    // restarts. (In single-expert domains: every view absent or judged unfit.)
    let inference = if inputs.iter().all(Option::is_none) {
        history.push_absent(inputs.len(), engine.manifest().window);
        let mut unseen = lock(&s.metrics.experts_unseen);
        *unseen.entry(s.experts[k].as_str().to_owned()).or_default() += 1;
        None
    } else {
        match engine.step_with(history, &inputs) {
            Ok(i) => Some(i),
            Err(e) => {
                s.metrics.step_errors.fetch_add(1, Ordering::Relaxed);
                if let Some(suppressed) = s.log.check("inference") {
                    tracing::error!(suppressed, "inference failed, set skipped: {e}");
                }
                return;
            }
        }
    };
    crate::metrics::Metrics::observe(&s.metrics.inference, started.elapsed().as_secs_f64());
    // A view contributes to an expert's step when it delivered a frame in which it was seen.
    let captures: Vec<Option<u64>> = set
        .frames
        .iter()
        .zip(&inputs)
        .map(|(f, input)| match (f, input) {
            (Some((capture, _)), Some(_)) => Some(*capture),
            _ => None,
        })
        .collect();
    let expert = &s.experts[k];
    let mut store = lock(&s.store);
    let step = build_step(
        s,
        expert,
        store.next_seq(expert.as_str()),
        set,
        &captures,
        inference.as_ref(),
    );
    if let Err(e) = store.append(&step) {
        drop(store);
        s.metrics.store_errors.fetch_add(1, Ordering::Relaxed);
        if let Some(suppressed) = s.log.check("store") {
            tracing::error!(suppressed, "step not stored (and so not published): {e}");
        }
        return;
    }
    drop(store);
    s.metrics.steps.fetch_add(1, Ordering::Relaxed);
    match serde_json::to_vec(&step) {
        Ok(body) => {
            if let Err(e) = live.put(body).wait() {
                s.metrics.publish_errors.fetch_add(1, Ordering::Relaxed);
                if let Some(suppressed) = s.log.check("publish") {
                    tracing::warn!(suppressed, "live step not published: {e}");
                }
            }
        }
        Err(e) => tracing::error!("step JSON: {e}"),
    }
    let newest = captures
        .iter()
        .flatten()
        .max()
        .copied()
        .unwrap_or(set.time_ns);
    let latency = unix_now_ns().saturating_sub(newest) as f64 * 1e-9;
    crate::metrics::Metrics::observe(&s.metrics.step_latency, latency);
}

fn prediction(name: &str, classes: &[String], fused: Option<&Fused>) -> Prediction {
    match fused.and_then(|f| classes.get(f.label).map(|c| (f, c))) {
        Some((f, class)) => Prediction {
            name: name.to_owned(),
            label: class.clone(),
            index: Some(f.label as u32),
            prob: f.confidence(),
        },
        None => Prediction {
            name: name.to_owned(),
            label: "unknown".into(),
            index: classes
                .iter()
                .position(|c| c == "unknown")
                .map(|i| i as u32),
            prob: 0.0,
        },
    }
}

/// `inference` is `None` for an expert no view found: every label `unknown`.
fn build_step(
    s: &Shared,
    expert: &ExpertId,
    seq: u64,
    set: &SyncSet<Prepared>,
    captures: &[Option<u64>],
    inference: Option<&Inference>,
) -> Step {
    let states = s
        .spec
        .state
        .iter()
        .enumerate()
        .map(|(i, var)| {
            prediction(
                &var.name,
                &var.classes,
                inference.and_then(|inf| inf.states.get(i)),
            )
        })
        .collect();
    let action = prediction(
        "action",
        &s.spec.action.classes,
        inference.and_then(|i| i.action.as_ref()),
    );
    let weight = |w: fn(&Inference) -> &Vec<f32>, i: usize| {
        inference
            .and_then(|inf| w(inf).get(i).copied())
            .unwrap_or(0.0)
    };
    let views = s
        .spec
        .views
        .iter()
        .map(|v| match s.views.iter().position(|m| *m == v.name) {
            Some(i) => ViewContribution {
                view: v.name.clone(),
                present: captures[i].is_some(),
                state_weight: weight(|inf| &inf.state_weights, i),
                action_weight: weight(|inf| &inf.action_weights, i),
                capture_ns: captures[i],
            },
            None => ViewContribution {
                view: v.name.clone(),
                present: false,
                state_weight: 0.0,
                action_weight: 0.0,
                capture_ns: None,
            },
        })
        .collect();
    Step {
        expert: expert.clone(),
        seq,
        time_ns: set.time_ns,
        span_ns: set.span_ns,
        states,
        action,
        views,
        model_id: s.model_id.clone(),
    }
}

#[derive(Debug, Serialize)]
struct CameraStatus {
    camera: String,
    view: String,
    alive: bool,
    /// Its token is up but nothing arrived from it for `sync.silent_after_ms`: sets do not
    /// wait for it until it sends again.
    silent: bool,
    last_frame_age_ms: Option<f64>,
    last_capture_ns: Option<u64>,
    last_seq: Option<u64>,
    /// Measured from the valid frames' capture stamps; the domain's rate is the model's.
    frame_rate_hz: Option<f64>,
    frames_received: u64,
    frames_accepted: u64,
    /// Valid frames left out (not decoded) to pace a camera faster than the domain's rate.
    frames_thinned: u64,
    /// Receipt minus capture stamp, smoothed: about the same for every camera of one network.
    capture_delay_ms: Option<f64>,
    /// The capture delay is further from the other cameras' than the sync tolerance: this
    /// camera's host clock is off, or its frames are slow to arrive (`clock_offset_ms` tells).
    clock_suspect: bool,
    /// Left out of the steps while its stamps are ahead of the other cameras' (they would set
    /// every step's time and the others' frames would miss it; see `ClockWatch::left_out`).
    clock_left_out: bool,
    /// The camera host's clock minus this server's, as queried (`<cams>/<camera>/clock`; the
    /// reading of the shortest round trip of the last few), and that round trip.
    clock_offset_ms: Option<f64>,
    clock_round_trip_ms: Option<f64>,
    /// Clock queries in a row the camera's host has left unanswered while the camera was up
    /// (its reading is forgotten after 8).
    clock_unanswered: u32,
    /// Accepted frames the view-health check judged unfit (treated as absent), by cause.
    frames_unfit: BTreeMap<String, u64>,
    intake_dropped: u64,
}

#[derive(Debug, Serialize)]
struct ExpertStatus {
    expert: String,
    stored: u64,
    last_seq: Option<u64>,
    last_time_ns: Option<u64>,
    /// Steps since start in which no view found this expert (multi-expert domains).
    unseen_since_start: u64,
}

/// All experts together.
#[derive(Debug, Serialize)]
struct StepsStatus {
    stored: u64,
    last_seq: Option<u64>,
    last_time_ns: Option<u64>,
    since_start: u64,
}

#[derive(Debug, Serialize)]
struct SyncStatus {
    tolerance_ms: f64,
    max_wait_ms: f64,
    silent_after_ms: f64,
    sets: u64,
    partial_sets: u64,
    unmatched: u64,
    late: u64,
    out_of_order: u64,
    overflow: u64,
    /// Frames missing from the cameras' sequence numbers: lost, dropped or refused.
    seq_gaps: u64,
    /// Times a live camera fell silent.
    silences: u64,
    /// Times a camera's capture clock went back.
    clock_steps: u64,
}

#[derive(Debug, Serialize)]
struct ModelStatus {
    id: String,
    variant: String,
    views: Vec<String>,
}

#[derive(Debug, Serialize)]
struct Status {
    domain: String,
    experts: Vec<ExpertStatus>,
    uptime_s: f64,
    cameras: Vec<CameraStatus>,
    steps: StepsStatus,
    sync: SyncStatus,
    rejected: BTreeMap<String, u64>,
    model: ModelStatus,
    /// Every camera host's clock, queried, reads more than the sync tolerance off this host's,
    /// all on one side: this host's clock is off (step times are the cameras').
    clock_off_from_cameras: bool,
    /// The store's background verification (`null`: off).
    store_scrub: Option<ScrubStatus>,
    /// What the store's open found: steps, torn bytes cut, corrupt segments.
    store_open: crate::store::Recovery,
}

fn status(s: &Shared) -> Status {
    let snap = s.snapshot();
    let states = lock(&s.camera_state).clone();
    let clocks = lock(&s.clocks).clone();
    let (config, silent) = {
        let sync = lock(&s.sync);
        (*sync.config(), sync.silent())
    };
    let unseen = lock(&s.metrics.experts_unseen).clone();
    let experts: Vec<ExpertStatus> = {
        let store = lock(&s.store);
        s.experts
            .iter()
            .map(|e| {
                let last = store.last(e.as_str());
                ExpertStatus {
                    expert: e.as_str().to_owned(),
                    stored: store.len(e.as_str()),
                    last_seq: last.map(|l| l.seq),
                    last_time_ns: last.map(|l| l.time_ns),
                    unseen_since_start: unseen.get(e.as_str()).copied().unwrap_or(0),
                }
            })
            .collect()
    };
    let stored = experts.iter().map(|e| e.stored).sum();
    let last = experts.iter().max_by_key(|e| e.last_time_ns);
    let (last_seq, last_time) = (
        last.and_then(|e| e.last_seq),
        last.and_then(|e| e.last_time_ns),
    );
    let rejected = s.metrics.rejected_by_cause();
    Status {
        domain: s.spec.name.clone(),
        experts,
        uptime_s: s.started.elapsed().as_secs_f64(),
        cameras: s
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| (i, c, clocks.reading(i)))
            .map(|(i, c, reading)| CameraStatus {
                camera: c.as_str().to_owned(),
                view: s.views[i].clone(),
                alive: states[i].alive,
                silent: silent[i],
                last_frame_age_ms: states[i]
                    .last_frame
                    .map(|t| t.elapsed().as_secs_f64() * 1e3),
                last_capture_ns: states[i].last_capture_ns,
                last_seq: states[i].last_seq,
                frame_rate_hz: states[i]
                    .pace
                    .rate()
                    .hz()
                    .map(|hz| (hz * 100.0).round() / 100.0),
                frames_thinned: s.metrics.thinned[i].load(Ordering::Relaxed),
                capture_delay_ms: clocks.delay_ms(i).map(|ms| (ms * 10.0).round() / 10.0),
                clock_suspect: clocks.suspect(i),
                clock_left_out: clocks.left_out(i),
                clock_offset_ms: reading.map(|r| (r.offset_ms * 10.0).round() / 10.0),
                clock_round_trip_ms: reading.map(|r| (r.round_trip_ms * 10.0).round() / 10.0),
                clock_unanswered: clocks.unanswered(i),
                frames_received: s.metrics.received[i].load(Ordering::Relaxed),
                frames_accepted: s.metrics.accepted[i].load(Ordering::Relaxed),
                frames_unfit: s.metrics.unfit_of(c.as_str()),
                intake_dropped: snap.intake_dropped.get(i).copied().unwrap_or(0),
            })
            .collect(),
        steps: StepsStatus {
            stored,
            last_seq,
            last_time_ns: last_time,
            since_start: s.metrics.steps.load(Ordering::Relaxed),
        },
        sync: SyncStatus {
            tolerance_ms: config.tolerance_ns as f64 * 1e-6,
            max_wait_ms: config.max_wait_ns as f64 * 1e-6,
            silent_after_ms: config.silent_after_ns as f64 * 1e-6,
            sets: snap.sync.sets,
            partial_sets: snap.sync.partial_sets,
            unmatched: snap.sync.unmatched,
            late: snap.sync.late,
            out_of_order: snap.sync.out_of_order,
            overflow: snap.sync.overflow,
            seq_gaps: snap.sync.seq_gaps,
            silences: snap.sync.silences,
            clock_steps: snap.sync.clock_steps,
        },
        rejected,
        clock_off_from_cameras: clocks.own_clock_off(),
        store_scrub: snap.scrub,
        store_open: snap.store_open,
        model: ModelStatus {
            id: s.model_id.clone(),
            variant: s.model_variant.clone(),
            views: s.views.clone(),
        },
    }
}
