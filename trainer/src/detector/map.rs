//! Average precision at one IoU threshold, per class, over a set of images: the PASCAL VOC
//! (2010 and later) definition with all-point interpolation.
//!
//! Per class, every detection of every image is ranked by score (best first, ties in input
//! order). Walking down the ranking, a detection is matched to the ground-truth box of its class
//! in its image with which it has the highest IoU; when that IoU is at least the threshold it is
//! a true positive if the box is not yet taken, else a false positive (a duplicate). A detection
//! whose best box is "difficult" is ignored (neither true nor false positive), and difficult
//! boxes do not count towards recall. Below the threshold it is a false positive. AP is the area
//! under the precision-recall curve after precision is made monotonically decreasing
//! (`precision(r) = max_{r' >= r} precision(r')`), summed at every recall change.
//!
//! A class with no (non-difficult) ground truth has no AP (`None`); the mean is over the classes
//! that have one.

use mvsa_model::detect::{Detection, iou};
use serde::{Deserialize, Serialize};

/// The IoU a detection needs with a ground-truth box to count: mAP@0.5.
pub const MAP_IOU: f32 = 0.5;

/// A ground-truth box in image pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    pub class: usize,
    /// `[x0, y0, x1, y1]`.
    pub bbox: [f32; 4],
    /// Ignored by the metric (VOC's `difficult`): neither missed nor matched.
    pub difficult: bool,
}

/// One image's detections and ground truth.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageResult {
    pub detections: Vec<Detection>,
    pub truth: Vec<GroundTruth>,
}

/// The metric of one class.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClassAp {
    /// Average precision; `None` when the class has no non-difficult ground truth.
    pub ap: Option<f64>,
    /// Non-difficult ground-truth boxes.
    pub ground_truth: usize,
    /// Detections of the class (every score).
    pub detections: usize,
    /// Precision and recall of the detections scoring strictly above `threshold` (the
    /// operating point), `None` when undefined (no such detection; no ground truth).
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub threshold: f32,
}

/// AP of every class `0..classes` at IoU `iou_threshold`; precision and recall also at the
/// operating point `score_threshold`. Detections of a class index `>= classes` are ignored.
pub fn average_precision(
    images: &[ImageResult],
    classes: usize,
    iou_threshold: f32,
    score_threshold: f32,
) -> Vec<ClassAp> {
    (0..classes)
        .map(|c| class_ap(images, c, iou_threshold, score_threshold))
        .collect()
}

/// The mean of the defined APs; `None` when no class has one.
pub fn mean_ap(per_class: &[ClassAp]) -> Option<f64> {
    let defined: Vec<f64> = per_class.iter().filter_map(|c| c.ap).collect();
    if defined.is_empty() {
        None
    } else {
        Some(defined.iter().sum::<f64>() / defined.len() as f64)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    True,
    False,
    Ignored,
}

fn class_ap(images: &[ImageResult], class: usize, iou_threshold: f32, score: f32) -> ClassAp {
    let truth: Vec<Vec<&GroundTruth>> = images
        .iter()
        .map(|im| im.truth.iter().filter(|g| g.class == class).collect())
        .collect();
    let positives = truth.iter().flatten().filter(|g| !g.difficult).count();
    // (score, image, detection box), best first; the sort is stable, so ties keep input order.
    let mut ranked: Vec<(f32, usize, [f32; 4])> = images
        .iter()
        .enumerate()
        .flat_map(|(i, im)| {
            im.detections
                .iter()
                .filter(|d| d.class == class)
                .map(move |d| (d.score, i, d.bbox))
        })
        .collect();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut taken: Vec<Vec<bool>> = truth.iter().map(|t| vec![false; t.len()]).collect();
    let mut outcomes = Vec::with_capacity(ranked.len());
    for &(s, i, bbox) in &ranked {
        let best = truth[i]
            .iter()
            .enumerate()
            .map(|(k, g)| (k, iou(&bbox, &g.bbox)))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        let outcome = match best {
            Some((k, o)) if o >= iou_threshold => {
                if truth[i][k].difficult {
                    Outcome::Ignored
                } else if taken[i][k] {
                    Outcome::False
                } else {
                    taken[i][k] = true;
                    Outcome::True
                }
            }
            _ => Outcome::False,
        };
        outcomes.push((s, outcome));
    }
    let detections = ranked.len();
    if positives == 0 {
        return ClassAp {
            ap: None,
            ground_truth: 0,
            detections,
            precision: None,
            recall: None,
            threshold: score,
        };
    }
    // The precision-recall curve, one point per counted detection.
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut recall = Vec::with_capacity(outcomes.len());
    let mut precision = Vec::with_capacity(outcomes.len());
    let (mut tp_at, mut fp_at) = (0usize, 0usize);
    for &(s, o) in &outcomes {
        match o {
            Outcome::True => tp += 1,
            Outcome::False => fp += 1,
            Outcome::Ignored => continue,
        }
        if s > score {
            (tp_at, fp_at) = (tp, fp);
        }
        recall.push(tp as f64 / positives as f64);
        precision.push(tp as f64 / (tp + fp) as f64);
    }
    ClassAp {
        ap: Some(all_point_ap(&recall, &precision)),
        ground_truth: positives,
        detections,
        precision: (tp_at + fp_at > 0).then(|| tp_at as f64 / (tp_at + fp_at) as f64),
        recall: Some(tp_at as f64 / positives as f64),
        threshold: score,
    }
}

/// VOC all-point interpolated AP of a precision-recall curve (recall non-decreasing).
pub fn all_point_ap(recall: &[f64], precision: &[f64]) -> f64 {
    let mut r = Vec::with_capacity(recall.len() + 2);
    let mut p = Vec::with_capacity(precision.len() + 2);
    r.push(0.0);
    p.push(0.0);
    r.extend_from_slice(recall);
    p.extend_from_slice(precision);
    r.push(1.0);
    p.push(0.0);
    for i in (0..p.len() - 1).rev() {
        p[i] = p[i].max(p[i + 1]);
    }
    (1..r.len())
        .filter(|&i| r[i] != r[i - 1])
        .map(|i| (r[i] - r[i - 1]) * p[i])
        .sum()
}
