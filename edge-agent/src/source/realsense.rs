//! An Intel RealSense RGB-D camera through librealsense2 (`mvsa-realsense`, loaded at run time).
//! Built with `--features realsense`.
//!
//! Streams colour RGB8 and depth Z16 at the requested size, depth aligned to colour, at the
//! smallest camera rate at or above the agent's, and at each tick takes the frame set
//! librealsense's pipeline hands out next (its queue is librealsense's, not bounded here). The
//! stamp is the host clock when the frame set is received, like every source's; depth units per
//! metre come from the device's depth scale and the intrinsics from the colour stream.

use std::path::Path;

use mvsa_domain::dataset::RgbdFrame;
use mvsa_proto::{CameraId, Intrinsics};
use mvsa_realsense::{Context, Library, Pipeline, StreamRequest, VideoFrame};

use super::{Captured, Source, SourceError, SourceInfo};

/// How long a tick waits for a frame set before counting the tick as skipped.
const FRAME_TIMEOUT_MS: u32 = 1000;
/// How long opening waits for the first frame set (the camera's auto-exposure settling).
const FIRST_FRAME_TIMEOUT_MS: u32 = 5000;
/// Frame rates RealSense colour and depth streams share.
const CAMERA_FPS: [u32; 5] = [6, 15, 30, 60, 90];

pub struct RealsenseSource {
    info: SourceInfo,
    // Dropped in this order: the pipeline stops before its context goes.
    pipeline: Pipeline,
    _context: Context,
}

impl std::fmt::Debug for RealsenseSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RealsenseSource")
            .field("camera", &self.info.camera)
            .field("device", self.pipeline.device())
            .finish_non_exhaustive()
    }
}

fn setup(e: mvsa_realsense::Error) -> SourceError {
    SourceError::Setup(format!("realsense source: {e}"))
}

impl RealsenseSource {
    /// Opens the device with serial number `serial` (else the first one) through the library
    /// at `library` (else `REALSENSE_DYLIB_PATH`, the cache, the system's).
    pub fn open(
        library: Option<&Path>,
        serial: Option<&str>,
        camera: &CameraId,
        width: u32,
        height: u32,
        fps: f64,
    ) -> Result<Self, SourceError> {
        let lib = Library::load(library).map_err(setup)?;
        let context = lib.context().map_err(setup)?;
        let camera_fps = CAMERA_FPS
            .into_iter()
            .find(|&r| f64::from(r) >= fps)
            .unwrap_or(CAMERA_FPS[CAMERA_FPS.len() - 1]);
        let mut pipeline = context
            .start(&StreamRequest {
                serial: serial.map(str::to_owned),
                width,
                height,
                fps: camera_fps,
            })
            .map_err(setup)?;
        let first = pipeline
            .wait(FIRST_FRAME_TIMEOUT_MS)
            .map_err(setup)?
            .ok_or_else(|| {
                SourceError::Setup(format!(
                    "realsense source: no frames within {FIRST_FRAME_TIMEOUT_MS} ms from {} {}",
                    pipeline.device().name,
                    pipeline.device().serial
                ))
            })?;
        let i = first.color.intrinsics().map_err(setup)?;
        let scale_m = pipeline.depth_scale_m();
        if !(scale_m.is_finite() && scale_m > 0.0) {
            return Err(SourceError::Setup(format!(
                "realsense source: device reports depth scale {scale_m} m"
            )));
        }
        tracing::info!(
            device = %pipeline.device().name,
            serial = %pipeline.device().serial,
            library = lib.path(),
            camera_fps,
            depth_scale_m = scale_m,
            "realsense streaming"
        );
        Ok(Self {
            info: SourceInfo {
                camera: camera.clone(),
                width: first.color.width,
                height: first.color.height,
                has_depth: true,
                depth_units_per_m: 1.0 / scale_m,
                intrinsics: Some(Intrinsics {
                    fx: i.fx,
                    fy: i.fy,
                    cx: i.ppx,
                    cy: i.ppy,
                }),
                recorded_fps: None,
                recording: false,
            },
            pipeline,
            _context: context,
        })
    }
}

/// Copies `height` rows of `row_bytes` from a strided frame; false if the frame is too small.
fn copy_rows(src: &VideoFrame, row_bytes: usize, out: &mut [u8]) -> bool {
    let (data, stride, h) = (src.data(), src.stride_bytes, src.height as usize);
    if row_bytes == 0 || stride < row_bytes || out.len() != row_bytes * h || data.len() < stride * h
    {
        return false;
    }
    for (row, dst) in out.chunks_exact_mut(row_bytes).enumerate() {
        dst.copy_from_slice(&data[row * stride..row * stride + row_bytes]);
    }
    true
}

/// Copies a strided little-endian Z16 frame into `out`; false if the frame is too small.
fn copy_depth(src: &VideoFrame, width: usize, out: &mut [u16]) -> bool {
    let (data, stride, h) = (src.data(), src.stride_bytes, src.height as usize);
    if width == 0 || stride < width * 2 || out.len() != width * h || data.len() < stride * h {
        return false;
    }
    for (row, dst) in out.chunks_exact_mut(width).enumerate() {
        let line = &data[row * stride..row * stride + width * 2];
        for (d, b) in dst.iter_mut().zip(line.chunks_exact(2)) {
            *d = u16::from_le_bytes([b[0], b[1]]);
        }
    }
    true
}

impl RealsenseSource {
    /// The device's serial number.
    pub fn serial(&self) -> &str {
        &self.pipeline.device().serial
    }
}

impl Source for RealsenseSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn capture(
        &mut self,
        _capture_ns: u64,
        frame: &mut RgbdFrame,
    ) -> Result<Captured, SourceError> {
        let set = match self.pipeline.wait(FRAME_TIMEOUT_MS) {
            Ok(Some(set)) => set,
            Ok(None) => {
                return Ok(Captured::Skipped {
                    cause: "device_timeout",
                    detail: format!("no frame set within {FRAME_TIMEOUT_MS} ms"),
                });
            }
            Err(e) => {
                return Ok(Captured::Skipped {
                    cause: "device_error",
                    detail: e.to_string(),
                });
            }
        };
        let capture_ns = crate::unix_now_ns();
        let (w, h) = (self.info.width, self.info.height);
        for f in [&set.color, &set.depth] {
            if f.width != w || f.height != h {
                return Ok(Captured::Skipped {
                    cause: "size_change",
                    detail: format!("frame is {}x{}, the stream is {w}x{h}", f.width, f.height),
                });
            }
        }
        frame.ensure_size(w, h);
        frame.depth_units_per_m = self.info.depth_units_per_m.round() as u32;
        if !copy_rows(&set.color, w as usize * 3, &mut frame.rgb)
            || !copy_depth(&set.depth, w as usize, &mut frame.depth)
        {
            return Ok(Captured::Skipped {
                cause: "bad_device_frame",
                detail: format!(
                    "colour {} or depth {} bytes too short for {w}x{h}",
                    set.color.data().len(),
                    set.depth.data().len()
                ),
            });
        }
        Ok(Captured::Frame { capture_ns })
    }
}

#[cfg(test)]
mod tests {
    use crate::{AgentError, Args, Config};

    /// With no camera attached (CI), the agent refuses to start and says why. Needs the library
    /// in the cache: skipped with a notice without it, unless `MVSA_REQUIRE_REALSENSE=1`.
    #[test]
    fn no_device_fails_at_start() {
        let env = mvsa_realsense::LookupEnv::from_process();
        let present = env
            .dylib_path
            .as_deref()
            .is_some_and(std::path::Path::is_file)
            || env.cache_path().is_file();
        if !present && std::env::var("MVSA_REQUIRE_REALSENSE").as_deref() != Ok("1") {
            println!(
                "skipped: librealsense is not in the cache; run `{}`",
                mvsa_realsense::SETUP_COMMAND
            );
            return;
        }
        let args = <Args as clap::Parser>::try_parse_from([
            "edge-agent",
            "--camera",
            "front",
            "--source",
            "realsense",
            "--width",
            "640",
            "--height",
            "480",
            "-m",
            "client",
            "-e",
            "tcp/127.0.0.1:1",
            "--no-multicast-scouting",
        ])
        .unwrap();
        let config = Config::from_args(&args).unwrap();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let err = rt
            .block_on(crate::run(config, std::future::pending()))
            .expect_err("no camera here");
        assert!(matches!(err, AgentError::Source(_)), "{err}");
        assert!(
            err.to_string().contains("no RealSense device found"),
            "{err}"
        );
    }
}
