//! The paper's masking paradigm for domains with several experts (patrolling: two robots),
//! shared by the fusion server (at run time) and the trainer (to build and score its datasets
//! the way the server will see them): a YOLO-format detector finds the experts in each view's
//! frame, one tracker per view keeps their identities across frames ([`crate::track`]), and each
//! expert gets its own copy of the frame with everything outside its box zeroed, preprocessed by
//! [`Preprocessing::apply_masked`]. An expert a view's detector does not find is absent from
//! that view; one no view finds gets `unknown` for every label.

use std::path::{Path, PathBuf};

use mvsa_domain::{DomainSpec, RgbdFrame};
use ort::environment::Environment;
use serde::Deserialize;

use crate::detect::{DetectConfig, Detection, Detector};
use crate::manifest::Preprocessing;
use crate::runtime::SessionOptions;
use crate::track::{MultiViewTracker, TrackingConfig, box_colour, mask_box};

/// The detector file and its card, as `mvsa-trainer detector` writes them.
pub const DETECTOR_FILE: &str = "detector.onnx";
pub const CARD_FILE: &str = "detector.json";

/// The class the experts are detected as, unless configured otherwise.
pub const DEFAULT_EXPERT_CLASS: &str = "robot";

#[derive(Debug, thiserror::Error)]
pub enum ExpertsError {
    #[error("detector card {path}: {reason}")]
    Card { path: PathBuf, reason: String },
    #[error(
        "detector {path} is for domain {card:?} (spec digest {card_digest}), not {domain:?} ({digest})"
    )]
    Domain {
        path: PathBuf,
        card: String,
        card_digest: String,
        domain: String,
        digest: String,
    },
    #[error("detector {path} has no class {class:?} (classes: {known})")]
    NoClass {
        path: PathBuf,
        class: String,
        known: String,
    },
    #[error(transparent)]
    Detect(#[from] crate::detect::DetectError),
    #[error(transparent)]
    Track(#[from] crate::track::TrackError),
}

/// What the runtime reads of `detector.json` (the trainer writes more: metrics, training).
#[derive(Debug, Clone, Deserialize)]
pub struct DetectorCard {
    pub domain: String,
    pub domain_digest: String,
    /// Class names in output order.
    pub classes: Vec<String>,
    /// The recommended runtime configuration.
    #[serde(default)]
    pub detect_config: DetectConfig,
    /// The recommended tracker configuration (multi-expert domains: each expert's reference
    /// colour, measured on the training boxes by `mvsa-trainer expert-colours`).
    #[serde(default)]
    pub tracking: Option<TrackingConfig>,
}

impl DetectorCard {
    pub fn read(dir: &Path) -> Result<Self, ExpertsError> {
        let path = dir.join(CARD_FILE);
        let card = |reason: String| ExpertsError::Card {
            path: path.clone(),
            reason,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| card(e.to_string()))?;
        serde_json::from_str(&text).map_err(|e| card(e.to_string()))
    }
}

/// How the experts are found and followed.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertsConfig {
    /// Directory holding `detector.onnx` and `detector.json`.
    pub detector: PathBuf,
    /// The detector class of an expert.
    pub class: String,
    /// Tracker thresholds and initial assignment; `None` takes the card's recommendation, or
    /// else the defaults. `class` is set from [`Self::class`].
    pub tracking: Option<TrackingConfig>,
    /// Overrides the card's recommended detector thresholds.
    pub detect: Option<DetectConfig>,
}

impl ExpertsConfig {
    pub fn new(detector: PathBuf) -> Self {
        Self {
            detector,
            class: DEFAULT_EXPERT_CLASS.to_owned(),
            tracking: None,
            detect: None,
        }
    }
}

/// One expert's frame in one view: the masked, preprocessed input and the detected box it kept
/// (image pixels).
#[derive(Debug, Clone, PartialEq)]
pub struct Masked {
    pub input: Vec<f32>,
    pub bbox: [f32; 4],
}

/// Detector + trackers. Frames of a view must be given in time order (the trackers follow
/// motion); [`ExpertSplitter::reset`] starts a new recording.
#[derive(Debug)]
pub struct ExpertSplitter {
    detector: Detector,
    tracker: MultiViewTracker,
    class: usize,
    experts: usize,
}

impl ExpertSplitter {
    /// Opens the detector and checks it against the domain; `views` are the view names the
    /// caller indexes [`ExpertSplitter::split`] by, each with its own tracker.
    pub fn open(
        config: &ExpertsConfig,
        spec: &DomainSpec,
        views: &[String],
        env: &Environment,
        options: SessionOptions,
    ) -> Result<Self, ExpertsError> {
        let card = DetectorCard::read(&config.detector)?;
        let path = config.detector.join(DETECTOR_FILE);
        if card.domain_digest != spec.digest() {
            return Err(ExpertsError::Domain {
                path,
                card: card.domain,
                card_digest: card.domain_digest,
                domain: spec.name.clone(),
                digest: spec.digest(),
            });
        }
        let class = card
            .classes
            .iter()
            .position(|c| *c == config.class)
            .ok_or_else(|| ExpertsError::NoClass {
                path: path.clone(),
                class: config.class.clone(),
                known: card.classes.join(", "),
            })?;
        let mut detect = config
            .detect
            .clone()
            .unwrap_or_else(|| card.detect_config.clone());
        detect.classes = Some(card.classes.len());
        let detector = Detector::open(env, &path, options, detect)?;
        let mut tracking = config
            .tracking
            .clone()
            .or_else(|| card.tracking.clone())
            .unwrap_or_default();
        tracking.default.class = Some(class);
        for v in tracking.views.values_mut() {
            v.class = Some(class);
        }
        let tracker = MultiViewTracker::new(&spec.experts.names, views, &tracking)?;
        Ok(Self {
            detector,
            tracker,
            class,
            experts: spec.n_experts(),
        })
    }

    /// Forgets every track (a new recording starts).
    pub fn reset(&mut self) {
        self.tracker.reset();
    }

    /// One view's frame: per expert (domain order), its masked, preprocessed frame, or `None`
    /// when this view does not see it. A detector failure is returned (the caller counts it)
    /// and every expert is treated as not seen.
    pub fn split(
        &mut self,
        view: usize,
        frame: &RgbdFrame,
        preprocessing: &Preprocessing,
    ) -> (Vec<Option<Masked>>, Option<ExpertsError>) {
        let mut error = None;
        let detections: Vec<Detection> = match self.detector.detect_frame(frame) {
            Ok(d) => d.into_iter().filter(|d| d.class == self.class).collect(),
            Err(e) => {
                error = Some(e.into());
                Vec::new()
            }
        };
        let colours: Option<Vec<Option<[f32; 3]>>> = self.tracker.uses_colours().then(|| {
            detections
                .iter()
                .map(|d| box_colour(&frame.rgb, frame.width, frame.height, d.bbox))
                .collect()
        });
        let assigned = match self
            .tracker
            .update_with_colours(view, &detections, colours.as_deref())
        {
            Ok(a) => a,
            Err(e) => return (vec![None; self.experts], Some(e.into())),
        };
        let frame_len = preprocessing.frame_len();
        let inputs = assigned
            .into_iter()
            .map(|found| {
                let found = found?;
                let bbox = mask_box(found.bbox, frame.width, frame.height)?;
                let mut input = vec![0.0f32; frame_len];
                preprocessing.apply_masked(frame, Some(bbox), &mut input);
                Some(Masked {
                    input,
                    bbox: found.bbox,
                })
            })
            .collect();
        (inputs, error)
    }
}
