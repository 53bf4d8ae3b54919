//! Writes the seed corpora: `cargo run --release --bin seeds -- corpus` in `fuzz/` writes
//! `corpus/wire_frame/*` (whole wire frames) and `corpus/frame_images/*` (the parts
//! `frame_from_parts` reads) for 8x6 frames of every RGB encoding and depth choice.

use std::io::Cursor;

use image::{ImageBuffer, ImageFormat, Luma, Rgb};
use mvsa_proto::{CameraId, Depth, DepthEncoding, Frame, RgbEncoding, encode_frame};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "corpus".into()));
    let (w, h) = (8u32, 6u32);
    let rgb = ImageBuffer::from_fn(w, h, |x, y| Rgb([(x * 30) as u8, (y * 40) as u8, 128u8]));
    let depth = ImageBuffer::from_fn(w, h, |x, y| Luma([(x * 100 + y * 7) as u16]));
    let encode = |img: &dyn Fn(&mut Cursor<Vec<u8>>) -> image::ImageResult<()>| {
        let mut c = Cursor::new(Vec::new());
        img(&mut c).map(|()| c.into_inner())
    };
    let jpeg = encode(&|c| rgb.write_to(c, ImageFormat::Jpeg))?;
    let png = encode(&|c| rgb.write_to(c, ImageFormat::Png))?;
    let raw = rgb.as_raw().clone();
    let png16 = encode(&|c| depth.write_to(c, ImageFormat::Png))?;
    let raw16: Vec<u8> = depth
        .as_raw()
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::create_dir_all(out.join("wire_frame"))?;
    std::fs::create_dir_all(out.join("frame_images"))?;
    let rgbs = [
        (RgbEncoding::Jpeg, &jpeg),
        (RgbEncoding::Png, &png),
        (RgbEncoding::RawRgb8, &raw),
    ];
    let depths = [
        None,
        Some((DepthEncoding::Png16, &png16)),
        Some((DepthEncoding::RawU16, &raw16)),
    ];
    for (r, (rgb_encoding, rgb)) in rgbs.iter().enumerate() {
        for (d, depth) in depths.iter().enumerate() {
            let frame = Frame {
                camera: CameraId::new("front")?,
                seq: 1,
                capture_ns: 1,
                width: w,
                height: h,
                rgb_encoding: *rgb_encoding,
                rgb: rgb.to_vec(),
                depth: depth.map(|(encoding, data)| Depth {
                    encoding,
                    units_per_m: 1000.0,
                    data: data.to_vec(),
                }),
                intrinsics: None,
            };
            std::fs::write(
                out.join(format!("wire_frame/rgb{r}_depth{d}")),
                encode_frame(&frame)?,
            )?;
            let split = (rgb.len() as u16).to_le_bytes();
            let mut parts = vec![
                (r + 3 * d) as u8,
                (w - 1) as u8,
                (h - 1) as u8,
                split[0],
                split[1],
            ];
            parts.extend_from_slice(rgb);
            if let Some((_, data)) = depth {
                parts.extend_from_slice(data);
            }
            std::fs::write(out.join(format!("frame_images/rgb{r}_depth{d}")), parts)?;
        }
    }
    Ok(())
}
