//! The agent's counters, shared by its threads and logged periodically.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Monotonic counters; read with [`Stats::snapshot`].
#[derive(Debug, Default)]
pub struct Stats {
    pub captured: AtomicU64,
    pub encoded: AtomicU64,
    pub published: AtomicU64,
    /// Dropped from the capture -> encode queue because encoding or the network fell behind.
    pub dropped_queue: AtomicU64,
    /// Capture deadlines missed because capturing itself overran.
    pub missed_ticks: AtomicU64,
    pub encode_errors: AtomicU64,
    pub publish_errors: AtomicU64,
    /// Times the camera was closed and opened again after giving no frame (`--reopen-after-s`).
    pub reopens: AtomicU64,
    /// Total time spent encoding (images plus wire format), ns.
    pub encode_ns_total: AtomicU64,
    skipped: Mutex<BTreeMap<&'static str, u64>>,
}

/// A consistent-enough copy of the counters.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Snapshot {
    pub captured: u64,
    pub encoded: u64,
    pub published: u64,
    pub dropped_queue: u64,
    pub missed_ticks: u64,
    pub encode_errors: u64,
    pub publish_errors: u64,
    pub reopens: u64,
    pub encode_ns_total: u64,
    /// Ticks the source gave no frame for, by cause (dead camera, dropped frame, corrupt file...).
    pub skipped: BTreeMap<&'static str, u64>,
}

impl Stats {
    pub fn count_skip(&self, cause: &'static str) {
        let mut skipped = self
            .skipped
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        *skipped.entry(cause).or_default() += 1;
    }

    pub fn snapshot(&self) -> Snapshot {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        Snapshot {
            captured: get(&self.captured),
            encoded: get(&self.encoded),
            published: get(&self.published),
            dropped_queue: get(&self.dropped_queue),
            missed_ticks: get(&self.missed_ticks),
            encode_errors: get(&self.encode_errors),
            publish_errors: get(&self.publish_errors),
            reopens: get(&self.reopens),
            encode_ns_total: get(&self.encode_ns_total),
            skipped: self
                .skipped
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .clone(),
        }
    }
}

impl Snapshot {
    /// Mean encode time per encoded frame, ms.
    pub fn encode_ms_mean(&self) -> f64 {
        if self.encoded == 0 {
            0.0
        } else {
            self.encode_ns_total as f64 / self.encoded as f64 / 1e6
        }
    }
}

/// Logs a warning at most once per `interval` per cause, counting what it held back.
#[derive(Debug)]
pub struct RateLimitedWarn {
    interval: std::time::Duration,
    last: Mutex<BTreeMap<&'static str, (std::time::Instant, u64)>>,
}

impl RateLimitedWarn {
    pub fn new(interval: std::time::Duration) -> Self {
        Self {
            interval,
            last: Mutex::new(BTreeMap::new()),
        }
    }

    /// Returns how many warnings of this cause were suppressed since the last one, or `None` if
    /// this one must be suppressed too.
    pub fn allow(&self, cause: &'static str) -> Option<u64> {
        let now = std::time::Instant::now();
        let mut last = self
            .last
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        match last.get_mut(cause) {
            Some((at, held)) if now.duration_since(*at) < self.interval => {
                *held += 1;
                None
            }
            Some((at, held)) => {
                let suppressed = *held;
                *at = now;
                *held = 0;
                Some(suppressed)
            }
            None => {
                last.insert(cause, (now, 0));
                Some(0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_limit_holds_back_repeats_per_cause() {
        let warn = RateLimitedWarn::new(std::time::Duration::from_secs(3600));
        assert_eq!(warn.allow("bad_file"), Some(0));
        assert_eq!(warn.allow("bad_file"), None);
        assert_eq!(warn.allow("size_change"), Some(0));
        let zero = RateLimitedWarn::new(std::time::Duration::ZERO);
        assert_eq!(zero.allow("x"), Some(0));
        assert_eq!(zero.allow("x"), Some(0));
    }
}
