//! The `fusion-server` command line.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use mvsa_domain::DomainSpec;
use mvsa_model::health::HealthLimits;
use mvsa_model::runtime::{Optimization, SessionOptions};
use mvsa_proto::CameraId;
use mvsa_proto::keys::CamPrefix;
use mvsa_transport::ZenohArgs;

use crate::engine::EncoderMode;
use crate::server::Config;
use crate::store::Durability;
use crate::sync::SyncConfig;

/// Synchronizes the camera streams, runs MVSA-Net and serves state-action trajectories.
#[derive(Debug, Clone, clap::Parser)]
#[command(name = "fusion-server", version)]
pub struct Args {
    /// Domain: a built-in name (onion_sorting, patrol) or a spec TOML file.
    #[arg(long, default_value = "onion_sorting")]
    pub domain: String,
    /// The trainer's model directory (default: `models/<domain>`).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Where the trajectory store lives.
    #[arg(long, default_value = "mvsa-data")]
    pub data_dir: PathBuf,
    /// Key prefix the cameras publish under.
    #[arg(long, default_value = "cams")]
    pub cams_prefix: String,
    /// Camera feeding a view, VIEW=CAMERA (repeatable; default: the domain spec's cameras).
    #[arg(long = "camera", value_name = "VIEW=CAMERA")]
    pub cameras: Vec<String>,
    /// Largest capture-time distance from a set's pivot at which a frame joins it
    /// (default: three quarters of a frame period; less than the frames queued per camera,
    /// about a second).
    #[arg(long)]
    pub tolerance_ms: Option<f64>,
    /// Longest a frame waits for the other cameras before a set goes out with them absent
    /// (default: two frame periods; less than the frames queued per camera, about a second).
    #[arg(long)]
    pub max_wait_ms: Option<f64>,
    /// A camera whose token is up but from which nothing arrived for this long is not waited
    /// for until it sends again (default: the max wait plus three frame periods; longer than
    /// the max wait; 0 = always wait for it).
    #[arg(long)]
    pub silent_after_ms: Option<f64>,
    /// Frames queued per camera before decoding; beyond it the oldest is dropped.
    #[arg(long, default_value_t = 4)]
    pub intake_queue: usize,
    /// Frames whose capture time is further than this from the server clock are refused (at
    /// least 1).
    #[arg(long, default_value_t = 5000)]
    pub max_clock_skew_ms: u64,
    /// Query every camera host's clock (`<cams>/*/clock`) every N seconds, to tell a clock that
    /// is off from frames slow to arrive (0 = never).
    #[arg(long, default_value_t = 5)]
    pub clock_query_s: u64,
    /// fdatasync the store at most every N ms instead of after every step (0 = every step).
    #[arg(long, default_value_t = 0)]
    pub fsync_interval_ms: u64,
    /// Keep about this many hours of trajectory per expert (by capture time); older segments
    /// are deleted whole, oldest first (default: keep everything).
    #[arg(long)]
    pub retain_hours: Option<f64>,
    /// Keep at most about this many MiB of trajectory per expert (whole segments of 8 MiB are
    /// deleted, oldest first; default: no limit).
    #[arg(long)]
    pub retain_mib: Option<u64>,
    /// Read every closed segment of the store whole every N hours, to find records gone bad on
    /// disk before a query needs them (0 = never; fractions allowed, at least a second).
    #[arg(long, default_value_t = crate::scrub::SCRUB_EVERY.as_secs_f64() / 3600.0)]
    pub scrub_every_h: f64,
    /// The most the store's scrub reads per second, MiB (at least 1).
    #[arg(long, default_value_t = crate::scrub::SCRUB_RATE >> 20)]
    pub scrub_mib_s: u64,
    /// ONNX Runtime library (default: ORT_DYLIB_PATH, then .cache/onnxruntime, then the exe dir).
    #[arg(long)]
    pub ort_dylib: Option<PathBuf>,
    /// ONNX Runtime threads per operator, at most the machine's cores.
    #[arg(long, default_value_t = 1)]
    pub intra_threads: usize,
    /// Re-encode all frames of each action window instead of caching encodings (benchmarks).
    #[arg(long)]
    pub recompute_window: bool,
    /// Detector directory (`detector.onnx` + `detector.json`, from `mvsa-trainer detector`)
    /// for domains with several experts (default: `models/detectors/<domain>` when it exists).
    #[arg(long)]
    pub detector: Option<PathBuf>,
    /// The detector class the experts are.
    #[arg(long, default_value = crate::experts::DEFAULT_EXPERT_CLASS)]
    pub expert_class: String,
    /// Tracker configuration, a JSON file of `mvsa_model::track::TrackingConfig` (thresholds,
    /// per-view initial assignment); default: the detector card's recommendation (each expert's
    /// reference colour), else the defaults (experts assigned left to right).
    #[arg(long)]
    pub tracking: Option<PathBuf>,
    /// A frame with more than this fraction of its pixels clipped to white is treated as an
    /// absent view and counted (`mvsa_frames_unfit_total`); 1 turns the test off. The trainer's
    /// `evaluate` scores with the default, its `score` with its flag of the same name.
    #[arg(long, default_value_t = HealthLimits::default().max_saturated_fraction,
          value_parser = mvsa_model::health::parse_limit)]
    pub max_saturated_fraction: f32,
    /// A frame whose RGB standard deviation (0..1 units) is below this is flat (a lens cap, a
    /// black or frozen sensor) and treated as an absent view; 0 turns the test off.
    #[arg(long, default_value_t = HealthLimits::default().min_rgb_std,
          value_parser = mvsa_model::health::parse_limit)]
    pub min_rgb_std: f32,
    /// A camera whose picture stays the same, bit for bit, for this many seconds (a frozen
    /// camera or driver: a real sensor's noise makes every frame differ) has its frames treated
    /// as absent views until it changes, counted as unfit `frozen`; 0 turns the test off.
    #[arg(long, default_value_t = crate::server::FROZEN_AFTER_S)]
    pub frozen_after_s: f64,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// The longest `--scrub-every-h`: a year.
const MAX_SCRUB_EVERY_H: f64 = 8760.0;

fn ms(flag: &str, v: f64) -> Result<u64> {
    if v.is_finite() && v >= 0.0 {
        Ok((v * 1e6) as u64)
    } else {
        Err(anyhow!("--{flag}: {v} is not a duration in ms"))
    }
}

impl Args {
    pub fn to_config(&self) -> Result<Config> {
        let spec = DomainSpec::builtin_or_path(&self.domain)
            .with_context(|| format!("--domain {}", self.domain))?;
        let models = self
            .models
            .clone()
            .unwrap_or_else(|| PathBuf::from("models").join(&spec.name));
        let mut zenoh = self.zenoh.to_config().context("zenoh flags")?;
        // A server may start before its router and must outlive router restarts.
        mvsa_transport::keep_retrying(&mut zenoh).context("zenoh flags")?;
        let mut config = Config::new(spec, models, self.data_dir.clone(), zenoh);
        config.cams_prefix = CamPrefix::new(&self.cams_prefix)
            .map_err(|e| anyhow!("--cams-prefix {}: {e}", self.cams_prefix))?;
        if !self.cameras.is_empty() {
            let mut cams: Vec<Option<CameraId>> = vec![None; config.spec.views.len()];
            for pair in &self.cameras {
                let (view, camera) = pair
                    .split_once('=')
                    .ok_or_else(|| anyhow!("--camera {pair}: expected VIEW=CAMERA"))?;
                let index = config.spec.view_index(view).ok_or_else(|| {
                    anyhow!(
                        "--camera {pair}: no view {view:?} in {} (views: {})",
                        config.spec.name,
                        config
                            .spec
                            .views
                            .iter()
                            .map(|v| v.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                })?;
                if cams[index].is_some() {
                    return Err(anyhow!(
                        "--camera {pair}: view {view} is given a camera twice"
                    ));
                }
                cams[index] =
                    Some(CameraId::new(camera).map_err(|e| anyhow!("--camera {pair}: {e}"))?);
            }
            config.camera_overrides = cams;
        }
        if let Some(t) = self.tolerance_ms {
            config.sync.tolerance_ns = ms("tolerance-ms", t)?;
        }
        if let Some(w) = self.max_wait_ms {
            config.sync.max_wait_ns = ms("max-wait-ms", w)?;
        }
        // Beyond the span of a camera's queue, frames are pushed out before they could be
        // matched (tolerance), and a full queue ends the wait (max wait): neither would be the
        // setting asked for.
        let rate = config.spec.frame_rate_hz;
        let span_ns = config.sync.queue_span_ns(rate);
        let span = || {
            format!(
                "the synchronizer keeps {} frames per camera, {:.0} ms at {rate} Hz",
                config.sync.queue_per_camera,
                span_ns as f64 * 1e-6
            )
        };
        if config.sync.tolerance_ns >= span_ns {
            return Err(anyhow!(
                "--tolerance-ms {:.0} must be shorter than the frames queued to match ({})",
                config.sync.tolerance_ns as f64 * 1e-6,
                span()
            ));
        }
        if config.sync.max_wait_ns >= span_ns {
            return Err(anyhow!(
                "--max-wait-ms {:.0} must be shorter than the frames queued to wait ({}): \
                 a full queue ends the wait sooner",
                config.sync.max_wait_ns as f64 * 1e-6,
                span()
            ));
        }
        config.sync.silent_after_ns = match self.silent_after_ms {
            None => SyncConfig::silent_after_for(config.sync.max_wait_ns, rate),
            Some(v) => ms("silent-after-ms", v)?,
        };
        if config.sync.silent_after_ns != 0
            && config.sync.silent_after_ns <= config.sync.max_wait_ns
        {
            return Err(anyhow!(
                "--silent-after-ms {:.0} must be longer than the max wait ({:.0} ms), or 0: a \
                 camera late by a frame would be given up on before its wait ran out",
                config.sync.silent_after_ns as f64 * 1e-6,
                config.sync.max_wait_ns as f64 * 1e-6
            ));
        }
        if self.intake_queue == 0 {
            return Err(anyhow!("--intake-queue must be at least 1"));
        }
        config.intake_queue = self.intake_queue;
        if self.max_clock_skew_ms == 0 {
            return Err(anyhow!(
                "--max-clock-skew-ms must be at least 1 (at 0 every frame would be refused)"
            ));
        }
        config.max_clock_skew_ns = self.max_clock_skew_ms.saturating_mul(1_000_000);
        config.clock_probe_every = match self.clock_query_s {
            0 => None,
            n if n > 86_400 => {
                return Err(anyhow!(
                    "--clock-query-s must be at most a day (86400), not {n} (0 turns it off)"
                ));
            }
            n => Some(Duration::from_secs(n)),
        };
        config.durability = match self.fsync_interval_ms {
            0 => Durability::EveryStep,
            n => Durability::Interval(Duration::from_millis(n)),
        };
        if let Some(h) = self.retain_hours {
            if !(h.is_finite() && h > 0.0) {
                return Err(anyhow!(
                    "--retain-hours must be a positive number of hours, got {h}"
                ));
            }
            // `from_secs_f64` panics past Duration's range (about 5e15 hours).
            let age = Duration::try_from_secs_f64(h * 3600.0)
                .map_err(|_| anyhow!("--retain-hours {h} is longer than a duration can be"))?;
            config.retention.max_age = Some(age);
        }
        if let Some(mib) = self.retain_mib {
            if mib == 0 {
                return Err(anyhow!("--retain-mib must be at least 1"));
            }
            config.retention.max_bytes = Some(mib.saturating_mul(1 << 20));
        }
        config.scrub = match self.scrub_every_h {
            0.0 => None,
            h if h.is_finite() && (1.0 / 3600.0..=MAX_SCRUB_EVERY_H).contains(&h) => {
                if self.scrub_mib_s == 0 {
                    return Err(anyhow!("--scrub-mib-s must be at least 1"));
                }
                Some(crate::scrub::ScrubConfig {
                    every: Duration::from_secs_f64(h * 3600.0),
                    rate_bytes_per_s: self.scrub_mib_s.saturating_mul(1 << 20),
                })
            }
            h => {
                return Err(anyhow!(
                    "--scrub-every-h must be 0 (never) or a second (0.0003) to a year \
                     ({MAX_SCRUB_EVERY_H}) of hours, got {h}"
                ));
            }
        };
        config.health = HealthLimits {
            max_saturated_fraction: self.max_saturated_fraction,
            min_rgb_std: self.min_rgb_std,
        };
        if !(self.frozen_after_s.is_finite() && (0.0..=3600.0).contains(&self.frozen_after_s)) {
            return Err(anyhow!(
                "--frozen-after-s must be 0 (off) to 3600 s, got {}",
                self.frozen_after_s
            ));
        }
        config.frozen_after_frames =
            crate::server::frozen_after_frames(self.frozen_after_s, config.spec.frame_rate_hz);
        config.ort_dylib = self.ort_dylib.clone();
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        if !(1..=cores).contains(&self.intra_threads) {
            return Err(anyhow!(
                "--intra-threads must be 1 to this machine's {cores} cores, got {}",
                self.intra_threads
            ));
        }
        config.session = SessionOptions {
            optimization: Optimization::All,
            intra_threads: self.intra_threads,
        };
        if self.recompute_window {
            config.encoder_mode = EncoderMode::RecomputeWindow;
        }
        if config.spec.n_experts() > 1 {
            let default = PathBuf::from("models/detectors").join(&config.spec.name);
            let dir = match &self.detector {
                Some(d) => Some(d.clone()),
                None => default
                    .join(crate::experts::CARD_FILE)
                    .is_file()
                    .then_some(default),
            };
            if let Some(dir) = dir {
                let mut experts = crate::experts::ExpertsConfig::new(dir);
                experts.class.clone_from(&self.expert_class);
                if let Some(path) = &self.tracking {
                    let text = std::fs::read_to_string(path)
                        .with_context(|| format!("--tracking {}", path.display()))?;
                    experts.tracking = Some(
                        serde_json::from_str(&text)
                            .with_context(|| format!("--tracking {}", path.display()))?,
                    );
                }
                config.experts = Some(experts);
            }
        } else if self.detector.is_some() || self.tracking.is_some() {
            return Err(anyhow!(
                "--detector and --tracking are for domains with several experts; {} has one",
                config.spec.name
            ));
        }
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser as _;

    use super::*;
    use crate::store::Retention;

    fn parse(extra: &[&str]) -> Result<Config> {
        let mut argv = vec!["fusion-server", "--domain", "onion_sorting"];
        argv.extend_from_slice(extra);
        Args::try_parse_from(argv)?.to_config()
    }

    #[test]
    fn retention_flags_set_the_store_policy_and_bad_values_are_refused() {
        let config = parse(&[]).unwrap();
        assert_eq!(config.retention, Retention::default());
        let config = parse(&["--retain-hours", "1.5", "--retain-mib", "64"]).unwrap();
        assert_eq!(config.retention.max_age, Some(Duration::from_secs(5400)));
        assert_eq!(config.retention.max_bytes, Some(64 << 20));
        for bad in [
            &["--retain-hours", "0"][..],
            &["--retain-hours=-2"],
            &["--retain-hours", "NaN"],
            &["--retain-hours", "1e30"],
            &["--retain-mib", "0"],
        ] {
            let err = parse(bad).unwrap_err().to_string();
            let flag = bad[0].split('=').next().unwrap_or_default();
            assert!(err.contains(flag), "{bad:?}: {err}");
        }
    }

    #[test]
    fn scrub_flags_set_the_pass_interval_and_rate_and_bad_values_are_refused() {
        use crate::scrub::ScrubConfig;
        assert_eq!(parse(&[]).unwrap().scrub, Some(ScrubConfig::default()));
        assert_eq!(parse(&["--scrub-every-h", "0"]).unwrap().scrub, None);
        assert_eq!(
            parse(&["--scrub-every-h", "0.5", "--scrub-mib-s", "4"])
                .unwrap()
                .scrub,
            Some(ScrubConfig {
                every: Duration::from_secs(1800),
                rate_bytes_per_s: 4 << 20,
            })
        );
        for bad in [
            &["--scrub-every-h", "0.0001"][..],
            &["--scrub-every-h=-1"],
            &["--scrub-every-h", "NaN"],
            &["--scrub-every-h", "1e30"],
            &["--scrub-mib-s", "0"],
        ] {
            let err = parse(bad).unwrap_err().to_string();
            let flag = bad[0].split('=').next().unwrap_or_default();
            assert!(err.contains(flag), "{bad:?}: {err}");
        }
    }

    /// Synchronizer, clock and thread settings the server cannot work with are refused with
    /// their flag; the largest that work are taken.
    #[test]
    fn sync_clock_and_thread_flags_outside_what_works_are_refused() {
        // Onion sorting runs at 10 Hz: 10 frames, a second, per camera.
        let config = parse(&["--tolerance-ms", "999", "--max-wait-ms", "999.5"]).unwrap();
        assert_eq!(
            (config.sync.tolerance_ns, config.sync.max_wait_ns),
            (999_000_000, 999_500_000)
        );
        // The silence follows the max wait unless given.
        assert_eq!(parse(&[]).unwrap().sync.silent_after_ns, 500_000_000);
        assert_eq!(
            parse(&["--max-wait-ms", "400"])
                .unwrap()
                .sync
                .silent_after_ns,
            700_000_000
        );
        assert_eq!(
            parse(&["--silent-after-ms", "0"])
                .unwrap()
                .sync
                .silent_after_ns,
            0
        );
        assert_eq!(
            parse(&["--silent-after-ms", "2500"])
                .unwrap()
                .sync
                .silent_after_ns,
            2_500_000_000
        );
        assert_eq!(
            parse(&["--max-clock-skew-ms", "1"])
                .unwrap()
                .max_clock_skew_ns,
            1_000_000
        );
        assert_eq!(
            parse(&[]).unwrap().clock_probe_every,
            Some(crate::server::CLOCK_PROBE_EVERY)
        );
        assert_eq!(
            parse(&["--clock-query-s", "0"]).unwrap().clock_probe_every,
            None
        );
        assert_eq!(
            parse(&["--clock-query-s", "60"]).unwrap().clock_probe_every,
            Some(Duration::from_secs(60))
        );
        for (bad, says) in [
            (
                &["--tolerance-ms", "1000"][..],
                "10 frames per camera, 1000 ms at 10 Hz",
            ),
            (
                &["--tolerance-ms", "1e300"],
                "shorter than the frames queued",
            ),
            (
                &["--max-wait-ms", "1000"],
                "a full queue ends the wait sooner",
            ),
            (&["--max-wait-ms=-1"], "not a duration"),
            (
                &["--silent-after-ms", "200"],
                "longer than the max wait (200 ms)",
            ),
            (&["--silent-after-ms", "NaN"], "not a duration"),
            (
                &["--max-clock-skew-ms", "0"],
                "every frame would be refused",
            ),
            (&["--clock-query-s", "100000"], "at most a day"),
            (&["--intra-threads", "0"], "cores, got 0"),
            (&["--intra-threads", "100000"], "cores, got 100000"),
            (
                &["--camera", "front=a", "--camera", "front=b"],
                "view front is given a camera twice",
            ),
        ] {
            let err = parse(bad).unwrap_err().to_string();
            let flag = bad[0].split('=').next().unwrap_or_default();
            assert!(err.contains(flag) && err.contains(says), "{bad:?}: {err}");
        }
    }

    /// The view-health flags default to the library's limits and refuse, at parsing, a value
    /// outside 0..=1 with the trainer's words (one parser, `health::parse_limit`).
    #[test]
    fn health_flags_set_the_limits_and_bad_values_are_refused() {
        assert_eq!(parse(&[]).unwrap().health, HealthLimits::default());
        let config = parse(&["--max-saturated-fraction", "1", "--min-rgb-std", "0"]).unwrap();
        assert_eq!(
            config.health,
            HealthLimits {
                max_saturated_fraction: 1.0,
                min_rgb_std: 0.0,
            }
        );
        // The freeze test: a second of frames at the domain's 10 Hz, or as given; 0 is off.
        assert_eq!(parse(&[]).unwrap().frozen_after_frames, 10);
        assert_eq!(
            parse(&["--frozen-after-s", "2.5"])
                .unwrap()
                .frozen_after_frames,
            25
        );
        assert_eq!(
            parse(&["--frozen-after-s", "0"])
                .unwrap()
                .frozen_after_frames,
            0
        );
        for bad in [
            "--frozen-after-s=-1",
            "--frozen-after-s=NaN",
            "--frozen-after-s=1e9",
        ] {
            let err = parse(&[bad]).unwrap_err().to_string();
            assert!(err.contains("--frozen-after-s"), "{bad}: {err}");
        }
        for (bad, says) in [
            ("--max-saturated-fraction=1.5", "1.5 is not in 0..=1"),
            ("--max-saturated-fraction=NaN", "NaN is not in 0..=1"),
            ("--min-rgb-std=-0.1", "-0.1 is not in 0..=1"),
            ("--min-rgb-std=x", "not a number"),
        ] {
            let err = parse(&[bad]).unwrap_err().to_string();
            let flag = bad.split('=').next().unwrap();
            assert!(err.contains(flag) && err.contains(says), "{bad}: {err}");
        }
    }
}
