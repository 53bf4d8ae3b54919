//! A live camera that goes away and comes back: closed and opened again once it has given no
//! frame for a while.
//!
//! A USB camera unplugged and plugged back, a hub that power-cycles, a driver or firmware reset:
//! the handle the agent holds then fails every capture (V4L2 answers ENODEV, librealsense errors
//! or times out) and stays failed, though the device is there again. [`Reopening`] wraps a device
//! source with the means to open it. After `after` without a frame it drops the handle, which
//! closes the device, and opens it anew at the next tick, then every 0.5 s doubling to 5 s while
//! it is absent. Until then every tick is skipped as `device_lost`, so the agent's counters and
//! log say what is happening; the fusion server stops waiting for the camera once it has been
//! silent for its `--silent-after-ms` and waits for it again at its first frame.
//!
//! A reopened device must give the stream the agent started with: the same size, depth or not,
//! depth units and intrinsics. The agent announced those and sends them with every frame, and the
//! networks were trained on that camera. Another device found at the same place (a webcam put
//! in another's port, a renumbered `/dev/videoN`) is closed again, counted `device_changed`, and
//! looked for again, until the right one returns or the agent is restarted to accept the new one.

use std::time::{Duration, Instant};

use mvsa_domain::dataset::RgbdFrame;

use super::{Captured, Source, SourceError, SourceInfo};

/// Opens the device again; called with the device closed.
pub type Opener = Box<dyn FnMut() -> Result<Box<dyn Source>, SourceError> + Send>;

/// The wait after the first failed reopen; each failure doubles it up to [`MAX_RETRY`].
pub const FIRST_RETRY: Duration = Duration::from_millis(500);
pub const MAX_RETRY: Duration = Duration::from_secs(5);

type Clock = Box<dyn Fn() -> Instant + Send>;

/// A device source reopened after `after` without a frame. See the module docs.
pub struct Reopening {
    info: SourceInfo,
    device: Option<Box<dyn Source>>,
    open: Opener,
    after: Duration,
    clock: Clock,
    /// The last frame, or the last (re)open.
    last_frame: Instant,
    /// While closed: when the device was closed, when to try next, and the wait after that.
    closed_at: Instant,
    retry_at: Instant,
    backoff: Duration,
    reopens: u64,
}

impl std::fmt::Debug for Reopening {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Reopening")
            .field("camera", &self.info.camera)
            .field("open", &self.device.is_some())
            .field("after", &self.after)
            .field("reopens", &self.reopens)
            .finish_non_exhaustive()
    }
}

impl Reopening {
    /// Wraps the opened `device`; `open` opens it again.
    pub fn new(device: Box<dyn Source>, open: Opener, after: Duration) -> Self {
        Self::with_clock(device, open, after, Box::new(Instant::now))
    }

    fn with_clock(device: Box<dyn Source>, open: Opener, after: Duration, clock: Clock) -> Self {
        let now = clock();
        Self {
            info: device.info().clone(),
            device: Some(device),
            open,
            after,
            clock,
            last_frame: now,
            closed_at: now,
            retry_at: now,
            backoff: FIRST_RETRY,
            reopens: 0,
        }
    }

    /// Schedules the next try `backoff` from now and doubles the wait after it.
    fn wait_to_retry(&mut self, now: Instant) {
        self.retry_at = now + self.backoff;
        self.backoff = (self.backoff * 2).min(MAX_RETRY);
    }

    /// With the device closed: opens it if it is time. `Err` is the tick's skip.
    fn reopen(&mut self) -> Result<(), Captured> {
        let now = (self.clock)();
        let camera = self.info.camera.clone();
        if now < self.retry_at {
            return Err(Captured::Skipped {
                cause: "device_lost",
                detail: format!(
                    "camera {camera} closed {:.1} s ago, next try to open it in {:.1} s",
                    now.duration_since(self.closed_at).as_secs_f64(),
                    self.retry_at.duration_since(now).as_secs_f64()
                ),
            });
        }
        let device = match (self.open)() {
            Ok(device) => device,
            Err(e) => {
                self.wait_to_retry(now);
                return Err(Captured::Skipped {
                    cause: "device_lost",
                    detail: format!("camera {camera} cannot be opened again: {e}"),
                });
            }
        };
        if let Some(change) = stream_change(&self.info, device.info()) {
            drop(device);
            self.wait_to_retry(now);
            tracing::error!(
                %camera,
                "the device opened in this camera's place gives another stream ({change}): \
                 closed again; put the camera back, or restart the agent to use this one"
            );
            return Err(Captured::Skipped {
                cause: "device_changed",
                detail: format!("camera {camera}: the device found gives another stream, {change}"),
            });
        }
        self.device = Some(device);
        self.reopens += 1;
        self.backoff = FIRST_RETRY;
        // Opening can take seconds (a RealSense waits for its first frame set): the wait for
        // the next frame starts once it is open.
        self.last_frame = (self.clock)();
        tracing::info!(
            %camera,
            down_s = format!("{:.1}", now.duration_since(self.closed_at).as_secs_f64()),
            reopens = self.reopens,
            "camera opened again"
        );
        Ok(())
    }
}

/// How `now` differs from the stream the agent started with, if it does.
fn stream_change(was: &SourceInfo, now: &SourceInfo) -> Option<String> {
    if (now.width, now.height) != (was.width, was.height) {
        Some(format!(
            "{}x{} where it was {}x{}",
            now.width, now.height, was.width, was.height
        ))
    } else if now.has_depth != was.has_depth {
        Some(format!(
            "depth {} where it was {}",
            if now.has_depth { "present" } else { "absent" },
            if was.has_depth { "present" } else { "absent" }
        ))
    } else if now.depth_units_per_m != was.depth_units_per_m {
        Some(format!(
            "{} depth units per metre where it was {}",
            now.depth_units_per_m, was.depth_units_per_m
        ))
    } else if now.intrinsics != was.intrinsics {
        Some(format!(
            "intrinsics {:?} where they were {:?}",
            now.intrinsics, was.intrinsics
        ))
    } else {
        None
    }
}

impl Source for Reopening {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn capture(&mut self, capture_ns: u64, frame: &mut RgbdFrame) -> Result<Captured, SourceError> {
        if self.device.is_none()
            && let Err(skip) = self.reopen()
        {
            return Ok(skip);
        }
        let Some(device) = self.device.as_mut() else {
            // reopen() either opened it or returned the skip.
            return Ok(Captured::Skipped {
                cause: "device_lost",
                detail: format!("camera {} is closed", self.info.camera),
            });
        };
        let got = device.capture(capture_ns, frame)?;
        let now = (self.clock)();
        match &got {
            Captured::Frame { .. } => self.last_frame = now,
            Captured::Skipped { cause, detail }
                if now.duration_since(self.last_frame) >= self.after =>
            {
                tracing::warn!(
                    camera = %self.info.camera,
                    cause,
                    after_s = self.after.as_secs_f64(),
                    "no frame for {:.1} s (last: {detail}): closing the camera to open it again",
                    now.duration_since(self.last_frame).as_secs_f64()
                );
                // Dropping the handle closes the device.
                self.device = None;
                self.closed_at = now;
                self.retry_at = now;
                self.backoff = FIRST_RETRY;
            }
            _ => {}
        }
        Ok(got)
    }

    fn reopens(&self) -> u64 {
        self.reopens
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicU32, Ordering};
    use std::sync::{Arc, Mutex};

    use mvsa_proto::CameraId;

    use super::*;

    /// What a scripted device does at each capture, in order; then it gives frames.
    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Step {
        Frame,
        Error,
    }

    struct Device {
        info: SourceInfo,
        script: std::vec::IntoIter<Step>,
        /// Dropped devices, as a real one is closed by its drop.
        closed: Arc<AtomicU32>,
    }

    impl Drop for Device {
        fn drop(&mut self) {
            self.closed.fetch_add(1, Ordering::Relaxed);
        }
    }

    impl Source for Device {
        fn info(&self) -> &SourceInfo {
            &self.info
        }
        fn capture(&mut self, capture_ns: u64, _: &mut RgbdFrame) -> Result<Captured, SourceError> {
            Ok(match self.script.next().unwrap_or(Step::Frame) {
                Step::Frame => Captured::Frame { capture_ns },
                Step::Error => Captured::Skipped {
                    cause: "device_error",
                    detail: "No such device (os error 19)".into(),
                },
            })
        }
    }

    fn info(width: u32) -> SourceInfo {
        SourceInfo {
            camera: CameraId::new("front").unwrap(),
            width,
            height: 480,
            has_depth: false,
            depth_units_per_m: 1000.0,
            intrinsics: None,
            recorded_fps: None,
            recording: false,
        }
    }

    /// The host: a clock the test moves, the devices the opener hands out in turn (`Err` for a
    /// device not there), how many times it was called, and how many devices were closed.
    struct Host {
        now: Arc<Mutex<Instant>>,
        opens: Arc<AtomicU32>,
        closed: Arc<AtomicU32>,
        source: Reopening,
    }

    impl Host {
        fn new(first: Vec<Step>, reopened: Vec<Option<(u32, Vec<Step>)>>) -> Self {
            let now = Arc::new(Mutex::new(Instant::now()));
            let (opens, closed) = (Arc::new(AtomicU32::new(0)), Arc::new(AtomicU32::new(0)));
            let device = |width, script: Vec<Step>| -> Box<dyn Source> {
                Box::new(Device {
                    info: info(width),
                    script: script.into_iter(),
                    closed: closed.clone(),
                })
            };
            let first = device(640, first);
            let mut queue: std::collections::VecDeque<_> = reopened
                .into_iter()
                .map(|d| d.map(|(w, s)| device(w, s)))
                .collect();
            let calls = opens.clone();
            let open: Opener = Box::new(move || {
                calls.fetch_add(1, Ordering::Relaxed);
                queue
                    .pop_front()
                    .flatten()
                    .ok_or_else(|| SourceError::Setup("cannot open video device: ENOENT".into()))
            });
            let clock = now.clone();
            let source = Reopening::with_clock(
                first,
                open,
                Duration::from_secs(2),
                Box::new(move || *clock.lock().unwrap()),
            );
            Self {
                now,
                opens,
                closed,
                source,
            }
        }

        /// One tick `step` after the last one: its outcome's cause ("frame" for a frame).
        fn tick(&mut self, step: Duration) -> &'static str {
            *self.now.lock().unwrap() += step;
            match self.source.capture(1, &mut RgbdFrame::default()).unwrap() {
                Captured::Frame { .. } => "frame",
                Captured::Skipped { cause, .. } => cause,
                Captured::End => "end",
            }
        }

        fn ticks(&mut self, n: usize, step: Duration) -> Vec<&'static str> {
            (0..n).map(|_| self.tick(step)).collect()
        }
    }

    const TICK: Duration = Duration::from_millis(100);

    #[test]
    fn a_device_failing_for_less_than_after_is_kept() {
        let mut host = Host::new(
            [vec![Step::Frame], vec![Step::Error; 19], vec![Step::Frame]].concat(),
            vec![],
        );
        let got = host.ticks(22, TICK);
        assert_eq!(got[0], "frame");
        assert!(got[1..20].iter().all(|&c| c == "device_error"), "{got:?}");
        assert_eq!(&got[20..], ["frame", "frame"]);
        assert_eq!(host.opens.load(Ordering::Relaxed), 0);
        assert_eq!(host.closed.load(Ordering::Relaxed), 0);
        assert_eq!(host.source.reopens(), 0);
    }

    #[test]
    fn a_device_without_frames_for_after_is_closed_and_opened_again_with_backoff() {
        // Unplugged at the second tick; absent for the first two tries; back at the third.
        let mut host = Host::new(
            [vec![Step::Frame], vec![Step::Error; 100]].concat(),
            vec![None, None, Some((640, vec![Step::Frame]))],
        );
        assert_eq!(host.tick(TICK), "frame");
        // 2 s after the last frame the handle is closed (dropped), at the 20th failing tick.
        let failing = host.ticks(20, TICK);
        assert!(failing.iter().all(|&c| c == "device_error"), "{failing:?}");
        assert_eq!(host.closed.load(Ordering::Relaxed), 1);
        assert_eq!(host.opens.load(Ordering::Relaxed), 0);
        // The next tick tries at once and fails; then after 0.5 s, then after 1 s.
        assert_eq!(host.tick(TICK), "device_lost");
        assert_eq!(host.opens.load(Ordering::Relaxed), 1);
        assert_eq!(host.ticks(4, TICK), ["device_lost"; 4]);
        assert_eq!(host.opens.load(Ordering::Relaxed), 1, "0.4 s: too soon");
        assert_eq!(host.tick(TICK), "device_lost");
        assert_eq!(
            host.opens.load(Ordering::Relaxed),
            2,
            "0.5 s after the first try"
        );
        assert_eq!(host.ticks(9, TICK), ["device_lost"; 9]);
        assert_eq!(host.opens.load(Ordering::Relaxed), 2, "0.9 s: too soon");
        assert_eq!(host.tick(TICK), "frame", "1 s after the second try");
        assert_eq!(host.opens.load(Ordering::Relaxed), 3);
        assert_eq!(host.source.reopens(), 1);
        assert_eq!(host.ticks(5, TICK), ["frame"; 5]);
        assert_eq!(host.closed.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn the_retry_wait_doubles_to_five_seconds_and_starts_over_after_a_reopen() {
        let mut host = Host::new(
            vec![Step::Error; 10_000],
            [
                vec![None; 6],
                vec![Some((640, vec![Step::Error; 10_000]))],
                vec![None, None],
            ]
            .concat(),
        );
        // Ticks of 10 ms: note the time of each try.
        let step = Duration::from_millis(10);
        let start = *host.now.lock().unwrap();
        let mut tries = Vec::new();
        for _ in 0..4000 {
            let before = host.opens.load(Ordering::Relaxed);
            host.tick(step);
            if host.opens.load(Ordering::Relaxed) > before {
                let at = host.now.lock().unwrap().duration_since(start);
                tries.push((at.as_millis() + 5) / 10 * 10);
            }
        }
        // Closed at 2 s; tries at +0, 0.5, 1, 2, 4, 5 s (capped); the 7th opens a device that
        // fails for 2 s more; closed again, the tries start over at +0 and 0.5 s.
        let gaps: Vec<u128> = tries.windows(2).map(|w| w[1] - w[0]).collect();
        assert_eq!(tries[0], 2010, "{tries:?}");
        assert_eq!(&gaps[..6], [500, 1000, 2000, 4000, 5000, 5000], "{tries:?}");
        assert_eq!(gaps[6], 2010, "{tries:?}");
        assert_eq!(gaps[7], 500, "{tries:?}");
        assert_eq!(host.source.reopens(), 1);
    }

    #[test]
    fn a_device_giving_another_stream_is_refused_and_the_camera_looked_for_again() {
        let mut host = Host::new(
            vec![Step::Error; 30],
            vec![
                Some((1280, vec![Step::Frame])),
                Some((640, vec![Step::Frame])),
            ],
        );
        let got = host.ticks(21, TICK);
        assert_eq!(got[20], "device_changed", "{got:?}");
        assert_eq!(
            host.closed.load(Ordering::Relaxed),
            2,
            "the first and the 1280-wide one"
        );
        assert_eq!(host.source.reopens(), 0);
        assert_eq!(host.ticks(4, TICK), ["device_lost"; 4]);
        assert_eq!(host.tick(TICK), "frame");
        assert_eq!(host.source.reopens(), 1);
        assert_eq!(host.source.info().width, 640);
    }

    #[test]
    fn stream_changes_name_what_differs() {
        let was = info(640);
        assert_eq!(stream_change(&was, &info(640)), None);
        assert_eq!(
            stream_change(&was, &info(320)).as_deref(),
            Some("320x480 where it was 640x480")
        );
        let depth = SourceInfo {
            has_depth: true,
            ..info(640)
        };
        assert_eq!(
            stream_change(&was, &depth).as_deref(),
            Some("depth present where it was absent")
        );
        let units = SourceInfo {
            depth_units_per_m: 4000.0,
            ..info(640)
        };
        assert!(
            stream_change(&was, &units)
                .unwrap()
                .contains("4000 depth units")
        );
        let intrinsics = SourceInfo {
            intrinsics: Some(mvsa_proto::Intrinsics {
                fx: 600.0,
                fy: 600.0,
                cx: 320.0,
                cy: 240.0,
            }),
            ..info(640)
        };
        assert!(
            stream_change(&was, &intrinsics)
                .unwrap()
                .starts_with("intrinsics")
        );
    }
}
