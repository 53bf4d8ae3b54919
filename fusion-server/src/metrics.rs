//! Counters, histograms, rate-limited logging and the Prometheus text of `mvsa/metrics`.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A fixed-bucket histogram (seconds), as Prometheus wants it.
#[derive(Debug, Clone)]
pub struct Histogram {
    bounds: &'static [f64],
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

/// Bucket bounds for latencies, seconds.
pub const LATENCY_BUCKETS: &[f64] = &[
    0.001, 0.0025, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0,
];

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            counts: vec![0; bounds.len()],
            sum: 0.0,
            count: 0,
        }
    }

    pub fn observe(&mut self, seconds: f64) {
        if !seconds.is_finite() {
            return;
        }
        for (b, c) in self.bounds.iter().zip(&mut self.counts) {
            if seconds <= *b {
                *c += 1;
            }
        }
        self.sum += seconds;
        self.count += 1;
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    fn render(&self, out: &mut String, name: &str, help: &str) {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        for (b, c) in self.bounds.iter().zip(&self.counts) {
            let _ = writeln!(out, "{name}_bucket{{le=\"{b}\"}} {c}");
        }
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {}", self.count);
        let _ = writeln!(out, "{name}_sum {}", self.sum);
        let _ = writeln!(out, "{name}_count {}", self.count);
    }
}

/// Logs a cause the first time, then at most once per interval with how many were not logged.
#[derive(Debug)]
pub struct LogLimiter {
    every: Duration,
    state: Mutex<HashMap<String, (Instant, u64)>>,
}

impl LogLimiter {
    pub fn new(every: Duration) -> Self {
        Self {
            every,
            state: Mutex::new(HashMap::new()),
        }
    }

    /// `Some(suppressed since the last log)` when this occurrence should be logged.
    pub fn check(&self, cause: &str) -> Option<u64> {
        let mut state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        match state.get_mut(cause) {
            None => {
                state.insert(cause.to_owned(), (now, 0));
                Some(0)
            }
            Some((last, suppressed)) => {
                if now.duration_since(*last) >= self.every {
                    let n = *suppressed;
                    *last = now;
                    *suppressed = 0;
                    Some(n)
                } else {
                    *suppressed += 1;
                    None
                }
            }
        }
    }
}

/// Everything the server counts. Per-camera vectors are indexed like the server's cameras.
#[derive(Debug)]
pub struct Metrics {
    pub cameras: Vec<String>,
    pub received: Vec<AtomicU64>,
    pub accepted: Vec<AtomicU64>,
    /// Valid frames left out, not decoded, to pace a camera faster than the domain's rate.
    pub thinned: Vec<AtomicU64>,
    /// (camera or "-", cause) -> count.
    pub rejected: Mutex<BTreeMap<(String, &'static str), u64>>,
    /// (camera, cause) -> accepted frames the view-health check treated as absent views.
    pub unfit: Mutex<BTreeMap<(String, &'static str), u64>>,
    pub steps: AtomicU64,
    pub step_errors: AtomicU64,
    /// Frames the detector failed on (multi-expert domains); their experts count as unseen.
    pub detector_errors: AtomicU64,
    /// Per expert (domain order): steps in which no view found the expert (stored `unknown`).
    pub experts_unseen: Mutex<BTreeMap<String, u64>>,
    pub store_errors: AtomicU64,
    /// Segment reads that met a record that does not read, or an I/O error, one per segment.
    pub store_corrupt_reads: AtomicU64,
    pub publish_errors: AtomicU64,
    /// (key, result) -> count.
    pub queries: Mutex<BTreeMap<(String, &'static str), u64>>,
    /// Newest capture in a set -> its step stored and published.
    pub step_latency: Mutex<Histogram>,
    /// Time in the networks and decision per set.
    pub inference: Mutex<Histogram>,
}

impl Metrics {
    pub fn new(cameras: Vec<String>) -> Self {
        let n = cameras.len();
        Self {
            received: (0..n).map(|_| AtomicU64::new(0)).collect(),
            accepted: (0..n).map(|_| AtomicU64::new(0)).collect(),
            thinned: (0..n).map(|_| AtomicU64::new(0)).collect(),
            cameras,
            rejected: Mutex::new(BTreeMap::new()),
            unfit: Mutex::new(BTreeMap::new()),
            steps: AtomicU64::new(0),
            step_errors: AtomicU64::new(0),
            detector_errors: AtomicU64::new(0),
            experts_unseen: Mutex::new(BTreeMap::new()),
            store_errors: AtomicU64::new(0),
            store_corrupt_reads: AtomicU64::new(0),
            publish_errors: AtomicU64::new(0),
            queries: Mutex::new(BTreeMap::new()),
            step_latency: Mutex::new(Histogram::new(LATENCY_BUCKETS)),
            inference: Mutex::new(Histogram::new(LATENCY_BUCKETS)),
        }
    }

    pub fn reject(&self, camera: &str, cause: &'static str) {
        let mut r = self.rejected.lock().unwrap_or_else(|p| p.into_inner());
        *r.entry((camera.to_owned(), cause)).or_default() += 1;
    }

    pub fn unfit(&self, camera: &str, cause: &'static str) {
        let mut u = self.unfit.lock().unwrap_or_else(|p| p.into_inner());
        *u.entry((camera.to_owned(), cause)).or_default() += 1;
    }

    /// One camera's unfit frames, by cause.
    pub fn unfit_of(&self, camera: &str) -> BTreeMap<String, u64> {
        let u = self.unfit.lock().unwrap_or_else(|p| p.into_inner());
        u.iter()
            .filter(|((c, _), _)| c == camera)
            .map(|((_, cause), n)| ((*cause).to_owned(), *n))
            .collect()
    }

    /// Refusals summed over cameras, by cause.
    pub fn rejected_by_cause(&self) -> BTreeMap<String, u64> {
        let r = self.rejected.lock().unwrap_or_else(|p| p.into_inner());
        let mut out = BTreeMap::new();
        for ((_, cause), n) in r.iter() {
            *out.entry((*cause).to_owned()).or_insert(0) += n;
        }
        out
    }

    pub fn query(&self, key: &str, result: &'static str) {
        let mut q = self.queries.lock().unwrap_or_else(|p| p.into_inner());
        *q.entry((key.to_owned(), result)).or_default() += 1;
    }

    pub fn observe(hist: &Mutex<Histogram>, seconds: f64) {
        hist.lock()
            .unwrap_or_else(|p| p.into_inner())
            .observe(seconds);
    }
}

/// Gauges and counters owned elsewhere, sampled when `mvsa/metrics` is asked.
#[derive(Debug, Clone, Default)]
pub struct Snapshot {
    pub alive: Vec<bool>,
    /// Per camera: live, but heard nothing from for the silence span (not waited for).
    pub silent: Vec<bool>,
    pub last_frame_age_s: Vec<Option<f64>>,
    /// Measured per camera from its valid frames' stamps.
    pub frame_rate_hz: Vec<Option<f64>>,
    /// Per camera: receipt minus capture stamp, smoothed.
    pub capture_delay_s: Vec<Option<f64>>,
    /// Per camera: its capture delay is further from the others' than the sync tolerance.
    pub clock_suspect: Vec<bool>,
    /// Per camera: its stamps are ahead of the others' and it is left out of the sets.
    pub clock_left_out: Vec<bool>,
    /// Per camera: its host clock minus this server's, as queried.
    pub clock_offset_s: Vec<Option<f64>>,
    /// Per camera: clock queries in a row its host left unanswered while it was up.
    pub clock_unanswered: Vec<u32>,
    pub intake_dropped: Vec<u64>,
    pub sync: crate::sync::SyncCounters,
    pub steps_stored: BTreeMap<String, u64>,
    /// Deleted by the store's retention since it opened: segments, steps, bytes.
    pub retired: crate::store::Retired,
    /// The store's scrub (`None`: off).
    pub scrub: Option<crate::scrub::ScrubStatus>,
    /// What the store's open found and cut.
    pub store_open: crate::store::Recovery,
    /// Steps stored earlier than the step before them (the cameras' clocks went back).
    pub store_time_regressions: u64,
}

/// The Prometheus text exposition of everything.
pub fn render(m: &Metrics, s: &Snapshot) -> String {
    let mut out = String::new();
    let mut counter = |name: &str, help: &str, rows: Vec<(String, u64)>| {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter");
        for (labels, v) in rows {
            let _ = writeln!(out, "{name}{labels} {v}");
        }
    };
    let per_cam = |v: &[AtomicU64]| -> Vec<(String, u64)> {
        m.cameras
            .iter()
            .zip(v)
            .map(|(c, n)| (format!("{{camera=\"{c}\"}}"), n.load(Ordering::Relaxed)))
            .collect()
    };
    counter(
        "mvsa_frames_received_total",
        "Frame samples received per camera.",
        per_cam(&m.received),
    );
    counter(
        "mvsa_frames_accepted_total",
        "Frames decoded, validated and given to the synchronizer.",
        per_cam(&m.accepted),
    );
    counter(
        "mvsa_frames_thinned_total",
        "Valid frames left out (not decoded) to pace a camera faster than the domain's frame rate to it.",
        per_cam(&m.thinned),
    );
    counter(
        "mvsa_intake_dropped_total",
        "Frames dropped from a full intake queue (the freshest win).",
        m.cameras
            .iter()
            .zip(&s.intake_dropped)
            .map(|(c, n)| (format!("{{camera=\"{c}\"}}"), *n))
            .collect(),
    );
    let rejected = m.rejected.lock().map(|r| r.clone()).unwrap_or_default();
    counter(
        "mvsa_frames_rejected_total",
        "Frames refused, by camera and cause.",
        rejected
            .iter()
            .map(|((c, cause), n)| (format!("{{camera=\"{c}\",cause=\"{cause}\"}}"), *n))
            .collect(),
    );
    let unfit = m.unfit.lock().map(|u| u.clone()).unwrap_or_default();
    counter(
        "mvsa_frames_unfit_total",
        "Accepted frames the view-health check treated as absent views, by camera and cause.",
        unfit
            .iter()
            .map(|((c, cause), n)| (format!("{{camera=\"{c}\",cause=\"{cause}\"}}"), *n))
            .collect(),
    );
    let sync = &s.sync;
    counter(
        "mvsa_sync_sets_total",
        "Synchronized sets emitted.",
        vec![(String::new(), sync.sets)],
    );
    counter(
        "mvsa_sync_partial_sets_total",
        "Sets emitted with a view absent.",
        vec![(String::new(), sync.partial_sets)],
    );
    counter(
        "mvsa_sync_unmatched_frames_total",
        "Frames that never joined a set.",
        vec![(String::new(), sync.unmatched)],
    );
    counter(
        "mvsa_sync_late_frames_total",
        "Frames that arrived after their set went out.",
        vec![(String::new(), sync.late)],
    );
    counter(
        "mvsa_sync_out_of_order_frames_total",
        "Frames not newer than their camera's previous frame.",
        vec![(String::new(), sync.out_of_order)],
    );
    counter(
        "mvsa_sync_overflow_frames_total",
        "Frames dropped from a full synchronizer queue.",
        vec![(String::new(), sync.overflow)],
    );
    counter(
        "mvsa_sync_seq_gap_frames_total",
        "Frames missing from the cameras' sequence numbers (lost, dropped or refused).",
        vec![(String::new(), sync.seq_gaps)],
    );
    counter(
        "mvsa_sync_silences_total",
        "Times a live camera sent nothing for the silence span and was no longer waited for.",
        vec![(String::new(), sync.silences)],
    );
    counter(
        "mvsa_sync_clock_steps_total",
        "Times a camera's capture clock went back (its stream started over from the new stamps).",
        vec![(String::new(), sync.clock_steps)],
    );
    counter(
        "mvsa_steps_total",
        "State-action steps stored and published since start.",
        vec![(String::new(), m.steps.load(Ordering::Relaxed))],
    );
    counter(
        "mvsa_step_errors_total",
        "Sets that failed in inference.",
        vec![(String::new(), m.step_errors.load(Ordering::Relaxed))],
    );
    counter(
        "mvsa_detector_errors_total",
        "Frames the detector failed on; their experts count as not found.",
        vec![(String::new(), m.detector_errors.load(Ordering::Relaxed))],
    );
    let unseen = m
        .experts_unseen
        .lock()
        .map(|u| u.clone())
        .unwrap_or_default();
    if !unseen.is_empty() {
        counter(
            "mvsa_expert_unseen_steps_total",
            "Steps in which no view found the expert (every label unknown).",
            unseen
                .into_iter()
                .map(|(e, n)| (format!("{{expert=\"{e}\"}}"), n))
                .collect(),
        );
    }
    counter(
        "mvsa_store_errors_total",
        "Steps the store failed to write.",
        vec![(String::new(), m.store_errors.load(Ordering::Relaxed))],
    );
    counter(
        "mvsa_store_corrupt_reads_total",
        "Segment reads that met a record that does not read (the steps around it served) or an \
         I/O error (the steps before it served).",
        vec![(String::new(), m.store_corrupt_reads.load(Ordering::Relaxed))],
    );
    counter(
        "mvsa_publish_errors_total",
        "Live step publications that failed.",
        vec![(String::new(), m.publish_errors.load(Ordering::Relaxed))],
    );
    let queries = m.queries.lock().map(|q| q.clone()).unwrap_or_default();
    counter(
        "mvsa_queries_total",
        "Queries answered, by key and result.",
        queries
            .iter()
            .map(|((k, r), n)| (format!("{{key=\"{k}\",result=\"{r}\"}}"), *n))
            .collect(),
    );
    counter(
        "mvsa_store_retired_steps_total",
        "Steps the store's retention deleted (whole segments, oldest first).",
        vec![(String::new(), s.retired.steps)],
    );
    counter(
        "mvsa_store_retired_bytes_total",
        "Bytes of segments the store's retention deleted.",
        vec![(String::new(), s.retired.bytes)],
    );
    counter(
        "mvsa_store_time_regressions_total",
        "Steps stored with an earlier time than the step before them (the cameras' clocks went \
         back between runs; page by from_seq).",
        vec![(String::new(), s.store_time_regressions)],
    );
    counter(
        "mvsa_store_retire_errors_total",
        "Segments retention could not delete (kept, served, tried again at the next pass).",
        vec![(String::new(), s.retired.failed)],
    );
    if let Some(scrub) = &s.scrub {
        counter(
            "mvsa_store_scrub_passes_total",
            "Passes of the store's scrub (every closed segment read whole) finished.",
            vec![(String::new(), scrub.passes)],
        );
        counter(
            "mvsa_store_scrub_read_bytes_total",
            "Bytes the store's scrub has read.",
            vec![(String::new(), scrub.bytes_read)],
        );
        let finished_s = scrub
            .last_pass
            .as_ref()
            .map_or(0.0, |p| p.finished_unix_ms as f64 * 1e-3);
        let _ = writeln!(
            out,
            "# HELP mvsa_store_scrub_corrupt_segments Closed segments the scrub found corrupt \
             (the last pass and the running one).\n# TYPE mvsa_store_scrub_corrupt_segments \
             gauge\nmvsa_store_scrub_corrupt_segments {}\n# HELP \
             mvsa_store_scrub_last_pass_timestamp_seconds When the last scrub pass ended, Unix \
             time (0: none yet).\n# TYPE mvsa_store_scrub_last_pass_timestamp_seconds \
             gauge\nmvsa_store_scrub_last_pass_timestamp_seconds {finished_s}",
            scrub.corrupt.len()
        );
    }
    let _ = writeln!(
        out,
        "# HELP mvsa_store_open_corrupt_segments Segments the store's open found bytes in that do \
         not read, between steps or after a closed one's last (kept; the steps around them \
         served; `mvsa verify-store` names them).\n# TYPE mvsa_store_open_corrupt_segments \
         gauge\nmvsa_store_open_corrupt_segments {}\n# HELP mvsa_store_open_truncated_bytes \
         Bytes of a torn write the store's open cut from the end of the newest segments.\n# TYPE \
         mvsa_store_open_truncated_bytes gauge\nmvsa_store_open_truncated_bytes {}",
        s.store_open.corrupt_segments, s.store_open.truncated_bytes
    );
    let _ = writeln!(
        out,
        "# HELP mvsa_steps_stored Steps in the durable store, per expert.\n# TYPE mvsa_steps_stored gauge"
    );
    for (e, n) in &s.steps_stored {
        let _ = writeln!(out, "mvsa_steps_stored{{expert=\"{e}\"}} {n}");
    }
    let mut camera_gauge = |name: &str, help: &str, values: Vec<Option<f64>>| {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge");
        for (c, v) in m.cameras.iter().zip(values) {
            if let Some(v) = v {
                let _ = writeln!(out, "{name}{{camera=\"{c}\"}} {v}");
            }
        }
    };
    let flag = |v: &[bool]| v.iter().map(|&a| Some(f64::from(u8::from(a)))).collect();
    camera_gauge(
        "mvsa_camera_alive",
        "1 while the camera's liveliness token is up.",
        flag(&s.alive),
    );
    camera_gauge(
        "mvsa_camera_silent",
        "1 while the camera's token is up but nothing arrived from it for the silence span: \
         sets do not wait for it.",
        flag(&s.silent),
    );
    camera_gauge(
        "mvsa_camera_last_frame_age_seconds",
        "Time since the camera's last accepted frame.",
        s.last_frame_age_s.clone(),
    );
    camera_gauge(
        "mvsa_camera_frame_rate_hz",
        "The camera's frame rate, measured from its valid frames' capture stamps.",
        s.frame_rate_hz.clone(),
    );
    camera_gauge(
        "mvsa_camera_capture_delay_seconds",
        "Receipt minus capture stamp of the camera's valid frames, smoothed (about the same for \
         every camera of one network; negative when its clock is ahead).",
        s.capture_delay_s.clone(),
    );
    camera_gauge(
        "mvsa_camera_clock_suspect",
        "1 while the camera's capture delay is further from the other cameras' than the sync \
         tolerance: its host clock is off.",
        flag(&s.clock_suspect),
    );
    camera_gauge(
        "mvsa_camera_clock_left_out",
        "1 while the camera is left out of the steps: its stamps are ahead of the other \
         cameras' (its host clock, queried, reads ahead of theirs, or its frames reach us \
         sooner after their stamps and its host clock is not shown to agree), and they would \
         set every step's time.",
        flag(&s.clock_left_out),
    );
    camera_gauge(
        "mvsa_camera_clock_offset_seconds",
        "The camera host's clock minus this server's, queried (the reading of the shortest \
         round trip of the last few).",
        s.clock_offset_s.clone(),
    );
    camera_gauge(
        "mvsa_camera_clock_unanswered_queries",
        "Clock queries in a row the camera's host has left unanswered while the camera was up.",
        s.clock_unanswered
            .iter()
            .map(|&n| Some(f64::from(n)))
            .collect(),
    );
    if let Ok(h) = m.step_latency.lock() {
        h.render(
            &mut out,
            "mvsa_step_latency_seconds",
            "Newest capture of a set to its step stored and published.",
        );
    }
    if let Ok(h) = m.inference.lock() {
        h.render(
            &mut out,
            "mvsa_inference_seconds",
            "Networks and decision per synchronized set.",
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limiter_logs_first_then_once_per_interval() {
        let l = LogLimiter::new(Duration::from_millis(50));
        assert_eq!(l.check("a"), Some(0));
        assert_eq!(l.check("a"), None);
        assert_eq!(l.check("a"), None);
        assert_eq!(l.check("b"), Some(0));
        std::thread::sleep(Duration::from_millis(60));
        assert_eq!(l.check("a"), Some(2));
    }

    #[test]
    fn histogram_buckets_are_cumulative_and_exposed() {
        let m = Metrics::new(vec!["front".into()]);
        Metrics::observe(&m.step_latency, 0.004);
        Metrics::observe(&m.step_latency, 0.2);
        m.reject("front", "malformed");
        m.unfit("front", "saturated");
        m.unfit("front", "saturated");
        m.unfit("side", "flat");
        let text = render(&m, &Snapshot::default());
        assert!(
            text.contains("mvsa_step_latency_seconds_bucket{le=\"0.005\"} 1"),
            "{text}"
        );
        assert!(text.contains("mvsa_step_latency_seconds_bucket{le=\"0.25\"} 2"));
        assert!(text.contains("mvsa_step_latency_seconds_count 2"));
        assert!(
            text.contains("mvsa_frames_rejected_total{camera=\"front\",cause=\"malformed\"} 1")
        );
        assert!(
            text.contains("mvsa_frames_unfit_total{camera=\"front\",cause=\"saturated\"} 2"),
            "{text}"
        );
        assert!(text.contains("mvsa_frames_unfit_total{camera=\"side\",cause=\"flat\"} 1"));
        assert_eq!(
            m.unfit_of("front"),
            BTreeMap::from([("saturated".to_owned(), 2)])
        );
        let snapshot = Snapshot {
            store_time_regressions: 3,
            ..Snapshot::default()
        };
        let text = render(&m, &snapshot);
        assert!(
            text.contains("\nmvsa_store_time_regressions_total 3\n"),
            "{text}"
        );
    }
}
