//! The onion-sorting domain's onion status from detections, by the paper's rules.
//!
//! Per view (paper, Section IV-A): the onion detections are taken in descending confidence;
//! 1. no onion (blemished or unblemished class) with confidence >= 0.5 -> `unknown`;
//! 2. else the most confident onion whose distance to the end-effector (the hand detection) is
//!    less than 40 pixels -> its label;
//! 3. else the label of the onion closest to the end of the conveyor belt.
//!
//! Across views: every view `unknown` -> `unknown`; any view `blemished` -> `blemished` (a blemish
//! may show from one viewpoint only); otherwise `unblemished`.
//!
//! Choices the paper leaves open, all configuration ([`OnionStatusConfig`]):
//! - distance to the end-effector: between box centres by default (the paper's "Euclidean
//!   distance between the onion and the end-effector", read for boxes; it does not depend on how
//!   much of the hand is visible on one side). [`EefDistance::BoxGap`], the gap between the two
//!   boxes (0 when they overlap), is the alternative for detectors whose hand box is large;
//! - the end-effector is the most confident detection of the hand class with confidence
//!   >= `min_eef_confidence`; without one, rule 2 is skipped;
//! - the 40 px are at a reference image width of 640 px (SA-Net's 360x640 input and YOLOv5's
//!   640 px input, where the rule was stated) and scale linearly with the view's width;
//! - the end of the conveyor is set per view, in image coordinates: a point (as fractions of the
//!   width and height, so it holds at any resolution) or the belt's direction of travel.
//!
//! The 0.5 and the 40 px comparisons are as the paper states them: `>=` and strictly `<`.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::detect::{Detection, centre};

/// Why an onion-status configuration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OnionStatusError {
    #[error("onion status configuration: {field} must be {requirement}, got {value}")]
    Config {
        field: String,
        requirement: &'static str,
        value: String,
    },
}

/// The status of the onion under inspection; the names are the domain spec's `status` classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnionStatus {
    Blemished,
    Unblemished,
    Unknown,
}

impl OnionStatus {
    /// The class name in the domain spec.
    pub fn as_str(self) -> &'static str {
        match self {
            OnionStatus::Blemished => "blemished",
            OnionStatus::Unblemished => "unblemished",
            OnionStatus::Unknown => "unknown",
        }
    }

    /// Class index in a list of class names (the domain spec's `status` classes).
    pub fn class_index(self, classes: &[String]) -> Option<usize> {
        classes.iter().position(|c| c == self.as_str())
    }
}

/// Where the conveyor ends in one view's image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ConveyorEnd {
    /// A point, as fractions of the image width and height (`0, 0` top-left, `1, 1`
    /// bottom-right): the onion whose box centre is nearest to it is chosen.
    Point { x: f32, y: f32 },
    /// The belt's direction of travel in the image (any length but zero): the onion furthest
    /// along it is chosen.
    Direction { dx: f32, dy: f32 },
}

impl Default for ConveyorEnd {
    /// The middle of the right edge; set each view's own in the configuration.
    fn default() -> Self {
        ConveyorEnd::Point { x: 1.0, y: 0.5 }
    }
}

/// How the onion-to-end-effector distance is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EefDistance {
    /// Between the two boxes' centres.
    #[default]
    Centres,
    /// The shortest distance between the two boxes, zero when they overlap.
    BoxGap,
}

/// Thresholds and geometry of the rules; every field has the paper's value or a stated default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OnionStatusConfig {
    /// Detector class of a blemished onion (`onion_blemished`).
    pub blemished_class: usize,
    /// Detector class of an unblemished onion (`onion_unblemished`).
    pub unblemished_class: usize,
    /// Detector class of the end-effector (`hand`).
    pub eef_class: usize,
    /// An onion counts when its confidence is at least this (paper: 0.5).
    pub min_onion_confidence: f32,
    /// The end-effector counts when its confidence is at least this.
    pub min_eef_confidence: f32,
    /// An onion is at the end-effector when closer than this, in pixels of an image
    /// `reference_width_px` wide (paper: 40).
    pub eef_distance_px: f32,
    /// Image width at which `eef_distance_px` holds; other widths scale it linearly.
    pub reference_width_px: u32,
    pub eef_distance: EefDistance,
    /// The conveyor's end by view name.
    pub conveyor_end: BTreeMap<String, ConveyorEnd>,
    /// The conveyor's end for a view not in `conveyor_end`.
    pub default_conveyor_end: ConveyorEnd,
}

/// Reference width of the 40 px rule.
pub const REFERENCE_WIDTH_PX: u32 = 640;

impl Default for OnionStatusConfig {
    fn default() -> Self {
        Self {
            blemished_class: 0,
            unblemished_class: 1,
            eef_class: 2,
            min_onion_confidence: 0.5,
            min_eef_confidence: 0.5,
            eef_distance_px: 40.0,
            reference_width_px: REFERENCE_WIDTH_PX,
            eef_distance: EefDistance::Centres,
            conveyor_end: BTreeMap::new(),
            default_conveyor_end: ConveyorEnd::default(),
        }
    }
}

/// Which rule decided a view's status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// No onion confident enough: `unknown`.
    NoOnion,
    /// An onion at the end-effector.
    AtEndEffector,
    /// The onion closest to the conveyor's end.
    ClosestToConveyorEnd,
}

/// One view's status and what decided it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewStatus {
    pub status: OnionStatus,
    pub rule: Rule,
    /// The onion whose label was taken (`None` for [`Rule::NoOnion`]).
    pub onion: Option<Detection>,
}

impl OnionStatusConfig {
    /// Refuses thresholds outside `[0, 1]`, non-positive distances, a class used twice and a
    /// conveyor end that does not define a point or direction.
    pub fn validate(&self) -> Result<(), OnionStatusError> {
        let bad = |field: &str, requirement: &'static str, value: String| {
            Err(OnionStatusError::Config {
                field: field.to_owned(),
                requirement,
                value,
            })
        };
        for (field, v) in [
            ("min_onion_confidence", self.min_onion_confidence),
            ("min_eef_confidence", self.min_eef_confidence),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(field, "within 0..=1", v.to_string());
            }
        }
        if !(self.eef_distance_px.is_finite() && self.eef_distance_px > 0.0) {
            return bad(
                "eef_distance_px",
                "positive",
                self.eef_distance_px.to_string(),
            );
        }
        if self.reference_width_px == 0 {
            return bad("reference_width_px", "positive", "0".into());
        }
        let classes = [self.blemished_class, self.unblemished_class, self.eef_class];
        if classes[0] == classes[1] || classes[0] == classes[2] || classes[1] == classes[2] {
            return bad(
                "blemished_class, unblemished_class and eef_class",
                "three different classes",
                format!("{classes:?}"),
            );
        }
        let ends = self
            .conveyor_end
            .iter()
            .map(|(view, end)| (format!("conveyor_end.{view}"), end))
            .chain([(
                "default_conveyor_end".to_owned(),
                &self.default_conveyor_end,
            )]);
        for (field, end) in ends {
            let ok = match *end {
                ConveyorEnd::Point { x, y } => x.is_finite() && y.is_finite(),
                ConveyorEnd::Direction { dx, dy } => {
                    dx.is_finite() && dy.is_finite() && (dx != 0.0 || dy != 0.0)
                }
            };
            if !ok {
                return bad(
                    &field,
                    "a finite point or non-zero direction",
                    format!("{end:?}"),
                );
            }
        }
        Ok(())
    }

    /// The end-effector distance threshold for an image `width` pixels wide.
    pub fn eef_distance_for_width(&self, width: u32) -> f32 {
        self.eef_distance_px * width as f32 / self.reference_width_px.max(1) as f32
    }

    /// The conveyor's end in `view`.
    pub fn conveyor_end_for(&self, view: &str) -> &ConveyorEnd {
        self.conveyor_end
            .get(view)
            .unwrap_or(&self.default_conveyor_end)
    }

    /// [`view_status`] with the conveyor end configured for `view`.
    pub fn view_status(
        &self,
        view: &str,
        detections: &[Detection],
        width: u32,
        height: u32,
    ) -> ViewStatus {
        view_status(detections, width, height, self.conveyor_end_for(view), self)
    }

    fn label(&self, d: &Detection) -> OnionStatus {
        if d.class == self.blemished_class {
            OnionStatus::Blemished
        } else {
            OnionStatus::Unblemished
        }
    }
}

/// One view's status from its detections (boxes in the view's image pixels, `width x height`).
pub fn view_status(
    detections: &[Detection],
    width: u32,
    height: u32,
    conveyor_end: &ConveyorEnd,
    config: &OnionStatusConfig,
) -> ViewStatus {
    let mut onions: Vec<&Detection> = detections
        .iter()
        .filter(|d| {
            (d.class == config.blemished_class || d.class == config.unblemished_class)
                && d.score >= config.min_onion_confidence
        })
        .collect();
    // Stable: equal confidences keep the detector's order.
    onions.sort_by(|a, b| b.score.total_cmp(&a.score));
    if onions.is_empty() {
        return ViewStatus {
            status: OnionStatus::Unknown,
            rule: Rule::NoOnion,
            onion: None,
        };
    }
    let decided = |d: &Detection, rule| ViewStatus {
        status: config.label(d),
        rule,
        onion: Some(*d),
    };

    let eef = detections
        .iter()
        .filter(|d| d.class == config.eef_class && d.score >= config.min_eef_confidence)
        .max_by(|a, b| a.score.total_cmp(&b.score));
    if let Some(eef) = eef {
        let limit = config.eef_distance_for_width(width);
        let near = onions
            .iter()
            .find(|o| distance(&o.bbox, &eef.bbox, config.eef_distance) < limit);
        if let Some(o) = near {
            return decided(o, Rule::AtEndEffector);
        }
    }

    // Lower key = closer to the end; the first onion (most confident) wins ties.
    let key = |d: &Detection| -> f32 {
        let [cx, cy] = centre(&d.bbox);
        match *conveyor_end {
            ConveyorEnd::Point { x, y } => (cx - x * width as f32).hypot(cy - y * height as f32),
            ConveyorEnd::Direction { dx, dy } => -(cx * dx + cy * dy) / dx.hypot(dy),
        }
    };
    let mut best = onions[0];
    let mut best_key = key(best);
    for o in &onions[1..] {
        let k = key(o);
        if k < best_key {
            best = o;
            best_key = k;
        }
    }
    decided(best, Rule::ClosestToConveyorEnd)
}

/// Distance between two `[x0, y0, x1, y1]` boxes by `how`.
pub fn distance(a: &[f32; 4], b: &[f32; 4], how: EefDistance) -> f32 {
    match how {
        EefDistance::Centres => {
            let ([ax, ay], [bx, by]) = (centre(a), centre(b));
            (ax - bx).hypot(ay - by)
        }
        EefDistance::BoxGap => {
            let gx = (a[0].max(b[0]) - a[2].min(b[2])).max(0.0);
            let gy = (a[1].max(b[1]) - a[3].min(b[3])).max(0.0);
            gx.hypot(gy)
        }
    }
}

/// The status across views: all `unknown` (or no view) -> `unknown`, any `blemished` ->
/// `blemished`, otherwise `unblemished`. An absent view counts as `unknown`.
pub fn combine(views: &[OnionStatus]) -> OnionStatus {
    if views.contains(&OnionStatus::Blemished) {
        OnionStatus::Blemished
    } else if views.contains(&OnionStatus::Unblemished) {
        OnionStatus::Unblemished
    } else {
        OnionStatus::Unknown
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BLEM: usize = 0;
    const CLEAN: usize = 1;
    const HAND: usize = 2;
    const W: u32 = 640;
    const H: u32 = 480;

    /// A 20x20 box centred at `(x, y)`.
    fn at(class: usize, score: f32, x: f32, y: f32) -> Detection {
        Detection {
            class,
            score,
            bbox: [x - 10.0, y - 10.0, x + 10.0, y + 10.0],
        }
    }

    fn status(dets: &[Detection]) -> ViewStatus {
        let config = OnionStatusConfig::default();
        view_status(dets, W, H, &config.default_conveyor_end, &config)
    }

    #[test]
    fn no_detection_is_unknown() {
        let s = status(&[]);
        assert_eq!(
            (s.status, s.rule, s.onion),
            (OnionStatus::Unknown, Rule::NoOnion, None)
        );
    }

    #[test]
    fn onions_below_half_confidence_are_unknown_and_half_counts() {
        let s = status(&[at(BLEM, 0.49, 100.0, 100.0), at(HAND, 0.9, 100.0, 100.0)]);
        assert_eq!((s.status, s.rule), (OnionStatus::Unknown, Rule::NoOnion));
        // "0.5 or higher": exactly 0.5 is an onion.
        let s = status(&[at(BLEM, 0.5, 100.0, 100.0)]);
        assert_eq!(s.status, OnionStatus::Blemished);
    }

    #[test]
    fn a_hand_alone_is_unknown() {
        let s = status(&[at(HAND, 0.99, 300.0, 200.0), at(7, 0.99, 300.0, 200.0)]);
        assert_eq!(s.status, OnionStatus::Unknown);
    }

    #[test]
    fn the_onion_at_the_end_effector_is_taken() {
        // The blemished onion is closer to the conveyor end (right edge), but the clean one is
        // in the hand.
        let dets = [
            at(BLEM, 0.95, 630.0, 240.0),
            at(HAND, 0.8, 100.0, 100.0),
            at(CLEAN, 0.7, 110.0, 110.0),
        ];
        let s = status(&dets);
        assert_eq!(
            (s.status, s.rule),
            (OnionStatus::Unblemished, Rule::AtEndEffector)
        );
        assert_eq!(s.onion, Some(dets[2]));
    }

    #[test]
    fn of_several_onions_at_the_end_effector_the_most_confident_wins() {
        let dets = [
            at(HAND, 0.8, 100.0, 100.0),
            at(CLEAN, 0.6, 100.0, 101.0),
            at(BLEM, 0.9, 120.0, 100.0),
        ];
        let s = status(&dets);
        assert_eq!(
            (s.status, s.rule),
            (OnionStatus::Blemished, Rule::AtEndEffector)
        );
    }

    #[test]
    fn forty_pixels_is_not_less_than_forty() {
        let edge = [at(HAND, 0.8, 100.0, 100.0), at(BLEM, 0.9, 140.0, 100.0)];
        assert_eq!(status(&edge).rule, Rule::ClosestToConveyorEnd);
        let inside = [at(HAND, 0.8, 100.0, 100.0), at(BLEM, 0.9, 139.9, 100.0)];
        assert_eq!(status(&inside).rule, Rule::AtEndEffector);
        // Euclidean, not per axis: (30, 30) is 42.4 px away.
        let diagonal = [at(HAND, 0.8, 100.0, 100.0), at(BLEM, 0.9, 130.0, 130.0)];
        assert_eq!(status(&diagonal).rule, Rule::ClosestToConveyorEnd);
    }

    #[test]
    fn the_distance_scales_with_the_image_width() {
        let config = OnionStatusConfig::default();
        assert_eq!(config.eef_distance_for_width(640), 40.0);
        assert_eq!(config.eef_distance_for_width(160), 10.0);
        // 12 px apart: at the end-effector at 640 px wide, not at 160 px wide.
        let dets = [at(HAND, 0.8, 50.0, 50.0), at(BLEM, 0.9, 62.0, 50.0)];
        let end = ConveyorEnd::default();
        assert_eq!(
            view_status(&dets, 640, 480, &end, &config).rule,
            Rule::AtEndEffector
        );
        assert_eq!(
            view_status(&dets, 160, 96, &end, &config).rule,
            Rule::ClosestToConveyorEnd
        );
    }

    #[test]
    fn a_weak_hand_is_ignored() {
        let dets = [
            at(HAND, 0.3, 100.0, 100.0),
            at(CLEAN, 0.9, 100.0, 100.0),
            at(BLEM, 0.9, 600.0, 240.0),
        ];
        let s = status(&dets);
        assert_eq!(
            (s.status, s.rule),
            (OnionStatus::Blemished, Rule::ClosestToConveyorEnd)
        );
    }

    #[test]
    fn box_gap_distance_counts_overlapping_boxes_as_touching() {
        let config = OnionStatusConfig {
            eef_distance: EefDistance::BoxGap,
            ..OnionStatusConfig::default()
        };
        // A big hand box whose centre is 70 px from the onion's, but the boxes overlap.
        let hand = Detection {
            class: HAND,
            score: 0.9,
            bbox: [0.0, 0.0, 150.0, 150.0],
        };
        let dets = [
            hand,
            at(CLEAN, 0.9, 145.0, 75.0),
            at(BLEM, 0.8, 630.0, 240.0),
        ];
        let end = ConveyorEnd::default();
        assert_eq!(status(&dets).status, OnionStatus::Blemished);
        let s = view_status(&dets, W, H, &end, &config);
        assert_eq!(
            (s.status, s.rule),
            (OnionStatus::Unblemished, Rule::AtEndEffector)
        );
        assert_eq!(
            distance(
                &[0.0, 0.0, 10.0, 10.0],
                &[13.0, 14.0, 20.0, 20.0],
                EefDistance::BoxGap
            ),
            5.0
        );
    }

    #[test]
    fn otherwise_the_onion_nearest_the_conveyor_end_point_is_taken() {
        let dets = [
            at(CLEAN, 0.95, 320.0, 240.0),
            at(BLEM, 0.6, 600.0, 250.0),
            at(CLEAN, 0.9, 50.0, 240.0),
        ];
        let s = status(&dets);
        assert_eq!(
            (s.status, s.rule),
            (OnionStatus::Blemished, Rule::ClosestToConveyorEnd)
        );
        // The end at the left edge instead.
        let config = OnionStatusConfig::default();
        let left = ConveyorEnd::Point { x: 0.0, y: 0.5 };
        let s = view_status(&dets, W, H, &left, &config);
        assert_eq!(s.onion, Some(dets[2]));
        assert_eq!(s.status, OnionStatus::Unblemished);
    }

    #[test]
    fn a_conveyor_direction_picks_the_onion_furthest_along_it() {
        let config = OnionStatusConfig::default();
        let dets = [at(CLEAN, 0.9, 100.0, 400.0), at(BLEM, 0.9, 500.0, 100.0)];
        let down = ConveyorEnd::Direction { dx: 0.0, dy: 2.0 };
        assert_eq!(
            view_status(&dets, W, H, &down, &config).status,
            OnionStatus::Unblemished
        );
        let right = ConveyorEnd::Direction { dx: 1.0, dy: 0.0 };
        assert_eq!(
            view_status(&dets, W, H, &right, &config).status,
            OnionStatus::Blemished
        );
    }

    #[test]
    fn ties_at_the_conveyor_end_go_to_the_more_confident_onion() {
        let dets = [at(CLEAN, 0.7, 600.0, 240.0), at(BLEM, 0.8, 600.0, 240.0)];
        assert_eq!(status(&dets).status, OnionStatus::Blemished);
    }

    #[test]
    fn views_use_their_configured_conveyor_end() {
        let config: OnionStatusConfig = serde_json::from_str(
            r#"{"conveyor_end": {"top": {"kind": "point", "x": 0.0, "y": 0.0}}}"#,
        )
        .unwrap();
        config.validate().unwrap();
        let dets = [at(CLEAN, 0.9, 20.0, 20.0), at(BLEM, 0.9, 620.0, 240.0)];
        assert_eq!(
            config.view_status("top", &dets, W, H).status,
            OnionStatus::Unblemished
        );
        assert_eq!(
            config.view_status("front", &dets, W, H).status,
            OnionStatus::Blemished
        );
    }

    #[test]
    fn multi_view_combination() {
        use OnionStatus::{Blemished as B, Unblemished as U, Unknown as X};
        assert_eq!(combine(&[]), X);
        assert_eq!(combine(&[X, X, X]), X);
        assert_eq!(combine(&[X, U, X]), U);
        assert_eq!(combine(&[U, U, U]), U);
        assert_eq!(combine(&[U, B, U]), B);
        assert_eq!(combine(&[X, X, B]), B);
        assert_eq!(combine(&[B, B, B]), B);
    }

    #[test]
    fn defaults_are_the_papers_and_bad_config_is_named() {
        let config: OnionStatusConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(config, OnionStatusConfig::default());
        assert_eq!(
            (config.min_onion_confidence, config.eef_distance_px),
            (0.5, 40.0)
        );
        config.validate().unwrap();
        let same = OnionStatusConfig {
            eef_class: 0,
            ..OnionStatusConfig::default()
        };
        assert!(
            same.validate()
                .unwrap_err()
                .to_string()
                .contains("eef_class")
        );
        let mut still = OnionStatusConfig::default();
        still
            .conveyor_end
            .insert("side".into(), ConveyorEnd::Direction { dx: 0.0, dy: 0.0 });
        let err = still.validate().unwrap_err().to_string();
        assert!(err.contains("conveyor_end.side"), "{err}");
        let far = OnionStatusConfig {
            min_onion_confidence: 5.0,
            ..OnionStatusConfig::default()
        };
        assert!(far.validate().is_err());
        assert!(serde_json::from_str::<OnionStatusConfig>(r#"{"distance": 3}"#).is_err());
    }

    #[test]
    fn statuses_name_the_spec_classes() {
        let classes: Vec<String> = ["blemished", "unblemished", "unknown"]
            .iter()
            .map(|s| (*s).to_owned())
            .collect();
        assert_eq!(OnionStatus::Blemished.class_index(&classes), Some(0));
        assert_eq!(OnionStatus::Unknown.class_index(&classes), Some(2));
        assert_eq!(
            serde_json::to_string(&OnionStatus::Unblemished).unwrap(),
            r#""unblemished""#
        );
    }
}
