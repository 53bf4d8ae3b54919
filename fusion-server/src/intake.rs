//! From a Zenoh sample to a network input: per-camera bounded queues (freshest wins), wire
//! decode, validation against what the camera sent before and what the model needs, image
//! decode and preprocessing. Everything refused is a [`Reject`] with a cause for the counters.

use std::collections::VecDeque;

use mvsa_domain::RgbdFrame;
use mvsa_model::manifest::{Channel, Preprocessing};
use mvsa_proto::{DecodeLimits, Frame, decode_frame};

/// Why a frame was refused. [`Reject::cause`] is the metrics label.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Reject {
    #[error("malformed frame on {key}: {reason}")]
    Malformed { key: String, reason: String },
    #[error("frame on {key} is not under the camera prefix or not a frame key")]
    BadKey { key: String },
    #[error("frame from unknown camera {camera:?} (known: {known})")]
    UnknownCamera { camera: String, known: String },
    #[error("camera {camera:?} feeds no view of this model")]
    UnusedCamera { camera: String },
    #[error("frame on {key} says it is from camera {inner:?}")]
    CameraMismatch { key: String, inner: String },
    #[error("camera {camera:?} changed resolution from {was} to {now} without restarting")]
    Resolution {
        camera: String,
        was: String,
        now: String,
    },
    #[error("camera {camera:?} sends no depth but the model uses depth")]
    NoDepth { camera: String },
    #[error("camera {camera:?}: {what} does not decode as its declared encoding: {reason}")]
    Image {
        camera: String,
        what: &'static str,
        reason: String,
    },
    #[error(
        "camera {camera:?}: capture time {capture_ns} is {skew_ms} ms from the server clock (limit {limit_ms} ms)"
    )]
    ClockSkew {
        camera: String,
        capture_ns: u64,
        skew_ms: i64,
        limit_ms: u64,
    },
    #[error("camera {camera:?}: frame captured at {capture_ns} arrived after its set went out")]
    Late { camera: String, capture_ns: u64 },
    #[error("camera {camera:?}: capture time {capture_ns} not after the previous frame's")]
    OutOfOrder { camera: String, capture_ns: u64 },
}

impl Reject {
    pub fn cause(&self) -> &'static str {
        match self {
            Reject::Malformed { .. } => "malformed",
            Reject::BadKey { .. } => "bad_key",
            Reject::UnknownCamera { .. } => "unknown_camera",
            Reject::UnusedCamera { .. } => "unused_camera",
            Reject::CameraMismatch { .. } => "camera_mismatch",
            Reject::Resolution { .. } => "resolution",
            Reject::NoDepth { .. } => "no_depth",
            Reject::Image { .. } => "image_decode",
            Reject::ClockSkew { .. } => "clock_skew",
            Reject::Late { .. } => "late",
            Reject::OutOfOrder { .. } => "out_of_order",
        }
    }

    /// Every cause, for metrics that list zeros too.
    pub const CAUSES: &'static [&'static str] = &[
        "malformed",
        "bad_key",
        "unknown_camera",
        "unused_camera",
        "camera_mismatch",
        "resolution",
        "no_depth",
        "image_decode",
        "clock_skew",
        "late",
        "out_of_order",
    ];
}

/// A raw sample waiting for the decoder.
#[derive(Debug)]
pub struct Raw {
    pub bytes: Vec<u8>,
    pub received_ns: u64,
}

/// Bounded per-camera queues between the Zenoh callback and the decoder: when the decoder
/// falls behind, the oldest frame of that camera goes (counted) and the freshest wins.
#[derive(Debug)]
pub struct Intake {
    queues: Vec<VecDeque<Raw>>,
    capacity: usize,
    dropped: Vec<u64>,
    next: usize,
}

impl Intake {
    pub fn new(cameras: usize, capacity: usize) -> Self {
        Self {
            queues: (0..cameras).map(|_| VecDeque::new()).collect(),
            capacity: capacity.max(1),
            dropped: vec![0; cameras],
            next: 0,
        }
    }

    /// Queues a sample; returns true when an older one was dropped for it.
    pub fn push(&mut self, camera: usize, raw: Raw) -> bool {
        let Some(q) = self.queues.get_mut(camera) else {
            return false;
        };
        let dropped = q.len() >= self.capacity;
        if dropped {
            q.pop_front();
            self.dropped[camera] += 1;
        }
        q.push_back(raw);
        dropped
    }

    /// The next sample, oldest first within a camera, cameras in turn.
    pub fn pop(&mut self) -> Option<(usize, Raw)> {
        let n = self.queues.len();
        for k in 0..n {
            let c = (self.next + k) % n;
            if let Some(raw) = self.queues[c].pop_front() {
                self.next = (c + 1) % n;
                return Some((c, raw));
            }
        }
        None
    }

    pub fn dropped(&self) -> &[u64] {
        &self.dropped
    }

    pub fn pending(&self) -> usize {
        self.queues.iter().map(VecDeque::len).sum()
    }
}

/// What the decoder checks a camera's frames against.
#[derive(Debug, Clone)]
pub struct Validator {
    pub camera: String,
    pub limits: DecodeLimits,
    pub needs_depth: bool,
    pub max_clock_skew_ns: u64,
    /// The resolution the camera started with; reset when its liveliness goes.
    pub resolution: Option<(u32, u32)>,
}

impl Validator {
    pub fn new(camera: &str, preprocessing: &Preprocessing, max_clock_skew_ns: u64) -> Self {
        Self {
            camera: camera.to_owned(),
            limits: DecodeLimits::default(),
            needs_depth: preprocessing.channels.contains(&Channel::Depth),
            max_clock_skew_ns,
            resolution: None,
        }
    }

    /// Wire decode and every check that needs no pixels.
    pub fn check(&mut self, key: &str, bytes: &[u8], now_ns: u64) -> Result<Frame, Reject> {
        let frame = decode_frame(bytes, &self.limits).map_err(|e| Reject::Malformed {
            key: key.to_owned(),
            reason: e.to_string(),
        })?;
        if frame.camera.as_str() != self.camera {
            return Err(Reject::CameraMismatch {
                key: key.to_owned(),
                inner: frame.camera.as_str().to_owned(),
            });
        }
        let skew = now_ns as i128 - frame.capture_ns as i128;
        if skew.unsigned_abs() > u128::from(self.max_clock_skew_ns) {
            return Err(Reject::ClockSkew {
                camera: self.camera.clone(),
                capture_ns: frame.capture_ns,
                skew_ms: (skew / 1_000_000) as i64,
                limit_ms: self.max_clock_skew_ns / 1_000_000,
            });
        }
        if self.needs_depth && frame.depth.is_none() {
            return Err(Reject::NoDepth {
                camera: self.camera.clone(),
            });
        }
        let size = (frame.width, frame.height);
        match self.resolution {
            None => self.resolution = Some(size),
            Some(was) if was != size => {
                return Err(Reject::Resolution {
                    camera: self.camera.clone(),
                    was: format!("{}x{}", was.0, was.1),
                    now: format!("{}x{}", size.0, size.1),
                });
            }
            Some(_) => {}
        }
        Ok(frame)
    }
}

/// Decodes a frame's images (each as its declared encoding, at its declared size):
/// [`mvsa_domain::pixels::decode_frame`], refusals as [`Reject::Image`].
pub fn decode_pixels(frame: &Frame) -> Result<RgbdFrame, Reject> {
    mvsa_domain::pixels::decode_frame(frame).map_err(|e| Reject::Image {
        camera: frame.camera.as_str().to_owned(),
        what: e.what,
        reason: e.reason,
    })
}

/// Whether a camera's pictures have stopped changing: a camera or driver that hands out its
/// last buffer again (a frozen stream) sends valid frames, newly stamped, that show one
/// instant over and over. A real sensor's noise makes two frames of even a still scene differ,
/// so pictures identical bit for bit are that fault.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FreezeWatch {
    last: Option<u32>,
    repeats: u32,
}

impl FreezeWatch {
    /// Takes a frame's RGB pixels; returns how many frames in a row before it showed the same.
    pub fn observe(&mut self, rgb: &[u8]) -> u32 {
        let digest = crc32fast::hash(rgb);
        self.repeats = if self.last == Some(digest) {
            self.repeats.saturating_add(1)
        } else {
            0
        };
        self.last = Some(digest);
        self.repeats
    }

    /// [`FreezeWatch::observe`], judged: `Some(repeats)` when the picture has been the same for
    /// `after` frames or more (`after` 0: never).
    pub fn frozen(&mut self, rgb: &[u8], after: u32) -> Option<u32> {
        if after == 0 {
            return None;
        }
        Some(self.observe(rgb)).filter(|&repeats| repeats >= after)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mvsa_proto::{CameraId, Depth, DepthEncoding, RgbEncoding, encode_frame};

    fn frame(w: u32, h: u32) -> Frame {
        Frame {
            camera: CameraId::new("front").unwrap(),
            seq: 1,
            capture_ns: 1_000_000_000,
            width: w,
            height: h,
            rgb_encoding: RgbEncoding::RawRgb8,
            rgb: vec![7; (w * h * 3) as usize],
            depth: Some(Depth {
                encoding: DepthEncoding::RawU16,
                units_per_m: 1000.0,
                data: vec![1; (w * h * 2) as usize],
            }),
            intrinsics: None,
        }
    }

    fn validator() -> Validator {
        Validator {
            camera: "front".into(),
            limits: DecodeLimits::default(),
            needs_depth: true,
            max_clock_skew_ns: 5_000_000_000,
            resolution: None,
        }
    }

    #[test]
    fn a_picture_repeated_bit_for_bit_is_counted_until_one_differs() {
        let mut w = FreezeWatch::default();
        let (a, b) = (vec![7u8; 300], vec![8u8; 300]);
        assert_eq!(w.observe(&a), 0);
        assert_eq!([w.observe(&a), w.observe(&a), w.observe(&a)], [1, 2, 3]);
        assert_eq!(w.observe(&b), 0);
        // Alternating pictures (a camera slower than its agent, every frame sent twice) are
        // never more than one repeat.
        let runs: Vec<u32> = (0..10)
            .map(|k| w.observe(if k / 2 % 2 == 0 { &a } else { &b }))
            .collect();
        assert!(runs.iter().all(|&r| r <= 1), "{runs:?}");
    }

    #[test]
    fn intake_keeps_the_freshest_and_counts_drops() {
        let mut intake = Intake::new(2, 2);
        for t in 0..5 {
            intake.push(
                0,
                Raw {
                    bytes: vec![t],
                    received_ns: u64::from(t),
                },
            );
        }
        intake.push(
            1,
            Raw {
                bytes: vec![9],
                received_ns: 9,
            },
        );
        assert_eq!(intake.dropped(), &[3, 0]);
        let order: Vec<(usize, u8)> =
            std::iter::from_fn(|| intake.pop().map(|(c, r)| (c, r.bytes[0]))).collect();
        assert_eq!(order, vec![(0, 3), (1, 9), (0, 4)]);
    }

    #[test]
    fn validator_refuses_each_cause() {
        let now = 1_000_000_000;
        let mut v = validator();
        let ok = encode_frame(&frame(4, 2)).unwrap();
        assert!(v.check("cams/front/rgbd", &ok, now).is_ok());

        let err = v
            .check("cams/front/rgbd", &ok[..ok.len() - 1], now)
            .unwrap_err();
        assert_eq!(err.cause(), "malformed");

        let bigger = encode_frame(&frame(8, 2)).unwrap();
        let err = v.check("cams/front/rgbd", &bigger, now).unwrap_err();
        assert_eq!(err.cause(), "resolution");
        assert!(err.to_string().contains("4x2 to 8x2"), "{err}");

        let mut other = frame(4, 2);
        other.camera = CameraId::new("side").unwrap();
        let err = v
            .check("cams/front/rgbd", &encode_frame(&other).unwrap(), now)
            .unwrap_err();
        assert_eq!(err.cause(), "camera_mismatch");

        let mut no_depth = frame(4, 2);
        no_depth.depth = None;
        let err = v
            .check("cams/front/rgbd", &encode_frame(&no_depth).unwrap(), now)
            .unwrap_err();
        assert_eq!(err.cause(), "no_depth");

        let err = v
            .check("cams/front/rgbd", &ok, now + 60_000_000_000)
            .unwrap_err();
        assert_eq!(err.cause(), "clock_skew");
        assert!(
            err.to_string().contains("60000 ms from the server clock"),
            "{err}"
        );
    }

    #[test]
    fn pixels_must_decode_as_declared() {
        let mut f = frame(4, 2);
        assert_eq!(decode_pixels(&f).unwrap().rgb.len(), 24);
        f.rgb.pop();
        assert_eq!(decode_pixels(&f).unwrap_err().cause(), "image_decode");
        let mut f = frame(4, 2);
        f.rgb_encoding = RgbEncoding::Jpeg;
        let err = decode_pixels(&f).unwrap_err();
        assert!(err.to_string().contains("rgb does not decode"), "{err}");
        let mut f = frame(4, 2);
        if let Some(d) = f.depth.as_mut() {
            d.units_per_m = f32::NAN;
        }
        assert_eq!(decode_pixels(&f).unwrap_err().cause(), "image_decode");
    }
}
