//! Fixed-rate capture deadlines that do not drift: tick k is due at `start + k * period`.

use std::time::{Duration, Instant};

#[derive(Debug)]
pub struct Pacer {
    start: Instant,
    period: Duration,
    next_tick: u64,
}

impl Pacer {
    pub fn new(period: Duration) -> Self {
        Self {
            start: Instant::now(),
            period,
            next_tick: 0,
        }
    }

    /// When the next tick is due.
    pub fn next_deadline(&self) -> Instant {
        self.start
            + self
                .period
                .saturating_mul(self.next_tick.min(u64::from(u32::MAX)) as u32)
    }

    /// Consumes the tick due at or before `now`, returning how many earlier ticks were missed
    /// (an overloaded host skips them instead of bursting to catch up).
    pub fn advance(&mut self, now: Instant) -> u64 {
        let elapsed = now.saturating_duration_since(self.start);
        let due = (elapsed.as_nanos() / self.period.as_nanos().max(1)) as u64;
        let missed = due.saturating_sub(self.next_tick);
        self.next_tick = due.max(self.next_tick) + 1;
        missed
    }

    pub fn period(&self) -> Duration {
        self.period
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadlines_are_multiples_of_the_period() {
        let mut p = Pacer::new(Duration::from_millis(100));
        let start = p.next_deadline();
        assert_eq!(p.advance(start), 0);
        assert_eq!(p.next_deadline() - start, Duration::from_millis(100));
        // Waking late within the period does not shift later deadlines.
        assert_eq!(p.advance(start + Duration::from_millis(130)), 0);
        assert_eq!(p.next_deadline() - start, Duration::from_millis(200));
    }

    #[test]
    fn an_overrun_skips_missed_ticks() {
        let mut p = Pacer::new(Duration::from_millis(100));
        let start = p.next_deadline();
        p.advance(start);
        assert_eq!(p.advance(start + Duration::from_millis(450)), 3);
        assert_eq!(p.next_deadline() - start, Duration::from_millis(500));
    }
}
