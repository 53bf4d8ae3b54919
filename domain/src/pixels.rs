//! Wire frames back into pixels: the one strict decoder every receiver uses (the fusion
//! server's intake, the edge agent's tests and recorder, the demo's spot check). Each image is
//! decoded as its declared encoding and must have the frame's declared size; depth units must
//! be a positive number.

use mvsa_proto::{DepthEncoding, Frame, RgbEncoding};

use crate::dataset::RgbdFrame;

/// Why a frame's images do not decode.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what}: {reason}")]
pub struct PixelError {
    /// `rgb` or `depth`.
    pub what: &'static str,
    pub reason: String,
}

fn err(what: &'static str, reason: String) -> PixelError {
    PixelError { what, reason }
}

/// One image of the declared `format`, refused unless it is `w x h`.
fn decode_image(
    what: &'static str,
    data: &[u8],
    format: image::ImageFormat,
    (w, h): (u32, u32),
) -> Result<image::DynamicImage, PixelError> {
    let img =
        image::load_from_memory_with_format(data, format).map_err(|e| err(what, e.to_string()))?;
    if (img.width(), img.height()) != (w, h) {
        return Err(err(
            what,
            format!(
                "image is {}x{}, the frame says {w}x{h}",
                img.width(),
                img.height()
            ),
        ));
    }
    Ok(img)
}

/// The frame's RGB and depth as pixels (depth all zeros, units 0, when the frame has none).
pub fn decode_frame(frame: &Frame) -> Result<RgbdFrame, PixelError> {
    let (w, h) = (frame.width, frame.height);
    let n = w as usize * h as usize;
    let rgb = match frame.rgb_encoding {
        RgbEncoding::RawRgb8 => {
            if frame.rgb.len() != n * 3 {
                return Err(err(
                    "rgb",
                    format!("{} bytes for {w}x{h} raw RGB", frame.rgb.len()),
                ));
            }
            frame.rgb.clone()
        }
        RgbEncoding::Png => decode_image("rgb", &frame.rgb, image::ImageFormat::Png, (w, h))?
            .into_rgb8()
            .into_raw(),
        RgbEncoding::Jpeg => decode_image("rgb", &frame.rgb, image::ImageFormat::Jpeg, (w, h))?
            .into_rgb8()
            .into_raw(),
    };
    let (depth, units) = match &frame.depth {
        None => (vec![0; n], 0),
        Some(d) => {
            if !(d.units_per_m.is_finite() && d.units_per_m > 0.0) {
                return Err(err("depth", format!("units per metre {}", d.units_per_m)));
            }
            let px = match d.encoding {
                DepthEncoding::RawU16 => {
                    if d.data.len() != n * 2 {
                        return Err(err(
                            "depth",
                            format!("{} bytes for {w}x{h} raw u16", d.data.len()),
                        ));
                    }
                    d.data
                        .chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]]))
                        .collect()
                }
                DepthEncoding::Png16 => {
                    decode_image("depth", &d.data, image::ImageFormat::Png, (w, h))?
                        .into_luma16()
                        .into_raw()
                }
            };
            (px, d.units_per_m.round() as u32)
        }
    };
    Ok(RgbdFrame {
        width: w,
        height: h,
        rgb,
        depth,
        depth_units_per_m: units,
    })
}
