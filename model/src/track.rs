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
//!    [`InitialAssignment`]: left to right in the expert list's order, the free expert whose
//!    configured start position is nearest, or by appearance.
//!
//! With [`InitialAssignment::Appearance`] each expert has a reference colour (mean chromaticity
//! of its boxes, [`box_colour`]) and a detection whose colour is within `max_distance` of one
//! reference, and nearer to it than to any other, is that expert's: it can match only that
//! expert's track, and starts (or replaces a coasting) track of it. Identity then holds across
//! views and across an expert leaving and re-entering the view, which no motion model can give
//! (a lone robot entering a view is not "the leftmost one"). Detections no reference claims are
//! tracked by motion and assigned left to right.
//!
//! An expert without a detection this frame (coasting or without a track) gets `None`: the
//! server reports `unknown` for it, as the paper does when YOLOv5 misses a robot. Without
//! appearance, identity across views comes from each view's own initial assignment (the start
//! positions are per view); there is no cross-view geometry.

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
    /// Each expert's reference colour (chromaticity `[r, g, b] / (r + g + b)`, see
    /// [`box_colour`]); a detection within `max_distance` (Euclidean) of its nearest reference
    /// belongs to that expert. Needs the detections' colours ([`Tracker::update_with_colours`]);
    /// without them it assigns left to right.
    Appearance {
        colours: BTreeMap<String, [f32; 3]>,
        max_distance: f32,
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
        match &self.initial {
            InitialAssignment::LeftToRight => Ok(()),
            InitialAssignment::NearestStart { positions } => {
                per_expert_values("initial.positions", positions, experts)
            }
            InitialAssignment::Appearance {
                colours,
                max_distance,
            } => {
                if !(max_distance.is_finite() && *max_distance > 0.0) {
                    return bad(
                        "initial.max_distance",
                        "finite and positive",
                        max_distance.to_string(),
                    );
                }
                per_expert_values("initial.colours", colours, experts)
            }
        }
    }
}

/// A per-expert table of the configuration (`field`): exactly the experts, finite values.
fn per_expert_values<const N: usize>(
    field: &str,
    values: &BTreeMap<String, [f32; N]>,
    experts: &[String],
) -> Result<(), TrackError> {
    let bad = |field: String, requirement: &'static str, value: String| {
        Err(TrackError::Config {
            field,
            requirement,
            value,
        })
    };
    if let Some(missing) = experts.iter().find(|e| !values.contains_key(*e)) {
        return bad(
            format!("{field}.{missing}"),
            "set for every expert",
            "nothing".into(),
        );
    }
    if let Some(extra) = values.keys().find(|p| !experts.contains(p)) {
        return bad(
            field.to_owned(),
            "keyed by the domain's expert names",
            format!("{extra:?}"),
        );
    }
    if let Some((name, v)) = values
        .iter()
        .find(|(_, v)| !v.iter().all(|x| x.is_finite()))
    {
        return bad(format!("{field}.{name}"), "finite", format!("{v:?}"));
    }
    Ok(())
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
    /// A new track at its first detection, not moving yet.
    fn start(bbox: [f32; 4]) -> Self {
        Self {
            bbox,
            velocity: [0.0, 0.0],
            missed: 0,
            hits: 1,
        }
    }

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
        self.update_with_colours(detections, None)
    }

    /// [`Tracker::update`] with each detection's colour ([`box_colour`], `None` where it could
    /// not be measured), which [`InitialAssignment::Appearance`] uses.
    pub fn update_with_colours(
        &mut self,
        detections: &[Detection],
        colours: Option<&[Option<[f32; 3]>]>,
    ) -> Vec<Option<Detection>> {
        let config = &self.config;
        let (candidates, owners): (Vec<Detection>, Vec<Option<usize>>) = detections
            .iter()
            .enumerate()
            .filter(|(_, d)| {
                config.class.is_none_or(|c| c == d.class)
                    && d.score >= config.min_score
                    && d.bbox.iter().all(|v| v.is_finite())
            })
            .map(|(i, d)| {
                let colour = colours.and_then(|c| c.get(i).copied().flatten());
                (*d, colour.and_then(|c| self.owner_by_colour(c)))
            })
            .unzip();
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
                if owners[j].is_some_and(|o| o != e) {
                    continue;
                }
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

        let mut fresh: Vec<usize> = (0..candidates.len())
            .filter(|&j| !taken[j] && candidates[j].score >= config.new_track_min_score)
            .collect();
        // A detection its colour gives to an expert not found this frame starts that expert's
        // track, replacing a coasting one (the expert re-entered elsewhere); the most confident
        // first when several claim one expert.
        fresh.sort_by(|&a, &b| candidates[b].score.total_cmp(&candidates[a].score));
        fresh.retain(|&j| match owners[j] {
            Some(e) if found[e].is_none() => {
                found[e] = Some(candidates[j]);
                self.tracks[e] = Some(Track::start(candidates[j].bbox));
                false
            }
            Some(_) => false,
            None => true,
        });
        let free: Vec<usize> = (0..self.experts.len())
            .filter(|&e| self.tracks[e].is_none() && found[e].is_none())
            .collect();
        for (e, j) in self.initial_pairs(&candidates, fresh, free) {
            found[e] = Some(candidates[j]);
            self.tracks[e] = Some(Track::start(candidates[j].bbox));
        }
        found
    }

    /// The expert a colour belongs to under [`InitialAssignment::Appearance`]: its nearest
    /// reference, if within `max_distance`.
    fn owner_by_colour(&self, colour: [f32; 3]) -> Option<usize> {
        let InitialAssignment::Appearance {
            colours,
            max_distance,
        } = &self.config.initial
        else {
            return None;
        };
        let distance = |r: &[f32; 3]| {
            let d: f32 = (0..3).map(|k| (colour[k] - r[k]).powi(2)).sum();
            d.sqrt()
        };
        self.experts
            .iter()
            .enumerate()
            .filter_map(|(e, name)| colours.get(name).map(|r| (distance(r), e)))
            .filter(|(d, _)| d <= max_distance)
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, e)| e)
    }

    /// `(expert, detection)` pairs for new tracks by the initial-assignment rule.
    fn initial_pairs(
        &self,
        candidates: &[Detection],
        mut fresh: Vec<usize>,
        free: Vec<usize>,
    ) -> Vec<(usize, usize)> {
        match &self.config.initial {
            // Detections no colour claimed: left to right.
            InitialAssignment::LeftToRight | InitialAssignment::Appearance { .. } => {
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
        self.update_with_colours(view, detections, None)
    }

    /// One view's frame; see [`Tracker::update_with_colours`].
    pub fn update_with_colours(
        &mut self,
        view: usize,
        detections: &[Detection],
        colours: Option<&[Option<[f32; 3]>]>,
    ) -> Result<Vec<Option<Detection>>, TrackError> {
        let views = self.views.len();
        let (_, tracker) = self
            .views
            .get_mut(view)
            .ok_or(TrackError::ViewIndex { view, views })?;
        Ok(tracker.update_with_colours(detections, colours))
    }

    /// Whether any view's tracker uses the detections' colours.
    pub fn uses_colours(&self) -> bool {
        self.views
            .iter()
            .any(|(_, t)| matches!(t.config.initial, InitialAssignment::Appearance { .. }))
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

/// Pixels darker than this (sum of R, G and B) carry no usable chromaticity.
const DARK_SUM: u32 = 30;

/// The mean chromaticity `[r, g, b] / (r + g + b)` of the pixels of an RGB8 image (`width x
/// height`, row-major) inside `bbox`, skipping near-black pixels; `None` when the box holds none.
/// Chromaticity leaves out brightness, so lighting changes move it little.
pub fn box_colour(rgb: &[u8], width: u32, height: u32, bbox: [f32; 4]) -> Option<[f32; 3]> {
    let [x0, y0, x1, y1] = mask_box(bbox, width, height)?;
    if rgb.len() < width as usize * height as usize * 3 {
        return None;
    }
    let mut sum = [0.0f64; 3];
    let mut n = 0usize;
    for y in y0..y1 {
        let row = (y * width) as usize * 3;
        for x in x0..x1 {
            let p = &rgb[row + x as usize * 3..row + x as usize * 3 + 3];
            let total = u32::from(p[0]) + u32::from(p[1]) + u32::from(p[2]);
            if total < DARK_SUM {
                continue;
            }
            for k in 0..3 {
                sum[k] += f64::from(p[k]) / f64::from(total);
            }
            n += 1;
        }
    }
    (n > 0).then(|| sum.map(|v| (v / n as f64) as f32))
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

    const RED: [f32; 3] = [0.6, 0.2, 0.2];
    const BLUE: [f32; 3] = [0.2, 0.25, 0.55];

    fn by_colour() -> TrackerConfig {
        TrackerConfig {
            initial: InitialAssignment::Appearance {
                colours: BTreeMap::from([
                    ("robot_a".to_owned(), RED),
                    ("robot_b".to_owned(), BLUE),
                ]),
                max_distance: 0.2,
            },
            ..TrackerConfig::default()
        }
    }

    #[test]
    fn a_lone_robot_is_named_by_its_colour_not_its_position() {
        let mut t = Tracker::new(&experts(), by_colour()).unwrap();
        // Robot b alone: left to right would call it robot_a.
        let got = t.update_with_colours(&[robot(30.0, 50.0)], Some(&[Some(BLUE)]));
        assert_eq!((cx(&got[0]), cx(&got[1])), (None, Some(30.0)));
        // Robot a enters to its right; each keeps its own.
        let got = t.update_with_colours(
            &[robot(150.0, 50.0), robot(32.0, 50.0)],
            Some(&[Some(RED), Some(BLUE)]),
        );
        assert_eq!((cx(&got[0]), cx(&got[1])), (Some(150.0), Some(32.0)));
        // Without colours the same rule falls back to left to right.
        let mut t = Tracker::new(&experts(), by_colour()).unwrap();
        let got = t.update(&[robot(30.0, 50.0)]);
        assert_eq!((cx(&got[0]), cx(&got[1])), (Some(30.0), None));
    }

    #[test]
    fn colour_overrides_motion_and_replaces_a_coasting_track() {
        let mut t = Tracker::new(&experts(), by_colour()).unwrap();
        t.update_with_colours(&[robot(100.0, 50.0)], Some(&[Some(RED)]));
        // A blue box where robot a's track predicts it: it cannot take robot a's track.
        let got = t.update_with_colours(&[robot(101.0, 50.0)], Some(&[Some(BLUE)]));
        assert_eq!((cx(&got[0]), cx(&got[1])), (None, Some(101.0)));
        assert!(t.is_tracked(0), "robot a coasts");
        // Robot a re-enters far away: its colour gives it back its identity at once.
        let got = t.update_with_colours(
            &[robot(400.0, 50.0), robot(102.0, 50.0)],
            Some(&[Some(RED), Some(BLUE)]),
        );
        assert_eq!((cx(&got[0]), cx(&got[1])), (Some(400.0), Some(102.0)));
        // A colour near neither reference is tracked by motion.
        let grey = [0.33, 0.33, 0.34];
        let got = t.update_with_colours(
            &[robot(403.0, 50.0), robot(103.0, 50.0)],
            Some(&[Some(grey), None]),
        );
        assert_eq!((cx(&got[0]), cx(&got[1])), (Some(403.0), Some(103.0)));
    }

    #[test]
    fn appearance_configuration_is_checked() {
        let mut config = by_colour();
        if let InitialAssignment::Appearance { colours, .. } = &mut config.initial {
            colours.remove("robot_b");
        }
        let err = Tracker::new(&experts(), config).unwrap_err().to_string();
        assert!(err.contains("initial.colours.robot_b"), "{err}");
        let mut config = by_colour();
        if let InitialAssignment::Appearance { max_distance, .. } = &mut config.initial {
            *max_distance = 0.0;
        }
        let err = Tracker::new(&experts(), config).unwrap_err().to_string();
        assert!(err.contains("initial.max_distance"), "{err}");
        let config: TrackerConfig = serde_json::from_str(
            r#"{"initial": {"rule": "appearance", "max_distance": 0.1, "colours": {"robot_a": [0.5, 0.3, 0.2], "robot_b": [0.2, 0.3, 0.5]}}}"#,
        )
        .unwrap();
        Tracker::new(&experts(), config).unwrap();
    }

    #[test]
    fn box_colour_is_the_mean_chromaticity_inside_the_box() {
        // 4x2 image: left half red (200, 50, 50), right half dark; one blue pixel at (3, 1).
        let mut rgb = vec![0u8; 4 * 2 * 3];
        for y in 0..2 {
            for x in 0..2 {
                rgb[(y * 4 + x) * 3..(y * 4 + x) * 3 + 3].copy_from_slice(&[200, 50, 50]);
            }
        }
        rgb[(4 + 3) * 3..(4 + 3) * 3 + 3].copy_from_slice(&[0, 0, 100]);
        let red = box_colour(&rgb, 4, 2, [0.0, 0.0, 2.0, 2.0]).unwrap();
        assert!((red[0] - 200.0 / 300.0).abs() < 1e-6 && (red[2] - 50.0 / 300.0).abs() < 1e-6);
        // The whole image: the dark pixels are skipped, the blue one counts.
        let all = box_colour(&rgb, 4, 2, [0.0, 0.0, 4.0, 2.0]).unwrap();
        assert!(
            (all[2] - (4.0 * 50.0 / 300.0 + 1.0) / 5.0).abs() < 1e-6,
            "{all:?}"
        );
        // Only dark pixels, or nothing inside the image: no colour.
        assert_eq!(box_colour(&rgb, 4, 2, [2.0, 0.0, 3.0, 1.0]), None);
        assert_eq!(box_colour(&rgb, 4, 2, [10.0, 10.0, 12.0, 12.0]), None);
        // A short buffer is refused, not indexed past its end.
        assert_eq!(box_colour(&rgb[..5], 4, 2, [0.0, 0.0, 2.0, 2.0]), None);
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
