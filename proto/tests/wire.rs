//! The frame wire format: golden bytes, round trips, and decoding of hostile input.

// Outside #[test] functions too, a test or benchmark should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use mvsa_proto::{
    CameraId, DecodeLimits, Depth, DepthEncoding, Frame, Intrinsics, RgbEncoding, WireError,
    decode_frame, encode_frame,
};
use proptest::prelude::*;

fn small_frame() -> Frame {
    Frame {
        camera: CameraId::new("front").unwrap(),
        seq: 7,
        capture_ns: 1_700_000_000_123_456_789,
        width: 2,
        height: 1,
        rgb_encoding: RgbEncoding::RawRgb8,
        rgb: vec![1, 2, 3, 250, 251, 252],
        depth: Some(Depth {
            encoding: DepthEncoding::RawU16,
            units_per_m: 1000.0,
            data: vec![0xE8, 0x03, 0x00, 0x00],
        }),
        intrinsics: Some(Intrinsics {
            fx: 1.0,
            fy: 1.0,
            cx: 0.5,
            cy: 0.5,
        }),
    }
}

/// Field order, integer encoding and enum tags are the protocol: these bytes must never change
/// without a new wire version.
const GOLDEN_SMALL: &str = "0105\
66726f6e74\
07\
fd15cd853dfe9c9717\
02\
01\
02\
06010203fafbfc\
01\
01\
00007a44\
04e8030000\
01\
0000803f0000803f0000003f0000003f";

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[test]
fn golden_small_frame() {
    let bytes = encode_frame(&small_frame()).unwrap();
    assert_eq!(hex(&bytes), GOLDEN_SMALL);
    assert_eq!(
        decode_frame(&bytes, &DecodeLimits::default()),
        Ok(small_frame())
    );
}

#[test]
fn golden_rgb_only_frame() {
    let mut frame = small_frame();
    frame.depth = None;
    frame.intrinsics = None;
    let bytes = encode_frame(&frame).unwrap();
    // Same prefix through the RGB payload, then two `None` tags.
    let prefix_len = GOLDEN_SMALL.find("06010203fafbfc").unwrap() + 14;
    assert_eq!(hex(&bytes), format!("{}0000", &GOLDEN_SMALL[..prefix_len]));
}

#[test]
fn real_png_and_jpeg_payloads_round_trip() {
    let (w, h) = (33u32, 17u32);
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    let depth: Vec<u16> = (0..w * h).map(|i| (i * 37) as u16).collect();

    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&rgb, w, h, image::ExtendedColorType::Rgb8)
        .unwrap();
    let mut png16 = Vec::new();
    let depth_be: Vec<u8> = depth.iter().flat_map(|d| d.to_be_bytes()).collect();
    image::codecs::png::PngEncoder::new(&mut png16)
        .write_image(&depth_be, w, h, image::ExtendedColorType::L16)
        .unwrap();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
        .write_image(&rgb, w, h, image::ExtendedColorType::Rgb8)
        .unwrap();

    for (enc, data) in [(RgbEncoding::Png, png.clone()), (RgbEncoding::Jpeg, jpeg)] {
        let frame = Frame {
            width: w,
            height: h,
            rgb_encoding: enc,
            rgb: data,
            depth: Some(Depth {
                encoding: DepthEncoding::Png16,
                units_per_m: 5000.0,
                data: png16.clone(),
            }),
            ..small_frame()
        };
        let bytes = encode_frame(&frame).unwrap();
        assert_eq!(
            decode_frame(&bytes, &DecodeLimits::default()).unwrap(),
            frame
        );
    }

    // The stated size must match the image inside.
    let lying = Frame {
        width: w + 1,
        height: h,
        rgb_encoding: RgbEncoding::Png,
        rgb: png,
        depth: None,
        ..small_frame()
    };
    assert!(matches!(
        encode_frame(&lying),
        Err(WireError::ImageSizeMismatch { .. })
    ));
}

use image::ImageEncoder as _;

#[test]
fn rejects_trailing_bytes_unknown_version_and_bad_sizes() {
    let limits = DecodeLimits::default();
    let mut bytes = encode_frame(&small_frame()).unwrap();
    bytes.push(0);
    assert_eq!(
        decode_frame(&bytes, &limits),
        Err(WireError::TrailingBytes { extra: 1 })
    );

    let mut bytes = encode_frame(&small_frame()).unwrap();
    bytes[0] = 2;
    assert_eq!(
        decode_frame(&bytes, &limits),
        Err(WireError::UnsupportedVersion { found: 2 })
    );

    let mut frame = small_frame();
    frame.rgb.pop();
    assert!(matches!(
        encode_frame(&frame),
        Err(WireError::PayloadSizeMismatch { which: "rgb", .. })
    ));

    let mut frame = small_frame();
    frame.width = 0;
    assert!(matches!(
        encode_frame(&frame),
        Err(WireError::BadDimensions { .. })
    ));

    let mut frame = small_frame();
    frame.depth.as_mut().unwrap().units_per_m = f32::NAN;
    assert!(matches!(
        encode_frame(&frame),
        Err(WireError::BadDepthScale(_))
    ));

    let bytes = encode_frame(&small_frame()).unwrap();
    let tight = DecodeLimits {
        max_payload_bytes: 5,
    };
    assert!(matches!(
        decode_frame(&bytes, &tight),
        Err(WireError::PayloadTooLarge {
            which: "rgb",
            len: 6,
            max: 5
        })
    ));
}

#[test]
fn errors_have_stable_causes() {
    let err = decode_frame(&[], &DecodeLimits::default()).unwrap_err();
    assert_eq!(err.cause(), "malformed");
    assert!(err.to_string().starts_with("malformed frame"), "{err}");
}

/// SplitMix64: a deterministic source for the hostile-input loops below.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

#[test]
fn hundred_thousand_random_byte_strings_never_panic() {
    let limits = DecodeLimits::default();
    let mut rng = Rng(1);
    let mut accepted = 0;
    for _ in 0..100_000 {
        let len = rng.below(300);
        let mut bytes: Vec<u8> = (0..len).map(|_| rng.next() as u8).collect();
        // Start most strings with a valid version so the body parser is exercised too.
        if len > 0 && rng.below(4) != 0 {
            bytes[0] = 1;
        }
        if decode_frame(&bytes, &limits).is_ok() {
            accepted += 1;
        }
    }
    // A random string that parses as a fully consistent frame is astronomically unlikely.
    assert_eq!(accepted, 0);
}

#[test]
fn hundred_thousand_mutated_frames_never_panic() {
    let limits = DecodeLimits::default();
    let valid = encode_frame(&small_frame()).unwrap();
    let mut rng = Rng(2);
    let (mut ok, mut err) = (0u32, 0u32);
    for _ in 0..100_000 {
        let mut bytes = valid.clone();
        for _ in 0..1 + rng.below(4) {
            match rng.below(4) {
                0 if !bytes.is_empty() => {
                    let i = rng.below(bytes.len());
                    bytes[i] ^= 1 << rng.below(8);
                }
                1 if !bytes.is_empty() => {
                    let i = rng.below(bytes.len());
                    bytes[i] = rng.next() as u8;
                }
                2 => {
                    let cut = rng.below(bytes.len() + 1);
                    bytes.truncate(cut);
                }
                _ => {
                    let i = rng.below(bytes.len() + 1);
                    bytes.insert(i, rng.next() as u8);
                }
            }
        }
        match decode_frame(&bytes, &limits) {
            // Whatever decodes must be a frame we would also send.
            Ok(frame) => {
                assert_eq!(
                    decode_frame(&encode_frame(&frame).unwrap(), &limits),
                    Ok(frame)
                );
                ok += 1;
            }
            Err(_) => err += 1,
        }
    }
    // Most mutations break structure; those hitting pixel, time or intrinsics bytes stay valid.
    assert!(err > 50_000, "only {err} of 100000 mutations were rejected");
    assert!(
        ok > 0,
        "no mutation kept a valid frame (e.g. a changed pixel)"
    );
}

fn arb_frame() -> impl Strategy<Value = Frame> {
    (
        "[a-z][a-z0-9_.-]{0,20}",
        any::<u64>(),
        any::<u64>(),
        1u32..12,
        1u32..12,
        any::<bool>(),
        any::<bool>(),
        1.0f32..10_000.0,
        any::<u64>(),
    )
        .prop_map(
            |(camera, seq, capture_ns, w, h, has_depth, has_k, units, salt)| {
                let n = (w * h) as usize;
                Frame {
                    camera: CameraId::new(camera).unwrap(),
                    seq,
                    capture_ns,
                    width: w,
                    height: h,
                    rgb_encoding: RgbEncoding::RawRgb8,
                    rgb: (0..n * 3)
                        .map(|i| (salt >> (i % 64)) as u8 ^ i as u8)
                        .collect(),
                    depth: has_depth.then(|| Depth {
                        encoding: DepthEncoding::RawU16,
                        units_per_m: units,
                        data: (0..n * 2).map(|i| (i as u64 ^ salt) as u8).collect(),
                    }),
                    intrinsics: has_k.then_some(Intrinsics {
                        fx: units,
                        fy: units * 0.5,
                        cx: w as f32 / 2.0,
                        cy: -1.0,
                    }),
                }
            },
        )
}

proptest! {
    #[test]
    fn round_trip(frame in arb_frame()) {
        let bytes = encode_frame(&frame).unwrap();
        prop_assert_eq!(decode_frame(&bytes, &DecodeLimits::default()), Ok(frame));
    }

    #[test]
    fn every_proper_prefix_is_rejected(frame in arb_frame()) {
        let bytes = encode_frame(&frame).unwrap();
        for cut in 0..bytes.len() {
            prop_assert!(decode_frame(&bytes[..cut], &DecodeLimits::default()).is_err());
        }
    }
}
