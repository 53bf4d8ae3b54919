//! Approximate-time synchronization of camera streams, with a maximum wait so that a late or
//! dead camera never stalls the pipeline.
//!
//! The policy, for the cameras currently alive:
//! - when every live camera has a pending frame, the *pivot* is the latest of their oldest
//!   frames: no set containing an older frame of the pivot's camera exists any more. Each other
//!   camera contributes its frame nearest the pivot, once a frame after the pivot has arrived
//!   (so no later arrival could be nearer) or the wait has run out. A camera whose nearest frame
//!   is more than the tolerance away is marked absent in that set.
//! - a camera whose oldest frame follows a gap in its sequence numbers (frames lost in transit,
//!   dropped or refused) may have missed the instant the others are at, so it does not set the
//!   pivot while a camera without a gap can: the others' frames of that instant make a set with
//!   it absent, instead of being passed over (one camera's lost frame costs its view, not the
//!   step). Without gaps this is the rule above, which also thins a faster camera to the pace
//!   of the slowest.
//! - when some live camera has nothing pending, the others wait until their oldest frame has
//!   waited `max_wait`, then a set is emitted with that camera absent.
//! - a live camera heard nothing from for `silent_after` (its token stays, but its camera was
//!   unplugged, its source stalled, or every frame it sends is refused before it gets here) is
//!   *silent*: not waited for until its next frame arrives, so the others' sets go out at once
//!   instead of each waiting out `max_wait`.
//! - a set consumes its frames and every older frame of the same camera (counted unmatched),
//!   so each frame is used at most once and sets come out in time order; a frame arriving older
//!   than what has been emitted is counted late and dropped, and so is a frame of a camera
//!   marked gone that is not newer than the last set (its set went out without it).
//!
//! Time is given by the caller (`now_ns`, the server's clock), so the policy is deterministic
//! and tested without sleeping.

use std::collections::VecDeque;
use std::time::Duration;

/// Synchronizer settings. Defaults derive from the frame rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyncConfig {
    /// Largest distance from the pivot at which a frame still joins a set.
    pub tolerance_ns: u64,
    /// How long a pending frame waits for the other cameras before a partial set goes out.
    pub max_wait_ns: u64,
    /// Pending frames kept per camera; beyond it the oldest is dropped (counted overflow).
    pub queue_per_camera: usize,
    /// A lower bound on the time between two frames of one camera (ROS message_filters'
    /// inter-message lower bound); 0 if unknown. With it a set goes out as soon as no later
    /// frame could be nearer the pivot, instead of waiting for the next frame.
    pub min_interval_ns: u64,
    /// A live camera from which no frame arrived for this long is not waited for until one
    /// does (it is *silent*); 0: a live camera is always waited for.
    pub silent_after_ns: u64,
}

impl SyncConfig {
    /// Three quarters of a frame period of tolerance (free-running cameras are up to half a
    /// period out of phase, plus jitter; a dropped frame's neighbour, a period away, is still
    /// refused), two periods of wait, a second of queue, frames assumed at least half a period
    /// apart, and a camera silent after [`SyncConfig::silent_after_for`] (five periods).
    pub fn for_rate(frame_rate_hz: f64) -> Self {
        let period_ns = period_ns(frame_rate_hz) as u64;
        let max_wait_ns = period_ns * 2;
        Self {
            tolerance_ns: period_ns * 3 / 4,
            max_wait_ns,
            queue_per_camera: (frame_rate_hz.ceil() as usize).clamp(4, 120),
            min_interval_ns: period_ns / 2,
            silent_after_ns: Self::silent_after_for(max_wait_ns, frame_rate_hz),
        }
    }

    /// The default silence: the max wait plus three frame periods. A camera that loses a frame
    /// or two (a gap of a period or two, then a frame at most `max_wait` late) is still waited
    /// for; one that sends nothing for that long costs the others one wait, not one per set.
    pub fn silent_after_for(max_wait_ns: u64, frame_rate_hz: f64) -> u64 {
        max_wait_ns + 3 * period_ns(frame_rate_hz) as u64
    }

    /// How long a camera's queue holds frames arriving at `frame_rate_hz`: a frame that waits
    /// longer is pushed out by the ones behind it.
    pub fn queue_span_ns(&self, frame_rate_hz: f64) -> u64 {
        (self.queue_per_camera as f64 * period_ns(frame_rate_hz)) as u64
    }
}

/// A frame period in ns (rates below 1 mHz count as 1 mHz).
fn period_ns(frame_rate_hz: f64) -> f64 {
    1e9 / frame_rate_hz.max(1e-3)
}

/// A camera's frame rate, measured from the capture stamps and sequence numbers of the frames
/// it delivered: the mean capture interval per sequence step (so dropped frames do not lower
/// it), smoothed over about the last ten intervals (the plain mean of the first ten, so no one
/// early interval outweighs the rest for long). A gap of more than 10 sequence numbers or a
/// stamp that does not advance (a restart) starts the measure over.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameRate {
    last: Option<(u64, u64)>,
    period_ns: Option<f64>,
    intervals: u64,
}

impl FrameRate {
    /// Intervals measured before [`FrameRate::off_by`] judges the rate.
    pub const SETTLED: u64 = 20;

    /// Takes a delivered frame.
    pub fn observe(&mut self, capture_ns: u64, seq: u64) {
        if let Some((t0, s0)) = self.last {
            let steps = seq.wrapping_sub(s0);
            if (1..=10).contains(&steps) && capture_ns > t0 {
                let period = (capture_ns - t0) as f64 / steps as f64;
                self.intervals += 1;
                let weight = (1.0 / self.intervals as f64).max(0.1);
                self.period_ns = Some(
                    self.period_ns
                        .map_or(period, |p| p * (1.0 - weight) + period * weight),
                );
            } else {
                *self = Self::default();
            }
        }
        self.last = Some((capture_ns, seq));
    }

    /// Frames per second, once an interval was measured.
    pub fn hz(&self) -> Option<f64> {
        self.period_ns.map(|p| 1e9 / p)
    }

    /// Once settled, how far the rate is from `expected_hz` as a ratio (0.25 = 25 % off).
    pub fn off_by(&self, expected_hz: f64) -> Option<f64> {
        let hz = self.hz().filter(|_| self.intervals >= Self::SETTLED)?;
        Some((hz / expected_hz - 1.0).abs())
    }
}

/// How long after its capture stamp a camera's frames reach the server (receipt minus
/// capture, smoothed over about the last twenty frames; negative when the camera's clock is
/// ahead of the server's). On one network every camera's delay is about the same, so one far
/// from the others' is a camera whose host clock is off: see [`ClockWatch`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CaptureDelay {
    ms: Option<f64>,
    samples: u64,
}

impl CaptureDelay {
    /// Frames measured before the delay is compared with the other cameras'.
    pub const SETTLED: u64 = 20;

    pub fn observe(&mut self, received_ns: u64, capture_ns: u64) {
        let ms = (received_ns as i128 - capture_ns as i128) as f64 * 1e-6;
        self.ms = Some(self.ms.map_or(ms, |d| d * 0.95 + ms * 0.05));
        self.samples += 1;
    }

    pub fn ms(&self) -> Option<f64> {
        self.ms
    }

    fn settled_ms(&self) -> Option<f64> {
        self.ms.filter(|_| self.samples >= Self::SETTLED)
    }
}

/// For each camera, how far (ms) its capture delay is from the cameras' common one: the
/// median over every settled camera when three or more are settled; `None` for a camera not
/// settled.
///
/// With two settled cameras (a two-camera domain, or three with one dead or not heard from
/// long enough) there is no majority, and this server's own clock decides: a camera whose delay
/// is within `plausible_ms` of zero (its clock agrees with the server's, its frames cross the
/// network in a normal time) is the reference, and the other is off from it. Without one such
/// camera, or with both: when every camera is settled, each is the difference off the other
/// (the clocks differ, which is off cannot be told); when not, all `None` (two of three cameras
/// would each seem off by their difference, though the third may side with either).
fn clock_outliers(delays: &[CaptureDelay], plausible_ms: f64) -> Vec<Option<f64>> {
    let mut settled: Vec<f64> = delays.iter().filter_map(CaptureDelay::settled_ms).collect();
    settled.sort_by(f64::total_cmp);
    let n = settled.len();
    let reference = match n {
        0 | 1 => None,
        2 => match [settled[0], settled[1]].map(|d| d.abs() < plausible_ms) {
            [true, false] => Some(Reference::One(settled[0])),
            [false, true] => Some(Reference::One(settled[1])),
            _ if n == delays.len() => Some(Reference::Other(settled[0] + settled[1])),
            _ => None,
        },
        _ => median(&settled).map(Reference::One),
    };
    let Some(reference) = reference else {
        return vec![None; delays.len()];
    };
    delays
        .iter()
        .map(|d| {
            let own = d.settled_ms()?;
            Some(match reference {
                Reference::One(delay) => own - delay,
                Reference::Other(sum) => own - (sum - own),
            })
        })
        .collect()
}

/// The median of `sorted` (ascending), the mean of the middle two where their number is even.
fn median(sorted: &[f64]) -> Option<f64> {
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some((sorted[n / 2 - 1] + sorted[n / 2]) / 2.0),
    }
}

/// What [`clock_outliers`] measures each camera's delay against.
#[derive(Debug, Clone, Copy)]
enum Reference {
    /// One delay, every camera's reference (the median, or the camera the server's clock agrees
    /// with).
    One(f64),
    /// Two cameras, each the other's reference (the sum of their delays).
    Other(f64),
}

/// One query of a camera host's clock (`<cams>/<camera>/clock`, see `mvsa_proto::clock`): how
/// far its clock is from this server's, taking the reading to have been made halfway through
/// the round trip (as NTP does, so it is off by at most half the round trip).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockReading {
    /// The host's clock minus this server's (ms; negative when the host's is behind).
    pub offset_ms: f64,
    pub round_trip_ms: f64,
    /// When the answer came (this server's clock, ns since the Unix epoch).
    pub at_ns: u64,
}

impl ClockReading {
    /// The reading `camera_ns` of a query sent at `sent_ns` and answered at `received_ns`
    /// (this server's clock).
    pub fn new(sent_ns: u64, received_ns: u64, camera_ns: u64) -> Self {
        let midway = (i128::from(sent_ns) + i128::from(received_ns)) / 2;
        Self {
            offset_ms: (i128::from(camera_ns) - midway) as f64 * 1e-6,
            round_trip_ms: received_ns.saturating_sub(sent_ns) as f64 * 1e-6,
            at_ns: received_ns,
        }
    }
}

/// A camera host's last few clock readings; the one with the shortest round trip is the
/// measure (the least delayed by the network, as NTP's clock filter takes). Each is kept with
/// the camera's capture delay when it was taken (see [`ClockProbe::forget_changed`]).
#[derive(Debug, Clone, Default)]
pub struct ClockProbe {
    readings: VecDeque<(ClockReading, Option<f64>)>,
}

impl ClockProbe {
    /// Readings kept.
    pub const KEPT: usize = 8;

    /// Takes `reading`, made while the camera's capture delay was `delay_ms`.
    pub fn add(&mut self, reading: ClockReading, delay_ms: Option<f64>) {
        if self.readings.len() == Self::KEPT {
            self.readings.pop_front();
        }
        self.readings.push_back((reading, delay_ms));
    }

    /// Forgets the readings that came before `since_ns`.
    pub fn expire(&mut self, since_ns: u64) {
        self.readings.retain(|(r, _)| r.at_ns >= since_ns);
    }

    /// Forgets the readings made while the camera's capture delay was more than `limit_ms` from
    /// `delay_ms`, its delay now: its clock (or its link) has changed since, and they read a
    /// clock that is gone. A clock stepped by less than a second (ntpd steps an offset over 128 ms) is
    /// not a clock set back ([`clock_set_back`]); a camera 300 ms ahead, stepped right, stayed
    /// left out on its old readings until they aged out, up to [`ClockProbe::KEPT`] queries.
    pub fn forget_changed(&mut self, delay_ms: f64, limit_ms: f64) {
        self.readings
            .retain(|(_, then)| then.is_none_or(|then| (then - delay_ms).abs() <= limit_ms));
    }

    pub fn best(&self) -> Option<ClockReading> {
        self.readings
            .iter()
            .map(|(r, _)| *r)
            .min_by(|a, b| a.round_trip_ms.total_cmp(&b.round_trip_ms))
    }
}

/// A live camera whose host has not answered the last [`ClockWatch::UNANSWERED_WARN`] clock
/// queries (its clock cannot be checked), or one answering again after that.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProbeChange {
    Unanswered { camera: usize, queries: u32 },
    Answered { camera: usize },
}

/// A camera's clock judged off the other cameras' (by `off_ms`, positive when its frames
/// arrive later after their stamps, i.e. its clock is behind), or agreeing again.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ClockChange {
    Off { camera: usize, off_ms: f64 },
    Back { camera: usize },
}

/// Watches the cameras' capture delays ([`CaptureDelay`]) for a host clock that is off: a camera
/// whose delay is further from the others' than the synchronizer's tolerance stamps frames that
/// rarely join a set, so its view is absent from most steps though every frame arrives. It is
/// judged off past the tolerance and agreeing again within half of it. Between two cameras, a
/// delay within half the tolerance of zero by this server's clock marks the camera that is
/// right (see `clock_outliers`).
#[derive(Debug, Clone)]
pub struct ClockWatch {
    delays: Vec<CaptureDelay>,
    suspect: Vec<bool>,
    /// Per camera: judged off with its frames reaching us sooner after their stamps than the
    /// others' (`off_ms < 0` when judged).
    ahead: Vec<bool>,
    /// Per camera: left out of the sets, as last given by [`ClockWatch::left_out_changes`].
    left_out: Vec<bool>,
    /// Per camera: the last frame observed, its stamp and sequence number (a clock set back
    /// is told by [`clock_set_back`]).
    last: Vec<Option<(u64, u64)>>,
    /// The cameras' host clocks as queried, where they answer (see [`ClockReading`]).
    probes: Vec<ClockProbe>,
    /// Every host's clock was read off this one's (see [`ClockWatch::probed`]).
    own_clock_off: bool,
    tolerance_ms: f64,
    /// Per camera: a reading came for the query under way ([`ClockWatch::query_done`]).
    answered: Vec<bool>,
    /// Per camera: queries in a row its host left unanswered while the camera was up.
    unanswered: Vec<u32>,
    /// Per camera: [`ProbeChange::Unanswered`] was given (until it answers).
    unanswered_said: Vec<bool>,
}

impl ClockWatch {
    pub fn new(cameras: usize, tolerance_ns: u64) -> Self {
        Self {
            delays: vec![CaptureDelay::default(); cameras],
            suspect: vec![false; cameras],
            ahead: vec![false; cameras],
            left_out: vec![false; cameras],
            last: vec![None; cameras],
            probes: vec![ClockProbe::default(); cameras],
            own_clock_off: false,
            tolerance_ms: tolerance_ns as f64 * 1e-6,
            answered: vec![false; cameras],
            unanswered: vec![0; cameras],
            unanswered_said: vec![false; cameras],
        }
    }

    /// Unanswered queries in a row after which a live camera's host is reported.
    pub const UNANSWERED_WARN: u32 = 3;

    /// Ends one query of every host's clock, sent at `sent_ns`; the queries go every `every`.
    /// Readings older than the last [`ClockProbe::KEPT`] queries are forgotten, so a host that
    /// stops answering is shown unmeasured rather than at what it read long ago. Each camera
    /// up (`alive`) whose host gave no reading to this query has one more unanswered query in a
    /// row (a camera down is not expected to answer: its count starts over). Returns the
    /// cameras now [`ClockWatch::UNANSWERED_WARN`] queries unanswered, once, and those
    /// answering again after that.
    pub fn query_done(
        &mut self,
        sent_ns: u64,
        every: Duration,
        alive: &[bool],
    ) -> Vec<ProbeChange> {
        let kept_ns = u64::try_from(every.as_nanos()).unwrap_or(u64::MAX) * ClockProbe::KEPT as u64;
        let since_ns = sent_ns.saturating_sub(kept_ns);
        let mut changes = Vec::new();
        for camera in 0..self.probes.len() {
            self.probes[camera].expire(since_ns);
            let up = alive.get(camera).copied().unwrap_or(false);
            let answered = std::mem::take(&mut self.answered[camera]);
            if answered || !up {
                self.unanswered[camera] = 0;
                if answered && std::mem::take(&mut self.unanswered_said[camera]) {
                    changes.push(ProbeChange::Answered { camera });
                }
                continue;
            }
            self.unanswered[camera] += 1;
            if self.unanswered[camera] >= Self::UNANSWERED_WARN && !self.unanswered_said[camera] {
                self.unanswered_said[camera] = true;
                changes.push(ProbeChange::Unanswered {
                    camera,
                    queries: self.unanswered[camera],
                });
            }
        }
        changes
    }

    /// Starts over what is known of `camera`'s clock, set back (seen by
    /// [`ClockWatch::observe`]): its capture delay, smoothed over the old stamps, and its host
    /// clock's readings are of a clock that is gone, and its new delay is judged once measured
    /// afresh (judged on the half-moved average, it and the cameras beside it were flagged and
    /// cleared frame after frame). It is no longer judged off, nor left out (given by the next
    /// [`ClockWatch::left_out_changes`]).
    fn restart(&mut self, camera: usize) {
        if let Some(delay) = self.delays.get_mut(camera) {
            *delay = CaptureDelay::default();
        }
        if let Some(probe) = self.probes.get_mut(camera) {
            *probe = ClockProbe::default();
        }
        if let Some(suspect) = self.suspect.get_mut(camera) {
            *suspect = false;
            self.ahead[camera] = false;
        }
    }

    /// Clock queries in a row the camera's host has left unanswered while the camera was up.
    pub fn unanswered(&self, camera: usize) -> u32 {
        self.unanswered.get(camera).copied().unwrap_or(0)
    }

    /// Takes a valid frame of `camera` received at `received_ns`; returns the cameras whose
    /// judgement it changed. A frame that shows the camera's clock set back
    /// ([`clock_set_back`], as the synchronizer judges it) starts its judgement over (see
    /// [`ClockWatch::restart`]) before it is measured: folded into the old average, it moved
    /// the camera's capture delay by a twentieth of the step, and a camera set back 3 s was
    /// judged off, 150 ms behind, on that one frame, a false warning just before the clock
    /// step's own.
    pub fn observe(
        &mut self,
        camera: usize,
        received_ns: u64,
        capture_ns: u64,
        seq: u64,
    ) -> Vec<ClockChange> {
        let Some(last) = self.last.get_mut(camera) else {
            return Vec::new();
        };
        let previous = last.replace((capture_ns, seq));
        if let Some((previous_ns, previous_seq)) = previous
            && clock_set_back(previous_ns, Some(previous_seq), capture_ns, seq)
        {
            self.restart(camera);
        }
        self.delays[camera].observe(received_ns, capture_ns);
        if let Some(delay_ms) = self.delays[camera].ms() {
            self.probes[camera].forget_changed(delay_ms, self.tolerance_ms / 2.0);
        }
        let mut changes = Vec::new();
        let plausible_ms = self.tolerance_ms / 2.0;
        for (camera, off) in clock_outliers(&self.delays, plausible_ms)
            .into_iter()
            .enumerate()
        {
            let Some(off_ms) = off else { continue };
            let suspect = &mut self.suspect[camera];
            if off_ms.abs() > self.tolerance_ms && !*suspect {
                *suspect = true;
                self.ahead[camera] = off_ms < 0.0;
                changes.push(ClockChange::Off { camera, off_ms });
            } else if off_ms.abs() < self.tolerance_ms / 2.0 && *suspect {
                *suspect = false;
                self.ahead[camera] = false;
                changes.push(ClockChange::Back { camera });
            }
        }
        changes
    }

    pub fn delay_ms(&self, camera: usize) -> Option<f64> {
        self.delays.get(camera).and_then(CaptureDelay::ms)
    }

    /// The camera's clock is judged off the others'.
    pub fn suspect(&self, camera: usize) -> bool {
        self.suspect.get(camera).copied().unwrap_or(false)
    }

    /// Whether `camera`'s stamps are to be kept from setting the sets' time
    /// ([`Synchronizer::set_clock_suspect`]). Either its host clock, queried, reads more than
    /// the tolerance ahead of the other cameras' hosts' ([`ClockWatch::clock_ahead_ms`]: the
    /// direct measure, there from the first clock query, a second after start, where the
    /// capture delays take twenty frames to judge); or its frames reach us sooner after their
    /// stamps than the others' do, by more than the tolerance, and its host clock is not shown
    /// to agree with theirs ([`ClockWatch::clock_agrees`]). A camera whose clock does agree is
    /// on a faster link than theirs: its stamps are as true as theirs, and leaving it out would
    /// lose a good view. A camera behind, or whose frames are slow to arrive, is never left
    /// out: it misses, on its own, the sets its frames are too late for.
    fn stamps_ahead(&self, camera: usize) -> bool {
        let read = self.clock_ahead_ms(camera);
        read.is_some_and(|ms| ms > self.tolerance_ms)
            || self.suspect(camera) && self.ahead[camera] && !self.agrees(read)
    }

    /// Whether `camera` is left out of the sets, as last given by
    /// [`ClockWatch::left_out_changes`] (see [`ClockWatch::stamps_ahead`]).
    pub fn left_out(&self, camera: usize) -> bool {
        self.left_out.get(camera).copied().unwrap_or(false)
    }

    /// The cameras whose [`ClockWatch::stamps_ahead`] changed since the last call, each with
    /// its new value, for [`Synchronizer::set_clock_suspect`]. Called after each frame
    /// observed, reading taken and restart: a reading that comes after the judgement changes
    /// it.
    pub fn left_out_changes(&mut self) -> Vec<(usize, bool)> {
        let mut changes = Vec::new();
        for camera in 0..self.left_out.len() {
            let now = self.stamps_ahead(camera);
            if std::mem::replace(&mut self.left_out[camera], now) != now {
                changes.push((camera, now));
            }
        }
        changes
    }

    /// `camera`'s host clock, queried, reads within half the tolerance of the other cameras'
    /// hosts' ([`ClockWatch::clock_ahead_ms`]). False where the camera or all the others give
    /// no reading.
    pub fn clock_agrees(&self, camera: usize) -> bool {
        self.agrees(self.clock_ahead_ms(camera))
    }

    /// Whether a clock read `ahead_ms` ahead of the common clock ([`ClockWatch::clock_ahead_ms`])
    /// agrees with it.
    fn agrees(&self, ahead_ms: Option<f64>) -> bool {
        ahead_ms.is_some_and(|ms| ms.abs() < self.tolerance_ms / 2.0)
    }

    /// How far (ms) `camera`'s host clock, queried, reads ahead of the cameras' hosts' common
    /// clock (behind where negative): the median reading of it and the other cameras not judged
    /// off, where they are three or more (one clock off does not move it: the median of the
    /// others alone, two of them, is their mean, and one of them off 300 ms put the other 150 ms
    /// ahead). Where they are two, no majority tells which is off, and this server's clock
    /// decides, as it does for the capture delays: the median of the two readings and this
    /// server's (a camera 300 ms behind the other, the other on this server's clock, is behind;
    /// taken against the other alone, the other was 300 ms ahead and left out, the good view
    /// lost). Each reading's round trip is within the tolerance (a reading is off by at most
    /// half its round trip). With three or more, only the readings' differences count, so a
    /// server whose own clock is off judges the same. `None` where the camera or all the others
    /// give no such reading.
    pub fn clock_ahead_ms(&self, camera: usize) -> Option<f64> {
        let trusted = |c: usize| {
            self.reading(c)
                .filter(|r| r.round_trip_ms <= self.tolerance_ms)
                .map(|r| r.offset_ms)
        };
        let own = trusted(camera)?;
        let mut votes: Vec<f64> = (0..self.probes.len())
            .filter(|&c| c != camera && !self.suspect[c])
            .filter_map(trusted)
            .collect();
        match votes.len() {
            0 => return None,
            1 => votes.extend([own, 0.0]),
            _ => votes.push(own),
        }
        votes.sort_by(f64::total_cmp);
        Some(own - median(&votes)?)
    }

    /// Takes a reading of `camera`'s host clock. Returns the offset (ms, the hosts' clock minus
    /// this one's) when every camera host has now been read more than the tolerance off this
    /// host's clock, all on one side (this host's clock is the one off; once until it is back
    /// within half the tolerance), and `None` otherwise.
    pub fn probed(&mut self, camera: usize, reading: ClockReading) -> Option<f64> {
        let delay_ms = self.delay_ms(camera);
        self.probes.get_mut(camera)?.add(reading, delay_ms);
        self.answered[camera] = true;
        let offsets: Option<Vec<f64>> = (0..self.probes.len())
            .map(|c| self.reading(c).map(|r| r.offset_ms))
            .collect();
        let offsets = offsets?;
        let (low, high) = offsets
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &o| {
                (l.min(o), h.max(o))
            });
        let nearest = if low > 0.0 { low } else { high.min(0.0) };
        if nearest.abs() > self.tolerance_ms && !self.own_clock_off {
            self.own_clock_off = true;
            return Some(offsets.iter().sum::<f64>() / offsets.len() as f64);
        }
        if nearest.abs() < self.tolerance_ms / 2.0 {
            self.own_clock_off = false;
        }
        None
    }

    /// Every camera host's clock is more than the tolerance off this host's (see
    /// [`ClockWatch::probed`]).
    pub fn own_clock_off(&self) -> bool {
        self.own_clock_off
    }

    /// What to tell the operator when every camera host's clock reads `offset_ms` (on average)
    /// off this host's.
    pub fn own_clock_warning(&self, offset_ms: f64) -> String {
        format!(
            "every camera host's clock, queried, reads about {:.0} ms {} this host's: this \
             host's clock is off (the cameras agree with each other, so sets still form, but \
             step times are the cameras' clock, and `since`/`until` in queries and the clock \
             skew limit are judged on theirs); synchronize this host's clock (chrony, PTP)",
            offset_ms.abs(),
            if offset_ms > 0.0 {
                "ahead of"
            } else {
                "behind"
            },
        )
    }

    /// The camera's host clock as queried (the best of its last readings).
    pub fn reading(&self, camera: usize) -> Option<ClockReading> {
        self.probes.get(camera).and_then(ClockProbe::best)
    }

    /// What to tell the operator about `camera`, `off_ms` off the others' (as in
    /// [`ClockChange::Off`]). Where the camera's host clock was queried, that says whether the
    /// clock is off or the frames are slow to arrive.
    pub fn warning(&self, camera: usize, off_ms: f64) -> String {
        let behind = off_ms > 0.0;
        let seen = format!(
            "camera's frames reach us {:.0} ms {} after their capture stamps than the other \
             cameras' do",
            off_ms.abs(),
            if behind { "longer" } else { "sooner" },
        );
        let fix = format!(
            "A clock off by more than the sync tolerance ({:.0} ms) keeps its frames out of the \
             sets; synchronize the camera hosts' clocks (chrony, PTP)",
            self.tolerance_ms
        );
        match self.reading(camera) {
            Some(r) if !behind && self.clock_agrees(camera) => format!(
                "{seen}, yet its host clock, queried, agrees with the other cameras' hosts' \
                 (round trip {:.1} ms): their frames are slower to arrive than its own (slow or \
                 congested links, or backlogs on their hosts), and its view stays in the sets",
                r.round_trip_ms,
            ),
            None => format!(
                "{seen}: its host clock is about that far {} theirs{}. {fix}",
                if behind { "behind" } else { "ahead of" },
                if behind {
                    ", or its frames take that much longer to arrive"
                } else {
                    ""
                },
            ),
            Some(r) if r.offset_ms.abs() >= self.tolerance_ms / 2.0 => format!(
                "{seen}, and its host clock, queried, reads {:.0} ms {} this server's (round \
                 trip {:.1} ms). {fix}",
                r.offset_ms.abs(),
                if r.offset_ms < 0.0 {
                    "behind"
                } else {
                    "ahead of"
                },
                r.round_trip_ms,
            ),
            Some(r) if behind => format!(
                "{seen}, yet its host clock, queried, is within {:.0} ms of this server's (round \
                 trip {:.1} ms): its frames are slow to arrive (a slow or congested link, or a \
                 backlog on the camera host), which keeps them out of the sets just the same",
                r.offset_ms.abs().max(1.0),
                r.round_trip_ms,
            ),
            Some(r) => format!(
                "{seen}, and its host clock, queried, is within {:.0} ms of this server's (round \
                 trip {:.1} ms) but not of the other cameras' hosts': theirs are behind. {fix}",
                r.offset_ms.abs().max(1.0),
                r.round_trip_ms,
            ),
        }
    }
}

/// A camera's capture clock without its stamps' jitter: an alpha-beta tracker of the capture
/// stamps, which predicts each frame's time from the last one and the tracked period (per
/// sequence step, so lost frames keep the cadence) and moves part of the way to the stamp: over
/// the first frames, as far as a least-squares line through them (so a rough first period does
/// not linger), then a tenth. With ±3 ms of jitter (1.7 ms rms) the tracked time is about 0.5 ms
/// (rms) from the true one. A stamp more than half a period from the prediction or a gap of
/// more than 10 sequence numbers starts it over at the stamp.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Cadence {
    last: Option<Track>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Track {
    /// The last frame's tracked time (ns) and seq.
    time: f64,
    seq: u64,
    /// The tracked period per sequence step (ns), from the second frame on.
    period: Option<f64>,
    /// Frames tracked since the start.
    frames: u32,
}

impl Cadence {
    /// The least the tracked time moves to a stamp...
    const ALPHA: f64 = 0.1;
    /// ...and the period's least gain, for a critically damped tracker: alpha^2 / (2 - alpha).
    const BETA: f64 = Self::ALPHA * Self::ALPHA / (2.0 - Self::ALPHA);

    /// Takes a delivered frame; its tracked capture time (ns).
    fn track(&mut self, capture_ns: u64, seq: u64) -> f64 {
        let stamp = capture_ns as f64;
        let start = Track {
            time: stamp,
            seq,
            period: None,
            frames: 1,
        };
        let next = self.last.and_then(|last| {
            let steps = seq.wrapping_sub(last.seq);
            if !(1..=10).contains(&steps) || stamp <= last.time {
                return None;
            }
            let steps = steps as f64;
            let Some(period) = last.period else {
                return Some(Track {
                    time: stamp,
                    seq,
                    period: Some((stamp - last.time) / steps),
                    frames: 2,
                });
            };
            let predicted = last.time + period * steps;
            let residual = stamp - predicted;
            if residual.abs() > period / 2.0 {
                return None;
            }
            // The gains of a least-squares line through the n frames so far (Kalata's
            // alpha-beta start), until they fall to the steady ones.
            let frames = last.frames.saturating_add(1);
            let n = f64::from(frames);
            let alpha = (2.0 * (2.0 * n - 1.0) / (n * (n + 1.0))).max(Self::ALPHA);
            let beta = (6.0 / (n * (n + 1.0))).max(Self::BETA);
            Some(Track {
                time: predicted + alpha * residual,
                seq,
                period: Some(period + beta * residual / steps),
                frames,
            })
        });
        let track = next.unwrap_or(start);
        self.last = Some(track);
        track.time
    }
}

/// Paces one camera to the domain's frame rate, so the sets it joins (the trajectory's steps)
/// come at that rate and the networks' action window, a number of frames trained at that
/// rate, spans the stretch of the task it was trained on.
///
/// A camera measured (see [`FrameRate`]) more than [`Pacer::START`] times the domain's rate
/// is thinned until it is back under [`Pacer::STOP`] times: time is cut into slots of one
/// domain period, the same for every camera (capture stamps share a clock), and only each
/// slot's first frame at least half a period after the last kept one is kept. So kept frames
/// are a period apart on average at any faster rate (30 FPS: every third; 15 FPS: alternately
/// one and two camera periods), never closer than half a period (what
/// [`SyncConfig::min_interval_ns`] assumes), and two cameras' kept frames of one slot are about
/// a camera period apart at most.
///
/// Which slot a frame is in is judged on its tracked time (see `Cadence`), not its jittering
/// stamp, and each camera's slot boundaries give way to its frames: a frame within
/// [`Pacer::CLEARANCE_NS`] of a boundary pushes this camera's boundaries away from it (by up to
/// [`Pacer::GIVE_NS`] or a quarter of a camera period, easing back when no frame is near). A
/// camera at a whole multiple of the rate whose frames sit on the boundaries would otherwise
/// have its jitter carry the kept frame back and forth across them (at 20 FPS, spacings of 50
/// and 150 ms in turn); now its kept frames stay a period apart until its drift carries them
/// clearly across, once.
///
/// The rate decides after [`Pacer::MEASURED`] intervals; before that a camera already plainly
/// faster ([`Pacer::EARLY_START`]: 30 FPS shows as about 3 times 10 Hz from its second frame)
/// is thinned from its second frame, so its first frames do not make steps at its own rate.
///
/// A camera at about the domain's rate is not thinned: jitter would carry two of its frames
/// into one slot. A frame not after the last kept one is kept, for the synchronizer to refuse.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Pacer {
    rate: FrameRate,
    cadence: Cadence,
    thinning: bool,
    /// How far this camera's slot boundaries are moved (ns, later when positive).
    give_ns: f64,
    /// The last kept frame's slot, capture stamp and tracked time.
    last: Option<(i64, u64, f64)>,
    /// Thinning was started by [`Pacer::EARLY_START`], before the rate was measured.
    early: bool,
}

impl Pacer {
    /// Thinning starts above this ratio of the measured to the domain's rate...
    pub const START: f64 = 1.25;
    /// ...and stops below this one.
    pub const STOP: f64 = 1.1;
    /// Intervals measured before the rate decides (a few camera periods).
    pub const MEASURED: u64 = 5;
    /// Before that, thinning starts above this ratio, judged from the intervals seen so far
    /// (at 10 Hz: 18 FPS and up), which a few milliseconds of jitter on one interval cannot
    /// make of a camera at or near the domain's rate.
    pub const EARLY_START: f64 = 1.8;
    /// How far from a slot boundary a frame's tracked time is kept.
    pub const CLEARANCE_NS: f64 = 2e6;
    /// How far a camera's slot boundaries may move from the shared ones.
    pub const GIVE_NS: f64 = 4e6;
    /// The fraction of the boundaries' move kept per frame with no frame near them.
    const EASE: f64 = 0.98;

    /// Takes the camera's next delivered frame, only to measure its rate (pacing off).
    pub fn observe(&mut self, capture_ns: u64, seq: u64) {
        self.rate.observe(capture_ns, seq);
    }

    /// Takes the camera's next delivered frame; false when it is to be left out.
    pub fn admit(&mut self, capture_ns: u64, seq: u64, domain_hz: f64) -> bool {
        // Its clock set back (see [`CLOCK_STEP_NS`]): the slots start over from the new stamps,
        // or every frame up to the old ones would be kept for the synchronizer to refuse.
        if self
            .last
            .is_some_and(|(_, last_ns, _)| capture_ns.saturating_add(CLOCK_STEP_NS) <= last_ns)
        {
            self.last = None;
        }
        self.rate.observe(capture_ns, seq);
        let time = self.cadence.track(capture_ns, seq);
        let camera_period = self.rate.hz().map(|hz| 1e9 / hz);
        if let Some(hz) = self.rate.hz() {
            let ratio = hz / domain_hz;
            if self.rate.intervals < Self::MEASURED {
                // Still measuring: only a camera plainly faster is thinned (its first frames
                // would otherwise make steps at its own rate), and once measured its rate
                // decides afresh. Thinning decided by a measured rate (before a restart of
                // the measure) goes on.
                if !self.thinning || self.early {
                    self.early = ratio > Self::EARLY_START;
                    self.thinning = self.early;
                }
            } else if ratio > Self::START {
                self.thinning = true;
                self.early = false;
            } else if ratio < Self::STOP || self.early {
                self.thinning = false;
                self.early = false;
            }
        }
        let period = period_ns(domain_hz);
        let give = Self::GIVE_NS.min(camera_period.unwrap_or(period) / 4.0);
        let clearance = Self::CLEARANCE_NS.min(give);
        let into = (time - self.give_ns).rem_euclid(period);
        if into < clearance {
            self.give_ns -= clearance - into;
        } else if into > period - clearance {
            self.give_ns += into - (period - clearance);
        } else {
            self.give_ns *= Self::EASE;
        }
        self.give_ns = self.give_ns.clamp(-give, give);
        let slot = ((time - self.give_ns) / period).floor() as i64;
        match self.last {
            Some((_, last_ns, _)) if capture_ns <= last_ns => true,
            Some((last_slot, _, last_time))
                if self.thinning && (slot == last_slot || time - last_time < period / 2.0) =>
            {
                false
            }
            _ => {
                self.last = Some((slot, capture_ns, time));
                true
            }
        }
    }

    /// The camera's measured rate (every delivered frame, kept or not).
    pub fn rate(&self) -> &FrameRate {
        &self.rate
    }

    /// Whether the camera is being thinned.
    pub fn thinning(&self) -> bool {
        self.thinning
    }
}

/// A synchronized set: one slot per camera, in the order the synchronizer was given.
#[derive(Debug, Clone, PartialEq)]
pub struct SyncSet<T> {
    /// `Some((capture_ns, item))` for each camera present in the set.
    pub frames: Vec<Option<(u64, T)>>,
    /// The pivot's capture time: the set's time.
    pub time_ns: u64,
    /// Newest minus oldest capture time among the present frames.
    pub span_ns: u64,
    /// True when the set went out because the wait ran out, not because it was complete.
    pub partial: bool,
}

impl<T> SyncSet<T> {
    pub fn present(&self) -> Vec<bool> {
        self.frames.iter().map(Option::is_some).collect()
    }
}

/// Why a frame was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PushError {
    #[error("camera index {0} is not synchronized")]
    UnknownCamera(usize),
    #[error("frame at {capture_ns} ns is older than the last set emitted ({last_ns} ns)")]
    Late { capture_ns: u64, last_ns: u64 },
    #[error(
        "frame at {capture_ns} ns is not after the previous frame of its camera ({previous_ns} ns)"
    )]
    OutOfOrder { capture_ns: u64, previous_ns: u64 },
}

/// Counters since creation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SyncCounters {
    pub sets: u64,
    pub partial_sets: u64,
    /// Frames dropped because a set passed them without using them.
    pub unmatched: u64,
    /// Frames that arrived older than a set already emitted.
    pub late: u64,
    pub out_of_order: u64,
    /// Frames dropped because their camera's queue was full.
    pub overflow: u64,
    /// Frames missing from the cameras' sequence numbers between two queued frames: lost in
    /// transit, dropped from a queue, or refused (here or before the synchronizer).
    pub seq_gaps: u64,
    /// Times a live camera fell silent (see [`SyncConfig::silent_after_ns`]).
    pub silences: u64,
    /// Times a camera's capture clock went back (see [`Synchronizer::push`]).
    pub clock_steps: u64,
}

/// How far back a camera's stamp must go, its sequence running on, to be taken for its clock
/// set back rather than a frame out of order: one sender's frames do not come a second out of
/// order.
pub const CLOCK_STEP_NS: u64 = 1_000_000_000;

/// Whether a camera's frame stamped `capture_ns`, sequence `seq`, after one stamped
/// `previous_ns`, sequence `previous_seq`, shows its clock set back: its stamp goes back at
/// least [`CLOCK_STEP_NS`] while its sequence runs on (by 1 to 10). The synchronizer and the
/// clock watch judge a step by this one rule.
fn clock_set_back(previous_ns: u64, previous_seq: Option<u64>, capture_ns: u64, seq: u64) -> bool {
    capture_ns.saturating_add(CLOCK_STEP_NS) <= previous_ns
        && previous_seq.is_some_and(|last| (1..=10).contains(&seq.wrapping_sub(last)))
}

/// A camera's capture clock gone back (by index), by how many ns, and the frames of its
/// queue dropped with the old timeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockStep {
    pub camera: usize,
    pub back_ns: u64,
    pub dropped: usize,
}

#[derive(Debug)]
struct Pending<T> {
    capture_ns: u64,
    arrived_ns: u64,
    /// Frames of this camera are missing just before this one.
    after_gap: bool,
    item: T,
}

#[derive(Debug)]
struct Stream<T> {
    queue: VecDeque<Pending<T>>,
    alive: bool,
    last_pushed_ns: Option<u64>,
    last_seq: Option<u64>,
    /// When a frame of this camera last arrived (queued, refused as late or out of order, or
    /// left out by the pacer).
    heard_ns: Option<u64>,
    /// Live, but heard nothing from for `silent_after`: not waited for.
    silent: bool,
    /// Its clock went back to before the last set, which no other camera's had (yet).
    stepped_back: bool,
    /// Its host clock is judged off the others' ([`Synchronizer::set_clock_suspect`]).
    clock_suspect: bool,
}

/// A camera falling silent (`true`) or heard again (`false`), by index.
pub type SilenceChange = (usize, bool);

/// The synchronizer over a fixed list of cameras (by index).
#[derive(Debug)]
pub struct Synchronizer<T> {
    config: SyncConfig,
    streams: Vec<Stream<T>>,
    last_set_ns: Option<u64>,
    /// The first arrival of any camera: a camera never heard from is silent this long after.
    first_heard_ns: Option<u64>,
    /// Silence changes not yet taken (at most two per camera between two takes).
    changes: Vec<SilenceChange>,
    /// Clock steps not yet taken.
    steps: Vec<ClockStep>,
    counters: SyncCounters,
}

impl<T> Synchronizer<T> {
    /// A synchronizer of `cameras` streams, all initially alive.
    pub fn new(cameras: usize, config: SyncConfig) -> Self {
        Self {
            config,
            streams: (0..cameras)
                .map(|_| Stream {
                    queue: VecDeque::new(),
                    alive: true,
                    last_pushed_ns: None,
                    last_seq: None,
                    heard_ns: None,
                    silent: false,
                    stepped_back: false,
                    clock_suspect: false,
                })
                .collect(),
            last_set_ns: None,
            first_heard_ns: None,
            changes: Vec::new(),
            steps: Vec::new(),
            counters: SyncCounters::default(),
        }
    }

    /// Which cameras are silent now: live, but heard nothing from for `silent_after`.
    pub fn silent(&self) -> Vec<bool> {
        self.streams.iter().map(|s| s.silent).collect()
    }

    /// The cameras that fell silent or were heard again since the last call, in order.
    pub fn take_silence_changes(&mut self) -> Vec<SilenceChange> {
        std::mem::take(&mut self.changes)
    }

    /// The cameras whose clocks went back since the last call, in order.
    pub fn take_clock_steps(&mut self) -> Vec<ClockStep> {
        std::mem::take(&mut self.steps)
    }

    /// Marks a camera's host clock as judged ahead of the others' ([`ClockWatch`]) or agreeing
    /// again. While any camera not so marked is live, a marked one neither sets a set's time nor
    /// is waited for or matched: its stamps do not tell the instant its frames show, so its view
    /// is absent. Before, a camera stamping ahead of the others (by more than the tolerance, up
    /// to the server's clock-skew limit) set every set's time, and every other camera's frames
    /// were refused as late or passed over: one host's clock took out every other view. (A
    /// camera behind, or whose frames are slow to arrive, is not marked: it misses the sets
    /// its frames are too late for, on its own, and is in those they reach in time. Nor is one
    /// whose frames arrive sooner only because the others' links are slower, its host clock
    /// agreeing with theirs: see [`ClockWatch::left_out`].) With every camera marked, the marks
    /// are not heeded.
    pub fn set_clock_suspect(&mut self, camera: usize, suspect: bool) {
        if let Some(s) = self.streams.get_mut(camera) {
            s.clock_suspect = suspect;
        }
    }

    /// Whether camera `c`'s frames are passed over: its clock is judged off while a camera
    /// whose clock is not is live and sending.
    fn distrusted(&self, c: usize) -> bool {
        self.streams[c].clock_suspect
            && self
                .streams
                .iter()
                .any(|s| s.alive && !s.silent && !s.clock_suspect)
    }

    /// Notes that a frame of `camera` arrived at `now_ns`: a silent camera is waited for again.
    fn heard(&mut self, camera: usize, now_ns: u64) {
        if let Some(stream) = self.streams.get_mut(camera) {
            self.first_heard_ns.get_or_insert(now_ns);
            stream.heard_ns = Some(stream.heard_ns.map_or(now_ns, |t| t.max(now_ns)));
            if std::mem::take(&mut stream.silent) {
                self.changes.push((camera, false));
            }
        }
    }

    /// Marks silent every live camera with nothing pending that was heard from (or, never
    /// heard from, since the first arrival of any camera) `silent_after` or longer ago.
    fn mark_silent(&mut self, now_ns: u64) {
        let after = self.config.silent_after_ns;
        let Some(first) = self.first_heard_ns.filter(|_| after > 0) else {
            return;
        };
        for (c, stream) in self.streams.iter_mut().enumerate() {
            let quiet_since = stream.heard_ns.unwrap_or(first);
            if stream.alive
                && !stream.silent
                && stream.queue.is_empty()
                && now_ns.saturating_sub(quiet_since) >= after
            {
                stream.silent = true;
                self.counters.silences += 1;
                self.changes.push((c, true));
            }
        }
    }

    pub fn config(&self) -> &SyncConfig {
        &self.config
    }

    pub fn counters(&self) -> SyncCounters {
        self.counters
    }

    /// Frames pending per camera.
    pub fn pending(&self) -> Vec<usize> {
        self.streams.iter().map(|s| s.queue.len()).collect()
    }

    /// Marks a camera alive or gone (its liveliness token) at `now_ns`. A gone camera is
    /// absent from every set until it is back, and is never waited for; its pending frames are
    /// still used. A gone camera is not silent, and a token that comes back counts as hearing
    /// from its camera (it has `silent_after` to send its first frame).
    pub fn set_alive(&mut self, camera: usize, alive: bool, now_ns: u64) {
        let Some(s) = self.streams.get_mut(camera) else {
            return;
        };
        let back = alive && !s.alive;
        s.alive = alive;
        if !alive {
            // Its token going says more than its silence did (no change to report).
            s.silent = false;
        } else if back {
            self.heard(camera, now_ns);
        }
    }

    /// Notes that frame `seq` of `camera` was left out on purpose (see [`Pacer`]): the next
    /// frame does not follow a gap in the camera's sequence.
    pub fn skip(&mut self, camera: usize, seq: u64, now_ns: u64) {
        self.heard(camera, now_ns);
        if let Some(stream) = self.streams.get_mut(camera)
            && stream
                .last_seq
                .is_none_or(|last| (1..u64::MAX / 2).contains(&seq.wrapping_sub(last)))
        {
            stream.last_seq = Some(seq);
        }
    }

    /// Queues frame `seq` (the camera's sequence number) of `camera`, captured at
    /// `capture_ns`, received at `now_ns`.
    ///
    /// A frame stamped [`CLOCK_STEP_NS`] or more before the camera's previous one while its
    /// sequence runs on (the next number, or a few frames lost) is its host clock set back
    /// (an NTP step, a clock that ran ahead corrected): the camera's stream starts over from
    /// it, its queued frames of the old timeline dropped (counted unmatched), and the step is
    /// reported ([`Synchronizer::take_clock_steps`]). When every live camera's clock has gone
    /// back past the last set (hosts stepped back together, as a correction of their one time
    /// source does), the sets start over from the new timeline; before, every frame was refused
    /// as out of order until the new stamps passed the old ones, an outage as long as the step.
    /// A camera set back alone to before the last set is late, as such a frame always is (its
    /// clock is now off the others').
    pub fn push(
        &mut self,
        camera: usize,
        capture_ns: u64,
        seq: u64,
        now_ns: u64,
        item: T,
    ) -> Result<(), PushError> {
        let tolerance = self.config.tolerance_ns;
        let last_set = self.last_set_ns;
        // Heard, even if refused below: a camera whose frames come late is not silent (were it
        // not waited for, its frames would never be in time again).
        self.heard(camera, now_ns);
        let stream = self
            .streams
            .get_mut(camera)
            .ok_or(PushError::UnknownCamera(camera))?;
        if let Some(previous_ns) = stream.last_pushed_ns
            && capture_ns <= previous_ns
        {
            if !clock_set_back(previous_ns, stream.last_seq, capture_ns, seq) {
                self.counters.out_of_order += 1;
                return Err(PushError::OutOfOrder {
                    capture_ns,
                    previous_ns,
                });
            }
            let dropped = stream.queue.len();
            stream.queue.clear();
            stream.last_pushed_ns = None;
            stream.stepped_back =
                last_set.is_some_and(|t| capture_ns.saturating_add(tolerance) < t);
            self.counters.unmatched += dropped as u64;
            self.counters.clock_steps += 1;
            self.steps.push(ClockStep {
                camera,
                back_ns: previous_ns - capture_ns,
                dropped,
            });
            // Every live camera's clock gone back past the last set: the sets start over.
            if self.streams.iter().all(|s| s.stepped_back || !s.alive) {
                self.last_set_ns = None;
                for s in &mut self.streams {
                    s.stepped_back = false;
                }
            }
            return self.push(camera, capture_ns, seq, now_ns, item);
        }
        // A camera marked gone whose frame is not after the last set: a straggler sent before it
        // went, whose set went out without it (made alone, it would be a second step of that
        // instant, and it would bring the camera back to be waited for).
        if let Some(last_ns) = last_set
            && (capture_ns.saturating_add(tolerance) < last_ns
                || (!stream.alive && capture_ns <= last_ns))
        {
            self.counters.late += 1;
            return Err(PushError::Late {
                capture_ns,
                last_ns,
            });
        }
        stream.last_pushed_ns = Some(capture_ns);
        stream.stepped_back = false;
        // A sequence that restarts (a restarted agent) is a gap of unknown length: counted as
        // none, but the frame still follows a gap.
        let missing = stream
            .last_seq
            .map(|last| seq.wrapping_sub(last).wrapping_sub(1));
        let after_gap = missing.is_some_and(|m| m != 0);
        self.counters.seq_gaps += missing.filter(|&m| m < u64::MAX / 2).unwrap_or(0);
        stream.last_seq = Some(seq);
        // A frame arriving from a camera marked gone means it is back.
        stream.alive = true;
        if stream.queue.len() >= self.config.queue_per_camera {
            stream.queue.pop_front();
            self.counters.overflow += 1;
        }
        stream.queue.push_back(Pending {
            capture_ns,
            arrived_ns: now_ns,
            after_gap,
            item,
        });
        Ok(())
    }

    /// The next set, if one is due at `now_ns`. Call until it returns `None`.
    pub fn poll(&mut self, now_ns: u64) -> Option<SyncSet<T>> {
        let nonempty: Vec<usize> = (0..self.streams.len())
            .filter(|&c| !self.streams[c].queue.is_empty())
            .collect();
        if nonempty.is_empty() {
            return None;
        }
        // A full queue ends the wait too: its next frame would push the head out, and with it
        // the wait would start over, so a camera that stalls with its token alive would stop
        // every set (cameras running faster than the domain's rate fill a queue sooner than
        // the span `--max-wait-ms` is checked against).
        let waited_out = nonempty.iter().any(|&c| {
            let stream = &self.streams[c];
            stream.queue.len() >= self.config.queue_per_camera
                || now_ns.saturating_sub(stream.queue[0].arrived_ns) >= self.config.max_wait_ns
        });
        self.mark_silent(now_ns);
        // Judged once per poll: nothing below changes who is live, silent or marked.
        let passed_over: Vec<bool> = (0..self.streams.len())
            .map(|c| self.distrusted(c))
            .collect();
        let live_missing = self
            .streams
            .iter()
            .zip(&passed_over)
            .any(|(s, &passed)| s.alive && !s.silent && s.queue.is_empty() && !passed);
        if live_missing && !waited_out {
            return None;
        }
        let head = |c: usize| &self.streams[c].queue[0];
        let trusted: Vec<usize> = nonempty
            .iter()
            .copied()
            .filter(|&c| !passed_over[c])
            .collect();
        // Only cameras whose clocks are off have frames: the others' are to come.
        if trusted.is_empty() {
            return None;
        }
        let pivot_ns = trusted
            .iter()
            .filter(|&&c| !head(c).after_gap)
            .map(|&c| head(c).capture_ns)
            .max()
            .or_else(|| trusted.iter().map(|&c| head(c).capture_ns).max())?;
        // Each camera's frame nearest the pivot; wait while a later arrival could be nearer.
        let mut chosen: Vec<Option<usize>> = vec![None; self.streams.len()];
        for &c in &trusted {
            let queue = &self.streams[c].queue;
            let (best, dist) = queue
                .iter()
                .enumerate()
                .map(|(i, p)| (i, p.capture_ns.abs_diff(pivot_ns)))
                .min_by_key(|&(_, d)| d)?;
            // The next frame of this camera comes at least `min_interval` after its newest.
            let next_dist =
                (queue[best].capture_ns + self.config.min_interval_ns).saturating_sub(pivot_ns);
            let could_improve =
                best + 1 == queue.len() && queue[best].capture_ns < pivot_ns && next_dist < dist;
            if could_improve && self.streams[c].alive && !waited_out {
                return None;
            }
            if dist <= self.config.tolerance_ns {
                chosen[c] = Some(best);
            }
        }
        let partial = chosen.iter().any(Option::is_none);
        let mut frames = Vec::with_capacity(self.streams.len());
        let (mut lo, mut hi) = (u64::MAX, 0u64);
        for (c, stream) in self.streams.iter_mut().enumerate() {
            match chosen[c] {
                Some(i) => {
                    // Everything older than the chosen frame can never be used.
                    self.counters.unmatched += i as u64;
                    stream.queue.drain(..i);
                    let p = stream.queue.pop_front()?;
                    lo = lo.min(p.capture_ns);
                    hi = hi.max(p.capture_ns);
                    frames.push(Some((p.capture_ns, p.item)));
                }
                None if passed_over[c] => {
                    // A camera whose clock is off: its frames are passed over.
                    self.counters.unmatched += stream.queue.len() as u64;
                    stream.queue.clear();
                    frames.push(None);
                }
                None => {
                    // Frames too old for any later pivot go; newer ones wait for the next set.
                    let floor = pivot_ns.saturating_sub(self.config.tolerance_ns);
                    while stream.queue.front().is_some_and(|p| p.capture_ns < floor) {
                        stream.queue.pop_front();
                        self.counters.unmatched += 1;
                    }
                    frames.push(None);
                }
            }
        }
        self.last_set_ns = Some(pivot_ns);
        self.counters.sets += 1;
        self.counters.partial_sets += u64::from(partial);
        Some(SyncSet {
            frames,
            time_ns: pivot_ns,
            span_ns: hi.saturating_sub(lo),
            partial,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn sync(cameras: usize) -> Synchronizer<&'static str> {
        Synchronizer::new(
            cameras,
            SyncConfig {
                tolerance_ns: 20 * MS,
                max_wait_ns: 200 * MS,
                queue_per_camera: 8,
                min_interval_ns: 0,
                silent_after_ns: 500 * MS,
            },
        )
    }

    impl<T> Synchronizer<T> {
        /// `push` with the camera's next sequence number: a stream without gaps.
        fn push_next(
            &mut self,
            camera: usize,
            capture_ns: u64,
            now_ns: u64,
            item: T,
        ) -> Result<(), PushError> {
            let seq = self
                .streams
                .get(camera)
                .and_then(|s| s.last_seq)
                .map_or(0, |s| s + 1);
            self.push(camera, capture_ns, seq, now_ns, item)
        }
    }

    fn times<T>(set: &SyncSet<T>) -> Vec<Option<u64>> {
        set.frames
            .iter()
            .map(|f| f.as_ref().map(|(t, _)| t / MS))
            .collect()
    }

    #[test]
    fn defaults_follow_the_frame_rate() {
        let c = SyncConfig::for_rate(10.0);
        assert_eq!((c.tolerance_ns, c.max_wait_ns), (75 * MS, 200 * MS));
        assert_eq!(SyncConfig::for_rate(30.0).tolerance_ns, 24_999_999);
    }

    #[test]
    fn complete_sets_pair_the_nearest_frames() {
        let mut s = sync(3);
        // Camera 1 runs 5 ms behind, camera 2 8 ms ahead.
        for k in 0..4u64 {
            let t = 100 * MS * (k + 1);
            s.push_next(0, t, t, "a").unwrap();
            s.push_next(1, t + 5 * MS, t, "b").unwrap();
            s.push_next(2, t - 8 * MS, t, "c").unwrap();
        }
        let mut sets = Vec::new();
        while let Some(set) = s.poll(400 * MS) {
            sets.push(set);
        }
        // The last frames wait: a later arrival could still be nearer their pivot.
        assert_eq!(sets.len(), 3);
        assert_eq!(times(&sets[0]), vec![Some(100), Some(105), Some(92)]);
        assert!(
            sets.iter()
                .all(|set| !set.partial && set.span_ns == 13 * MS)
        );
        assert!(sets.windows(2).all(|w| w[0].time_ns < w[1].time_ns));
        assert_eq!(s.counters().unmatched, 0);
    }

    #[test]
    fn inter_frame_lower_bound_emits_without_waiting_for_the_next_frame() {
        // 10 FPS cameras 5 ms apart: with the bound, the last set need not wait for frame k+1.
        let mut config = *sync(3).config();
        config.min_interval_ns = 50 * MS;
        let mut s = Synchronizer::new(3, config);
        let t = 100 * MS;
        s.push_next(0, t, t, "a").unwrap();
        s.push_next(1, t + 5 * MS, t + 5 * MS, "b").unwrap();
        assert!(
            s.poll(t + 5 * MS).is_none(),
            "camera 2 is alive and has nothing yet"
        );
        s.push_next(2, t - 3 * MS, t + 6 * MS, "c").unwrap();
        let set = s
            .poll(t + 6 * MS)
            .expect("no later frame can be nearer the pivot");
        assert_eq!(times(&set), vec![Some(100), Some(105), Some(97)]);
        // With a 10 ms bound a frame 15 ms before the pivot could still be beaten: wait.
        config.min_interval_ns = 10 * MS;
        let mut s = Synchronizer::new(2, config);
        s.push_next(0, 300 * MS, 300 * MS, "a").unwrap();
        s.push_next(1, 285 * MS, 300 * MS, "b").unwrap();
        assert!(s.poll(301 * MS).is_none());
        s.push_next(1, 296 * MS, 302 * MS, "b2").unwrap();
        let set = s.poll(302 * MS).unwrap();
        assert_eq!(times(&set), vec![Some(300), Some(296)]);
        assert_eq!(s.counters().unmatched, 1);
    }

    #[test]
    fn each_frame_is_used_once_and_unpaired_ones_are_counted() {
        let mut s: Synchronizer<u64> = Synchronizer::new(2, *sync(2).config());
        // Camera 0 at 30 FPS, camera 1 at 10 FPS, arriving in time order and polled as they
        // arrive: two of every three fast frames go unmatched.
        let mut arrivals: Vec<(u64, usize, u64)> = (0..30u64)
            .map(|k| (k * 33 * MS + 1, 0, k))
            .chain((0..10u64).map(|k| (k * 100 * MS + 2, 1, 100 + k)))
            .collect();
        arrivals.sort_unstable();
        let mut used = std::collections::HashSet::new();
        let mut n = 0;
        for (t, camera, item) in arrivals {
            s.push_next(camera, t, t, item).unwrap();
            while let Some(set) = s.poll(t) {
                for (_, item) in set.frames.iter().flatten() {
                    assert!(used.insert(*item), "frame {item} used twice");
                }
                assert!(set.span_ns <= 20 * MS);
                assert!(!set.partial, "{set:?}");
                n += 1;
            }
        }
        assert!(n >= 9, "{n} sets");
        assert!(s.counters().unmatched >= 18, "{:?}", s.counters());
    }

    #[test]
    fn a_frame_one_camera_lost_costs_its_view_not_the_step() {
        // Three cameras in phase at 10 FPS; camera 0 loses its frame 2 (its seq jumps 1 -> 3).
        let mut s = sync(3);
        let mut sets = Vec::new();
        for k in 0..6u64 {
            let t = 100 * MS * (k + 1);
            for camera in 0..3 {
                if (camera, k) != (0, 2) {
                    s.push(camera, t, k, t, "f").unwrap();
                }
            }
            while let Some(set) = s.poll(t) {
                sets.push(set);
            }
        }
        // Every instant is a set (passing over the others' frames at 300 would lose it).
        let at: Vec<u64> = sets.iter().map(|set| set.time_ns / MS).collect();
        assert_eq!(at, vec![100, 200, 300, 400, 500, 600]);
        assert_eq!(times(&sets[2]), vec![None, Some(300), Some(300)]);
        assert!(
            sets.iter()
                .enumerate()
                .all(|(i, set)| set.partial == (i == 2))
        );
        assert_eq!(
            (s.counters().seq_gaps, s.counters().unmatched),
            (1, 0),
            "{:?}",
            s.counters()
        );

        // Two cameras: the same, and a sequence that restarts is a gap of unknown length.
        let mut s = sync(2);
        let mut sets = Vec::new();
        for (k, seq) in [(0u64, 7u64), (1, 8), (2, 0), (3, 1), (4, 2)] {
            let t = 100 * MS * (k + 1);
            if k != 1 {
                s.push(0, t, seq, t, "a").unwrap();
            }
            s.push(1, t, k, t, "b").unwrap();
            while let Some(set) = s.poll(t) {
                sets.push(set);
            }
        }
        let present: Vec<Vec<bool>> = sets.iter().map(SyncSet::present).collect();
        assert_eq!(
            present,
            [
                [true, true],
                [false, true],
                [true, true],
                [true, true],
                [true, true]
            ]
        );
        assert_eq!(s.counters().seq_gaps, 0);
    }

    #[test]
    fn a_silent_camera_is_waited_for_only_max_wait() {
        let mut s = sync(2);
        s.push_next(0, 100 * MS, 100 * MS, "a").unwrap();
        assert!(s.poll(150 * MS).is_none(), "still within the wait");
        let set = s.poll(300 * MS).expect("wait ran out");
        assert!(set.partial);
        assert_eq!(set.present(), vec![true, false]);
        assert_eq!(s.counters().partial_sets, 1);
    }

    #[test]
    fn a_dead_camera_is_not_waited_for_and_rejoins() {
        let mut s = sync(2);
        s.set_alive(1, false, 0);
        s.push_next(0, 100 * MS, 100 * MS, "a").unwrap();
        let set = s.poll(100 * MS).expect("nobody to wait for");
        assert_eq!(set.present(), vec![true, false]);
        // It is back: sets are complete again.
        s.push_next(1, 200 * MS, 200 * MS, "b").unwrap();
        s.push_next(0, 201 * MS, 201 * MS, "a").unwrap();
        s.push_next(0, 301 * MS, 301 * MS, "a").unwrap();
        s.push_next(1, 300 * MS, 300 * MS, "b").unwrap();
        let set = s.poll(301 * MS).unwrap();
        assert_eq!(times(&set), vec![Some(201), Some(200)]);
    }

    /// Runs `s` on a 10 ms clock from `from_ms` to `to_ms`: `arrive(s, now_ms)` pushes what
    /// arrives then, and every set due is polled. Returns (set time, emitted at), in ms.
    fn run_clock(
        s: &mut Synchronizer<&'static str>,
        from_ms: u64,
        to_ms: u64,
        mut arrive: impl FnMut(&mut Synchronizer<&'static str>, u64),
    ) -> Vec<(u64, u64)> {
        let mut out = Vec::new();
        for now in (from_ms..=to_ms).step_by(10) {
            arrive(s, now);
            while let Some(set) = s.poll(now * MS) {
                out.push((set.time_ns / MS, now));
            }
        }
        out
    }

    /// A camera whose token stays up but which sends nothing (unplugged, its source stalled,
    /// every frame refused before the synchronizer) used to cost every later set the whole
    /// max wait, for as long as it stayed so. After `silent_after` it is not waited for; its
    /// next frame makes it waited for again.
    #[test]
    fn a_silent_camera_is_waited_for_until_silent_after_and_again_once_it_sends() {
        let mut s = sync(2);
        // Camera 0 sends every 100 ms; camera 1 at 100 ms, then nothing until 1000 ms.
        let sets = run_clock(&mut s, 100, 1_000, |s, now| {
            if now % 100 == 0 {
                s.push_next(0, now * MS, now * MS, "a").unwrap();
                if now == 100 || now == 1_000 {
                    s.push_next(1, now * MS, now * MS, "b").unwrap();
                }
            }
        });
        // Until 600 ms (500 after it was last heard) each set waits out max_wait (200 ms);
        // then the sets go out as the frames come; at 1000 ms it is back, complete at once.
        assert_eq!(
            sets,
            vec![
                (100, 100),
                (200, 400),
                (300, 500),
                (400, 600),
                (500, 600),
                (600, 600),
                (700, 700),
                (800, 800),
                (900, 900),
                (1_000, 1_000)
            ]
        );
        assert_eq!(s.take_silence_changes(), vec![(1, true), (1, false)]);
        assert_eq!(s.counters().silences, 1);
        // Waited for again: camera 0's next frame waits for it.
        let sets = run_clock(&mut s, 1_010, 1_400, |s, now| {
            if now % 100 == 0 {
                s.push_next(0, now * MS, now * MS, "a").unwrap();
            }
        });
        assert_eq!(sets, vec![(1_100, 1_300), (1_200, 1_400)]);
        assert_eq!(s.silent(), vec![false, false]);
    }

    /// A camera never heard from is silent `silent_after` after the first frame of any camera;
    /// its token arriving gives it `silent_after` again; a gone camera is not silent.
    #[test]
    fn a_camera_never_heard_from_or_whose_token_returns_gets_silent_after_to_send() {
        let mut s = sync(2);
        s.push_next(0, 100 * MS, 100 * MS, "a").unwrap();
        assert!(s.poll(599 * MS).unwrap().partial);
        s.push_next(0, 600 * MS, 600 * MS, "a").unwrap();
        assert!(s.poll(600 * MS).is_some(), "camera 1 never sent: silent");
        assert_eq!(s.take_silence_changes(), vec![(1, true)]);
        // Its token goes (not silent: gone) and comes back at 700 ms.
        s.set_alive(1, false, 650 * MS);
        assert_eq!(s.silent(), vec![false, false]);
        s.set_alive(1, true, 700 * MS);
        s.push_next(0, 700 * MS, 700 * MS, "a").unwrap();
        assert!(s.poll(899 * MS).is_none(), "its token is back: waited for");
        assert!(s.poll(900 * MS).unwrap().partial);
        s.push_next(0, 1_200 * MS, 1_200 * MS, "a").unwrap();
        assert!(
            s.poll(1_200 * MS).is_some(),
            "500 ms after its token: silent"
        );
        assert_eq!(s.take_silence_changes(), vec![(1, true)]);
        assert_eq!(s.counters().silences, 2);
    }

    /// A camera whose frames come, but late, is heard: not waited for, its frames would never
    /// be in time again. And `silent_after` 0 waits for a live camera always, as before.
    #[test]
    fn late_frames_keep_a_camera_heard_and_a_zero_silence_always_waits() {
        let mut s = sync(2);
        // Camera 1's frames arrive 350 ms after capture, after their sets went out.
        let mut late = 0;
        let sets = run_clock(&mut s, 100, 2_000, |s, now| {
            if now % 100 == 0 {
                s.push_next(0, now * MS, now * MS, "a").unwrap();
                if now >= 450 {
                    let pushed = s.push_next(1, (now - 350) * MS, now * MS, "b");
                    late += u64::from(matches!(pushed, Err(PushError::Late { .. })));
                }
            }
        });
        assert!(late >= 10, "{late}");
        assert!(sets.iter().all(|&(t, at)| at == t + 200), "{sets:?}");
        assert_eq!(s.counters().silences, 0);
        let mut s = Synchronizer::new(
            2,
            SyncConfig {
                silent_after_ns: 0,
                ..*sync(2).config()
            },
        );
        let sets = run_clock(&mut s, 100, 2_000, |s, now| {
            if now % 100 == 0 {
                s.push_next(0, now * MS, now * MS, "a").unwrap();
            }
        });
        assert_eq!(sets.len(), 18);
        assert!(sets.iter().all(|&(t, at)| at == t + 200), "{sets:?}");
        assert_eq!(s.silent(), vec![false, false]);
    }

    /// A camera host that stops withdraws its token, and its last frame may reach the
    /// synchronizer after that: its set has gone out without it. It is refused as late, not
    /// made a second step of that instant alone, and the camera is not waited for again (every
    /// later set waited out `max_wait` for it). One newer than the last set is taken.
    #[test]
    fn a_gone_cameras_straggler_is_late_and_does_not_bring_it_back() {
        let mut s = sync(2);
        s.push_next(0, 100 * MS, 100 * MS, "a").unwrap();
        s.push_next(1, 100 * MS, 100 * MS, "b").unwrap();
        assert!(!s.poll(100 * MS).unwrap().partial);
        // Camera 1 goes; camera 0's frame of 200 ms goes out alone.
        s.set_alive(1, false, 0);
        s.push_next(0, 200 * MS, 200 * MS, "a").unwrap();
        assert_eq!(times(&s.poll(200 * MS).unwrap()), vec![Some(200), None]);
        // Camera 1's frame of 200 ms, sent before it went, arrives now.
        assert!(matches!(
            s.push_next(1, 200 * MS, 205 * MS, "b"),
            Err(PushError::Late { .. })
        ));
        assert_eq!(s.counters().late, 1);
        assert!(s.poll(205 * MS).is_none(), "no set of the straggler alone");
        // Camera 0 goes on; its sets go out at once, not after max_wait.
        s.push_next(0, 300 * MS, 300 * MS, "a").unwrap();
        assert_eq!(times(&s.poll(300 * MS).unwrap()), vec![Some(300), None]);
    }

    #[test]
    fn a_frame_far_from_the_pivot_is_absent_not_forced_in() {
        let mut s = sync(2);
        s.push_next(0, 100 * MS, 100 * MS, "a").unwrap();
        s.push_next(1, 160 * MS, 160 * MS, "b").unwrap();
        s.push_next(0, 200 * MS, 200 * MS, "a").unwrap();
        let first = s.poll(200 * MS).unwrap();
        // Pivot 160: camera 0's nearest (200, 40 ms away) is beyond tolerance.
        assert_eq!(times(&first), vec![None, Some(160)]);
        assert!(first.partial);
        // Camera 0's 100 ms frame is now too old for any set.
        assert_eq!(s.counters().unmatched, 1);
    }

    #[test]
    fn late_and_out_of_order_frames_are_refused_and_counted() {
        let mut s = sync(2);
        s.push_next(0, 500 * MS, 500 * MS, "a").unwrap();
        s.push_next(1, 500 * MS, 500 * MS, "b").unwrap();
        s.push_next(0, 600 * MS, 600 * MS, "a").unwrap();
        s.push_next(1, 600 * MS, 600 * MS, "b").unwrap();
        assert!(s.poll(600 * MS).is_some());
        assert!(matches!(
            s.push_next(1, 590 * MS, 610 * MS, "b"),
            Err(PushError::OutOfOrder { .. })
        ));
        let mut t = sync(2);
        t.push_next(0, 500 * MS, 500 * MS, "a").unwrap();
        t.set_alive(1, false, 0);
        assert!(t.poll(500 * MS).is_some());
        assert!(matches!(
            t.push_next(1, 100 * MS, 600 * MS, "b"),
            Err(PushError::Late { .. })
        ));
        assert_eq!((t.counters().late, s.counters().out_of_order), (1, 1));
        assert!(matches!(
            t.push_next(7, 1, 1, "x"),
            Err(PushError::UnknownCamera(7))
        ));
    }

    /// A camera whose host clock is set back (its stamps far behind its last, its sequence
    /// running on) starts its stream over from the new stamps; when every camera's clock has
    /// gone back past the last set, the sets start over, where every frame used to be refused
    /// as out of order until the stamps caught up. One camera set back alone is late, and the
    /// other's sets go on. A frame a little out of order is still refused as before.
    #[test]
    fn a_camera_clock_set_back_starts_its_stream_over_and_all_set_back_start_the_sets_over() {
        let mut s = sync(2);
        let mut sets = Vec::new();
        // Camera 0's clock alone set back a minute at its frame 10.
        for k in 0..20u64 {
            let t = 100_000 * MS + k * 100 * MS;
            let back = if k >= 10 { 60_000 * MS } else { 0 };
            let _ = s.push_next(0, t - back, t, "a");
            s.push_next(1, t, t, "b").unwrap();
            while let Some(set) = s.poll(t + 250 * MS) {
                sets.push(set);
            }
        }
        let steps = s.take_clock_steps();
        assert_eq!(
            steps,
            [ClockStep {
                camera: 0,
                back_ns: 60_000 * MS - 100 * MS,
                dropped: steps[0].dropped,
            }]
        );
        assert_eq!(s.counters().clock_steps, 1);
        assert_eq!(s.counters().out_of_order, 0);
        assert_eq!(s.counters().late, 10);
        // Camera 1's sets go on, without camera 0.
        let later: Vec<&SyncSet<&str>> = sets
            .iter()
            .filter(|set| set.time_ns >= 101_000 * MS)
            .collect();
        assert!(later.len() >= 8, "{} sets", later.len());
        assert!(
            later
                .iter()
                .all(|set| set.frames[0].is_none() && set.frames[1].is_some())
        );

        // Both clocks set back an hour, camera 1 two frames after camera 0: once both are, the
        // sets start over from the new timeline.
        let mut s = sync(2);
        let mut sets = Vec::new();
        for k in 0..40u64 {
            let t = 3_600_000 * MS + k * 100 * MS;
            let back = |lag: u64| {
                if k >= 20 + lag {
                    3_600_000 * MS - 2_000 * MS
                } else {
                    0
                }
            };
            let _ = s.push_next(0, t - back(0), t, "a");
            let _ = s.push_next(1, t - back(2), t, "b");
            while let Some(set) = s.poll(t + 250 * MS) {
                sets.push(set);
            }
        }
        assert_eq!(s.counters().clock_steps, 2);
        assert_eq!(s.counters().out_of_order, 0);
        let after: Vec<&SyncSet<&str>> = sets
            .iter()
            .filter(|set| set.time_ns < 3_600_000 * MS)
            .collect();
        assert!(after.len() >= 15, "{} sets after the step", after.len());
        assert!(
            after[2..]
                .iter()
                .all(|set| set.frames.iter().all(Option::is_some))
        );

        // A frame 590 ms after one at 600 ms is out of order, not a clock step.
        let mut s = sync(1);
        s.push_next(0, 600 * MS, 600 * MS, "a").unwrap();
        assert!(matches!(
            s.push_next(0, 590 * MS, 610 * MS, "a"),
            Err(PushError::OutOfOrder { .. })
        ));
        assert!(s.take_clock_steps().is_empty());
    }

    /// One camera of three stamping ahead of the others (300 ms or 2 s: within the server's
    /// clock-skew limit) set every set's time, and the other two cameras' frames were passed
    /// over or refused as late: every set held that camera alone. Once the clock watch judges
    /// it off, it is passed over instead and the other two make the sets; with every camera
    /// judged off, the marks are not heeded.
    #[test]
    fn a_camera_whose_clock_is_judged_off_does_not_set_the_sets_time() {
        for ahead_ms in [300, 2_000] {
            let run = |suspect: &[usize]| {
                let mut s: Synchronizer<u8> = Synchronizer::new(3, SyncConfig::for_rate(10.0));
                for &c in suspect {
                    s.set_clock_suspect(c, true);
                }
                let mut sets = Vec::new();
                for k in 0..100u64 {
                    let t = 100_000 * MS + k * 100 * MS;
                    for c in 0..3 {
                        let stamp = if c == 0 { t + ahead_ms * MS } else { t };
                        let _ = s.push(c, stamp, k, t + 5 * MS, 0);
                    }
                    while let Some(set) = s.poll(t + 10 * MS) {
                        sets.push(set.present());
                    }
                }
                (sets, s.counters())
            };
            let (before, _) = run(&[]);
            assert!(
                before.iter().all(|p| p == &[true, false, false]),
                "{before:?}"
            );
            let (judged, counters) = run(&[0]);
            assert!(judged.len() >= 98, "{}", judged.len());
            assert!(
                judged.iter().all(|p| p == &[false, true, true]),
                "{judged:?}"
            );
            assert_eq!(counters.late, 0);
            let (all_judged, _) = run(&[0, 1, 2]);
            assert_eq!(all_judged, before);
        }
    }

    /// A camera whose frames reach us sooner after their stamps than the others' is judged off
    /// and left out of the sets (its stamps would set their time), unless its host clock,
    /// queried, agrees with theirs: then the others are on slower links, its stamps are as
    /// true as theirs, and leaving it out would lose a good view. Only the readings'
    /// differences count (a server whose own clock is off judges the same); a reading of a long
    /// round trip, or none, shows nothing; a restart lets it back in.
    #[test]
    fn a_camera_judged_ahead_is_left_out_unless_its_host_clock_agrees_with_the_others() {
        let sec = 1_000 * MS;
        // Camera 0's frames arrive 5 ms after their stamps, 1's and 2's 120 ms after.
        let judged = || {
            let mut watch = ClockWatch::new(3, 75 * MS);
            for k in 0..2 * CaptureDelay::SETTLED {
                let t = 100 * sec + k * 100 * MS;
                for (c, late_ms) in [(0, 5), (1, 120), (2, 120)] {
                    watch.observe(c, t + late_ms * MS, t, k);
                }
            }
            assert!(watch.suspect(0) && !watch.suspect(1) && !watch.suspect(2));
            watch
        };
        // Host clocks reading `offsets_ms` off this server's, round trip `rtt_ms`.
        let read = |watch: &mut ClockWatch, offsets_ms: [i64; 3], rtt_ms: [u64; 3]| {
            for c in 0..3 {
                let sent = 110 * sec;
                let host =
                    (sent + rtt_ms[c] * MS / 2).saturating_add_signed(offsets_ms[c] * 1_000_000);
                watch.probed(c, ClockReading::new(sent, sent + rtt_ms[c] * MS, host));
            }
        };
        let mut unqueried = judged();
        assert_eq!(unqueried.left_out_changes(), [(0, true)]);
        assert_eq!(unqueried.left_out_changes(), []);
        assert!(unqueried.left_out(0));
        // Every clock agrees: the others' links are slower. A reading after the judgement
        // lets it back in.
        read(&mut unqueried, [0, 0, 0], [2, 2, 2]);
        assert_eq!(unqueried.left_out_changes(), [(0, false)]);
        assert!(!unqueried.left_out(0));
        let warning = unqueried.warning(0, -115.0);
        assert!(
            warning.contains("agrees with the other cameras' hosts'")
                && warning.contains("its view stays in the sets"),
            "{warning}"
        );
        // This server's clock 400 ms off every host's: the same.
        let mut own_off = judged();
        read(&mut own_off, [-400, -400, -400], [2, 2, 2]);
        assert_eq!(own_off.left_out_changes(), []);
        // The others' clocks 120 ms behind camera 0's (and this server's): the sets follow
        // theirs, so camera 0's stamps are ahead of the sets'.
        let mut others_behind = judged();
        read(&mut others_behind, [0, -120, -120], [2, 2, 2]);
        assert_eq!(others_behind.left_out_changes(), [(0, true)]);
        let warning = others_behind.warning(0, -115.0);
        assert!(
            warning.contains("but not of the other cameras' hosts'"),
            "{warning}"
        );
        // Camera 0's own reading of a 200 ms round trip could be 100 ms off: not taken.
        let mut slow_reading = judged();
        read(&mut slow_reading, [0, 0, 0], [200, 2, 2]);
        assert_eq!(slow_reading.left_out_changes(), [(0, true)]);
        // Its clock set back 3 s: no longer judged, nor left out.
        let next = 100 * sec + 2 * CaptureDelay::SETTLED * 100 * MS;
        let set_back =
            slow_reading.observe(0, next + 5 * MS, next - 3 * sec, 2 * CaptureDelay::SETTLED);
        assert_eq!(set_back, []);
        assert!(!slow_reading.suspect(0));
        assert_eq!(slow_reading.left_out_changes(), [(0, false)]);
        // A camera judged behind is never left out.
        let mut behind = ClockWatch::new(3, 75 * MS);
        for k in 0..2 * CaptureDelay::SETTLED {
            let t = 100 * sec + k * 100 * MS;
            for (c, late_ms) in [(0, 200), (1, 5), (2, 5)] {
                behind.observe(c, t + late_ms * MS, t, k);
            }
        }
        assert!(behind.suspect(0));
        assert_eq!(behind.left_out_changes(), []);
    }

    /// Hosts whose clocks, 3 s ahead of this server's and agreeing, are set back together (a
    /// correction of their one time source): each camera's judgement starts over at its first
    /// frame of the new clock, and none is judged off. Before, that frame was folded into the
    /// old average, which it moved 150 ms, and each camera in turn was judged 150 ms behind the
    /// others, a false warning, until the synchronizer saw the step.
    #[test]
    fn clocks_set_back_together_start_their_judgement_over_and_none_is_judged_off() {
        let sec = 1_000 * MS;
        let mut watch = ClockWatch::new(3, 75 * MS);
        let settled = 2 * CaptureDelay::SETTLED;
        for k in 0..3 * settled {
            let received = 100 * sec + k * 100 * MS;
            let ahead = if k < settled { 3 * sec } else { 0 };
            for c in 0..3 {
                let changes = watch.observe(c, received, received - 10 * MS + ahead, k);
                assert_eq!(changes, [], "camera {c}, frame {k}");
                if k == settled {
                    // Measured afresh from the new clock's first frame.
                    assert_eq!(watch.delay_ms(c), Some(10.0));
                }
            }
        }
        assert!((0..3).all(|c| !watch.suspect(c)));
        // A frame a second out of order, its sequence running on, is a step (the
        // synchronizer's rule too); one a little less out of order, or of a sequence started
        // over, or after none, is not.
        assert!(clock_set_back(10 * sec, Some(7), 9 * sec, 8));
        assert!(!clock_set_back(10 * sec, Some(7), 9 * sec + 1, 8));
        assert!(!clock_set_back(10 * sec, Some(7), 5 * sec, 0));
        assert!(!clock_set_back(10 * sec, None, 5 * sec, 8));
    }

    /// A camera whose host clock, queried, reads more than the tolerance ahead of the others'
    /// hosts' is left out at once, before any capture delay is judged (twenty frames, two
    /// seconds at 10 Hz, in which its stamps set every set's time); one reading behind, or
    /// within the tolerance, or of a long round trip, is not; readings that come to agree let
    /// it back in.
    #[test]
    fn a_host_clock_read_ahead_of_the_others_is_left_out_before_any_delay_is_judged() {
        let sec = 1_000 * MS;
        let read = |watch: &mut ClockWatch, at: u64, offsets_ms: [i64; 3], rtt_ms: [u64; 3]| {
            for c in 0..3 {
                let host =
                    (at + rtt_ms[c] * MS / 2).saturating_add_signed(offsets_ms[c] * 1_000_000);
                watch.probed(c, ClockReading::new(at, at + rtt_ms[c] * MS, host));
            }
        };
        let mut watch = ClockWatch::new(3, 75 * MS);
        read(&mut watch, 10 * sec, [300, 0, 0], [2, 2, 2]);
        assert!((0..3).all(|c| !watch.suspect(c)));
        assert!(
            watch
                .clock_ahead_ms(0)
                .is_some_and(|ms| (ms - 300.0).abs() < 1.0)
        );
        assert_eq!(watch.left_out_changes(), [(0, true)]);
        // Corrected (slewed): the shortest round trip's reading now agrees.
        read(&mut watch, 15 * sec, [0, 0, 0], [1, 1, 1]);
        assert_eq!(watch.left_out_changes(), [(0, false)]);
        for (offsets, rtt) in [
            ([-300, 0, 0], [2, 2, 2]),
            ([60, 0, 0], [2, 2, 2]),
            ([300, 0, 0], [200, 2, 2]),
        ] {
            let mut watch = ClockWatch::new(3, 75 * MS);
            read(&mut watch, 10 * sec, offsets, rtt);
            assert_eq!(watch.left_out_changes(), [], "{offsets:?} {rtt:?}");
        }
        // Two cameras: this server's clock decides which is off. One 300 ms behind the other
        // and this server is behind, and not left out; one 300 ms ahead of both is.
        for (offsets_ms, left_out) in [([-300, 0], vec![]), ([300, 0], vec![(0, true)])] {
            let mut two = ClockWatch::new(2, 75 * MS);
            for (c, offset_ms) in offsets_ms.into_iter().enumerate() {
                let host = (10 * sec + MS).saturating_add_signed(offset_ms * 1_000_000);
                two.probed(c, ClockReading::new(10 * sec, 10 * sec + 2 * MS, host));
            }
            assert_eq!(two.left_out_changes(), left_out, "{offsets_ms:?}");
        }
    }

    /// A camera whose host clock, 300 ms ahead, is stepped right (by less than a second: not
    /// a clock set back) is taken back once its capture delay has settled, though no reading
    /// of its new clock has come: the readings of its old clock are forgotten as its delay
    /// moves away from theirs. Kept, they held it out until they aged out (8 queries, 40 s).
    /// And one read right, then stepped ahead, is left out once judged ahead: its old reading
    /// does not show it agreeing.
    #[test]
    fn readings_of_a_clock_since_stepped_are_forgotten_and_the_camera_is_taken_back() {
        let sec = 1_000 * MS;
        let mut watch = ClockWatch::new(3, 75 * MS);
        let frame = |watch: &mut ClockWatch, k: u64, top_ahead_ms: u64| {
            let received = 100 * sec + k * 100 * MS;
            for c in 0..3 {
                let ahead = if c == 0 { top_ahead_ms * MS } else { 0 };
                watch.observe(c, received, received - 10 * MS + ahead, k);
            }
        };
        let settled = 2 * CaptureDelay::SETTLED;
        for k in 0..settled {
            frame(&mut watch, k, 300);
        }
        for (c, offset_ms) in [(0, 300), (1, 0), (2, 0)] {
            let at = 100 * sec + settled * 100 * MS;
            let host = (at + MS).saturating_add_signed(offset_ms * 1_000_000);
            watch.probed(c, ClockReading::new(at, at + 2 * MS, host));
        }
        assert!(watch.suspect(0));
        assert_eq!(watch.left_out_changes(), [(0, true)]);
        // Stepped right: the stamps go back 200 ms from one frame to the next.
        let (mut forgotten, mut back) = (None, None);
        for k in settled..3 * settled {
            frame(&mut watch, k, 0);
            if watch.reading(0).is_none() {
                forgotten.get_or_insert(k - settled);
            }
            if watch.left_out_changes() == [(0, false)] {
                back = Some(k - settled);
            }
        }
        // Forgotten within a few frames of the step (its delay 37.5 ms from theirs by the
        // third); taken back once its delay is judged back with the others'.
        assert!(forgotten.is_some_and(|k| k < 5), "{forgotten:?}");
        assert!(watch.reading(1).is_some(), "the others' readings are kept");
        assert!(back.is_some_and(|k| k < 2 * settled), "{back:?}");
        assert!(!watch.suspect(0) && !watch.left_out(0));
        // The other way: read right, then stepped 300 ms ahead. Its old reading, kept, showed
        // its clock agreeing with the others' and kept it in the sets once it was judged ahead.
        let mut watch = ClockWatch::new(3, 75 * MS);
        for k in 0..settled {
            frame(&mut watch, k, 0);
        }
        for c in 0..3 {
            let at = 100 * sec + settled * 100 * MS;
            watch.probed(c, ClockReading::new(at, at + 2 * MS, at + MS));
        }
        let mut judged = None;
        for k in settled..2 * settled {
            frame(&mut watch, k, 300);
            if watch.suspect(0) {
                judged.get_or_insert(k - settled);
            }
        }
        assert!(judged.is_some(), "judged ahead");
        assert_eq!(watch.left_out_changes(), [(0, true)]);
    }

    /// A paced camera whose clock is set back goes on being paced from its new stamps.
    #[test]
    fn a_paced_camera_set_back_goes_on_being_paced() {
        let stamps = (0..600u64).map(|k| {
            let t = 7_200_000 * MS + k * 1_000 * MS / 30;
            if k >= 300 { t - 3_600_000 * MS } else { t }
        });
        let kept = kept(stamps);
        assert!((198..=202).contains(&kept.len()), "{}", kept.len());
        let after: Vec<u64> = kept.into_iter().filter(|&t| t < 7_200_000).collect();
        assert!(
            gaps(&after[1..]).iter().all(|&g| (99..=101).contains(&g)),
            "{after:?}"
        );
    }

    /// While a live camera sends nothing, a wait longer than the queue holds is cut short by
    /// the full queue: without that, every other camera's head was pushed out before its wait
    /// ran out, the wait started over, and no set ever went out. Nothing is dropped either.
    #[test]
    fn a_wait_longer_than_the_queue_holds_is_cut_short_by_the_full_queue() {
        let at_10hz = |max_wait_ms: u64| {
            let mut s = Synchronizer::new(
                2,
                SyncConfig {
                    max_wait_ns: max_wait_ms * MS,
                    // The silence would end the wait sooner still: this is the queue's rule.
                    silent_after_ns: 0,
                    ..SyncConfig::for_rate(10.0)
                },
            );
            let mut sets = 0;
            for k in 1..=100u64 {
                s.push_next(0, k * 100 * MS, k * 100 * MS, "a").unwrap();
                while s.poll(k * 100 * MS).is_some() {
                    sets += 1;
                }
            }
            (
                sets,
                s.counters().overflow,
                s.config().queue_span_ns(10.0) / MS,
            )
        };
        // 10 frames, a second, per camera at 10 Hz: the set of frame k goes out with frame k+9.
        assert_eq!(at_10hz(900), (91, 0, 1000));
        assert_eq!(at_10hz(1100), (91, 0, 1000));
        assert_eq!(at_10hz(60_000), (91, 0, 1000));
        assert_eq!(at_10hz(500).0, 95);
    }

    #[test]
    fn frame_rates_follow_the_stamps_through_drops_and_restarts() {
        let mut r = FrameRate::default();
        assert_eq!(r.hz(), None);
        // 30 Hz with every third frame lost: still 30 Hz.
        for k in 0..40u64 {
            if k % 3 != 2 {
                r.observe(1_000 * MS + k * 33_333_333, k);
            }
        }
        let hz = r.hz().unwrap();
        assert!((hz - 30.0).abs() < 0.01, "{hz}");
        assert!(r.off_by(10.0).unwrap() > 1.9);
        // A restart (the sequence starts over) measures afresh: not settled yet.
        r.observe(5_000 * MS, 0);
        assert_eq!(r.hz(), None);
        for k in 1..=25u64 {
            r.observe(5_000 * MS + k * 100 * MS, k);
        }
        assert!(r.off_by(10.0).unwrap() < 1e-9);
    }

    /// Half the 75 ms tolerance of 10 FPS, as [`ClockWatch`] uses.
    const PLAUSIBLE: f64 = 37.5;

    #[test]
    fn a_camera_whose_clock_is_off_stands_out_from_the_others_delays() {
        let mut delays = [CaptureDelay::default(); 3];
        for k in 0..30u64 {
            let now = 10_000 * MS + k * 100 * MS;
            // Front and side arrive 8-12 ms after capture; top's clock runs 300 ms behind.
            delays[0].observe(now, now - 8 * MS - (k % 5) * MS);
            delays[1].observe(now, now - 10 * MS);
            delays[2].observe(now, now - 310 * MS);
            if k == 5 {
                assert_eq!(
                    clock_outliers(&delays, PLAUSIBLE),
                    vec![None, None, None],
                    "not settled"
                );
            }
        }
        let off = clock_outliers(&delays, PLAUSIBLE);
        assert!(
            off[0].unwrap().abs() < 5.0 && off[1].unwrap().abs() < 5.0,
            "{off:?}"
        );
        assert!((off[2].unwrap() - 300.0).abs() < 5.0, "{off:?}");
        // A camera ahead of the server's clock has a negative delay, as far off.
        let mut ahead = CaptureDelay::default();
        for k in 0..30u64 {
            ahead.observe(10_000 * MS + k * MS, 10_200 * MS + k * MS);
        }
        assert!((ahead.ms().unwrap() + 200.0).abs() < 1e-6);
        // Two cameras: the one whose delay this server's clock finds normal (side, 10 ms) is
        // the reference and top is off from it...
        let pair = clock_outliers(&[delays[1], delays[2]], PLAUSIBLE);
        assert_eq!(pair[0], Some(0.0));
        assert!((pair[1].unwrap() - 300.0).abs() < 1e-6, "{pair:?}");
        // ...also when they are two of three, the third not heard from...
        let partial = [delays[1], delays[2], CaptureDelay::default()];
        let off = clock_outliers(&partial, PLAUSIBLE);
        assert_eq!((off[0], off[2]), (Some(0.0), None));
        assert!((off[1].unwrap() - 300.0).abs() < 1e-6, "{off:?}");
        // ...but with the server's clock off too (both delays far from normal), each is the
        // difference off the other, and two of three are not judged.
        let mut late = [CaptureDelay::default(); 2];
        for k in 0..30u64 {
            let now = 10_000 * MS + k * 100 * MS;
            late[0].observe(now, now - 510 * MS);
            late[1].observe(now, now - 810 * MS);
        }
        let pair = clock_outliers(&late, PLAUSIBLE);
        assert!((pair[0].unwrap() + 300.0).abs() < 1e-6 && (pair[1].unwrap() - 300.0).abs() < 1e-6);
        let partial = [late[0], late[1], CaptureDelay::default()];
        assert_eq!(clock_outliers(&partial, PLAUSIBLE), vec![None, None, None]);
        // Two of three agreeing are not judged before the third is heard from.
        let partial = [delays[0], delays[1], CaptureDelay::default()];
        assert_eq!(clock_outliers(&partial, PLAUSIBLE), vec![None, None, None]);
        // Alone, or beside cameras not yet heard from, a camera has nothing to be off from.
        assert_eq!(clock_outliers(&delays[2..], PLAUSIBLE), vec![None]);
        assert_eq!(
            clock_outliers(&[delays[2], CaptureDelay::default()], PLAUSIBLE),
            vec![None, None]
        );
    }

    #[test]
    fn a_queried_clock_tells_a_clock_that_is_off_from_a_slow_link() {
        // A query out at 1000 ms and back at 1004 (server clock); the host read 700 ms + 2 ms
        // at the midpoint: 300 ms behind, round trip 4 ms.
        let behind = ClockReading::new(1_000 * MS, 1_004 * MS, 702 * MS);
        assert_eq!((behind.offset_ms, behind.round_trip_ms), (-300.0, 4.0));
        // The probe keeps the reading of the shortest round trip of the last few: one delayed
        // 50 ms on the way back reads 25 ms off and is passed over.
        let mut probe = ClockProbe::default();
        probe.add(ClockReading::new(0, 60 * MS, 5 * MS), None);
        probe.add(ClockReading::new(100 * MS, 102 * MS, 101 * MS), None);
        assert_eq!(probe.best().map(|r| r.offset_ms), Some(0.0));
        for k in 0..ClockProbe::KEPT as u64 {
            probe.add(
                ClockReading::new(k * MS, k * MS + 10 * MS, k * MS + 8 * MS),
                None,
            );
        }
        assert_eq!(
            probe.best().map(|r| r.offset_ms),
            Some(3.0),
            "the 2 ms one aged out"
        );
        // The warning for a camera 300 ms off the others: unqueried, it says both causes; a
        // reading 300 ms behind says it is the clock, one within a few ms says it is the link.
        let mut watch = ClockWatch::new(2, 75 * MS);
        let unqueried = watch.warning(0, 300.0);
        assert!(
            unqueried.contains("or its frames take that much longer to arrive"),
            "{unqueried}"
        );
        watch.probed(0, behind);
        let clock = watch.warning(0, 300.0);
        assert!(
            clock.contains("reads 300 ms behind this server's (round trip 4.0 ms)"),
            "{clock}"
        );
        assert!(clock.contains("chrony, PTP"), "{clock}");
        watch.probed(
            1,
            ClockReading::new(1_000 * MS, 1_002 * MS, 1_001 * MS + 400_000),
        );
        let link = watch.warning(1, 300.0);
        assert!(link.contains("is within 1 ms of this server's"), "{link}");
        assert!(
            link.contains("slow to arrive") && !link.contains("chrony"),
            "{link}"
        );
    }

    #[test]
    fn a_live_cameras_host_that_stops_answering_the_clock_query_is_said_once_and_forgotten() {
        let every = Duration::from_secs(5);
        let sec = 1_000 * MS;
        let mut watch = ClockWatch::new(2, 75 * MS);
        let read = |watch: &mut ClockWatch, camera, at_ns: u64| {
            watch.probed(camera, ClockReading::new(at_ns, at_ns + 2 * MS, at_ns + MS));
        };
        // Queries every 5 s: both hosts answer the first; then camera 1's stops answering.
        read(&mut watch, 0, sec);
        read(&mut watch, 1, sec);
        assert_eq!(watch.query_done(sec, every, &[true, true]), []);
        let mut said = Vec::new();
        for k in 1..=10u64 {
            let sent = sec + k * 5 * sec;
            read(&mut watch, 0, sent);
            said.push(watch.query_done(sent, every, &[true, true]));
        }
        // Said once, at the third unanswered query; counted on.
        assert_eq!(
            said[2],
            [ProbeChange::Unanswered {
                camera: 1,
                queries: 3
            }]
        );
        assert!(
            said.iter().enumerate().all(|(i, c)| i == 2 || c.is_empty()),
            "{said:?}"
        );
        assert_eq!((watch.unanswered(0), watch.unanswered(1)), (0, 10));
        // Its one reading, 50 s old, is past the last 8 queries (40 s): forgotten.
        assert!(watch.reading(1).is_none());
        assert!(watch.reading(0).is_some());
        // It answers again: said, and the count starts over.
        let sent = sec + 55 * sec;
        read(&mut watch, 1, sent);
        assert_eq!(
            watch.query_done(sent, every, &[true, true]),
            [ProbeChange::Answered { camera: 1 }]
        );
        assert_eq!(watch.unanswered(1), 0);
        assert!(watch.reading(1).is_some());
        // A camera that is down is not expected to answer.
        for k in 0..5u64 {
            watch.query_done(sent + k * 5 * sec, every, &[true, false]);
        }
        assert_eq!(watch.unanswered(1), 0);
        assert_eq!(
            watch.unanswered(0),
            6,
            "camera 0 read no more since the 55 s query"
        );
    }

    #[test]
    fn every_host_clock_off_this_ones_says_this_clock_is_off() {
        let at = |offset_ms: i64| {
            let mid = 1_000 * MS as i64;
            ClockReading::new(999 * MS, 1_001 * MS, (mid + offset_ms * MS as i64) as u64)
        };
        let mut watch = ClockWatch::new(2, 75 * MS);
        // One host read 300 ms behind: the other not read yet, nothing said.
        assert_eq!(watch.probed(0, at(-300)), None);
        // Both: this host's clock is the one off, said once.
        assert_eq!(watch.probed(1, at(-310)), Some(-305.0));
        assert!(watch.own_clock_off());
        assert_eq!(watch.probed(1, at(-310)), None);
        let text = watch.own_clock_warning(-305.0);
        assert!(text.contains("about 305 ms behind this host's"), "{text}");
        // Hosts on either side of this clock: not this clock (the hosts disagree).
        let mut split = ClockWatch::new(2, 75 * MS);
        split.probed(0, at(-300));
        assert_eq!(split.probed(1, at(300)), None);
        assert!(!split.own_clock_off());
        // One host close to this clock: not off either.
        let mut near = ClockWatch::new(2, 75 * MS);
        near.probed(0, at(-300));
        assert_eq!(near.probed(1, at(-20)), None);
    }

    /// The capture times (ms) a pacer keeps of frames at `times_ns` (seq = index).
    fn kept(times_ns: impl IntoIterator<Item = u64>) -> Vec<u64> {
        let mut pacer = Pacer::default();
        times_ns
            .into_iter()
            .enumerate()
            .filter(|&(seq, t)| pacer.admit(t, seq as u64, 10.0))
            .map(|(_, t)| t / MS)
            .collect()
    }

    fn gaps(kept: &[u64]) -> Vec<u64> {
        kept.windows(2).map(|w| w[1] - w[0]).collect()
    }

    #[test]
    fn a_faster_camera_is_thinned_to_the_domain_rate() {
        // 30 FPS from 1 s on (stamps 33.3 ms apart): one frame per 100 ms slot, every third,
        // from the first frame on (its second shows it plainly fast): slots 10 to 109.
        let at_30 = kept((0..300u64).map(|k| 1_000 * MS + k * 1_000 * MS / 30));
        assert!(
            gaps(&at_30).iter().all(|&g| (99..=100).contains(&g)),
            "{:?}",
            gaps(&at_30)
        );
        assert_eq!(at_30.len(), 100);
        // 15 FPS: alternately one and two camera periods, a domain period on average.
        let at_15 = kept((0..150u64).map(|k| 1_000 * MS + k * 1_000 * MS / 15));
        let settled = gaps(&at_15[6..]);
        assert!(settled.iter().all(|&g| g == 67 || g == 133), "{settled:?}");
        let mean = settled.iter().sum::<u64>() as f64 / settled.len() as f64;
        assert!((mean - 100.0).abs() < 1.0, "{mean}");
        // 60 FPS: every sixth, from the first frame on.
        let at_60 = kept((0..600u64).map(|k| 1_000 * MS + k * 1_000 * MS / 60));
        assert!(gaps(&at_60).iter().all(|&g| (99..=101).contains(&g)));
    }

    #[test]
    fn a_plainly_faster_camera_is_thinned_before_its_rate_is_measured_and_a_near_one_is_not() {
        // 30 FPS with ±3 ms of jitter, from its first frame: no two kept frames closer than
        // half a period, the first ones included.
        for seed in 0..20 {
            let at_30 = kept(jittered(30.0, 0.0, 1_000.0, 60, seed));
            assert!(gaps(&at_30).iter().all(|&g| g >= 50), "{at_30:?}");
            assert!((19..=21).contains(&at_30.len()), "{at_30:?}");
        }
        // A 12 FPS camera whose second stamp is 40 ms early: its first interval reads 23 FPS
        // and its second frame is left out, but the mean of two intervals reads 12 FPS, so
        // thinning stops at once and every later frame is kept.
        let mut pacer = Pacer::default();
        let admitted: Vec<bool> = (0..40u64)
            .map(|k| 1_000 * MS + k * 1_000 * MS / 12 - if k == 1 { 40 * MS } else { 0 })
            .enumerate()
            .map(|(seq, t)| pacer.admit(t, seq as u64, 10.0))
            .collect();
        assert!(!pacer.thinning());
        assert_eq!(admitted.iter().filter(|&&a| !a).count(), 1, "{admitted:?}");
        assert!(!admitted[1]);
        assert!((pacer.rate().hz().unwrap() - 12.0).abs() < 0.1);
        // At the domain's rate, jittering: never thinned, not even at the start.
        for seed in 0..20 {
            assert_eq!(kept(jittered(10.0, 0.0, 1_000.0, 30, seed)).len(), 30);
        }
    }

    #[test]
    fn a_camera_at_the_domain_rate_is_never_thinned_however_it_jitters() {
        // 10 FPS stamped right at the slot boundaries, jittering 20 ms either way: every frame
        // is kept (two of them fall into one slot now and then).
        let jitter = |k: u64| [0, 20, 0, 19, 0, 1][k as usize % 6] * MS;
        let times: Vec<u64> = (0..200u64)
            .map(|k| 1_000 * MS + k * 100 * MS + jitter(k) - 10 * MS)
            .collect();
        assert_eq!(kept(times.iter().copied()).len(), 200);
        // And 12 FPS (20 % fast, under the start ratio).
        assert_eq!(kept((0..120u64).map(|k| k * 1_000 * MS / 12)).len(), 120);
    }

    /// Capture stamps (ns) of a camera at `fps` (its clock `drift_ppm` fast) starting at
    /// `start_ms`, each jittered by up to ±3 ms (a fixed pseudo-random sequence).
    fn jittered(fps: f64, drift_ppm: f64, start_ms: f64, frames: usize, seed: u64) -> Vec<u64> {
        let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        let camera_ms = 1e3 / fps / (1.0 + drift_ppm * 1e-6);
        (0..frames)
            .map(|k| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                let jitter_ms = ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 6.0;
                ((start_ms + k as f64 * camera_ms + jitter_ms) * 1e6) as u64
            })
            .collect()
    }

    fn mean_sd(values: &[u64]) -> (f64, f64) {
        let n = values.len() as f64;
        let mean = values.iter().sum::<u64>() as f64 / n;
        let var = values
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        (mean, var.sqrt())
    }

    #[test]
    fn the_tracked_capture_clock_sheds_the_jitter_and_keeps_the_cadence_through_losses() {
        // 30 FPS with ±3 ms of jitter, every 7th frame lost: after the first 30 frames the
        // tracked time is about 0.5 ms (rms) and under 2 ms from the true capture time (the
        // stamps: 1.7 ms rms, up to 3 ms).
        let stamps = jittered(30.0, 0.0, 1_000.0, 900, 3);
        let truth = |k: usize| 1_000e6 + k as f64 * 1e9 / 30.0;
        let mut cadence = Cadence::default();
        let mut errors = Vec::new();
        for (k, &stamp) in stamps.iter().enumerate().filter(|(k, _)| k % 7 != 6) {
            let error = cadence.track(stamp, k as u64) - truth(k);
            if k >= 30 {
                errors.push(error);
            }
        }
        let worst = errors.iter().fold(0.0f64, |w, e| w.max(e.abs()));
        let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
        assert!(rms < 0.6e6 && worst < 2e6, "rms {rms} ns, worst {worst} ns");
        // A camera that restarts (its stamps jump back, its seq starts over) is tracked from
        // its new stamps at once.
        assert_eq!(cadence.track(500 * MS, 0), (500 * MS) as f64);
        assert_eq!(cadence.track(540 * MS, 1), (540 * MS) as f64);
        // A jump of more than half a period (a stall) starts over too.
        assert_eq!(cadence.track(700 * MS, 2), (700 * MS) as f64);
    }

    #[test]
    fn paced_frames_average_a_period_and_stay_with_the_other_cameras_at_any_rate_and_phase() {
        for fps in [12.5, 15.0, 20.0, 25.0, 30.0, 60.0] {
            let camera_ms = 1e3 / fps;
            // A whole multiple of the rate keeps its frames a period apart (but for the
            // jitter: two stamps' ±3 ms differ by 2.4 ms sd); others alternate two spacings.
            let whole = fps % 10.0 == 0.0;
            // 0.5 and 3 ms: frames at about the boundaries, where the jitter takes them across.
            let phases = [
                (0.0, 20.0),
                (0.0, 50.0),
                (12.0, 12.0),
                (5.0, 83.0),
                (0.5, 3.0),
            ];
            // Clocks 40 ppm fast and slow: over the two minutes, the frames slide 5 ms along
            // the slots.
            let cases = phases.iter().flat_map(|&p| [(p, 0.0), (p, 40.0)]);
            for ((phase_a, phase_b), drift) in cases {
                let frames = (fps * 120.0) as usize;
                let a = kept(jittered(fps, drift, 1_000.0 + phase_a, frames, 1));
                let b = kept(jittered(fps, -drift, 1_000.0 + phase_b, frames, 2));
                let case = format!("{fps} FPS, phases {phase_a}/{phase_b}, drift {drift}");
                for kept in [&a, &b] {
                    let g = gaps(&kept[10..]);
                    let (mean, sd) = mean_sd(&g);
                    assert!((mean - 100.0).abs() < 1.0, "{case}: mean {mean}");
                    assert!(g.iter().all(|&g| g >= 50), "{case}: {g:?}");
                    assert!(!whole || sd < 4.0, "{case}: sd {sd}, {:?}", &g[..20]);
                }
                // Each step's frames of the two cameras: about a camera period apart at most
                // (plus the jitter and the boundaries' give either way), since they share
                // the slots.
                for &t in &a[10..a.len() - 10] {
                    let nearest = b.iter().map(|&u| u.abs_diff(t)).min().unwrap();
                    let bound = camera_ms + 7.0 + 2.0 * Pacer::GIVE_NS / 1e6;
                    assert!((nearest as f64) < bound, "{case}: {nearest} ms at {t}");
                }
            }
        }
    }

    #[test]
    fn thinning_stops_when_the_camera_slows_and_kept_frames_stay_half_a_period_apart() {
        let mut pacer = Pacer::default();
        let mut t = 1_000 * MS;
        let mut seq = 0;
        let mut frame = |pacer: &mut Pacer, step_ms: u64| {
            t += step_ms * MS;
            seq += 1;
            pacer.admit(t, seq, 10.0).then_some(t / MS)
        };
        let fast: Vec<u64> = (0..60).filter_map(|_| frame(&mut pacer, 25)).collect();
        assert!(pacer.thinning());
        assert!(gaps(&fast[5..]).iter().all(|&g| g == 100), "{fast:?}");
        // Frames lost so that a slot's first frame comes late and the next slot's early: the
        // late one (90 ms into its slot) is kept, the next slot's is not, 35 ms on.
        let (a, b) = (frame(&mut pacer, 190), frame(&mut pacer, 35));
        assert_eq!((a.is_some(), b), (true, None), "{a:?}");
        // Back to 10 FPS: measured under 1.1 times the rate within a few frames, then kept.
        let slow: Vec<Option<u64>> = (0..30).map(|_| frame(&mut pacer, 100)).collect();
        assert!(!pacer.thinning());
        assert!(slow[20..].iter().all(Option::is_some));
    }

    #[test]
    fn thinned_frames_are_not_gaps_and_paced_cameras_make_sets_at_the_domain_rate() {
        // Two 30 FPS cameras, the second 20 ms out of phase: paced, they make one complete set
        // per 100 ms, their frames less than a camera period apart, no sequence gap counted.
        let mut s: Synchronizer<u64> = Synchronizer::new(2, SyncConfig::for_rate(10.0));
        let mut pacers = [Pacer::default(); 2];
        let mut sets = Vec::new();
        for k in 0..90u64 {
            for (c, phase) in [(0, 0), (1, 20 * MS)] {
                let t = 1_000 * MS + phase + k * 1_000 * MS / 30;
                if pacers[c].admit(t, k, 10.0) {
                    s.push(c, t, k, t, k).unwrap();
                } else {
                    s.skip(c, k, t);
                }
                while let Some(set) = s.poll(t) {
                    sets.push(set);
                }
            }
        }
        let settled = &sets[5..];
        assert!(
            settled
                .iter()
                .all(|set| !set.partial && set.span_ns < 34 * MS)
        );
        let steps: Vec<u64> = settled
            .windows(2)
            .map(|w| (w[1].time_ns - w[0].time_ns) / MS)
            .collect();
        assert!(steps.iter().all(|&g| (99..=100).contains(&g)), "{steps:?}");
        assert_eq!(s.counters().seq_gaps, 0);
        assert_eq!(s.counters().unmatched, 0);
    }

    #[test]
    fn queues_are_bounded() {
        let mut s = sync(2);
        for k in 1..=20u64 {
            s.push_next(0, k * MS, k * MS, "a").unwrap();
        }
        assert_eq!(s.pending()[0], 8);
        assert_eq!(s.counters().overflow, 12);
    }
}
