//! The detector's data: every camera image of a dataset with its ground-truth boxes.
//!
//! Each step of each episode gives one image per camera that delivered a frame; its boxes are
//! the step's `BoxLabel`s for that camera, in image pixels (`[x0, y0, x1, y1)` pixel bounds are
//! the continuous box `[x0, x1] x [y0, y1]`). A box is *difficult* (ignored by training and by
//! the metric, as VOC ignores its difficult objects) when the object is barely seen by the
//! simulator's own visibility rule: fewer than 4 visible pixels or under 30 % of its unoccluded
//! extent.

use mvsa_domain::Dataset;

use super::DetectorError;
use super::map::GroundTruth;

/// Fewer visible pixels than this makes a box difficult (the simulator's visibility rule).
pub const MIN_VISIBLE_PX: u32 = 4;
/// A smaller visible fraction of the unoccluded extent makes a box difficult.
pub const MIN_VISIBLE_FRACTION: f32 = 0.3;

/// Detector classes of the built-in domains, in output order. The onion-sorting order is the
/// one `mvsa_model::onion_status::OnionStatusConfig` assumes by default (blemished 0,
/// unblemished 1, end-effector 2).
pub fn builtin_classes(domain: &str) -> Option<Vec<String>> {
    let names: &[&str] = match domain {
        "onion_sorting" => &["onion_blemished", "onion_unblemished", "hand"],
        "patrol" => &["robot"],
        _ => return None,
    };
    Some(names.iter().map(|s| (*s).to_owned()).collect())
}

/// One camera image and its boxes.
#[derive(Debug, Clone, PartialEq)]
pub struct DetImage {
    /// Dataset episode index.
    pub episode: usize,
    pub step: u64,
    /// Camera index (dataset order).
    pub camera: usize,
    pub width: u32,
    pub height: u32,
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    pub truth: Vec<GroundTruth>,
}

/// Reads every image of `episodes` with its boxes; box classes are indices into `classes`.
///
/// A box whose class is not in `classes` is an error (the class list does not fit the data).
pub fn load_images(
    dataset: &Dataset,
    classes: &[String],
    episodes: &[usize],
) -> Result<Vec<DetImage>, DetectorError> {
    let cameras = &dataset.meta().cameras;
    let mut images = Vec::new();
    for &e in episodes {
        let episode_id = dataset
            .episodes()
            .get(e)
            .map(|ep| ep.id.clone())
            .unwrap_or_default();
        for step in dataset.steps(e) {
            let step = step?;
            for (ci, frame) in step.frames.into_iter().enumerate() {
                let Some(frame) = frame else { continue };
                let Some(meta) = cameras.get(ci) else {
                    continue;
                };
                let boxes = step
                    .record
                    .cameras
                    .get(&meta.camera)
                    .map(|c| c.boxes.as_slice())
                    .unwrap_or_default();
                let mut truth = Vec::with_capacity(boxes.len());
                for b in boxes {
                    let class = classes.iter().position(|c| *c == b.class).ok_or_else(|| {
                        DetectorError::UnknownClass {
                            class: b.class.clone(),
                            classes: classes.to_vec(),
                            episode: episode_id.clone(),
                            step: step.record.step,
                            camera: meta.camera.clone(),
                        }
                    })?;
                    if b.x1 <= b.x0 || b.y1 <= b.y0 {
                        continue;
                    }
                    truth.push(GroundTruth {
                        class,
                        bbox: [b.x0 as f32, b.y0 as f32, b.x1 as f32, b.y1 as f32],
                        difficult: b.visible_px < MIN_VISIBLE_PX
                            || b.visible_fraction < MIN_VISIBLE_FRACTION,
                    });
                }
                images.push(DetImage {
                    episode: e,
                    step: step.record.step,
                    camera: ci,
                    width: frame.width,
                    height: frame.height,
                    rgb: frame.rgb,
                    truth,
                });
            }
        }
    }
    Ok(images)
}

/// Non-difficult boxes per class.
pub fn box_counts(images: &[DetImage], classes: usize) -> Vec<usize> {
    let mut counts = vec![0; classes];
    for g in images.iter().flat_map(|im| &im.truth) {
        if !g.difficult
            && let Some(c) = counts.get_mut(g.class)
        {
            *c += 1;
        }
    }
    counts
}
