//! Where frames come from: one trait, several sources.

#[cfg(feature = "realsense")]
pub mod realsense;
pub mod reopen;
pub mod replay;
pub mod sim;
pub mod tum;
#[cfg(feature = "v4l2")]
pub mod v4l2;

use mvsa_domain::dataset::RgbdFrame;
use mvsa_proto::{CameraId, Intrinsics};

/// What a source tells the agent about its camera before the first frame.
#[derive(Debug, Clone)]
pub struct SourceInfo {
    pub camera: CameraId,
    pub width: u32,
    pub height: u32,
    /// False for RGB-only cameras: depth is never sent.
    pub has_depth: bool,
    pub depth_units_per_m: f32,
    pub intrinsics: Option<Intrinsics>,
    /// The rate the source was recorded at, where it knows one (replays).
    pub recorded_fps: Option<f64>,
    /// A recording (replays): every frame is data and none goes stale, so the agent's
    /// publisher blocks under congestion instead of dropping, as it does for a live camera.
    pub recording: bool,
}

/// The outcome of one capture.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Captured {
    /// `frame` holds a new image; `capture_ns` is the stamp to send (the host clock, or the host
    /// clock plus simulated jitter).
    Frame { capture_ns: u64 },
    /// No frame this tick (a dropped frame, a dead camera, a corrupt file): counted, not fatal.
    Skipped { cause: &'static str, detail: String },
    /// A replay ran out.
    End,
}

/// Why a source cannot go on at all.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Dataset(#[from] mvsa_domain::dataset::DatasetError),
}

/// A camera, real or simulated or recorded.
pub trait Source: Send {
    fn info(&self) -> &SourceInfo;

    /// Captures the frame due at host time `capture_ns` into `frame`.
    fn capture(&mut self, capture_ns: u64, frame: &mut RgbdFrame) -> Result<Captured, SourceError>;

    /// How many times the device was closed and opened again ([`reopen::Reopening`]).
    fn reopens(&self) -> u64 {
        0
    }
}

/// Checks a replayed image against the stream's size: a size change mid-stream is skipped.
pub(crate) fn check_size(
    info: &SourceInfo,
    frame: &RgbdFrame,
    file: &std::path::Path,
) -> Option<Captured> {
    (frame.width != info.width || frame.height != info.height).then(|| Captured::Skipped {
        cause: "size_change",
        detail: format!(
            "image is {}x{}, the stream is {}x{}: {}",
            frame.width,
            frame.height,
            info.width,
            info.height,
            file.display()
        ),
    })
}
