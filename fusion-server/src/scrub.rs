//! The store's scrub: every closed segment read whole in the background, at a bounded rate, so
//! that a record gone bad on disk (bit rot, a bad sector, a file changed under the store) is
//! found and reported before a query needs it, while a backup still holds it.
//!
//! A restart does not find such a record: a closed segment is not read at open, its summary
//! stands for it while the file keeps its size (`store`'s module docs). A query over it finds
//! it, and serves the steps around it ([`crate::store::Page::corrupt`]), but only when someone
//! asks, perhaps months later. The scrub reads each closed segment with
//! [`store::verify_segment`]: every record's checksum and decoding, the steps' seqs and times,
//! the file's size, against the store's index. It reports what it finds (an ERROR naming the
//! segment and the byte, `store_scrub` in `mvsa/status`, `mvsa_store_scrub_*` metrics) and
//! changes nothing: with no second copy there is nothing to repair from, and the steps around
//! the fault are still served.
//!
//! A pass runs every [`ScrubConfig::every`] (default a day), reading at most
//! [`ScrubConfig::rate_bytes_per_s`] (default 16 MiB/s) so it never competes with the appends'
//! fsyncs. The end of each pass is kept in `<data-dir>/scrub.json`, so a restarted server goes
//! on from the last pass instead of scrubbing again at every start; without that file the first
//! pass starts at once. The segment being written is not scrubbed (it is read whole at every
//! start).

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::store::{self, ClosedSegment, StepStore, Verdict};

/// The default [`ScrubConfig::every`].
pub const SCRUB_EVERY: Duration = Duration::from_secs(24 * 3600);
/// The default [`ScrubConfig::rate_bytes_per_s`].
pub const SCRUB_RATE: u64 = 16 << 20;
/// The file, in the data directory, holding the last pass.
pub const RECORD_FILE: &str = "scrub.json";
/// How often a waiting or throttled scrub looks at the stop flag.
const STOP_CHECK: Duration = Duration::from_millis(100);

/// When and how fast the scrub reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScrubConfig {
    /// The time from the end of one pass to the start of the next.
    pub every: Duration,
    /// The most the scrub reads per second.
    pub rate_bytes_per_s: u64,
}

impl Default for ScrubConfig {
    fn default() -> Self {
        Self {
            every: SCRUB_EVERY,
            rate_bytes_per_s: SCRUB_RATE,
        }
    }
}

/// A closed segment the scrub found at fault.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Finding {
    pub expert: String,
    pub path: PathBuf,
    /// Where in the file the fault is: reads over the segment stop there.
    pub at_byte: u64,
    pub reason: String,
}

/// A finished pass, as kept in [`RECORD_FILE`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PassRecord {
    pub version: u32,
    /// When it ended, ms since the Unix epoch (this host's clock).
    pub finished_unix_ms: u64,
    pub segments: u64,
    pub bytes: u64,
    pub duration_ms: u64,
    pub corrupt: Vec<Finding>,
}

impl PassRecord {
    const VERSION: u32 = 1;

    /// The last pass kept in `data_dir`, if there is one that reads. One that does not (torn,
    /// another version) is logged and passed over: a pass then starts at once.
    pub fn load(data_dir: &Path) -> Option<Self> {
        let path = data_dir.join(RECORD_FILE);
        let text = match fs::read(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
            Err(e) => {
                tracing::warn!(path = %path.display(), "store scrub: last pass not read: {e}");
                return None;
            }
        };
        match serde_json::from_slice::<Self>(&text) {
            Ok(record) if record.version == Self::VERSION => Some(record),
            Ok(record) => {
                tracing::warn!(
                    path = %path.display(),
                    version = record.version,
                    "store scrub: last pass of another version, scrubbing again"
                );
                None
            }
            Err(e) => {
                tracing::warn!(
                    path = %path.display(),
                    "store scrub: last pass does not read, scrubbing again: {e}"
                );
                None
            }
        }
    }

    /// Keeps the pass in `data_dir` (a temporary file renamed over it).
    fn save(&self, data_dir: &Path) -> std::io::Result<()> {
        let body = serde_json::to_vec_pretty(self).map_err(std::io::Error::other)?;
        store::replace_file(&data_dir.join(RECORD_FILE), &body)
    }
}

/// How long from `now_unix_ms` until the pass after `last` is due: at once without one, and
/// never more than `every` (a clock set back does not put the scrub off).
pub fn due_in(last: Option<&PassRecord>, every: Duration, now_unix_ms: u64) -> Duration {
    let Some(last) = last else {
        return Duration::ZERO;
    };
    let every_ms = u64::try_from(every.as_millis()).unwrap_or(u64::MAX);
    let due_ms = last.finished_unix_ms.saturating_add(every_ms);
    Duration::from_millis(due_ms.saturating_sub(now_unix_ms).min(every_ms))
}

/// Keeps reading at `rate` bytes per second from `start`: after `bytes` more are read,
/// how long to wait. Waits under 10 ms are saved up, so a record of a few hundred bytes does
/// not cost a sleep.
#[derive(Debug)]
pub struct Throttle {
    rate: u64,
    start: Instant,
    bytes: u64,
}

impl Throttle {
    pub fn new(rate_bytes_per_s: u64, start: Instant) -> Self {
        Self {
            rate: rate_bytes_per_s.max(1),
            start,
            bytes: 0,
        }
    }

    pub fn wait(&mut self, bytes: u64, now: Instant) -> Duration {
        self.bytes += bytes;
        let due = self.start + Duration::from_secs_f64(self.bytes as f64 / self.rate as f64);
        let wait = due.saturating_duration_since(now);
        if wait < Duration::from_millis(10) {
            Duration::ZERO
        } else {
            wait
        }
    }
}

/// What the scrub has done, for `mvsa/status` and the metrics.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ScrubStatus {
    pub every_s: f64,
    pub rate_mib_s: f64,
    /// Passes finished since the server started.
    pub passes: u64,
    /// Bytes read since the server started.
    pub bytes_read: u64,
    pub running: bool,
    /// The last finished pass (also from before a restart).
    pub last_pass: Option<PassSummary>,
    /// Segments at fault: the last pass's, and the running pass's so far (a segment retention
    /// has deleted since is left out at the next pass).
    pub corrupt: Vec<Finding>,
}

#[derive(Debug, Clone, Serialize)]
pub struct PassSummary {
    pub finished_unix_ms: u64,
    pub segments: u64,
    pub bytes: u64,
    pub duration_ms: u64,
}

/// The scrub's state, shared with the status and metrics handlers.
#[derive(Debug, Default)]
pub struct Scrub {
    status: Mutex<ScrubStatus>,
}

impl Scrub {
    pub fn new(config: &ScrubConfig, last: Option<&PassRecord>) -> Self {
        let status = ScrubStatus {
            every_s: config.every.as_secs_f64(),
            rate_mib_s: config.rate_bytes_per_s as f64 / f64::from(1 << 20),
            last_pass: last.map(summary),
            corrupt: last.map(|l| l.corrupt.clone()).unwrap_or_default(),
            ..ScrubStatus::default()
        };
        Self {
            status: Mutex::new(status),
        }
    }

    pub fn status(&self) -> ScrubStatus {
        self.lock().clone()
    }

    fn lock(&self) -> MutexGuard<'_, ScrubStatus> {
        self.status.lock().unwrap_or_else(|p| p.into_inner())
    }
}

fn summary(record: &PassRecord) -> PassSummary {
    PassSummary {
        finished_unix_ms: record.finished_unix_ms,
        segments: record.segments,
        bytes: record.bytes,
        duration_ms: record.duration_ms,
    }
}

/// Sleeps `d`, or less if `stop` is set meanwhile; false if it was.
fn sleep_unless_stopped(d: Duration, stop: &AtomicBool) -> bool {
    let end = Instant::now() + d;
    loop {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return true;
        }
        std::thread::sleep(left.min(STOP_CHECK));
    }
}

/// The scrub thread: a pass whenever one is due after `last` (the pass kept in `data_dir`),
/// until `stop`.
pub fn run(
    config: ScrubConfig,
    data_dir: &Path,
    mut last: Option<PassRecord>,
    store: &Mutex<StepStore>,
    scrub: &Scrub,
    stop: &AtomicBool,
) {
    if let Some(found) = last.as_ref().filter(|l| !l.corrupt.is_empty()) {
        tracing::error!(
            segments = ?found.corrupt.iter().map(|f| f.path.display().to_string()).collect::<Vec<_>>(),
            "step store: the last scrub found {} closed segments corrupt (restore them from a \
             backup; `store_scrub` in mvsa/status says where)",
            found.corrupt.len()
        );
    }
    loop {
        let wait = due_in(
            last.as_ref(),
            config.every,
            crate::server::unix_now_ns() / 1_000_000,
        );
        if !sleep_unless_stopped(wait, stop) {
            return;
        }
        let segments = store
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .closed_segments();
        let Some(record) = pass(&segments, config, scrub, last.as_ref(), stop) else {
            return;
        };
        if let Err(e) = record.save(data_dir) {
            tracing::warn!(
                dir = %data_dir.display(),
                "store scrub: the pass is not kept (the next start scrubs again): {e}"
            );
        }
        last = Some(record);
    }
}

/// One pass over `segments`; `None` if `stop` cut it short.
pub fn pass(
    segments: &[ClosedSegment],
    config: ScrubConfig,
    scrub: &Scrub,
    last: Option<&PassRecord>,
    stop: &AtomicBool,
) -> Option<PassRecord> {
    let started = Instant::now();
    let known: BTreeSet<PathBuf> = last
        .map(|l| l.corrupt.iter().map(|f| f.path.clone()).collect())
        .unwrap_or_default();
    scrub.lock().running = true;
    tracing::info!(segments = segments.len(), "store scrub: pass started");
    let mut throttle = Throttle::new(config.rate_bytes_per_s, started);
    let (mut read, mut checked) = (0u64, 0u64);
    let mut corrupt = Vec::new();
    for seg in segments {
        // The status's byte count is brought up to date every MiB and at each segment's end,
        // not at every record.
        let mut unshown = 0u64;
        let mut pace = |n: u64| {
            read += n;
            unshown += n;
            if unshown >= 1 << 20 {
                scrub.lock().bytes_read += std::mem::take(&mut unshown);
            }
            sleep_unless_stopped(throttle.wait(n, Instant::now()), stop)
        };
        let verdict = store::verify_segment(seg, &mut pace);
        let mut status = scrub.lock();
        status.bytes_read += unshown;
        let Some(verdict) = verdict else {
            status.running = false;
            return None;
        };
        drop(status);
        match verdict {
            Verdict::Sound => checked += 1,
            Verdict::Gone => {}
            Verdict::Corrupt { at_byte, reason } => {
                checked += 1;
                let finding = Finding {
                    expert: seg.expert.clone(),
                    path: seg.path.clone(),
                    at_byte,
                    reason,
                };
                // Logged when found, not again at every pass (the status keeps it).
                if !known.contains(&finding.path) {
                    tracing::error!(
                        expert = %finding.expert,
                        path = %finding.path.display(),
                        at_byte,
                        "step store: a closed segment is corrupt: {}; queries over it stop \
                         there (the steps before are served): restore the file from a backup",
                        finding.reason
                    );
                }
                let mut status = scrub.lock();
                if !status.corrupt.iter().any(|f| f.path == finding.path) {
                    status.corrupt.push(finding.clone());
                }
                corrupt.push(finding);
            }
        }
    }
    let record = PassRecord {
        version: PassRecord::VERSION,
        finished_unix_ms: crate::server::unix_now_ns() / 1_000_000,
        segments: checked,
        bytes: read,
        duration_ms: u64::try_from(started.elapsed().as_millis()).unwrap_or(u64::MAX),
        corrupt,
    };
    tracing::info!(
        segments = record.segments,
        mib = format!("{:.1}", record.bytes as f64 / f64::from(1 << 20)),
        seconds = format!("{:.1}", record.duration_ms as f64 * 1e-3),
        corrupt = record.corrupt.len(),
        "store scrub: pass finished"
    );
    let mut status = scrub.lock();
    status.running = false;
    status.passes += 1;
    status.last_pass = Some(summary(&record));
    status.corrupt.clone_from(&record.corrupt);
    drop(status);
    Some(record)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(finished_unix_ms: u64) -> PassRecord {
        PassRecord {
            version: PassRecord::VERSION,
            finished_unix_ms,
            segments: 3,
            bytes: 1800,
            duration_ms: 5,
            corrupt: Vec::new(),
        }
    }

    #[test]
    fn a_pass_is_due_at_once_without_a_last_one_then_every_interval() {
        let day = Duration::from_secs(86_400);
        assert_eq!(due_in(None, day, 5_000), Duration::ZERO);
        let last = record(1_000_000);
        assert_eq!(
            due_in(Some(&last), day, 1_000_000 + 3_600_000),
            Duration::from_secs(23 * 3600)
        );
        // Overdue (the server was down past it): at once.
        assert_eq!(
            due_in(Some(&last), day, 1_000_000 + 2 * 86_400_000),
            Duration::ZERO
        );
        // A clock set back a week does not put it off beyond one interval.
        assert_eq!(due_in(Some(&last), day, 0), day);
    }

    #[test]
    fn the_throttle_keeps_to_its_rate_and_saves_up_short_waits() {
        let start = Instant::now();
        let mut throttle = Throttle::new(1000, start);
        // 5 bytes at once: 5 ms ahead, not worth a sleep.
        assert_eq!(throttle.wait(5, start), Duration::ZERO);
        // 500 more (505 in all): due at 505 ms.
        assert_eq!(throttle.wait(500, start), Duration::from_millis(505));
        // Read slower than the rate: no wait.
        assert_eq!(
            throttle.wait(100, start + Duration::from_secs(2)),
            Duration::ZERO
        );
    }

    #[test]
    fn a_pass_reports_the_corrupt_segment_once_and_the_next_pass_forgets_a_mended_one() {
        let (dir, config) = crate::store::tests::forty_steps_in_small_segments();
        let closed = StepStore::open(config.clone()).unwrap().closed_segments();
        let bad = &closed[2];
        let good = fs::read(&bad.path).unwrap();
        let mut bytes = good.clone();
        bytes[20] ^= 0x10;
        fs::write(&bad.path, &bytes).unwrap();
        let fast = ScrubConfig {
            every: SCRUB_EVERY,
            rate_bytes_per_s: u64::MAX,
        };
        let scrub = Scrub::new(&fast, None);
        let stop = AtomicBool::new(false);
        let first = pass(&closed, fast, &scrub, None, &stop).unwrap();
        assert_eq!(first.segments, closed.len() as u64);
        let total: u64 = closed.iter().map(|s| s.bytes).sum();
        // The bad segment is read up to its first record, the one with the flipped byte.
        assert_eq!(first.bytes, total - bad.bytes);
        assert_eq!(first.corrupt.len(), 1, "{:?}", first.corrupt);
        assert_eq!(
            (&first.corrupt[0].path, first.corrupt[0].at_byte),
            (&bad.path, 0)
        );
        let status = scrub.status();
        assert_eq!((status.passes, status.running), (1, false));
        assert_eq!(status.corrupt, first.corrupt);
        assert_eq!(status.bytes_read, first.bytes);
        // Restored from a backup: the next pass finds every segment sound.
        fs::write(&bad.path, &good).unwrap();
        let second = pass(&closed, fast, &scrub, Some(&first), &stop).unwrap();
        assert!(second.corrupt.is_empty());
        assert_eq!(second.bytes, total);
        assert!(scrub.status().corrupt.is_empty());
        // A stop ends a pass without a record.
        stop.store(true, Ordering::Relaxed);
        assert_eq!(pass(&closed, fast, &scrub, None, &stop), None);
        assert!(!scrub.status().running);
        drop(dir);
    }

    #[test]
    fn the_last_pass_is_kept_and_a_bad_file_starts_over() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(PassRecord::load(dir.path()), None);
        let mut kept = record(42);
        kept.corrupt.push(Finding {
            expert: "sorter".into(),
            path: "steps/sorter/seg-00000000000000000003.log".into(),
            at_byte: 120,
            reason: "a record does not read".into(),
        });
        kept.save(dir.path()).unwrap();
        assert_eq!(PassRecord::load(dir.path()), Some(kept));
        fs::write(dir.path().join(RECORD_FILE), b"{\"version\": 1, \"finis").unwrap();
        assert_eq!(PassRecord::load(dir.path()), None);
        fs::write(
            dir.path().join(RECORD_FILE),
            serde_json::to_vec(&PassRecord {
                version: 9,
                ..record(42)
            })
            .unwrap(),
        )
        .unwrap();
        assert_eq!(PassRecord::load(dir.path()), None);
    }
}
