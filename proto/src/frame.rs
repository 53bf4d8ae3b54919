//! The camera frame: what an edge agent publishes on `<cams>/<camera>/rgbd`.

use serde::{Deserialize, Serialize};

use crate::ids::{CameraId, IdError, validate_id};
use crate::image_header::{self, HeaderError};

/// The wire version this build writes and the only one it reads.
pub const WIRE_VERSION: u16 = 1;

/// Largest width or height accepted.
pub const MAX_DIMENSION: u32 = 16_384;

/// How the colour image is carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RgbEncoding {
    Jpeg,
    Png,
    /// Row-major, 3 bytes a pixel, no padding.
    RawRgb8,
}

/// How the depth image is carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DepthEncoding {
    /// 16-bit grayscale PNG.
    Png16,
    /// Row-major little-endian u16, no padding.
    RawU16,
}

/// The depth image of an RGB-D frame. A value of 0 means no return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Depth {
    pub encoding: DepthEncoding,
    /// Depth units per metre: 1000 for RealSense and Azure Kinect (mm), 5000 for TUM RGB-D.
    pub units_per_m: f32,
    pub data: Vec<u8>,
}

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

/// One captured RGB-D (or RGB-only) frame of one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub camera: CameraId,
    /// Per-camera sequence number, one more for every captured frame (gaps mean drops).
    pub seq: u64,
    /// Capture time on the camera host's clock, ns since the Unix epoch.
    pub capture_ns: u64,
    pub width: u32,
    pub height: u32,
    pub rgb_encoding: RgbEncoding,
    pub rgb: Vec<u8>,
    /// Absent for RGB-only cameras.
    pub depth: Option<Depth>,
    pub intrinsics: Option<Intrinsics>,
}

/// Bounds applied by [`decode_frame`]. Anything past them is refused before it is copied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Largest RGB or depth payload, in bytes.
    pub max_payload_bytes: usize,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self {
            max_payload_bytes: 64 << 20,
        }
    }
}

/// Why bytes are not a valid frame, or a frame cannot be sent.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("frame is {len} bytes, more than the {max}-byte limit")]
    TooLarge { len: usize, max: usize },
    #[error("malformed frame: {0}")]
    Malformed(String),
    #[error("frame has {extra} trailing bytes after a complete message")]
    TrailingBytes { extra: usize },
    #[error("unsupported wire version {found} (this build reads version {WIRE_VERSION})")]
    UnsupportedVersion { found: u16 },
    #[error(transparent)]
    InvalidId(#[from] IdError),
    #[error("frame size {width}x{height} is out of range (1..={MAX_DIMENSION} each way)")]
    BadDimensions { width: u32, height: u32 },
    #[error("{which} payload is {len} bytes, more than the {max}-byte limit")]
    PayloadTooLarge {
        which: &'static str,
        len: usize,
        max: usize,
    },
    #[error("{which} payload is {actual} bytes, but {width}x{height} needs {expected}")]
    PayloadSizeMismatch {
        which: &'static str,
        width: u32,
        height: u32,
        expected: usize,
        actual: usize,
    },
    #[error("{which} payload: {source}")]
    BadImage {
        which: &'static str,
        source: HeaderError,
    },
    #[error("{which} image is {found_w}x{found_h}, but the frame says {width}x{height}")]
    ImageSizeMismatch {
        which: &'static str,
        found_w: u32,
        found_h: u32,
        width: u32,
        height: u32,
    },
    #[error("depth units per metre must be finite and positive, got {0}")]
    BadDepthScale(f32),
    #[error("intrinsics must be finite with positive focal lengths, got {0:?}")]
    BadIntrinsics(Intrinsics),
}

impl WireError {
    /// A short stable name for counters and rate-limited logs.
    pub fn cause(&self) -> &'static str {
        match self {
            Self::TooLarge { .. } | Self::PayloadTooLarge { .. } => "too_large",
            Self::Malformed(_) => "malformed",
            Self::TrailingBytes { .. } => "trailing_bytes",
            Self::UnsupportedVersion { .. } => "wire_version",
            Self::InvalidId(_) => "invalid_id",
            Self::BadDimensions { .. } => "bad_dimensions",
            Self::PayloadSizeMismatch { .. } | Self::ImageSizeMismatch { .. } => "size_mismatch",
            Self::BadImage { .. } => "bad_image",
            Self::BadDepthScale(_) => "bad_depth_scale",
            Self::BadIntrinsics(_) => "bad_intrinsics",
        }
    }
}

/// The frame as laid on the wire. Field order is the protocol: golden vectors pin it.
/// Payloads borrow from the input, so a decoder never allocates what a length prefix claims.
#[derive(Serialize, Deserialize)]
struct WireFrame<'a> {
    version: u16,
    camera: &'a str,
    seq: u64,
    capture_ns: u64,
    width: u32,
    height: u32,
    rgb_encoding: RgbEncoding,
    #[serde(with = "serde_bytes")]
    rgb: &'a [u8],
    #[serde(borrow)]
    depth: Option<WireDepth<'a>>,
    intrinsics: Option<Intrinsics>,
}

#[derive(Serialize, Deserialize)]
struct WireDepth<'a> {
    encoding: DepthEncoding,
    units_per_m: f32,
    #[serde(with = "serde_bytes")]
    data: &'a [u8],
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard()
}

/// Serializes a frame after checking it is one [`decode_frame`] accepts with default limits.
pub fn encode_frame(frame: &Frame) -> Result<Vec<u8>, WireError> {
    let wire = WireFrame {
        version: WIRE_VERSION,
        camera: frame.camera.as_str(),
        seq: frame.seq,
        capture_ns: frame.capture_ns,
        width: frame.width,
        height: frame.height,
        rgb_encoding: frame.rgb_encoding,
        rgb: &frame.rgb,
        depth: frame.depth.as_ref().map(|d| WireDepth {
            encoding: d.encoding,
            units_per_m: d.units_per_m,
            data: &d.data,
        }),
        intrinsics: frame.intrinsics,
    };
    validate(&wire, &DecodeLimits::default())?;
    bincode::serde::encode_to_vec(&wire, config()).map_err(|e| WireError::Malformed(e.to_string()))
}

/// Parses and checks a frame. Never panics, whatever the bytes.
pub fn decode_frame(bytes: &[u8], limits: &DecodeLimits) -> Result<Frame, WireError> {
    let max_len = limits
        .max_payload_bytes
        .saturating_mul(2)
        .saturating_add(4096);
    if bytes.len() > max_len {
        return Err(WireError::TooLarge {
            len: bytes.len(),
            max: max_len,
        });
    }
    // The version leads so a future layout is reported as such, not as garbage.
    let (version, _): (u16, usize) = bincode::serde::decode_from_slice(bytes, config())
        .map_err(|e| WireError::Malformed(e.to_string()))?;
    if version != WIRE_VERSION {
        return Err(WireError::UnsupportedVersion { found: version });
    }
    let (wire, read): (WireFrame<'_>, usize) =
        bincode::serde::borrow_decode_from_slice(bytes, config())
            .map_err(|e| WireError::Malformed(e.to_string()))?;
    if read != bytes.len() {
        return Err(WireError::TrailingBytes {
            extra: bytes.len().saturating_sub(read),
        });
    }
    validate(&wire, limits)?;
    Ok(Frame {
        camera: CameraId::new(wire.camera)?,
        seq: wire.seq,
        capture_ns: wire.capture_ns,
        width: wire.width,
        height: wire.height,
        rgb_encoding: wire.rgb_encoding,
        rgb: wire.rgb.to_vec(),
        depth: wire.depth.map(|d| Depth {
            encoding: d.encoding,
            units_per_m: d.units_per_m,
            data: d.data.to_vec(),
        }),
        intrinsics: wire.intrinsics,
    })
}

fn validate(wire: &WireFrame<'_>, limits: &DecodeLimits) -> Result<(), WireError> {
    validate_id("camera", wire.camera)?;
    let (width, height) = (wire.width, wire.height);
    if !(1..=MAX_DIMENSION).contains(&width) || !(1..=MAX_DIMENSION).contains(&height) {
        return Err(WireError::BadDimensions { width, height });
    }
    let pixels = width as usize * height as usize;
    check_cap("rgb", wire.rgb.len(), limits)?;
    match wire.rgb_encoding {
        RgbEncoding::RawRgb8 => check_raw("rgb", wire.rgb.len(), pixels * 3, width, height)?,
        RgbEncoding::Png => check_header(
            "rgb",
            image_header::png(wire.rgb, image_header::PngKind::Rgb8),
            width,
            height,
        )?,
        RgbEncoding::Jpeg => check_header("rgb", image_header::jpeg(wire.rgb), width, height)?,
    }
    if let Some(depth) = &wire.depth {
        if !(depth.units_per_m.is_finite() && depth.units_per_m > 0.0) {
            return Err(WireError::BadDepthScale(depth.units_per_m));
        }
        check_cap("depth", depth.data.len(), limits)?;
        match depth.encoding {
            DepthEncoding::RawU16 => {
                check_raw("depth", depth.data.len(), pixels * 2, width, height)?;
            }
            DepthEncoding::Png16 => check_header(
                "depth",
                image_header::png(depth.data, image_header::PngKind::Gray16),
                width,
                height,
            )?,
        }
    }
    if let Some(k) = wire.intrinsics {
        let finite = [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite());
        if !finite || k.fx <= 0.0 || k.fy <= 0.0 {
            return Err(WireError::BadIntrinsics(k));
        }
    }
    Ok(())
}

fn check_cap(which: &'static str, len: usize, limits: &DecodeLimits) -> Result<(), WireError> {
    if len > limits.max_payload_bytes {
        return Err(WireError::PayloadTooLarge {
            which,
            len,
            max: limits.max_payload_bytes,
        });
    }
    Ok(())
}

fn check_raw(
    which: &'static str,
    actual: usize,
    expected: usize,
    width: u32,
    height: u32,
) -> Result<(), WireError> {
    if actual != expected {
        return Err(WireError::PayloadSizeMismatch {
            which,
            width,
            height,
            expected,
            actual,
        });
    }
    Ok(())
}

fn check_header(
    which: &'static str,
    header: Result<(u32, u32), HeaderError>,
    width: u32,
    height: u32,
) -> Result<(), WireError> {
    let (found_w, found_h) = header.map_err(|source| WireError::BadImage { which, source })?;
    if (found_w, found_h) != (width, height) {
        return Err(WireError::ImageSizeMismatch {
            which,
            found_w,
            found_h,
            width,
            height,
        });
    }
    Ok(())
}
