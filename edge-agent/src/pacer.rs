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

    /// Ticks on the grid `epoch_ns + k * period` of the host clock (ns since the Unix epoch)
    /// from the next grid point on: every camera of one simulated world, each on its own host,
    /// captures at the same instants, as hardware-triggered cameras do.
    pub fn aligned(period: Duration, epoch_ns: u64, now_ns: u64) -> Self {
        let p = period.as_nanos().max(1);
        let phase = (i128::from(now_ns) - i128::from(epoch_ns)).rem_euclid(p as i128) as u128;
        let wait = if phase == 0 { 0 } else { p - phase };
        Self {
            start: Instant::now() + Duration::from_nanos(wait as u64),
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
    fn aligned_ticks_start_at_the_next_grid_point() {
        let period = Duration::from_millis(100);
        let before = Instant::now();
        // 30 ms past a grid point: the first tick is 70 ms away.
        let p = Pacer::aligned(
            period,
            1_000_000_000,
            1_000_000_000 + 5 * 100_000_000 + 30_000_000,
        );
        let wait = p.next_deadline().saturating_duration_since(before);
        let after = Instant::now().saturating_duration_since(before);
        // `before` <= the pacer's own now <= `after`.
        assert!(wait >= Duration::from_millis(70), "{wait:?}");
        assert!(wait <= Duration::from_millis(70) + after, "{wait:?}");
        // An epoch in the future still defines the grid.
        let p = Pacer::aligned(period, 2_000_000_000, 1_000_000_000 + 10_000_000);
        let wait = p.next_deadline().saturating_duration_since(before);
        let after = Instant::now().saturating_duration_since(before);
        assert!(
            wait >= Duration::from_millis(90) && wait <= Duration::from_millis(90) + after,
            "{wait:?}"
        );
        // On a grid point: now.
        let p = Pacer::aligned(period, 0, 7 * 100_000_000);
        assert!(p.next_deadline() <= Instant::now());
    }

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
