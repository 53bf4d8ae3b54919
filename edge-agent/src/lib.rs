//! MVSA edge agent: captures one camera at a fixed rate, stamps each frame with the host clock,
//! encodes it and publishes it on `<cams>/<camera>/rgbd`, with a liveliness token for the host
//! and its clock as a queryable (`<cams>/<camera>/clock`).
//!
//! Threads: a capture thread paced by deadlines, a bounded drop-oldest queue, an encode and
//! publish thread. Zenoh runs on its own runtime; the async part of [`run`] only supervises.

pub mod encode;
pub mod pacer;
pub mod queue;
pub mod source;
pub mod stats;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mvsa_domain::dataset::RgbdFrame;
use mvsa_proto::keys::CamPrefix;
use mvsa_proto::{CameraId, encode_frame};
use mvsa_transport::ZenohArgs;
use zenoh::Wait as _;
use zenoh::qos::{CongestionControl, Priority};

use crate::encode::{DepthCodec, Encoder, FrameMeta, RgbCodec};
use crate::pacer::Pacer;
use crate::queue::{DropOldest, Pop};
use crate::source::{Captured, Source, SourceError};
pub use crate::stats::Snapshot;
use crate::stats::{RateLimitedWarn, Stats};

/// The paper's capture rate.
pub const DEFAULT_FPS: f64 = 10.0;

/// The fastest capture rate `--fps` takes.
pub const MAX_FPS: f64 = 1000.0;

/// A capture rate `--fps` takes, in (0, [`MAX_FPS`]] frames per second, else why not.
pub fn check_fps(fps: f64) -> Result<f64, String> {
    if fps.is_finite() && fps > 0.0 && fps <= MAX_FPS {
        Ok(fps)
    } else {
        Err(format!("must be in (0, {MAX_FPS}], got {fps}"))
    }
}

/// The deepest capture-to-encode queue `--queue` takes: 64 frames is over 6 s at 10 FPS, and
/// about 650 MB of 1080p RGB-D; a queue that deep only delays what it publishes.
pub const MAX_QUEUE: usize = 64;

/// The longest `--stats-interval-s`: one stats line a day.
const MAX_STATS_INTERVAL_S: f64 = 86_400.0;
/// `--reopen-after-s`: two of a device's one-second frame waits, and its bounds.
pub const DEFAULT_REOPEN_AFTER: Duration = Duration::from_secs(2);
const MIN_REOPEN_AFTER_S: f64 = 1.0;
const MAX_REOPEN_AFTER_S: f64 = 3600.0;

/// Zenoh's default wait before dropping a congested message is 1 ms, which silently loses large
/// frames on any hiccup; a third of a 30 FPS frame period rides those out (see the README).
const WAIT_BEFORE_DROP_US: &str = "10000";
const WAIT_BEFORE_DROP_KEY: &str =
    "transport/link/tx/queue/congestion_control/drop/wait_before_drop";

/// Which kind of source feeds the agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SourceKind {
    /// This host's own camera of a simulated domain, rendered from a shared seed and the clock.
    Sim,
    /// One camera of a dataset folder in the project's format.
    Replay,
    /// A TUM RGB-D benchmark folder (rgb.txt, depth.txt).
    Tum,
    /// A V4L2 webcam, RGB only (built with `--features v4l2`).
    #[cfg(feature = "v4l2")]
    V4l2,
    /// An Intel RealSense RGB-D camera (needs an agent built with `--features realsense`).
    Realsense,
}

/// Command-line flags of `edge-agent`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "edge-agent",
    version,
    about = "Capture one camera and publish its frames over Zenoh"
)]
pub struct Args {
    /// This camera's id: the `<camera>` of `cams/<camera>/rgbd`.
    #[arg(long)]
    pub camera: String,
    #[arg(long, value_enum, default_value = "sim")]
    pub source: SourceKind,
    /// Capture rate [default: the recording's rate for replays, else 10].
    #[arg(long)]
    pub fps: Option<f64>,
    /// Stop after this many captured frames, at least 1 (default: run until stopped or a
    /// replay ends).
    #[arg(long)]
    pub max_frames: Option<u64>,

    /// Simulated domain: a built-in name (onion_sorting, patrol) or a spec file (sim source).
    #[arg(long, default_value = "onion_sorting")]
    pub domain: String,
    /// World seed shared by every agent of one simulated world (sim source).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Render or capture width and height (sim source; v4l2 and realsense: e.g. 640x480).
    #[arg(long, default_value_t = 160)]
    pub width: u32,
    #[arg(long, default_value_t = 96)]
    pub height: u32,
    /// World time zero, ns since the Unix epoch; agents of one world share it (sim source).
    #[arg(long, default_value_t = 0)]
    pub epoch_ns: u64,
    /// Fraction of time an occluder passes each camera (sim source).
    #[arg(long)]
    pub occlusion_rate: Option<f64>,
    /// Length of one simulated episode in seconds [default: the domain's, 40 onion sorting, 60
    /// patrol]; agents of one world share it (sim source).
    #[arg(long)]
    pub episode_s: Option<f64>,
    /// Degradations of this camera, e.g. `noise@5s`, `dead@10s`, `drop=0.2@0s`, `freeze@5s` (sim source; repeatable).
    #[arg(long = "degrade")]
    pub degrade: Vec<String>,

    /// Dataset folder (replay and tum sources).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Replay only this episode (replay source).
    #[arg(long)]
    pub episode: Option<String>,
    /// Video device (v4l2 source; default /dev/video0) or camera serial number (realsense
    /// source; default the first camera found).
    #[cfg(any(feature = "v4l2", feature = "realsense"))]
    #[arg(long)]
    pub device: Option<PathBuf>,
    /// librealsense2 library file (realsense source; default: REALSENSE_DYLIB_PATH, then
    /// .cache/realsense, then the system's librealsense2.so.2.59).
    #[cfg(feature = "realsense")]
    #[arg(long)]
    pub realsense_lib: Option<PathBuf>,
    /// Seconds a camera device (v4l2, realsense) may give no frame before the agent closes it
    /// and opens it again, as after an unplug; 0: never [default: 2, 1 to 3600].
    #[arg(long)]
    pub reopen_after_s: Option<f64>,

    /// Start over when the replay ends.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Decode the whole replay into memory first (replay source; at most 2 GiB), so capture
    /// costs a copy, as a camera driver's would.
    #[arg(long)]
    pub preload: bool,

    #[arg(long, value_enum, default_value = "jpeg")]
    pub rgb_encoding: RgbCodec,
    /// JPEG quality, 1-100.
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    #[arg(long, value_enum, default_value = "png16")]
    pub depth_encoding: DepthCodec,
    /// Frames held between capture and encoding, 1-64; when full the oldest is dropped.
    #[arg(long, default_value_t = 2)]
    pub queue: usize,
    /// Seconds between stats lines, at most a day (0: never).
    #[arg(long, default_value_t = 10.0)]
    pub stats_interval_s: f64,
    /// Key prefix cameras publish under.
    #[arg(long, default_value = "cams")]
    pub cams_prefix: String,

    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

impl Args {
    /// Flags of a simulated camera reaching `endpoint` as a Zenoh client with multicast
    /// scouting off, as the demo and tests start agents; set other fields from there.
    pub fn sim_client(camera: &str, endpoint: &str) -> Result<Self, clap::Error> {
        <Self as clap::Parser>::try_parse_from([
            "edge-agent",
            "--camera",
            camera,
            "-m",
            "client",
            "-e",
            endpoint,
            "--no-multicast-scouting",
        ])
    }
}

/// Why the agent cannot start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("{flag}: {reason}")]
    Flag { flag: &'static str, reason: String },
    #[error(transparent)]
    Zenoh(#[from] mvsa_transport::ConfigError),
    #[error("zenoh: {0}")]
    Session(String),
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error("a worker thread failed: {0}")]
    Thread(String),
}

/// The source settings after validation.
#[derive(Debug, Clone)]
pub enum SourceConfig {
    Sim(source::sim::SimConfig),
    Replay {
        dataset: PathBuf,
        episode: Option<String>,
        looping: bool,
        preload: bool,
    },
    Tum {
        dataset: PathBuf,
        looping: bool,
    },
    #[cfg(feature = "v4l2")]
    V4l2 {
        device: PathBuf,
        width: u32,
        height: u32,
    },
    #[cfg(feature = "realsense")]
    Realsense {
        library: Option<PathBuf>,
        serial: Option<String>,
        width: u32,
        height: u32,
    },
}

/// A validated agent configuration.
#[derive(Debug, Clone)]
pub struct Config {
    pub camera: CameraId,
    pub source: SourceConfig,
    pub fps: Option<f64>,
    pub max_frames: Option<u64>,
    pub encoder: Encoder,
    pub queue: usize,
    pub stats_interval: Option<Duration>,
    /// Camera devices: how long without a frame before the device is reopened (None: never).
    pub reopen_after: Option<Duration>,
    pub cams_prefix: CamPrefix,
    pub zenoh: zenoh::Config,
}

impl Config {
    /// Checks every flag; a bad one is refused with its name.
    pub fn from_args(args: &Args) -> Result<Self, AgentError> {
        let flag = |flag: &'static str, reason: String| AgentError::Flag { flag, reason };
        let camera = CameraId::new(&args.camera).map_err(|e| flag("--camera", e.to_string()))?;
        let cams_prefix =
            CamPrefix::new(&args.cams_prefix).map_err(|e| flag("--cams-prefix", e.to_string()))?;
        if let Some(fps) = args.fps {
            check_fps(fps).map_err(|e| flag("--fps", e))?;
        }
        if !(1..=100).contains(&args.jpeg_quality) {
            return Err(flag(
                "--jpeg-quality",
                format!("must be 1-100, got {}", args.jpeg_quality),
            ));
        }
        if !(args.stats_interval_s.is_finite()
            && (0.0..=MAX_STATS_INTERVAL_S).contains(&args.stats_interval_s))
        {
            return Err(flag(
                "--stats-interval-s",
                format!(
                    "must be 0 (never) to {MAX_STATS_INTERVAL_S} s, got {}",
                    args.stats_interval_s
                ),
            ));
        }
        if args.max_frames == Some(0) {
            return Err(flag(
                "--max-frames",
                "must be at least 1 (leave it out to run until stopped)".into(),
            ));
        }
        if !(1..=MAX_QUEUE).contains(&args.queue) {
            return Err(flag(
                "--queue",
                format!(
                    "must be 1-{MAX_QUEUE} frames (a deeper queue only adds latency and memory), \
                     got {}",
                    args.queue
                ),
            ));
        }
        let device = match args.source {
            SourceKind::Sim | SourceKind::Replay | SourceKind::Tum => false,
            #[cfg(feature = "v4l2")]
            SourceKind::V4l2 => true,
            SourceKind::Realsense => true,
        };
        let reopen_after = match args.reopen_after_s {
            Some(_) if !device => {
                return Err(flag(
                    "--reopen-after-s",
                    "applies to camera devices (--source v4l2 or realsense) only".into(),
                ));
            }
            Some(0.0) => None,
            Some(s) if s.is_finite() && (MIN_REOPEN_AFTER_S..=MAX_REOPEN_AFTER_S).contains(&s) => {
                Some(Duration::from_secs_f64(s))
            }
            Some(s) => {
                return Err(flag(
                    "--reopen-after-s",
                    format!(
                        "must be 0 (never) or {MIN_REOPEN_AFTER_S} to {MAX_REOPEN_AFTER_S} s (a \
                         device waits up to a second for each frame), got {s}"
                    ),
                ));
            }
            None => device.then_some(DEFAULT_REOPEN_AFTER),
        };
        let dataset = || {
            args.dataset.clone().ok_or_else(|| {
                flag(
                    "--dataset",
                    "is required with --source replay or tum".into(),
                )
            })
        };
        let source = match args.source {
            SourceKind::Sim => SourceConfig::Sim(source::sim::SimConfig::from_args(args)?),
            SourceKind::Replay => SourceConfig::Replay {
                dataset: dataset()?,
                episode: args.episode.clone(),
                looping: args.looping,
                preload: args.preload,
            },
            SourceKind::Tum => SourceConfig::Tum {
                dataset: dataset()?,
                looping: args.looping,
            },
            #[cfg(feature = "v4l2")]
            SourceKind::V4l2 => SourceConfig::V4l2 {
                device: args
                    .device
                    .clone()
                    .unwrap_or_else(|| PathBuf::from("/dev/video0")),
                width: args.width,
                height: args.height,
            },
            #[cfg(feature = "realsense")]
            SourceKind::Realsense => SourceConfig::Realsense {
                library: args.realsense_lib.clone(),
                serial: match &args.device {
                    None => None,
                    Some(d) => Some(d.to_str().map(str::to_owned).ok_or_else(|| {
                        flag(
                            "--device",
                            format!("serial number is not UTF-8: {}", d.display()),
                        )
                    })?),
                },
                width: args.width,
                height: args.height,
            },
            #[cfg(not(feature = "realsense"))]
            SourceKind::Realsense => {
                return Err(flag(
                    "--source",
                    "realsense is not built into this edge agent; build it with \
                     `cargo build -p mvsa-edge-agent --features realsense`"
                        .into(),
                ));
            }
        };
        let mut zenoh = args.zenoh.to_config()?;
        mvsa_transport::keep_retrying(&mut zenoh)?;
        if zenoh.get_json(WAIT_BEFORE_DROP_KEY).ok().as_deref() == Some("1000") {
            zenoh
                .insert_json5(WAIT_BEFORE_DROP_KEY, WAIT_BEFORE_DROP_US)
                .map_err(|e| AgentError::Session(e.to_string()))?;
        }
        Ok(Self {
            camera,
            source,
            fps: args.fps,
            max_frames: args.max_frames,
            encoder: Encoder {
                rgb: args.rgb_encoding,
                jpeg_quality: args.jpeg_quality,
                depth: args.depth_encoding,
            },
            queue: args.queue,
            stats_interval: (args.stats_interval_s > 0.0)
                .then(|| Duration::from_secs_f64(args.stats_interval_s)),
            reopen_after,
            cams_prefix,
            zenoh,
        })
    }

    /// Opens the configured source.
    pub fn open_source(&self) -> Result<Box<dyn Source>, SourceError> {
        Ok(match &self.source {
            SourceConfig::Sim(sim) => Box::new(source::sim::SimSource::open(sim, &self.camera)?),
            SourceConfig::Replay {
                dataset,
                episode,
                looping,
                preload,
            } => Box::new(source::replay::ReplaySource::open(
                dataset,
                &self.camera,
                episode.as_deref(),
                *looping,
                *preload,
            )?),
            SourceConfig::Tum { dataset, looping } => Box::new(source::tum::TumSource::open(
                dataset,
                &self.camera,
                *looping,
            )?),
            #[cfg(feature = "v4l2")]
            SourceConfig::V4l2 {
                device,
                width,
                height,
            } => {
                let (device, camera, width, height) =
                    (device.clone(), self.camera.clone(), *width, *height);
                let fps = self.fps.unwrap_or(DEFAULT_FPS);
                self.reopening(Box::new(move || {
                    source::v4l2::V4l2Source::open(&device, &camera, width, height, fps)
                        .map(|s| Box::new(s) as Box<dyn Source>)
                }))?
            }
            #[cfg(feature = "realsense")]
            SourceConfig::Realsense {
                library,
                serial,
                width,
                height,
            } => {
                let (library, mut serial, camera) =
                    (library.clone(), serial.clone(), self.camera.clone());
                let (width, height, fps) = (*width, *height, self.fps.unwrap_or(DEFAULT_FPS));
                self.reopening(Box::new(move || {
                    let source = source::realsense::RealsenseSource::open(
                        library.as_deref(),
                        serial.as_deref(),
                        &camera,
                        width,
                        height,
                        fps,
                    )?;
                    // Opened again, it must be the same camera, not the first one found.
                    serial.get_or_insert_with(|| source.serial().to_owned());
                    Ok(Box::new(source) as Box<dyn Source>)
                }))?
            }
        })
    }

    /// Opens a camera device with `open`, and wraps it to be opened again by `open` when it
    /// gives no frame for `reopen_after`.
    #[cfg(any(feature = "v4l2", feature = "realsense"))]
    fn reopening(&self, mut open: source::reopen::Opener) -> Result<Box<dyn Source>, SourceError> {
        let device = open()?;
        Ok(match self.reopen_after {
            Some(after) => Box::new(source::reopen::Reopening::new(device, open, after)),
            None => device,
        })
    }
}

/// Host clock, ns since the Unix epoch.
pub fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// How long a stopping agent leaves its last frames to arrive before withdrawing its token.
const LAST_FRAMES_GRACE: Duration = Duration::from_millis(100);

struct Job {
    frame: RgbdFrame,
    seq: u64,
    capture_ns: u64,
}

/// Why the capture loop ended.
#[derive(Debug)]
enum CaptureEnd {
    Stopped,
    SourceEnded,
    MaxFrames,
}

/// Runs the agent until `shutdown` resolves, a replay ends or `max_frames` are captured.
/// Returns the final counters.
pub async fn run(
    config: Config,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<Snapshot, AgentError> {
    let source = config.open_source()?;
    let info = source.info().clone();
    let fps = config.fps.or(info.recorded_fps).unwrap_or(DEFAULT_FPS);
    let encoder = Encoder {
        depth: if info.has_depth {
            config.encoder.depth
        } else {
            DepthCodec::None
        },
        ..config.encoder
    };

    let session = zenoh::open(config.zenoh.clone())
        .await
        .map_err(|e| AgentError::Session(e.to_string()))?;
    // Live video: a stale frame is worth nothing, so congestion drops rather than blocks (a
    // blocked put would stall the router's other traffic). A recording has no staleness and a
    // dropped frame is data lost, so it blocks (and the agent's own queue, counted, absorbs the
    // wait). Express skips batching latency; DataHigh ranks frames above bulk data but below
    // zenoh's control traffic.
    let congestion = if info.recording {
        CongestionControl::Block
    } else {
        CongestionControl::Drop
    };
    let publisher = session
        .declare_publisher(config.cams_prefix.frame(&config.camera))
        .congestion_control(congestion)
        .priority(Priority::DataHigh)
        .express(true)
        .await
        .map_err(|e| AgentError::Session(e.to_string()))?;
    let token = session
        .liveliness()
        .declare_token(config.cams_prefix.liveliness(&config.camera))
        .await
        .map_err(|e| AgentError::Session(e.to_string()))?;
    // The host clock, the one capture stamps come from, for the fusion server to measure how
    // far it is from its own (`mvsa_proto::clock`).
    let clock_key = config.cams_prefix.clock(&config.camera);
    let clock = session
        .declare_queryable(clock_key.as_str())
        .await
        .map_err(|e| AgentError::Session(e.to_string()))?;
    let clock_task = tokio::spawn(async move {
        while let Ok(query) = clock.recv_async().await {
            let reading = mvsa_proto::clock::encode_clock_reading(unix_now_ns());
            let _ = query.reply(clock_key.as_str(), reading).await;
        }
    });
    tracing::info!(
        camera = %config.camera,
        fps,
        width = info.width,
        height = info.height,
        depth = info.has_depth,
        "edge agent started"
    );

    let stats = Arc::new(Stats::default());
    let stop = Arc::new(AtomicBool::new(false));
    let queue = Arc::new(DropOldest::<Job>::new(config.queue));
    let pool = Arc::new(std::sync::Mutex::new(Vec::<RgbdFrame>::new()));
    let warn = Arc::new(RateLimitedWarn::new(Duration::from_secs(5)));

    let capture = {
        let (stats, stop, queue, pool, warn) = (
            stats.clone(),
            stop.clone(),
            queue.clone(),
            pool.clone(),
            warn.clone(),
        );
        let period = Duration::from_secs_f64(1.0 / fps);
        let max_frames = config.max_frames;
        // A simulated camera ticks on its world's frame grid (epoch + k * period).
        let grid = match &config.source {
            SourceConfig::Sim(sim) => Some(sim.epoch_ns),
            _ => None,
        };
        std::thread::Builder::new()
            .name("capture".into())
            .spawn(move || {
                capture_loop(
                    source, period, grid, max_frames, &stats, &stop, &queue, &pool, &warn,
                )
            })
            .map_err(|e| AgentError::Thread(e.to_string()))?
    };
    let publish = {
        let (stats, queue, pool) = (stats.clone(), queue.clone(), pool.clone());
        let meta = (info.camera.clone(), info.depth_units_per_m, info.intrinsics);
        std::thread::Builder::new()
            .name("encode-publish".into())
            .spawn(move || {
                let (camera, depth_units_per_m, intrinsics) = meta;
                let warn = RateLimitedWarn::new(Duration::from_secs(5));
                loop {
                    let job = match queue.pop_timeout(Duration::from_millis(100)) {
                        Pop::Item(job) => job,
                        Pop::TimedOut => continue,
                        Pop::Closed => break,
                    };
                    let started = Instant::now();
                    let meta = FrameMeta {
                        camera: camera.clone(),
                        seq: job.seq,
                        capture_ns: job.capture_ns,
                        depth_units_per_m,
                        intrinsics,
                    };
                    let bytes = encoder
                        .encode(&job.frame, meta)
                        .map_err(|e| e.to_string())
                        .and_then(|f| encode_frame(&f).map_err(|e| e.to_string()));
                    recycle(&pool, job.frame);
                    let bytes = match bytes {
                        Ok(b) => b,
                        Err(e) => {
                            stats.encode_errors.fetch_add(1, Ordering::Relaxed);
                            if let Some(held) = warn.allow("encode") {
                                tracing::warn!(
                                    suppressed = held,
                                    "frame not encoded, dropped: {e}"
                                );
                            }
                            continue;
                        }
                    };
                    stats
                        .encode_ns_total
                        .fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
                    stats.encoded.fetch_add(1, Ordering::Relaxed);
                    match publisher.put(bytes).wait() {
                        Ok(()) => stats.published.fetch_add(1, Ordering::Relaxed),
                        Err(e) => {
                            if let Some(held) = warn.allow("publish") {
                                tracing::warn!(suppressed = held, "frame not published: {e}");
                            }
                            stats.publish_errors.fetch_add(1, Ordering::Relaxed)
                        }
                    };
                }
                // Dropping the publisher undeclares it before the session closes.
                drop(publisher);
            })
            .map_err(|e| AgentError::Thread(e.to_string()))?
    };

    let capture_done = tokio::task::spawn_blocking(move || capture.join());
    let logger = config.stats_interval.map(|every| {
        let stats = stats.clone();
        let camera = config.camera.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            tick.tick().await;
            loop {
                tick.tick().await;
                let s = stats.snapshot();
                tracing::info!(
                    %camera,
                    captured = s.captured,
                    encoded = s.encoded,
                    published = s.published,
                    dropped = s.dropped_queue,
                    missed_ticks = s.missed_ticks,
                    skipped = ?s.skipped,
                    reopens = s.reopens,
                    encode_ms = format!("{:.2}", s.encode_ms_mean()),
                    "stats"
                );
            }
        })
    });

    tokio::pin!(capture_done);
    let ended = tokio::select! {
        () = shutdown => {
            stop.store(true, Ordering::Relaxed);
            (&mut capture_done).await
        }
        joined = &mut capture_done => joined,
    };
    let ended = ended
        .map_err(|e| AgentError::Thread(e.to_string()))?
        .map_err(|_| AgentError::Thread("capture thread panicked".into()))?;
    queue.close();
    tokio::task::spawn_blocking(move || publish.join())
        .await
        .map_err(|e| AgentError::Thread(e.to_string()))?
        .map_err(|_| AgentError::Thread("encode thread panicked".into()))?;
    if let Some(logger) = logger {
        logger.abort();
    }
    // Withdraw the liveliness token first, so the fusion server hears of the departure at once,
    // but only once the last frames have had time to arrive: the withdrawal goes at zenoh's
    // control priority, ahead of frames still queued, and a frame arriving after it missed its
    // set (the server went on without this camera) and is refused as late.
    tokio::time::sleep(LAST_FRAMES_GRACE).await;
    let _ = token.undeclare().await;
    clock_task.abort();
    let _ = session.close().await;
    let summary = stats.snapshot();
    match ended {
        Ok(reason) => {
            tracing::info!(camera = %config.camera, ?reason, published = summary.published, "edge agent stopped");
            Ok(summary)
        }
        Err(e) => Err(e.into()),
    }
}

fn recycle(pool: &std::sync::Mutex<Vec<RgbdFrame>>, frame: RgbdFrame) {
    let mut pool = pool
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    if pool.len() < 4 {
        pool.push(frame);
    }
}

#[allow(clippy::too_many_arguments)] // The loop's shared state, each passed once at spawn.
fn capture_loop(
    mut source: Box<dyn Source>,
    period: Duration,
    grid: Option<u64>,
    max_frames: Option<u64>,
    stats: &Stats,
    stop: &AtomicBool,
    queue: &DropOldest<Job>,
    pool: &std::sync::Mutex<Vec<RgbdFrame>>,
    warn: &RateLimitedWarn,
) -> Result<CaptureEnd, SourceError> {
    let mut pacer = match grid {
        Some(epoch_ns) => Pacer::aligned(period, epoch_ns, unix_now_ns()),
        None => Pacer::new(period),
    };
    let mut seq = 0u64;
    let mut captured = 0u64;
    loop {
        // Sleep to the deadline in short slices so a stop request is seen promptly.
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(CaptureEnd::Stopped);
            }
            let left = pacer
                .next_deadline()
                .saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            std::thread::sleep(left.min(Duration::from_millis(50)));
        }
        let missed = pacer.advance(Instant::now());
        stats.missed_ticks.fetch_add(missed, Ordering::Relaxed);
        // A simulated camera on its world's grid exposes at the grid instant of the tick it
        // woke for (a real one stamps when it captured).
        let capture_ns = pacer.tick_ns().unwrap_or_else(unix_now_ns);
        let mut frame = pool
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .pop()
            .unwrap_or_default();
        match source.capture(capture_ns, &mut frame)? {
            Captured::Frame { capture_ns } => {
                stats.captured.fetch_add(1, Ordering::Relaxed);
                if queue
                    .push(Job {
                        frame,
                        seq,
                        capture_ns,
                    })
                    .is_some()
                {
                    stats.dropped_queue.fetch_add(1, Ordering::Relaxed);
                }
                captured += 1;
            }
            Captured::Skipped { cause, detail } => {
                stats.count_skip(cause);
                if let Some(held) = warn.allow(cause) {
                    tracing::warn!(cause, suppressed = held, "no frame this tick: {detail}");
                }
                recycle(pool, frame);
            }
            Captured::End => return Ok(CaptureEnd::SourceEnded),
        }
        stats.reopens.store(source.reopens(), Ordering::Relaxed);
        // A lost frame still consumes its sequence number, so receivers see the gap.
        seq += 1;
        if max_frames.is_some_and(|max| captured >= max) {
            return Ok(CaptureEnd::MaxFrames);
        }
    }
}
