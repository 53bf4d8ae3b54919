//! Keeping several experts' identities across frames for the masking paradigm: which detected
//! box is `robot_a` and which is `robot_b`.
//!
//! One [`Tracker`] per view; the experts are the domain spec's fixed list, each with at most one
//! track. Per frame:
//! 1. every track predicts its box by constant velocity (its last box moved by its velocity
//!    times the frames since it was seen);
//! 2. detections are matched to tracks greedily, cheapest pair first, with
//!    `cost = (1 - IoU(predicted, detected)) + centre distance / predicted box diagonal`; a pair
//!    is allowed only when the IoU is at least `min_iou` or the centres are within
//!    `max_centre_distance` diagonals. With a handful of experts greedy matching is as good as
//!    the Hungarian method in practice and has no ties to break arbitrarily: equal costs keep
//!    the expert order;
//! 3. a matched track takes the detected box and updates its velocity (exponential smoothing of
//!    the measured displacement per frame); an unmatched one coasts, and is dropped once it has
//!    been missed for more than `max_missed_frames` frames in a row;
//! 4. a detection left over goes to a free expert (one without a track) by the configured
//!    [`InitialAssignment`]: left to right in the expert list's order, or the free expert whose
//!    configured start position is nearest.
//!
//! An expert without a detection this frame (coasting or without a track) gets `None`: the
//! server reports `unknown` for it, as the paper does when YOLOv5 misses a robot. Identity across
//! views comes from each view's own initial assignment (the start positions are per view);
//! there is no cross-view geometry.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::detect::{Detection, centre, iou};

/// Why a tracker could not be built or updated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackError {
    #[error("a tracker needs at least one expert")]
    NoExperts,
    #[error("expert {0:?} is listed twice")]
    DuplicateExpert(String),
    #[error("tracker configuration: {field} must be {requirement}, got {value}")]
    Config {
        field: String,
        requirement: &'static str,
        value: String,
    },
    #[error(
        "tracker configuration names view {view:?}, which the domain does not have (views: {known})"
    )]
    UnknownView { view: String, known: String },
    #[error("view index {view} is out of range ({views} views)")]
    ViewIndex { view: usize, views: usize },
}

/// How a detection no track claimed gets an expert.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum InitialAssignment {
    /// New detections, ordered by box centre x (then y), go to the free experts in the order of
    /// the expert list: at the start, the leftmost box is the first expert.
    LeftToRight,
    /// Each expert's start position in this view, in image pixels `[x, y]`; new detections go
    /// to free experts nearest pair first.
    NearestStart {
        positions: BTreeMap<String, [f32; 2]>,
    },
}

/// Tracker thresholds; every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerConfig {
    /// Detector class of an expert (`robot`); `None` takes every detection.
    pub class: Option<usize>,
    /// Detections below this confidence are ignored.
    pub min_score: f32,
    /// A detection must be at least this confident to start a track.
    pub new_track_min_score: f32,
    /// A track missed for more than this many frames in a row is dropped (K).
    pub max_missed_frames: u32,
    /// A detection may match a track when their IoU is at least this ...
    pub min_iou: f32,
    /// ... or their centres are within this many predicted box diagonals.
    pub max_centre_distance: f32,
    /// Weight of the newest measured velocity in the smoothed one (1 = no smoothing, 0 = no
    /// motion model).
    pub velocity_smoothing: f32,
    pub initial: InitialAssignment,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            class: None,
            min_score: 0.25,
            new_track_min_score: 0.5,
            max_missed_frames: 5,
            min_iou: 0.1,
            max_centre_distance: 1.0,
            velocity_smoothing: 0.5,
            initial: InitialAssignment::LeftToRight,
        }
    }
}

impl TrackerConfig {
    /// Checks thresholds, and that start positions name exactly `experts`.
    pub fn validate(&self, experts: &[String]) -> Result<(), TrackError> {
        let bad = |field: &str, requirement: &'static str, value: String| {
            Err(TrackError::Config {
                field: field.to_owned(),
                requirement,
                value,
            })
        };
        for (field, v) in [
            ("min_score", self.min_score),
            ("new_track_min_score", self.new_track_min_score),
            ("min_iou", self.min_iou),
            ("velocity_smoothing", self.velocity_smoothing),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(field, "within 0..=1", v.to_string());
            }
        }
        if !(self.max_centre_distance.is_finite() && self.max_centre_distance >= 0.0) {
            return bad(
                "max_centre_distance",
                "finite and not negative",
                self.max_centre_distance.to_string(),
            );
        }
        if let InitialAssignment::NearestStart { positions } = &self.initial {
            if let Some(missing) = experts.iter().find(|e| !positions.contains_key(*e)) {
                return bad(
                    &format!("initial.positions.{missing}"),
                    "set for every expert",
                    "nothing".into(),
                );
            }
            if let Some(extra) = positions.keys().find(|p| !experts.contains(p)) {
                return bad(
                    "initial.positions",
                    "keyed by the domain's expert names",
                    format!("{extra:?}"),
                );
            }
            if let Some((name, p)) = positions
                .iter()
                .find(|(_, p)| !p.iter().all(|v| v.is_finite()))
            {
                return bad(
                    &format!("initial.positions.{name}"),
                    "finite",
                    format!("{p:?}"),
                );
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Track {
    /// Last detected box.
    bbox: [f32; 4],
    /// Centre displacement per frame.
    velocity: [f32; 2],
    /// Frames in a row without a detection.
    missed: u32,
    /// Detections matched so far.
    hits: u32,
}

impl Track {
    /// The box expected `missed + 1` frames after the last detection, i.e. in the current frame.
    fn predicted(&self) -> [f32; 4] {
        let steps = (self.missed + 1) as f32;
        let [dx, dy] = [self.velocity[0] * steps, self.velocity[1] * steps];
        let b = self.bbox;
        [b[0] + dx, b[1] + dy, b[2] + dx, b[3] + dy]
    }
}

/// The experts' tracks in one view.
#[derive(Debug, Clone)]
pub struct Tracker {
    experts: Vec<String>,
    config: TrackerConfig,
    tracks: Vec<Option<Track>>,
}

impl Tracker {
    /// A tracker for a fixed list of experts (the domain spec's `experts.names`).
    pub fn new(experts: &[String], config: TrackerConfig) -> Result<Self, TrackError> {
        if experts.is_empty() {
            return Err(TrackError::NoExperts);
        }
        for (i, e) in experts.iter().enumerate() {
            if experts[..i].contains(e) {
                return Err(TrackError::DuplicateExpert(e.clone()));
            }
        }
        config.validate(experts)?;
        Ok(Self {
            experts: experts.to_vec(),
            config,
            tracks: vec![None; experts.len()],
        })
    }

    pub fn experts(&self) -> &[String] {
        &self.experts
    }

    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// Whether the expert at `index` has a track (seen, or coasting for at most K frames).
    pub fn is_tracked(&self, index: usize) -> bool {
        self.tracks.get(index).is_some_and(Option::is_some)
    }

    /// Where the expert at `index` is expected in the next frame, if it has a track.
    pub fn predicted_box(&self, index: usize) -> Option<[f32; 4]> {
        self.tracks
            .get(index)
            .copied()
            .flatten()
            .map(|t| t.predicted())
    }

    /// Forgets every track (a new episode).
    pub fn reset(&mut self) {
        self.tracks.fill(None);
    }

    /// Takes one frame's detections; returns, in expert order, each expert's detection in this
    /// frame or `None` when it was not found.
    pub fn update(&mut self, detections: &[Detection]) -> Vec<Option<Detection>> {
        let config = &self.config;
        let candidates: Vec<Detection> = detections
            .iter()
            .filter(|d| {
                config.class.is_none_or(|c| c == d.class)
                    && d.score >= config.min_score
                    && d.bbox.iter().all(|v| v.is_finite())
            })
            .copied()
            .collect();
        let mut found: Vec<Option<Detection>> = vec![None; self.experts.len()];
        let mut taken = vec![false; candidates.len()];

        let mut pairs: Vec<(f32, usize, usize)> = Vec::new();
        for (e, track) in self.tracks.iter().enumerate() {
            let Some(track) = track else { continue };
            let predicted = track.predicted();
            let [px, py] = centre(&predicted);
            let diagonal = (predicted[2] - predicted[0])
                .hypot(predicted[3] - predicted[1])
                .max(f32::EPSILON);
            for (j, d) in candidates.iter().enumerate() {
                let overlap = iou(&predicted, &d.bbox);
                let [cx, cy] = d.centre();
                let offset = (cx - px).hypot(cy - py) / diagonal;
                if overlap >= config.min_iou || offset <= config.max_centre_distance {
                    pairs.push(((1.0 - overlap) + offset, e, j));
                }
            }
        }
        // Stable sort: equal costs keep expert order, then detection order.
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, e, j) in pairs {
            if found[e].is_some() || taken[j] {
                continue;
            }
            taken[j] = true;
            found[e] = Some(candidates[j]);
        }

        let alpha = config.velocity_smoothing;
        for (slot, hit) in self.tracks.iter_mut().zip(&found) {
            let Some(track) = slot else { continue };
            match hit {
                Some(d) => {
                    let steps = (track.missed + 1) as f32;
                    let ([ox, oy], [nx, ny]) = (centre(&track.bbox), d.centre());
                    let measured = [(nx - ox) / steps, (ny - oy) / steps];
                    // The first displacement is the first velocity there is (unless the motion
                    // model is off).
                    let a = if track.hits == 1 && alpha > 0.0 {
                        1.0
                    } else {
                        alpha
                    };
                    track.velocity = [
                        a * measured[0] + (1.0 - a) * track.velocity[0],
                        a * measured[1] + (1.0 - a) * track.velocity[1],
                    ];
                    track.bbox = d.bbox;
                    track.missed = 0;
                    track.hits += 1;
                }
                None => {
                    track.missed += 1;
                    if track.missed > config.max_missed_frames {
                        *slot = None;
                    }
                }
            }
        }

        let fresh: Vec<usize> = (0..candidates.len())
            .filter(|&j| !taken[j] && candidates[j].score >= config.new_track_min_score)
            .collect();
        let free: Vec<usize> = (0..self.experts.len())
            .filter(|&e| self.tracks[e].is_none() && found[e].is_none())
            .collect();
        for (e, j) in self.initial_pairs(&candidates, fresh, free) {
            found[e] = Some(candidates[j]);
            self.tracks[e] = Some(Track {
                bbox: candidates[j].bbox,
                velocity: [0.0, 0.0],
                missed: 0,
                hits: 1,
            });
        }
        found
    }

    /// `(expert, detection)` pairs for new tracks by the initial-assignment rule.
    fn initial_pairs(
        &self,
        candidates: &[Detection],
        mut fresh: Vec<usize>,
        free: Vec<usize>,
    ) -> Vec<(usize, usize)> {
        match &self.config.initial {
            InitialAssignment::LeftToRight => {
                fresh.sort_by(|&a, &b| {
                    let (ca, cb) = (candidates[a].centre(), candidates[b].centre());
                    ca[0].total_cmp(&cb[0]).then(ca[1].total_cmp(&cb[1]))
                });
                free.into_iter().zip(fresh).collect()
            }
            InitialAssignment::NearestStart { positions } => {
                let mut pairs: Vec<(f32, usize, usize)> = Vec::new();
                for &e in &free {
                    let Some([sx, sy]) = positions.get(&self.experts[e]) else {
                        continue;
                    };
                    for &j in &fresh {
                        let [cx, cy] = candidates[j].centre();
                        pairs.push(((cx - sx).hypot(cy - sy), e, j));
                    }
                }
                pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
                let mut out = Vec::new();
                for (_, e, j) in pairs {
                    if !out.iter().any(|&(oe, oj)| oe == e || oj == j) {
                        out.push((e, j));
                    }
                }
                out
            }
        }
    }
}

/// Per-view tracker configuration: one for every view unless a view has its own.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingConfig {
    pub default: TrackerConfig,
    /// By view name.
    pub views: BTreeMap<String, TrackerConfig>,
}

/// One [`Tracker`] per view, in the domain's view order.
#[derive(Debug, Clone)]
pub struct MultiViewTracker {
    views: Vec<(String, Tracker)>,
}

impl MultiViewTracker {
    /// Trackers for `views` (names, in view-index order) over the same experts.
    pub fn new(
        experts: &[String],
        views: &[String],
        config: &TrackingConfig,
    ) -> Result<Self, TrackError> {
        if let Some(view) = config.views.keys().find(|v| !views.contains(v)) {
            return Err(TrackError::UnknownView {
                view: view.clone(),
                known: views.join(", "),
            });
        }
        let views = views
            .iter()
            .map(|v| {
                let c = config.views.get(v).unwrap_or(&config.default).clone();
                Ok((v.clone(), Tracker::new(experts, c)?))
            })
            .collect::<Result<_, TrackError>>()?;
        Ok(Self { views })
    }

    /// Trackers for a domain spec's views and experts.
    pub fn for_spec(
        spec: &mvsa_domain::DomainSpec,
        config: &TrackingConfig,
    ) -> Result<Self, TrackError> {
        let views: Vec<String> = spec.views.iter().map(|v| v.name.clone()).collect();
        Self::new(&spec.experts.names, &views, config)
    }

    /// One view's frame; see [`Tracker::update`].
    pub fn update(
        &mut self,
        view: usize,
        detections: &[Detection],
    ) -> Result<Vec<Option<Detection>>, TrackError> {
        let views = self.views.len();
        let (_, tracker) = self
            .views
            .get_mut(view)
            .ok_or(TrackError::ViewIndex { view, views })?;
        Ok(tracker.update(detections))
    }

    pub fn view(&self, view: usize) -> Option<&Tracker> {
        self.views.get(view).map(|(_, t)| t)
    }

    pub fn view_names(&self) -> impl Iterator<Item = &str> {
        self.views.iter().map(|(n, _)| n.as_str())
    }

    pub fn reset(&mut self) {
        for (_, t) in &mut self.views {
            t.reset();
        }
    }
}

/// A detection box as the integer `[x0, y0, x1, y1)` box
/// [`Preprocessing::apply_masked`](crate::manifest::Preprocessing::apply_masked) takes: grown
/// outwards to whole pixels and clamped to the `width x height` image; `None` when nothing of it
/// is inside.
pub fn mask_box(bbox: [f32; 4], width: u32, height: u32) -> Option<[u32; 4]> {
    if !bbox.iter().all(|v| v.is_finite()) {
        return None;
    }
    let clamp = |v: f32, max: u32| v.clamp(0.0, max as f32) as u32;
    let b = [
        clamp(bbox[0].floor(), width),
        clamp(bbox[1].floor(), height),
        clamp(bbox[2].ceil(), width),
        clamp(bbox[3].ceil(), height),
    ];
    (b[2] > b[0] && b[3] > b[1]).then_some(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn experts() -> Vec<String> {
        vec!["robot_a".into(), "robot_b".into()]
    }

    /// A 20x20 box centred at `(x, y)`.
    fn robot(x: f32, y: f32) -> Detection {
        Detection {
            class: 0,
            score: 0.9,
            bbox: [x - 10.0, y - 10.0, x + 10.0, y + 10.0],
        }
    }

    fn cx(d: &Option<Detection>) -> Option<f32> {
        d.map(|d| d.centre()[0])
    }

    #[test]
    fn first_assignment_is_left_to_right() {
        let mut t = Tracker::new(&experts(), TrackerConfig::default()).unwrap();
        let got = t.update(&[robot(150.0, 50.0), robot(30.0, 60.0)]);
        assert_eq!(cx(&got[0]), Some(30.0));
        assert_eq!(cx(&got[1]), Some(150.0));
    }

    #[test]
    fn first_assignment_by_nearest_start_position() {
        let positions = BTreeMap::from([
            ("robot_a".to_owned(), [200.0, 50.0]),
            ("robot_b".to_owned(), [0.0, 50.0]),
        ]);
        let config = TrackerConfig {
            initial: InitialAssignment::NearestStart { positions },
            ..TrackerConfig::default()
        };
        let mut t = Tracker::new(&experts(), config).unwrap();
        let got = t.update(&[robot(30.0, 50.0), robot(150.0, 50.0)]);
        assert_eq!(cx(&got[0]), Some(150.0));
        assert_eq!(cx(&got[1]), Some(30.0));
        // One robot only: it goes to the expert whose start is nearest, the other gets None.
        let mut t = Tracker::new(&experts(), t.config().clone()).unwrap();
        let got = t.update(&[robot(20.0, 50.0)]);
        assert_eq!((cx(&got[0]), cx(&got[1])), (None, Some(20.0)));
    }

    /// Robot a moves right, robot b left, on nearly the same row: they cross at frame 8.
    fn crossing(frame: usize) -> (Detection, Detection) {
        let t = frame as f32;
        (robot(20.0 + 10.0 * t, 50.0), robot(180.0 - 10.0 * t, 54.0))
    }

    #[test]
    fn crossing_paths_keep_identity_with_the_motion_model() {
        let mut t = Tracker::new(&experts(), TrackerConfig::default()).unwrap();
        for frame in 0..17 {
            let (a, b) = crossing(frame);
            // Detector order says nothing about identity: sort by x like a scan would.
            let mut dets = vec![a, b];
            dets.sort_by(|p, q| p.bbox[0].total_cmp(&q.bbox[0]));
            let got = t.update(&dets);
            assert_eq!(got[0], Some(a), "frame {frame}: robot_a");
            assert_eq!(got[1], Some(b), "frame {frame}: robot_b");
        }
    }

    #[test]
    fn crossing_with_a_merged_detection_keeps_identity() {
        // At the crossing the detector sees one box (NMS merged the two): robot_b coasts on its
        // prediction and is picked up again on the other side.
        let mut t = Tracker::new(&experts(), TrackerConfig::default()).unwrap();
        for frame in 0..17 {
            let (a, b) = crossing(frame);
            let dets = if (7..=9).contains(&frame) {
                vec![a]
            } else {
                vec![b, a]
            };
            let got = t.update(&dets);
            assert_eq!(got[0], Some(a), "frame {frame}");
            if (7..=9).contains(&frame) {
                assert_eq!(got[1], None, "frame {frame}");
                assert!(t.is_tracked(1));
            } else {
                assert_eq!(got[1], Some(b), "frame {frame}");
            }
        }
    }

    #[test]
    fn a_missed_frame_keeps_the_track() {
        let mut t = Tracker::new(&experts(), TrackerConfig::default()).unwrap();
        let a = |f: f32| robot(20.0 + 15.0 * f, 50.0);
        let b = |f: f32| robot(300.0, 50.0 + 5.0 * f);
        t.update(&[a(0.0), b(0.0)]);
        t.update(&[a(1.0), b(1.0)]);
        let got = t.update(&[b(2.0)]);
        assert_eq!(got[0], None);
        assert!(t.is_tracked(0));
        // Coasting: expected two steps on from frame 1.
        let p = t.predicted_box(0).unwrap();
        assert!((centre(&p)[0] - a(3.0).centre()[0]).abs() < 1e-3, "{p:?}");
        // It comes back 30 px from where it was last seen, more than a box diagonal (28 px) and
        // with no overlap: only the motion model finds it.
        let got = t.update(&[b(3.0), a(3.0)]);
        assert_eq!(got[0], Some(a(3.0)));
        assert_eq!(got[1], Some(b(3.0)));
    }

    #[test]
    fn a_long_gap_drops_the_track() {
        let config = TrackerConfig {
            max_missed_frames: 2,
            ..TrackerConfig::default()
        };
        let mut t = Tracker::new(&experts(), config).unwrap();
        t.update(&[robot(20.0, 50.0), robot(200.0, 50.0)]);
        for _ in 0..2 {
            let got = t.update(&[robot(200.0, 50.0)]);
            assert_eq!(got[0], None);
            assert!(t.is_tracked(0));
        }
        t.update(&[robot(200.0, 50.0)]);
        assert!(!t.is_tracked(0), "missed 3 > K = 2 frames");
        assert!(t.is_tracked(1));
        // A robot appearing now, on the far side of robot_b, is robot_a again: the only free
        // expert. Robot_b keeps its track.
        let got = t.update(&[robot(200.0, 50.0), robot(400.0, 50.0)]);
        assert_eq!(cx(&got[0]), Some(400.0));
        assert_eq!(cx(&got[1]), Some(200.0));
    }

    #[test]
    fn only_the_expert_class_and_confident_boxes_count() {
        let config = TrackerConfig {
            class: Some(3),
            ..TrackerConfig::default()
        };
        let mut t = Tracker::new(&experts(), config).unwrap();
        let person = robot(10.0, 10.0);
        let weak = Detection {
            class: 3,
            score: 0.1,
            ..robot(50.0, 10.0)
        };
        let unsure = Detection {
            class: 3,
            score: 0.4,
            ..robot(90.0, 10.0)
        };
        let sure = Detection {
            class: 3,
            ..robot(130.0, 10.0)
        };
        let broken = Detection {
            class: 3,
            bbox: [f32::NAN, 0.0, 1.0, 1.0],
            ..sure
        };
        let got = t.update(&[person, weak, unsure, broken, sure]);
        // 0.4 is enough to follow a track but not to start one.
        assert_eq!(got, vec![Some(sure), None]);
        let moved = Detection { score: 0.4, ..sure };
        let got = t.update(&[moved]);
        assert_eq!(got, vec![Some(moved), None]);
    }

    #[test]
    fn a_far_away_box_does_not_steal_a_track() {
        let mut t = Tracker::new(&experts(), TrackerConfig::default()).unwrap();
        t.update(&[robot(20.0, 50.0), robot(200.0, 50.0)]);
        // Robot_a vanishes; a box appears far from it and from robot_b's track.
        let got = t.update(&[robot(500.0, 300.0), robot(200.0, 50.0)]);
        assert_eq!(got[0], None);
        assert_eq!(cx(&got[1]), Some(200.0));
    }

    #[test]
    fn bad_configuration_is_named() {
        assert_eq!(
            Tracker::new(&[], TrackerConfig::default()).unwrap_err(),
            TrackError::NoExperts
        );
        let twice = vec!["r".to_owned(), "r".to_owned()];
        assert_eq!(
            Tracker::new(&twice, TrackerConfig::default()).unwrap_err(),
            TrackError::DuplicateExpert("r".into())
        );
        let config = TrackerConfig {
            initial: InitialAssignment::NearestStart {
                positions: BTreeMap::from([("robot_a".to_owned(), [0.0, 0.0])]),
            },
            ..TrackerConfig::default()
        };
        let err = Tracker::new(&experts(), config).unwrap_err().to_string();
        assert!(err.contains("initial.positions.robot_b"), "{err}");
        let config = TrackerConfig {
            min_iou: -1.0,
            ..TrackerConfig::default()
        };
        assert!(Tracker::new(&experts(), config).is_err());
        let config: TrackerConfig = serde_json::from_str(
            r#"{"max_missed_frames": 3, "initial": {"rule": "nearest_start", "positions": {"robot_a": [1, 2], "robot_b": [3, 4]}}}"#,
        )
        .unwrap();
        assert_eq!(config.max_missed_frames, 3);
        Tracker::new(&experts(), config).unwrap();
    }

    #[test]
    fn every_view_has_its_own_tracker() {
        let views = vec!["cam1".to_owned(), "cam2".to_owned()];
        let mut config = TrackingConfig::default();
        config.views.insert(
            "cam2".into(),
            TrackerConfig {
                initial: InitialAssignment::NearestStart {
                    positions: BTreeMap::from([
                        ("robot_a".to_owned(), [300.0, 0.0]),
                        ("robot_b".to_owned(), [0.0, 0.0]),
                    ]),
                },
                ..TrackerConfig::default()
            },
        );
        let mut m = MultiViewTracker::new(&experts(), &views, &config).unwrap();
        let dets = [robot(20.0, 50.0), robot(200.0, 50.0)];
        let one = m.update(0, &dets).unwrap();
        let two = m.update(1, &dets).unwrap();
        assert_eq!((cx(&one[0]), cx(&one[1])), (Some(20.0), Some(200.0)));
        assert_eq!((cx(&two[0]), cx(&two[1])), (Some(200.0), Some(20.0)));
        assert_eq!(
            m.update(2, &dets).unwrap_err(),
            TrackError::ViewIndex { view: 2, views: 2 }
        );
        config.views.insert("cam3".into(), TrackerConfig::default());
        let err = MultiViewTracker::new(&experts(), &views, &config).unwrap_err();
        assert!(matches!(err, TrackError::UnknownView { .. }), "{err}");
        let spec = mvsa_domain::DomainSpec::builtin("patrol").unwrap();
        let m = MultiViewTracker::for_spec(&spec, &TrackingConfig::default()).unwrap();
        assert_eq!(m.view_names().collect::<Vec<_>>(), vec!["cam1", "cam2"]);
        assert_eq!(m.view(0).unwrap().experts(), &experts()[..]);
    }

    #[test]
    fn mask_boxes_cover_the_detection_in_whole_pixels() {
        assert_eq!(
            mask_box([1.2, 2.7, 10.1, 20.0], 100, 50),
            Some([1, 2, 11, 20])
        );
        assert_eq!(
            mask_box([-5.0, -1.0, 200.0, 60.0], 100, 50),
            Some([0, 0, 100, 50])
        );
        assert_eq!(mask_box([120.0, 0.0, 130.0, 10.0], 100, 50), None);
        assert_eq!(mask_box([f32::NAN, 0.0, 1.0, 1.0], 100, 50), None);
    }
}
