//! The pixel decoder every receiver runs (the fusion server's `decode_pixels`) on frames whose
//! image payloads were damaged after encoding: it refuses what no longer decodes at the
//! declared size, and never panics. `fuzz/` runs the same path under libFuzzer.
// Helpers outside #[test] functions are not covered by clippy.toml's allow-unwrap-in-tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::Cursor;
use std::sync::OnceLock;

use image::{ImageBuffer, ImageFormat, Luma, Rgb};
use mvsa_domain::pixels::decode_frame;
use mvsa_proto::{CameraId, Depth, DepthEncoding, Frame, RgbEncoding};
use proptest::prelude::*;

const W: u32 = 16;
const H: u32 = 12;

fn encoded(write: impl FnOnce(&mut Cursor<Vec<u8>>) -> image::ImageResult<()>) -> Vec<u8> {
    let mut c = Cursor::new(Vec::new());
    write(&mut c).unwrap();
    c.into_inner()
}

/// Valid frames with a JPEG RGB, a PNG RGB and a PNG16 depth image (beside raw RGB).
fn frames() -> &'static [Frame; 3] {
    static FRAMES: OnceLock<[Frame; 3]> = OnceLock::new();
    FRAMES.get_or_init(|| {
        let rgb = ImageBuffer::from_fn(W, H, |x, y| Rgb([(x * 15) as u8, (y * 20) as u8, 90u8]));
        let depth = ImageBuffer::from_fn(W, H, |x, y| Luma([(x * 300 + y * 11) as u16]));
        let frame = |rgb_encoding, rgb: Vec<u8>, depth: Option<Vec<u8>>| Frame {
            camera: CameraId::new("front").unwrap(),
            seq: 1,
            capture_ns: 1,
            width: W,
            height: H,
            rgb_encoding,
            rgb,
            depth: depth.map(|data| Depth {
                encoding: DepthEncoding::Png16,
                units_per_m: 1000.0,
                data,
            }),
            intrinsics: None,
        };
        [
            frame(
                RgbEncoding::Jpeg,
                encoded(|c| rgb.write_to(c, ImageFormat::Jpeg)),
                None,
            ),
            frame(
                RgbEncoding::Png,
                encoded(|c| rgb.write_to(c, ImageFormat::Png)),
                None,
            ),
            frame(
                RgbEncoding::RawRgb8,
                rgb.as_raw().clone(),
                Some(encoded(|c| depth.write_to(c, ImageFormat::Png))),
            ),
        ]
    })
}

/// The payload of frame `which` that the test damages: the RGB image, or the depth image.
fn payload(frame: &mut Frame) -> &mut Vec<u8> {
    match frame.rgb_encoding {
        RgbEncoding::RawRgb8 => &mut frame.depth.as_mut().unwrap().data,
        _ => &mut frame.rgb,
    }
}

#[test]
fn the_valid_frames_decode_and_cut_images_are_refused() {
    for frame in frames() {
        let px = decode_frame(frame).unwrap();
        assert_eq!(
            (px.width, px.height, px.rgb.len()),
            (W, H, (W * H * 3) as usize)
        );
        let mut cut = frame.clone();
        let p = payload(&mut cut);
        p.truncate(p.len() / 2);
        let err = decode_frame(&cut).unwrap_err();
        assert_eq!(
            err.what,
            if frame.depth.is_some() {
                "depth"
            } else {
                "rgb"
            },
            "{err}"
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
    #[test]
    fn damaged_images_are_refused_never_panic(
        which in 0usize..3,
        edits in prop::collection::vec((0u8..4, any::<prop::sample::Index>(), any::<u8>()), 1..6),
    ) {
        let mut frame = frames()[which].clone();
        let p = payload(&mut frame);
        for (op, at, byte) in edits {
            match op {
                0 if !p.is_empty() => {
                    let i = at.index(p.len());
                    p[i] ^= 1 << (byte % 8);
                }
                1 if !p.is_empty() => {
                    let i = at.index(p.len());
                    p[i] = byte;
                }
                2 => p.truncate(at.index(p.len() + 1)),
                _ => p.insert(at.index(p.len() + 1), byte),
            }
        }
        // A JPEG decoder may fill a damaged scan with something: accepted, it has the size.
        if let Ok(px) = decode_frame(&frame) {
            prop_assert_eq!((px.width, px.height), (W, H));
            prop_assert_eq!(px.rgb.len(), (W * H * 3) as usize);
            prop_assert_eq!(px.depth.len(), (W * H) as usize);
        }
    }
}
