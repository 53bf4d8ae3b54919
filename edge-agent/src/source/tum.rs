//! Replays a TUM RGB-D benchmark folder: `rgb.txt` and `depth.txt` list `timestamp path` lines,
//! RGB is 8-bit colour PNG, depth 16-bit PNG at 5000 units per metre.

use std::path::{Path, PathBuf};

use mvsa_domain::dataset::RgbdFrame;
use mvsa_proto::CameraId;

use super::{Captured, Source, SourceError, SourceInfo, check_size};

/// TUM RGB-D stores depth at 5000 units per metre.
pub const TUM_DEPTH_UNITS_PER_M: f32 = 5000.0;
/// Largest gap between an RGB image and the depth image paired with it.
const MAX_PAIR_GAP_S: f64 = 0.02;

#[derive(Debug)]
pub struct TumSource {
    info: SourceInfo,
    /// RGB file and, where one lies within [`MAX_PAIR_GAP_S`], its depth file.
    pairs: Vec<(PathBuf, Option<PathBuf>)>,
    next: usize,
    looping: bool,
}

/// Parses a TUM list file: `#` comments, then `timestamp relative/path` per line.
fn read_list(root: &Path, name: &str) -> Result<Vec<(f64, PathBuf)>, SourceError> {
    let path = root.join(name);
    let text = std::fs::read_to_string(&path).map_err(|e| {
        SourceError::Setup(format!("cannot read TUM list ({e}): {}", path.display()))
    })?;
    let mut entries = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(stamp), Some(file), None) = (parts.next(), parts.next(), parts.next()) else {
            return Err(SourceError::Setup(format!(
                "line {} is not `timestamp path`: {}",
                i + 1,
                path.display()
            )));
        };
        let stamp: f64 = stamp.parse().map_err(|_| {
            SourceError::Setup(format!(
                "line {}: bad timestamp {stamp:?}: {}",
                i + 1,
                path.display()
            ))
        })?;
        if entries
            .last()
            .is_some_and(|(prev, _): &(f64, PathBuf)| stamp < *prev)
        {
            return Err(SourceError::Setup(format!(
                "line {}: timestamps go backwards: {}",
                i + 1,
                path.display()
            )));
        }
        entries.push((stamp, root.join(file)));
    }
    if entries.is_empty() {
        return Err(SourceError::Setup(format!(
            "no entries: {}",
            path.display()
        )));
    }
    Ok(entries)
}

fn load_rgb(path: &Path) -> Result<image::RgbImage, String> {
    Ok(image::open(path)
        .map_err(|e| format!("{e}: {}", path.display()))?
        .into_rgb8())
}

fn load_depth(path: &Path) -> Result<image::ImageBuffer<image::Luma<u16>, Vec<u16>>, String> {
    let img = image::open(path).map_err(|e| format!("{e}: {}", path.display()))?;
    match img {
        image::DynamicImage::ImageLuma16(d) => Ok(d),
        other => Err(format!(
            "depth image is {:?}, not 16-bit grayscale: {}",
            other.color(),
            path.display()
        )),
    }
}

impl TumSource {
    pub fn open(root: &Path, camera: &CameraId, looping: bool) -> Result<Self, SourceError> {
        let rgb = read_list(root, "rgb.txt")?;
        let depth = match root.join("depth.txt").exists() {
            true => read_list(root, "depth.txt")?,
            false => Vec::new(),
        };
        let mut pairs = Vec::with_capacity(rgb.len());
        let mut d = 0;
        for (stamp, file) in &rgb {
            // Both lists are sorted: walk depth forward to the nearest stamp.
            while d + 1 < depth.len()
                && (depth[d + 1].0 - stamp).abs() <= (depth[d].0 - stamp).abs()
            {
                d += 1;
            }
            let paired = depth
                .get(d)
                .filter(|(ds, _)| (ds - stamp).abs() <= MAX_PAIR_GAP_S)
                .map(|(_, p)| p.clone());
            pairs.push((file.clone(), paired));
        }
        let first = load_rgb(&pairs[0].0)
            .map_err(|e| SourceError::Setup(format!("first RGB image: {e}")))?;
        let stamps: Vec<i64> = rgb.iter().map(|(s, _)| (s * 1e9) as i64).collect();
        let info = SourceInfo {
            camera: camera.clone(),
            width: first.width(),
            height: first.height(),
            has_depth: !depth.is_empty(),
            depth_units_per_m: TUM_DEPTH_UNITS_PER_M,
            intrinsics: None,
            recorded_fps: super::replay::recorded_fps(&stamps),
            recording: true,
        };
        Ok(Self {
            info,
            pairs,
            next: 0,
            looping,
        })
    }
}

impl Source for TumSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn capture(&mut self, capture_ns: u64, frame: &mut RgbdFrame) -> Result<Captured, SourceError> {
        if self.next >= self.pairs.len() {
            if !self.looping {
                return Ok(Captured::End);
            }
            self.next = 0;
        }
        let (rgb_path, depth_path) = self.pairs[self.next].clone();
        self.next += 1;
        let skipped = |cause: &'static str, detail: String| Ok(Captured::Skipped { cause, detail });
        let rgb = match load_rgb(&rgb_path) {
            Ok(img) => img,
            Err(e) => return skipped("bad_file", e),
        };
        let (w, h) = rgb.dimensions();
        let mut loaded = RgbdFrame {
            width: w,
            height: h,
            rgb: rgb.into_raw(),
            depth: vec![0; w as usize * h as usize],
            depth_units_per_m: TUM_DEPTH_UNITS_PER_M as u32,
        };
        if let Some(skip) = check_size(&self.info, &loaded, &rgb_path) {
            return Ok(skip);
        }
        if self.info.has_depth {
            let Some(depth_path) = depth_path else {
                return skipped(
                    "missing_depth",
                    format!("no depth image within 20 ms of {}", rgb_path.display()),
                );
            };
            match load_depth(&depth_path) {
                Ok(d) if d.dimensions() == (w, h) => loaded.depth = d.into_raw(),
                Ok(d) => {
                    return skipped(
                        "size_change",
                        format!(
                            "depth is {:?}, rgb {w}x{h}: {}",
                            d.dimensions(),
                            depth_path.display()
                        ),
                    );
                }
                Err(e) => return skipped("bad_file", e),
            }
        }
        *frame = loaded;
        Ok(Captured::Frame { capture_ns })
    }
}
