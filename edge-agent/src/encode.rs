//! Image encoding for the wire: RGB as JPEG, PNG or raw, depth as 16-bit PNG or raw.

use image::ImageEncoder as _;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use mvsa_domain::dataset::RgbdFrame;
use mvsa_proto::{CameraId, Depth, DepthEncoding, Frame, Intrinsics, RgbEncoding};

/// How RGB is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RgbCodec {
    Jpeg,
    Png,
    Raw,
}

/// How depth is encoded; `None` sends RGB only.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DepthCodec {
    Png16,
    Raw,
    None,
}

/// Why a frame could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    #[error("jpeg encoding failed: {0}")]
    Jpeg(String),
    #[error("png encoding failed: {0}")]
    Png(String),
    #[error("frame is {width}x{height}, too large for JPEG (65535 max each way)")]
    TooLargeForJpeg { width: u32, height: u32 },
    #[error("frame buffers do not match {width}x{height}")]
    BadBuffers { width: u32, height: u32 },
}

/// Encoding settings for one camera.
#[derive(Debug, Clone, Copy)]
pub struct Encoder {
    pub rgb: RgbCodec,
    /// 1-100.
    pub jpeg_quality: u8,
    pub depth: DepthCodec,
}

impl Default for Encoder {
    fn default() -> Self {
        Self {
            rgb: RgbCodec::Jpeg,
            jpeg_quality: 90,
            depth: DepthCodec::Png16,
        }
    }
}

/// What the encoder needs to know about the camera besides the pixels.
#[derive(Debug, Clone)]
pub struct FrameMeta {
    pub camera: CameraId,
    pub seq: u64,
    pub capture_ns: u64,
    pub depth_units_per_m: f32,
    pub intrinsics: Option<Intrinsics>,
}

impl Encoder {
    /// Encodes `raw` into a wire frame.
    pub fn encode(&self, raw: &RgbdFrame, meta: FrameMeta) -> Result<Frame, EncodeError> {
        let (width, height) = (raw.width, raw.height);
        let n = width as usize * height as usize;
        if raw.rgb.len() != n * 3 || (self.depth != DepthCodec::None && raw.depth.len() != n) {
            return Err(EncodeError::BadBuffers { width, height });
        }
        let (rgb_encoding, rgb) = match self.rgb {
            RgbCodec::Raw => (RgbEncoding::RawRgb8, raw.rgb.clone()),
            RgbCodec::Png => (
                RgbEncoding::Png,
                png(&raw.rgb, width, height, image::ExtendedColorType::Rgb8)?,
            ),
            RgbCodec::Jpeg => (RgbEncoding::Jpeg, self.jpeg(raw)?),
        };
        let depth = match self.depth {
            DepthCodec::None => None,
            DepthCodec::Raw => Some(Depth {
                encoding: DepthEncoding::RawU16,
                units_per_m: meta.depth_units_per_m,
                data: raw.depth.iter().flat_map(|d| d.to_le_bytes()).collect(),
            }),
            DepthCodec::Png16 => {
                // The PNG encoder takes 16-bit samples in native byte order.
                let bytes: Vec<u8> = raw.depth.iter().flat_map(|d| d.to_ne_bytes()).collect();
                Some(Depth {
                    encoding: DepthEncoding::Png16,
                    units_per_m: meta.depth_units_per_m,
                    data: png(&bytes, width, height, image::ExtendedColorType::L16)?,
                })
            }
        };
        Ok(Frame {
            camera: meta.camera,
            seq: meta.seq,
            capture_ns: meta.capture_ns,
            width,
            height,
            rgb_encoding,
            rgb,
            depth,
            intrinsics: meta.intrinsics,
        })
    }

    fn jpeg(&self, raw: &RgbdFrame) -> Result<Vec<u8>, EncodeError> {
        let (Ok(w), Ok(h)) = (u16::try_from(raw.width), u16::try_from(raw.height)) else {
            return Err(EncodeError::TooLargeForJpeg {
                width: raw.width,
                height: raw.height,
            });
        };
        let mut out = Vec::with_capacity(raw.rgb.len() / 8);
        jpeg_encoder::Encoder::new(&mut out, self.jpeg_quality.clamp(1, 100))
            .encode(&raw.rgb, w, h, jpeg_encoder::ColorType::Rgb)
            .map_err(|e| EncodeError::Jpeg(e.to_string()))?;
        Ok(out)
    }
}

fn png(
    data: &[u8],
    width: u32,
    height: u32,
    color: image::ExtendedColorType,
) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::with_capacity(data.len() / 2);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(data, width, height, color)
        .map_err(|e| EncodeError::Png(e.to_string()))?;
    Ok(out)
}

/// Decodes a wire frame's images back into pixels, as a receiver would (tests, the recorder,
/// the demo): the strict decoder the fusion server uses too.
pub use mvsa_domain::pixels::decode_frame as decode_pixels;

#[cfg(test)]
mod tests {
    use super::*;

    fn test_frame() -> RgbdFrame {
        let (w, h) = (40u32, 24u32);
        let mut f = RgbdFrame::new(w, h, 1000);
        for (i, p) in f.rgb.iter_mut().enumerate() {
            *p = ((i / 3) % 40 * 6) as u8;
        }
        for (i, d) in f.depth.iter_mut().enumerate() {
            *d = if i % 17 == 0 { 0 } else { 500 + i as u16 * 3 };
        }
        f
    }

    fn meta() -> FrameMeta {
        FrameMeta {
            camera: CameraId::new("front").unwrap(),
            seq: 3,
            capture_ns: 99,
            depth_units_per_m: 1000.0,
            intrinsics: None,
        }
    }

    #[test]
    fn lossless_codecs_round_trip_exactly() {
        let raw = test_frame();
        for (rgb, depth) in [
            (RgbCodec::Png, DepthCodec::Png16),
            (RgbCodec::Raw, DepthCodec::Raw),
        ] {
            let enc = Encoder {
                rgb,
                jpeg_quality: 90,
                depth,
            };
            let frame = enc.encode(&raw, meta()).unwrap();
            let wire = mvsa_proto::encode_frame(&frame).unwrap();
            let back = mvsa_proto::decode_frame(&wire, &Default::default()).unwrap();
            assert_eq!(decode_pixels(&back).unwrap(), raw, "{rgb:?} {depth:?}");
        }
    }

    #[test]
    fn jpeg_is_close_and_depth_exact() {
        let raw = test_frame();
        let frame = Encoder::default().encode(&raw, meta()).unwrap();
        assert!(mvsa_proto::encode_frame(&frame).is_ok());
        let back = decode_pixels(&frame).unwrap();
        assert_eq!(back.depth, raw.depth);
        let mean_err: f64 = back
            .rgb
            .iter()
            .zip(&raw.rgb)
            .map(|(a, b)| f64::from(a.abs_diff(*b)))
            .sum::<f64>()
            / raw.rgb.len() as f64;
        assert!(mean_err < 4.0, "mean abs error {mean_err}");
    }

    #[test]
    fn rgb_only_and_bad_buffers() {
        let raw = test_frame();
        let enc = Encoder {
            depth: DepthCodec::None,
            ..Encoder::default()
        };
        assert!(enc.encode(&raw, meta()).unwrap().depth.is_none());
        let mut short = raw.clone();
        short.rgb.pop();
        assert!(matches!(
            Encoder::default().encode(&short, meta()),
            Err(EncodeError::BadBuffers { .. })
        ));
    }
}
