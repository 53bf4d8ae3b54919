//! What the fuzz targets share: the fusion server's path from bytes off the network to pixels.

use mvsa_proto::{DecodeLimits, Frame, decode_frame, encode_frame};

/// The intake's path for one payload, as `fusion-server`'s `Validator::check` and
/// `decode_pixels` run it: wire decode under the default limits, then the images. Anything may
/// be refused; nothing may panic, and a frame the wire accepts re-encodes to itself.
pub fn intake(bytes: &[u8]) {
    let Ok(frame) = decode_frame(bytes, &DecodeLimits::default()) else {
        return;
    };
    let again = encode_frame(&frame).expect("a decoded frame encodes");
    let back = decode_frame(&again, &DecodeLimits::default()).expect("its encoding decodes");
    assert!(same(&back, &frame), "{back:?} != {frame:?}");
    if let Ok(rgbd) = mvsa_domain::pixels::decode_frame(&frame) {
        let n = frame.width as usize * frame.height as usize;
        assert_eq!(rgbd.rgb.len(), n * 3);
        assert_eq!(rgbd.depth.len(), n);
    }
}

/// Equal field for field, a NaN equal to itself (depth units are checked by the pixel decoder,
/// not by the wire).
fn same(a: &Frame, b: &Frame) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

/// A wire frame made of `data`: byte 0 picks the RGB encoding (`% 3`) and the depth (`/ 3 % 3`:
/// none, PNG16, raw), bytes 1 and 2 the size (1..=64 each way), bytes 3-4 where the RGB payload
/// ends; the rest are the two payloads. `None` when `encode_frame` refuses it (a raw payload of
/// the wrong length, say).
pub fn frame_from_parts(data: &[u8]) -> Option<Vec<u8>> {
    use mvsa_proto::{CameraId, Depth, DepthEncoding, RgbEncoding};
    let (head, rest) = data.split_at_checked(5)?;
    let rgb_encoding =
        [RgbEncoding::Jpeg, RgbEncoding::Png, RgbEncoding::RawRgb8][head[0] as usize % 3];
    let split = (u16::from_le_bytes([head[3], head[4]]) as usize).min(rest.len());
    let (rgb, depth) = rest.split_at(split);
    let depth = match head[0] / 3 % 3 {
        0 => None,
        d => Some(Depth {
            encoding: if d == 1 {
                DepthEncoding::Png16
            } else {
                DepthEncoding::RawU16
            },
            units_per_m: 1000.0,
            data: depth.to_vec(),
        }),
    };
    let frame = Frame {
        camera: CameraId::new("front").ok()?,
        seq: 1,
        capture_ns: 1,
        width: u32::from(head[1] % 64) + 1,
        height: u32::from(head[2] % 64) + 1,
        rgb_encoding,
        rgb: rgb.to_vec(),
        depth,
        intrinsics: None,
    };
    encode_frame(&frame).ok()
}
