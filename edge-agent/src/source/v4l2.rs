//! A V4L2 webcam (RGB only: depth is absent). Built with `--features v4l2`.
//!
//! Asks the driver for YUYV (or accepts MJPG) at the requested size and the agent's rate, and
//! converts each frame to RGB8. The stamp is the host clock at dequeue, like every source's.
//!
//! A tick waits at most [`FRAME_TIMEOUT`] for a frame (without a timeout a stalled device would
//! hold the capture thread forever); an unplugged device fails each tick at once (ENODEV) until
//! the agent reopens it (`source::reopen`).

use std::path::Path;
use std::time::Duration;

use mvsa_domain::dataset::RgbdFrame;
use mvsa_proto::CameraId;
use v4l::buffer::Type;
use v4l::io::mmap::Stream;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::video::Capture;
use v4l::{Device, FourCC};

use super::{Captured, Source, SourceError, SourceInfo};

/// How long a tick waits for a frame before counting the tick as skipped.
const FRAME_TIMEOUT: Duration = Duration::from_secs(1);
/// `ENODEV`: the device is gone (unplugged).
const ENODEV: i32 = 19;

pub struct V4l2Source {
    info: SourceInfo,
    /// Always `Some` until dropped, stopped by hand then (see the `Drop` impl).
    stream: Option<Stream<'static>>,
    fourcc: FourCC,
    stride: usize,
}

impl std::fmt::Debug for V4l2Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Source")
            .field("camera", &self.info.camera)
            .finish_non_exhaustive()
    }
}

const YUYV: &[u8; 4] = b"YUYV";
const MJPG: &[u8; 4] = b"MJPG";

impl V4l2Source {
    pub fn open(
        device: &Path,
        camera: &CameraId,
        width: u32,
        height: u32,
        fps: f64,
    ) -> Result<Self, SourceError> {
        let setup = |what: &str, e: std::io::Error| {
            SourceError::Setup(format!("{what}: {e}: {}", device.display()))
        };
        let dev = Device::with_path(device).map_err(|e| setup("cannot open video device", e))?;
        let mut fmt = dev
            .format()
            .map_err(|e| setup("cannot read the device format", e))?;
        fmt.width = width;
        fmt.height = height;
        fmt.fourcc = FourCC::new(YUYV);
        let fmt = dev
            .set_format(&fmt)
            .map_err(|e| setup("cannot set the device format", e))?;
        if fmt.fourcc != FourCC::new(YUYV) && fmt.fourcc != FourCC::new(MJPG) {
            return Err(SourceError::Setup(format!(
                "device offers {} but this source reads YUYV or MJPG: {}",
                fmt.fourcc,
                device.display()
            )));
        }
        // Ask for the agent's rate so the driver does not queue stale frames; not every
        // driver honours it, and two buffers bound the staleness where it does not.
        let _ = dev.set_params(&v4l::video::capture::Parameters::with_fps(
            fps.round().max(1.0) as u32,
        ));
        let mut stream = Stream::with_buffers(&dev, Type::VideoCapture, 2)
            .map_err(|e| setup("cannot start streaming", e))?;
        stream.set_timeout(FRAME_TIMEOUT);
        Ok(Self {
            info: SourceInfo {
                camera: camera.clone(),
                width: fmt.width,
                height: fmt.height,
                has_depth: false,
                depth_units_per_m: 1000.0,
                intrinsics: None,
                recorded_fps: None,
                recording: false,
            },
            stream: Some(stream),
            fourcc: fmt.fourcc,
            stride: fmt.stride as usize,
        })
    }
}

/// BT.601 limited-range YUYV (4:2:2) to RGB8.
fn yuyv_to_rgb(src: &[u8], width: usize, height: usize, stride: usize, rgb: &mut [u8]) -> bool {
    if stride < width * 2
        || src.len() < stride * (height.saturating_sub(1)) + width * 2
        || rgb.len() != width * height * 3
    {
        return false;
    }
    let convert = |y: u8, u: i32, v: i32| {
        let c = (i32::from(y) - 16) * 298;
        let clamp = |x: i32| ((x + 128) >> 8).clamp(0, 255) as u8;
        [
            clamp(c + 409 * v),
            clamp(c - 100 * u - 208 * v),
            clamp(c + 516 * u),
        ]
    };
    for row in 0..height {
        let line = &src[row * stride..row * stride + width * 2];
        let out = &mut rgb[row * width * 3..(row + 1) * width * 3];
        for (pair, px) in line.chunks_exact(4).zip(out.chunks_exact_mut(6)) {
            let (u, v) = (i32::from(pair[1]) - 128, i32::from(pair[3]) - 128);
            px[..3].copy_from_slice(&convert(pair[0], u, v));
            px[3..].copy_from_slice(&convert(pair[2], u, v));
        }
    }
    true
}

impl Source for V4l2Source {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn capture(&mut self, capture_ns: u64, frame: &mut RgbdFrame) -> Result<Captured, SourceError> {
        let (w, h) = (self.info.width, self.info.height);
        let Some(stream) = self.stream.as_mut() else {
            return Ok(Captured::Skipped {
                cause: "device_error",
                detail: "the stream is closed".into(),
            });
        };
        let (buf, meta) = match stream.next() {
            Ok(next) => next,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                return Ok(Captured::Skipped {
                    cause: "device_timeout",
                    detail: format!("no frame within {} ms", FRAME_TIMEOUT.as_millis()),
                });
            }
            Err(e) => {
                return Ok(Captured::Skipped {
                    cause: "device_error",
                    detail: e.to_string(),
                });
            }
        };
        let data = &buf[..(meta.bytesused as usize).min(buf.len())];
        frame.ensure_size(w, h);
        frame.depth.clear();
        let ok = if self.fourcc == FourCC::new(MJPG) {
            match image::load_from_memory_with_format(data, image::ImageFormat::Jpeg) {
                Ok(img) if img.width() == w && img.height() == h => {
                    frame.rgb.copy_from_slice(img.into_rgb8().as_raw());
                    true
                }
                _ => false,
            }
        } else {
            yuyv_to_rgb(data, w as usize, h as usize, self.stride, &mut frame.rgb)
        };
        if !ok {
            return Ok(Captured::Skipped {
                cause: "bad_device_frame",
                detail: format!(
                    "{} bytes of {} could not be converted at {w}x{h}",
                    data.len(),
                    self.fourcc
                ),
            });
        }
        Ok(Captured::Frame { capture_ns })
    }
}

impl Drop for V4l2Source {
    /// v4l's stream stops streaming when dropped and panics if that fails for any reason but
    /// ENODEV (an unplugged device). Stopped here first: stopping twice is allowed, so after a
    /// stop that worked or met ENODEV the drop's own stop cannot panic. After any other failure
    /// its buffers and file are left to the process rather than panicking the capture thread.
    fn drop(&mut self) {
        let Some(mut stream) = self.stream.take() else {
            return;
        };
        match stream.stop() {
            Err(e) if e.raw_os_error() != Some(ENODEV) => {
                tracing::warn!(
                    camera = %self.info.camera,
                    "the video device did not stop streaming, its buffers are left open: {e}"
                );
                std::mem::forget(stream);
            }
            _ => drop(stream),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuyv_grey_and_colour() {
        // Two pixels: black and white (Y 16 and 235), neutral chroma.
        let mut rgb = [0u8; 6];
        assert!(yuyv_to_rgb(&[16, 128, 235, 128], 2, 1, 4, &mut rgb));
        assert_eq!(rgb, [0, 0, 0, 255, 255, 255]);
        // Strong V gives red.
        assert!(yuyv_to_rgb(&[81, 90, 81, 240], 2, 1, 4, &mut rgb));
        assert!(rgb[0] > 200 && rgb[1] < 60 && rgb[2] < 60, "{rgb:?}");
        // A short buffer is refused, not read past.
        assert!(!yuyv_to_rgb(&[0; 3], 2, 1, 4, &mut rgb));
    }
}
