//! Each expert's reference colour for the trackers' appearance rule
//! (`mvsa_model::track::InitialAssignment::Appearance`), measured on the dataset's labelled boxes
//! with the same [`box_colour`] the fusion server applies to its detections, and written into
//! the detector card as its recommended tracking configuration (`mvsa-trainer expert-colours`).
//!
//! The references are the mean colour of each expert's training boxes. `max_distance` is half
//! the smallest distance between two references, so a box is claimed only by a reference it is
//! clearly nearest to. The held-out boxes score the rule: the fraction claimed by their own
//! expert, by another (an identity error), or by none (left to the motion model).

use std::collections::BTreeMap;
use std::path::Path;

use mvsa_domain::{Dataset, DomainSpec};
use mvsa_model::track::{InitialAssignment, TrackingConfig, box_colour};
use serde::{Deserialize, Serialize};

use super::DetectorError;

/// Boxes smaller than this many visible pixels are skipped: a sliver at the image edge is mostly
/// background.
pub const MIN_VISIBLE_PX: u32 = 40;

/// What was measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdentityReport {
    /// Per expert, the mean chromaticity of its training boxes.
    pub colours: BTreeMap<String, [f32; 3]>,
    pub max_distance: f32,
    pub training_boxes: usize,
    pub held_out_boxes: usize,
    /// Of the held-out boxes: claimed by their own expert, by another, by none.
    pub held_out_own: usize,
    pub held_out_other: usize,
    pub held_out_none: usize,
}

impl IdentityReport {
    /// The tracking configuration the card recommends.
    pub fn tracking(&self) -> TrackingConfig {
        let mut t = TrackingConfig::default();
        t.default.initial = InitialAssignment::Appearance {
            colours: self.colours.clone(),
            max_distance: self.max_distance,
        };
        t
    }
}

/// `(expert, colour)` of every labelled expert box with enough visible pixels in `episodes`.
fn expert_box_colours(
    dataset: &Dataset,
    spec: &DomainSpec,
    episodes: &[usize],
) -> Result<Vec<(usize, [f32; 3])>, DetectorError> {
    let cameras = dataset.meta().camera_names();
    let mut out = Vec::new();
    for &e in episodes {
        for step in dataset.steps(e) {
            let step = step?;
            for (view, frame) in step.frames.iter().enumerate() {
                let (Some(frame), Some(camera)) = (frame, cameras.get(view)) else {
                    continue;
                };
                let Some(labels) = step.record.cameras.get(camera) else {
                    continue;
                };
                for b in &labels.boxes {
                    let Some(expert) =
                        b.id.as_deref()
                            .and_then(|id| spec.experts.names.iter().position(|n| n == id))
                    else {
                        continue;
                    };
                    if b.visible_px < MIN_VISIBLE_PX {
                        continue;
                    }
                    let bbox = [b.x0 as f32, b.y0 as f32, b.x1 as f32, b.y1 as f32];
                    if let Some(c) = box_colour(&frame.rgb, frame.width, frame.height, bbox) {
                        out.push((expert, c));
                    }
                }
            }
        }
    }
    Ok(out)
}

fn distance(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>().sqrt()
}

/// Measures the references on `train` episodes and scores them on `held_out` ones.
pub fn measure(
    dataset: &Dataset,
    spec: &DomainSpec,
    train: &[usize],
    held_out: &[usize],
) -> Result<IdentityReport, DetectorError> {
    let names = &spec.experts.names;
    let config = |reason: String| DetectorError::Config {
        field: "expert colours",
        reason,
    };
    if names.len() < 2 {
        return Err(config(format!(
            "domain {} has one expert; identity needs several",
            spec.name
        )));
    }
    let training = expert_box_colours(dataset, spec, train)?;
    let mut sums = vec![([0.0f64; 3], 0usize); names.len()];
    for (e, c) in &training {
        for (sum, v) in sums[*e].0.iter_mut().zip(c) {
            *sum += f64::from(*v);
        }
        sums[*e].1 += 1;
    }
    let mut colours = BTreeMap::new();
    for (name, (sum, n)) in names.iter().zip(&sums) {
        if *n == 0 {
            return Err(config(format!(
                "expert {name} has no labelled box of at least {MIN_VISIBLE_PX} visible pixels in the training episodes"
            )));
        }
        colours.insert(name.clone(), sum.map(|v| (v / *n as f64) as f32));
    }
    let refs: Vec<[f32; 3]> = names.iter().map(|n| colours[n]).collect();
    let mut closest = f32::INFINITY;
    for i in 0..refs.len() {
        for j in i + 1..refs.len() {
            closest = closest.min(distance(&refs[i], &refs[j]));
        }
    }
    if closest.is_nan() || closest <= 1e-3 {
        return Err(config(format!(
            "the experts' mean colours are indistinguishable ({colours:?}); use another initial assignment"
        )));
    }
    let max_distance = closest / 2.0;
    let held = expert_box_colours(dataset, spec, held_out)?;
    let (mut own, mut other, mut none) = (0, 0, 0);
    for (e, c) in &held {
        let nearest = refs
            .iter()
            .enumerate()
            .map(|(k, r)| (distance(c, r), k))
            .filter(|(d, _)| *d <= max_distance)
            .min_by(|a, b| a.0.total_cmp(&b.0));
        match nearest {
            Some((_, k)) if k == *e => own += 1,
            Some(_) => other += 1,
            None => none += 1,
        }
    }
    Ok(IdentityReport {
        colours,
        max_distance,
        training_boxes: training.len(),
        held_out_boxes: held.len(),
        held_out_own: own,
        held_out_other: other,
        held_out_none: none,
    })
}

/// Writes `tracking` (the recommendation) and `identity` (the measurement) into the card in
/// `dir`, keeping every other field as it is.
pub fn write_into_card(dir: &Path, report: &IdentityReport) -> Result<(), DetectorError> {
    let mut card = super::DetectorCard::read(dir)?;
    card.tracking = Some(report.tracking());
    card.identity = Some(report.clone());
    let path = dir.join(super::CARD_FILE);
    let text = serde_json::to_string_pretty(&card)?;
    crate::write_atomic(&path, (text + "\n").as_bytes())
        .map_err(|source| DetectorError::Io { path, source })
}
