//! Replays one camera of a dataset in the project's format.

use std::path::Path;

use mvsa_domain::dataset::{Dataset, DatasetError, FrameEntry, RgbdFrame};
use mvsa_proto::{CameraId, Intrinsics};

use super::{Captured, Source, SourceError, SourceInfo};

#[derive(Debug)]
pub struct ReplaySource {
    info: SourceInfo,
    dataset: Dataset,
    camera_index: usize,
    /// (episode, position in that episode's index) in playback order.
    order: Vec<(usize, usize)>,
    next: usize,
    looping: bool,
    /// Every frame decoded up front (`--preload`), in playback order.
    preloaded: Option<Vec<RgbdFrame>>,
}

/// The most memory `--preload` may take.
const MAX_PRELOAD_BYTES: u64 = 2 << 30;

impl ReplaySource {
    /// Opens `root` (refusing a broken dataset with a message naming the file) and selects
    /// `camera`, optionally one episode.
    pub fn open(
        root: &Path,
        camera: &CameraId,
        episode: Option<&str>,
        looping: bool,
        preload: bool,
    ) -> Result<Self, SourceError> {
        let dataset = Dataset::open(root)?;
        let cameras = &dataset.meta().cameras;
        let camera_index = cameras
            .iter()
            .position(|c| c.camera == camera.as_str())
            .ok_or_else(|| {
                let known: Vec<&str> = cameras.iter().map(|c| c.camera.as_str()).collect();
                SourceError::Setup(format!(
                    "camera {camera:?} is not in the dataset (it has {}): {}",
                    known.join(", "),
                    root.display()
                ))
            })?;
        let meta = cameras[camera_index].clone();
        if let Some(id) = episode
            && !dataset.episodes().iter().any(|ep| ep.id == id)
        {
            let known: Vec<&str> = dataset.episodes().iter().map(|ep| ep.id.as_str()).collect();
            return Err(SourceError::Setup(format!(
                "no episode {id:?} in the dataset (it has {}): {}",
                known.join(", "),
                root.display()
            )));
        }
        let mut order = Vec::new();
        for (ei, ep) in dataset.episodes().iter().enumerate() {
            if episode.is_some_and(|id| id != ep.id) {
                continue;
            }
            order.extend((0..ep.frames[camera_index].len()).map(|fi| (ei, fi)));
        }
        if order.is_empty() {
            return Err(SourceError::Setup(format!(
                "no frames of camera {camera:?}{} in the dataset: {}",
                episode
                    .map(|e| format!(" in episode {e:?}"))
                    .unwrap_or_default(),
                root.display()
            )));
        }
        let stamps: Vec<i64> = order
            .iter()
            .map(|&(e, f)| dataset.episodes()[e].frames[camera_index][f].capture_ns)
            .collect();
        let info = SourceInfo {
            camera: camera.clone(),
            width: meta.width,
            height: meta.height,
            has_depth: dataset.episodes()[order[0].0].frames[camera_index][order[0].1]
                .depth
                .is_some(),
            depth_units_per_m: meta.depth_units_per_m as f32,
            intrinsics: meta.intrinsics.map(|k| Intrinsics {
                fx: k.fx as f32,
                fy: k.fy as f32,
                cx: k.cx as f32,
                cy: k.cy as f32,
            }),
            recorded_fps: recorded_fps(&stamps),
            recording: true,
        };
        let mut source = Self {
            info,
            dataset,
            camera_index,
            order,
            next: 0,
            looping,
            preloaded: None,
        };
        if preload {
            let bytes =
                source.order.len() as u64 * u64::from(meta.width) * u64::from(meta.height) * 5;
            if bytes > MAX_PRELOAD_BYTES {
                return Err(SourceError::Setup(format!(
                    "--preload would take {} MiB (limit {} MiB); replay from disk instead: {}",
                    bytes >> 20,
                    MAX_PRELOAD_BYTES >> 20,
                    root.display()
                )));
            }
            let frames = (0..source.order.len())
                .map(|at| source.dataset.load_frame(source.entry(at), camera_index))
                .collect::<Result<Vec<_>, _>>()?;
            source.preloaded = Some(frames);
        }
        Ok(source)
    }

    fn entry(&self, at: usize) -> &FrameEntry {
        let (e, f) = self.order[at];
        &self.dataset.episodes()[e].frames[self.camera_index][f]
    }
}

/// The median frame interval of increasing stamps, as a rate.
pub(crate) fn recorded_fps(stamps_ns: &[i64]) -> Option<f64> {
    let mut gaps: Vec<i64> = stamps_ns
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|g| *g > 0)
        .collect();
    if gaps.is_empty() {
        return None;
    }
    gaps.sort_unstable();
    Some(1e9 / gaps[gaps.len() / 2] as f64)
}

impl Source for ReplaySource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn capture(&mut self, capture_ns: u64, frame: &mut RgbdFrame) -> Result<Captured, SourceError> {
        if self.next >= self.order.len() {
            if !self.looping {
                return Ok(Captured::End);
            }
            self.next = 0;
        }
        let at = self.next;
        self.next += 1;
        if let Some(frames) = &self.preloaded {
            frame.clone_from(&frames[at]);
            return Ok(Captured::Frame { capture_ns });
        }
        let entry = self.entry(at).clone();
        match self.dataset.load_frame(&entry, self.camera_index) {
            Ok(loaded) => {
                *frame = loaded;
                Ok(Captured::Frame { capture_ns })
            }
            Err(e) => {
                // The reader checks each image against the camera's declared size.
                let cause = match &e {
                    DatasetError::Invalid { .. } => "size_change",
                    DatasetError::Io { .. } => "missing_file",
                    _ => "bad_file",
                };
                Ok(Captured::Skipped {
                    cause,
                    detail: e.to_string(),
                })
            }
        }
    }
}
