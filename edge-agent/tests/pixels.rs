//! The pixel decoder every receiver runs (the fusion server's `decode_pixels`) on frames the
//! edge agent encoded, their image payloads damaged afterwards: it refuses what no longer
//! decodes at the declared size, and never panics. `fuzz/` runs the same path under libFuzzer.
// Helpers outside #[test] functions are not covered by clippy.toml's allow-unwrap-in-tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::OnceLock;

use mvsa_domain::dataset::RgbdFrame;
use mvsa_edge_agent::encode::{DepthCodec, Encoder, FrameMeta, RgbCodec, decode_pixels};
use mvsa_proto::{CameraId, Frame, RgbEncoding};
use proptest::prelude::*;

const W: u32 = 16;
const H: u32 = 12;

/// Valid frames as the edge agent encodes them: a JPEG RGB, a PNG RGB and a PNG16 depth image
/// (beside raw RGB).
fn frames() -> &'static [Frame; 3] {
    static FRAMES: OnceLock<[Frame; 3]> = OnceLock::new();
    FRAMES.get_or_init(|| {
        let mut raw = RgbdFrame::new(W, H, 1000);
        for (i, p) in raw.rgb.iter_mut().enumerate() {
            *p = ((i / 3) as u32 % W * 15 + i as u32 % 3 * 40) as u8;
        }
        for (i, d) in raw.depth.iter_mut().enumerate() {
            *d = 300 * (i as u32 % W) as u16 + 11 * (i as u32 / W) as u16;
        }
        let frame = |rgb, depth| {
            let meta = FrameMeta {
                camera: CameraId::new("front").unwrap(),
                seq: 1,
                capture_ns: 1,
                depth_units_per_m: 1000.0,
                intrinsics: None,
            };
            let encoder = Encoder {
                rgb,
                jpeg_quality: 90,
                depth,
            };
            encoder.encode(&raw, meta).unwrap()
        };
        [
            frame(RgbCodec::Jpeg, DepthCodec::None),
            frame(RgbCodec::Png, DepthCodec::None),
            frame(RgbCodec::Raw, DepthCodec::Png16),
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
        let px = decode_pixels(frame).unwrap();
        assert_eq!(
            (px.width, px.height, px.rgb.len()),
            (W, H, (W * H * 3) as usize)
        );
        let mut cut = frame.clone();
        let p = payload(&mut cut);
        p.truncate(p.len() / 2);
        let err = decode_pixels(&cut).unwrap_err();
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
        if let Ok(px) = decode_pixels(&frame) {
            prop_assert_eq!((px.width, px.height), (W, H));
            prop_assert_eq!(px.rgb.len(), (W * H * 3) as usize);
            prop_assert_eq!(px.depth.len(), (W * H) as usize);
        }
    }
}
