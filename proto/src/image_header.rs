//! Reads the size from PNG and JPEG headers without decoding, so a frame whose payload does not
//! match its stated size is refused at the wire.

/// What is wrong with an image header.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    #[error("not a PNG file")]
    NotPng,
    #[error("PNG is not {expected} (bit depth {bit_depth}, colour type {color_type})")]
    WrongPngKind {
        expected: &'static str,
        bit_depth: u8,
        color_type: u8,
    },
    #[error("not a JPEG file")]
    NotJpeg,
    #[error("JPEG has no frame header before its scan data or end")]
    NoJpegFrameHeader,
    #[error("JPEG is not 3-component colour ({components} components)")]
    WrongJpegComponents { components: u8 },
}

/// The PNG pixel formats MVSA carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PngKind {
    /// 8-bit RGB (colour type 2).
    Rgb8,
    /// 16-bit grayscale (colour type 0).
    Gray16,
}

const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

/// Width and height from a PNG's IHDR chunk, checking the pixel format.
pub fn png(data: &[u8], kind: PngKind) -> Result<(u32, u32), HeaderError> {
    if data.get(..8) != Some(&PNG_SIGNATURE[..]) || data.get(12..16) != Some(&b"IHDR"[..]) {
        return Err(HeaderError::NotPng);
    }
    let width = be_u32(data, 16).ok_or(HeaderError::NotPng)?;
    let height = be_u32(data, 20).ok_or(HeaderError::NotPng)?;
    let bit_depth = *data.get(24).ok_or(HeaderError::NotPng)?;
    let color_type = *data.get(25).ok_or(HeaderError::NotPng)?;
    let (want, name) = match kind {
        PngKind::Rgb8 => ((8, 2), "8-bit RGB"),
        PngKind::Gray16 => ((16, 0), "16-bit grayscale"),
    };
    if (bit_depth, color_type) != want {
        return Err(HeaderError::WrongPngKind {
            expected: name,
            bit_depth,
            color_type,
        });
    }
    Ok((width, height))
}

/// Width and height from a JPEG's first start-of-frame segment.
pub fn jpeg(data: &[u8]) -> Result<(u32, u32), HeaderError> {
    if data.get(..2) != Some(&[0xFF, 0xD8][..]) {
        return Err(HeaderError::NotJpeg);
    }
    let mut pos = 2;
    loop {
        // Markers may be preceded by any number of 0xFF fill bytes.
        while data.get(pos) == Some(&0xFF) && data.get(pos + 1) == Some(&0xFF) {
            pos += 1;
        }
        if data.get(pos) != Some(&0xFF) {
            return Err(HeaderError::NoJpegFrameHeader);
        }
        let marker = *data.get(pos + 1).ok_or(HeaderError::NoJpegFrameHeader)?;
        pos += 2;
        match marker {
            // Standalone markers carry no length.
            0x01 | 0xD0..=0xD7 => continue,
            // Start of scan or end of image before any frame header.
            0xDA | 0xD9 => return Err(HeaderError::NoJpegFrameHeader),
            _ => {}
        }
        let len = usize::from(be_u16(data, pos).ok_or(HeaderError::NoJpegFrameHeader)?);
        if len < 2 {
            return Err(HeaderError::NoJpegFrameHeader);
        }
        let is_sof = matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC);
        if is_sof {
            let height = be_u16(data, pos + 3).ok_or(HeaderError::NoJpegFrameHeader)?;
            let width = be_u16(data, pos + 5).ok_or(HeaderError::NoJpegFrameHeader)?;
            let components = *data.get(pos + 7).ok_or(HeaderError::NoJpegFrameHeader)?;
            if components != 3 {
                return Err(HeaderError::WrongJpegComponents { components });
            }
            return Ok((u32::from(width), u32::from(height)));
        }
        pos += len;
    }
}

fn be_u32(data: &[u8], at: usize) -> Option<u32> {
    let b = data.get(at..at.checked_add(4)?)?;
    Some(u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
}

fn be_u16(data: &[u8], at: usize) -> Option<u16> {
    let b = data.get(at..at.checked_add(2)?)?;
    Some(u16::from_be_bytes([b[0], b[1]]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_header(w: u32, h: u32, depth: u8, color: u8) -> Vec<u8> {
        let mut v = PNG_SIGNATURE.to_vec();
        v.extend_from_slice(&13u32.to_be_bytes());
        v.extend_from_slice(b"IHDR");
        v.extend_from_slice(&w.to_be_bytes());
        v.extend_from_slice(&h.to_be_bytes());
        v.extend_from_slice(&[depth, color, 0, 0, 0]);
        v
    }

    #[test]
    fn png_sizes_and_kinds() {
        assert_eq!(
            png(&png_header(640, 480, 8, 2), PngKind::Rgb8),
            Ok((640, 480))
        );
        assert_eq!(
            png(&png_header(64, 48, 16, 0), PngKind::Gray16),
            Ok((64, 48))
        );
        assert!(matches!(
            png(&png_header(64, 48, 8, 6), PngKind::Rgb8),
            Err(HeaderError::WrongPngKind { .. })
        ));
        assert_eq!(
            png(&png_header(1, 1, 8, 2)[..20], PngKind::Rgb8),
            Err(HeaderError::NotPng)
        );
        assert_eq!(png(b"GIF89a", PngKind::Rgb8), Err(HeaderError::NotPng));
    }

    #[test]
    fn jpeg_skips_segments_to_the_frame_header() {
        // SOI, APP0 (length 4, 2 bytes of data), fill byte, SOF0 for 3 components at 320x200.
        let data = [
            0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x04, 0xAA, 0xBB, 0xFF, 0xFF, 0xC0, 0x00, 0x11, 0x08,
            0x00, 0xC8, 0x01, 0x40, 0x03,
        ];
        assert_eq!(jpeg(&data), Ok((320, 200)));
        assert_eq!(jpeg(&data[..15]), Err(HeaderError::NoJpegFrameHeader));
        assert_eq!(
            jpeg(&[0xFF, 0xD8, 0xFF, 0xDA]),
            Err(HeaderError::NoJpegFrameHeader)
        );
        assert_eq!(jpeg(b"\x89PNG"), Err(HeaderError::NotJpeg));
        // A zero segment length must not loop forever.
        assert_eq!(
            jpeg(&[0xFF, 0xD8, 0xFF, 0xE0, 0, 0]),
            Err(HeaderError::NoJpegFrameHeader)
        );
    }
}
