//! Fixed-rate capture deadlines that do not drift: tick k is due at `start + k * period`.

use std::time::{Duration, Instant};

#[derive(Debug)]
pub struct Pacer {
    start: Instant,
    period: Duration,
    next_tick: u64,
    /// Aligned pacers: the host-clock time (ns since the Unix epoch) of tick 0, a grid point.
    grid_start_ns: Option<u64>,
}

impl Pacer {
    pub fn new(period: Duration) -> Self {
        Self {
            start: Instant::now(),
            period,
            next_tick: 0,
            grid_start_ns: None,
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
            grid_start_ns: Some(now_ns.saturating_add(wait as u64)),
        }
    }

    /// Aligned pacers: the grid instant (host clock, ns since the Unix epoch) of the tick the
    /// last [`Pacer::advance`] consumed. Ticks only move forward, so these strictly increase
    /// however late the host wakes (rounding the wake-up time to the nearest grid point gave
    /// two frames one instant when a wake-up was more than half a period late).
    pub fn tick_ns(&self) -> Option<u64> {
        let tick = self.next_tick.checked_sub(1)?;
        let period = u64::try_from(self.period.as_nanos()).unwrap_or(u64::MAX);
        self.grid_start_ns?.checked_add(tick.checked_mul(period)?)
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
    fn aligned_tick_instants_strictly_increase_however_late_the_wake_up() {
        let period = Duration::from_millis(100);
        let mut p = Pacer::aligned(period, 0, 7 * 100_000_000);
        assert_eq!(p.tick_ns(), None, "no tick consumed yet");
        let start = p.next_deadline();
        // On time, then 60 ms late (more than half a period, less than one), then on time for
        // the next tick, then 250 ms late: instants 0.7 s, 0.8 s, 0.9 s, 1.2 s.
        let mut got = Vec::new();
        for late_ms in [0u64, 160, 200, 550] {
            p.advance(start + Duration::from_millis(late_ms));
            got.push(p.tick_ns().unwrap());
        }
        assert_eq!(got, [700_000_000, 800_000_000, 900_000_000, 1_200_000_000]);
        assert!(Pacer::new(period).tick_ns().is_none());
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
