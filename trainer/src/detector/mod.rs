//! A small detector of our own: a compact single-scale, anchor-free detector trained on the
//! simulator's ground-truth boxes, exported to ONNX in the YOLOv8 output layout that
//! `mvsa_model::detect::Detector` reads, and scored by mAP@0.5 per class on held-out episodes.
//!
//! [`run`] is the whole `mvsa-trainer detector` command: load the images of the training
//! episodes, train ([`train::train`]), export `detector.onnx` ([`export::export_onnx`]), detect
//! on every image of the held-out episodes through ONNX Runtime exactly as the fusion server
//! would ([`train::detect_onnx`]), score ([`map::average_precision`]) and write
//! `detector.json` ([`DetectorCard`]).

pub mod data;
pub mod export;
pub mod identity;
pub mod map;
pub mod net;
pub mod status;
pub mod train;

use std::path::{Path, PathBuf};

use mvsa_domain::{Dataset, DatasetError, DomainSpec};
use mvsa_model::detect::{DetectConfig, DetectError, LETTERBOX_PAD, OutputLayout};
use mvsa_model::runtime::SessionOptions;
use serde::{Deserialize, Serialize};

use self::data::{DetImage, box_counts, builtin_classes, load_images};
use self::map::{ClassAp, MAP_IOU, average_precision, mean_ap};
use self::net::DetectorArch;
use self::train::{DetTrainConfig, DetTrainStats};

/// File names in the output directory.
pub const MODEL_FILE: &str = "detector.onnx";
pub const CARD_FILE: &str = "detector.json";
/// `format` of `detector.json`.
pub const CARD_FORMAT: &str = "mvsa-detector";
pub const CARD_FORMAT_VERSION: u32 = 1;
/// Confidence threshold for scoring: mAP integrates the whole precision-recall curve, so
/// nearly every candidate is kept (ultralytics validates at 0.001 too).
pub const EVAL_CONFIDENCE_THRESHOLD: f32 = 0.001;
/// Detections kept per image for scoring.
pub const EVAL_MAX_DETECTIONS: usize = 100;

/// Why the detector could not be trained, exported or scored.
#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(
        "no detector classes are known for domain {domain:?} (known: onion_sorting, patrol); pass --classes"
    )]
    UnknownDomain { domain: String },
    #[error(
        "the dataset is for domain {dataset:?} (digest {dataset_digest}), --domain is {domain:?} (digest {domain_digest})"
    )]
    DomainMismatch {
        dataset: String,
        dataset_digest: String,
        domain: String,
        domain_digest: String,
    },
    #[error(
        "box class {class:?} at step {step} of episode {episode:?}, camera {camera:?}, is not one of the detector classes {classes:?}"
    )]
    UnknownClass {
        class: String,
        classes: Vec<String>,
        episode: String,
        step: u64,
        camera: String,
    },
    #[error("the class list is empty or repeats a name: {classes:?}")]
    Classes { classes: Vec<String> },
    #[error(
        "no training episodes left after holding out every {holdout_every}th of {episodes}; lower --holdout-every"
    )]
    NoTrainingEpisodes {
        holdout_every: usize,
        episodes: usize,
    },
    #[error("the training episodes have no camera images")]
    NoImages,
    #[error(
        "the training images have no usable ground-truth box (of classes {classes:?}); the dataset has no box labels"
    )]
    NoBoxes { classes: Vec<String> },
    #[error("{field}: {reason}")]
    Config { field: &'static str, reason: String },
    #[error("the loss became {value} at step {step}; lower the learning rate")]
    Diverged { step: usize, value: f32 },
    #[error("cannot read a tensor: {0}")]
    Tensor(String),
    #[error(transparent)]
    Export(#[from] crate::export::ExportError),
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error("cannot read {}: {source}", .path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {}: {source}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot encode the detector card: {0}")]
    Json(#[from] serde_json::Error),
}

/// What `mvsa-trainer detector` was asked to do.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorRunConfig {
    /// Detector classes in output order; `None` takes the built-in list of the domain.
    pub classes: Option<Vec<String>>,
    /// Network input `[width, height]`; `None` takes the first camera's size rounded up to a
    /// multiple of the stride.
    pub input: Option<[usize; 2]>,
    pub train: DetTrainConfig,
    /// Hold out every K-th episode (1-based K-th, 2K-th, ...) for scoring; 0 holds out none.
    pub holdout_every: usize,
    pub progress: bool,
    /// The command line, for the card.
    pub command: String,
    /// Description of the dataset, for the card.
    pub dataset: String,
}

/// The network input of `detector.onnx`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputCard {
    pub name: String,
    /// `[1, 3, height, width]`.
    pub shape: Vec<usize>,
    pub width: usize,
    pub height: usize,
    /// How an image becomes the input.
    pub preprocessing: String,
}

/// The output of `detector.onnx`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutputCard {
    pub name: String,
    /// `[1, 4 + classes, candidates]`.
    pub shape: Vec<usize>,
    pub rows: String,
}

/// AP and counts of one class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassMetric {
    pub class: String,
    #[serde(flatten)]
    pub metric: ClassAp,
}

/// The held-out scores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorMetrics {
    pub iou_threshold: f32,
    /// Dataset episode ids scored.
    pub episodes: Vec<String>,
    pub images: usize,
    /// Mean AP@0.5 over the classes with held-out ground truth; `None` without any.
    pub map50: Option<f64>,
    /// Per class, in output order.
    pub per_class: Vec<ClassMetric>,
    /// AP@0.5 with every class merged into one (after class-aware NMS): how well objects are
    /// found and boxed regardless of their class, to tell localisation from class mix-ups.
    pub class_agnostic_ap50: Option<f64>,
    /// How detections were produced for scoring (ONNX Runtime through
    /// `mvsa_model::detect::Detector`).
    pub detect_config: DetectConfig,
    pub how: String,
}

/// How the detector was trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorTraining {
    pub dataset: String,
    /// Dataset episode ids trained on.
    pub episodes: Vec<String>,
    /// Camera images of those episodes (`stats.images` counts the images drawn for the steps).
    pub images: usize,
    /// Non-difficult training boxes per class, in output order.
    pub boxes: Vec<usize>,
    #[serde(flatten)]
    pub config: DetTrainConfig,
    pub stats: DetTrainStats,
    pub command: String,
}

/// `detector.json`: everything needed to run `detector.onnx` and what it scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorCard {
    pub format: String,
    pub format_version: u32,
    pub domain: String,
    pub domain_digest: String,
    pub model: String,
    pub sha256: String,
    /// Class names in output order (score row `4 + k` is class `k`).
    pub classes: Vec<String>,
    pub layout: OutputLayout,
    pub input: InputCard,
    pub output: OutputCard,
    /// Recommended configuration of `mvsa_model::detect::Detector`.
    pub detect_config: DetectConfig,
    pub architecture: DetectorArch,
    /// `None` when no episode was held out.
    pub metrics: Option<DetectorMetrics>,
    pub training: DetectorTraining,
    /// Multi-expert domains: the recommended tracker configuration (each expert's reference
    /// colour, [`identity`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracking: Option<mvsa_model::track::TrackingConfig>,
    /// What the reference colours were measured on and how well they name held-out boxes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub identity: Option<identity::IdentityReport>,
}

impl DetectorCard {
    /// Reads a card written by [`run`].
    pub fn read(dir: &Path) -> Result<Self, DetectorError> {
        let path = dir.join(CARD_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| DetectorError::Read {
            path: path.clone(),
            source,
        })?;
        Ok(serde_json::from_str(&text)?)
    }
}

/// The class list of a run: given, or the domain's built-in one; refused when empty or repeated.
pub fn classes(spec: &DomainSpec, given: Option<&[String]>) -> Result<Vec<String>, DetectorError> {
    let classes = match given {
        Some(c) => c.to_vec(),
        None => builtin_classes(&spec.name).ok_or_else(|| DetectorError::UnknownDomain {
            domain: spec.name.clone(),
        })?,
    };
    let mut sorted = classes.clone();
    sorted.sort();
    sorted.dedup();
    if classes.is_empty() || sorted.len() != classes.len() || classes.iter().any(String::is_empty) {
        return Err(DetectorError::Classes { classes });
    }
    Ok(classes)
}

/// The recommended detector configuration for a model of `classes` classes: ultralytics'
/// thresholds, the layout and class count pinned.
pub fn recommended_config(classes: usize) -> DetectConfig {
    DetectConfig {
        layout: Some(OutputLayout::Yolov8),
        classes: Some(classes),
        ..DetectConfig::default()
    }
}

/// The configuration detections are scored with (everything above 0.001).
pub fn eval_config(classes: usize) -> DetectConfig {
    DetectConfig {
        confidence_threshold: EVAL_CONFIDENCE_THRESHOLD,
        max_detections: Some(EVAL_MAX_DETECTIONS),
        ..recommended_config(classes)
    }
}

/// Scores detections against the images' ground truth: AP@0.5 per class, precision and recall
/// at the recommended confidence threshold.
pub fn score(
    images: &[DetImage],
    detections: Vec<Vec<mvsa_model::detect::Detection>>,
    classes: usize,
) -> Vec<ClassAp> {
    let results = train::results(images, detections);
    average_precision(
        &results,
        classes,
        MAP_IOU,
        recommended_config(classes).confidence_threshold,
    )
}

/// AP@0.5 with every detection and box relabelled class 0.
pub fn class_agnostic(
    images: &[DetImage],
    detections: &[Vec<mvsa_model::detect::Detection>],
) -> Option<f64> {
    let merged: Vec<map::ImageResult> = images
        .iter()
        .zip(detections)
        .map(|(im, d)| map::ImageResult {
            detections: d
                .iter()
                .map(|d| mvsa_model::detect::Detection { class: 0, ..*d })
                .collect(),
            truth: im
                .truth
                .iter()
                .map(|g| map::GroundTruth { class: 0, ..*g })
                .collect(),
        })
        .collect();
    average_precision(
        &merged,
        1,
        MAP_IOU,
        recommended_config(1).confidence_threshold,
    )
    .first()
    .and_then(|c| c.ap)
}

fn held_out(holdout_every: usize, e: usize) -> bool {
    holdout_every > 0 && (e + 1).is_multiple_of(holdout_every)
}

fn round_up(v: usize, m: usize) -> usize {
    v.div_ceil(m) * m
}

/// Trains, exports and scores a detector on `dataset`, writing `detector.onnx` and
/// `detector.json` into `out`.
pub fn run(
    spec: &DomainSpec,
    dataset: &Dataset,
    cfg: &DetectorRunConfig,
    out: &Path,
) -> Result<DetectorCard, DetectorError> {
    let ds = dataset.spec();
    if ds.digest() != spec.digest() {
        return Err(DetectorError::DomainMismatch {
            dataset: ds.name.clone(),
            dataset_digest: ds.digest(),
            domain: spec.name.clone(),
            domain_digest: spec.digest(),
        });
    }
    let classes = classes(spec, cfg.classes.as_deref())?;
    let n = dataset.episodes().len();
    let (test_eps, train_eps): (Vec<usize>, Vec<usize>) =
        (0..n).partition(|&e| held_out(cfg.holdout_every, e));
    if train_eps.is_empty() {
        return Err(DetectorError::NoTrainingEpisodes {
            holdout_every: cfg.holdout_every,
            episodes: n,
        });
    }
    // Scoring needs ONNX Runtime: fail before training when it is missing.
    if !test_eps.is_empty() {
        mvsa_model::runtime::environment(None).map_err(DetectError::from)?;
    }
    let images = load_images(dataset, &classes, &train_eps)?;
    if images.is_empty() {
        return Err(DetectorError::NoImages);
    }
    let boxes = box_counts(&images, classes.len());
    if boxes.iter().all(|&b| b == 0) {
        return Err(DetectorError::NoBoxes { classes });
    }
    for (class, _) in classes.iter().zip(&boxes).filter(|(_, b)| **b == 0) {
        tracing::warn!(%class, "no training box of this class; the detector will not learn it");
    }
    let stride = net::default_stride();
    let [width, height] = match cfg.input {
        Some(size) => size,
        None => {
            let cam = dataset.meta().cameras.first();
            let (w, h) = cam.map_or((160, 96), |c| (c.width as usize, c.height as usize));
            [round_up(w, stride), round_up(h, stride)]
        }
    };
    let arch = DetectorArch::new(width, height, classes.len())?;
    tracing::info!(
        images = images.len(),
        boxes = ?boxes,
        input = format!("{width}x{height}"),
        steps = cfg.train.steps,
        "training the detector"
    );
    let (net, stats) = train::train(&arch, &images, &cfg.train, cfg.progress)?;
    let train_images = images.len();
    drop(images);

    std::fs::create_dir_all(out).map_err(|source| DetectorError::Io {
        path: out.to_owned(),
        source,
    })?;
    // Both files are staged and renamed into place once both are written, the card last, as
    // the model export does: a run that fails leaves a detector already in `out` as it was.
    let model_path = crate::export::staged(out, MODEL_FILE);
    let card_path = crate::export::staged(out, CARD_FILE);
    let result = (|| -> Result<DetectorCard, DetectorError> {
        let bytes = export::export_onnx(&net, &arch)?;
        std::fs::write(&model_path, &bytes).map_err(|source| DetectorError::Io {
            path: model_path.clone(),
            source,
        })?;
        let sha256 =
            mvsa_model::manifest::file_sha256(&model_path).map_err(|source| DetectorError::Io {
                path: model_path.clone(),
                source,
            })?;

        let ids = |eps: &[usize]| -> Vec<String> {
            eps.iter()
                .filter_map(|&e| dataset.episodes().get(e).map(|ep| ep.id.clone()))
                .collect()
        };
        let metrics = if test_eps.is_empty() {
            None
        } else {
            let test = load_images(dataset, &classes, &test_eps)?;
            let config = eval_config(classes.len());
            let detections =
                train::detect_onnx(&model_path, &test, &config, SessionOptions::default())?;
            let agnostic = class_agnostic(&test, &detections);
            let per_class = score(&test, detections, classes.len());
            let map50 = mean_ap(&per_class);
            Some(DetectorMetrics {
                iou_threshold: MAP_IOU,
                episodes: ids(&test_eps),
                images: test.len(),
                map50,
                class_agnostic_ap50: agnostic,
                per_class: classes
                    .iter()
                    .zip(per_class)
                    .map(|(c, metric)| ClassMetric {
                        class: c.clone(),
                        metric,
                    })
                    .collect(),
                detect_config: config,
                how: format!(
                    "every camera image of the held-out episodes through {MODEL_FILE} on ONNX Runtime \
                 (mvsa_model::detect::Detector); VOC all-point AP at IoU >= {MAP_IOU}, boxes with \
                 fewer than {} visible pixels or under {} of their extent visible ignored",
                    data::MIN_VISIBLE_PX,
                    data::MIN_VISIBLE_FRACTION
                ),
            })
        };
        // The colours are a recommendation: a dataset they cannot be measured on (an expert never
        // seen) still gets its detector, and a card without `tracking`.
        let identity = if spec.n_experts() > 1 {
            match identity::measure(dataset, spec, &train_eps, &test_eps) {
                Ok(r) => Some(r),
                Err(DetectorError::Config { reason, .. }) => {
                    tracing::warn!("the card recommends no expert colours: {reason}");
                    None
                }
                Err(e) => return Err(e),
            }
        } else {
            None
        };
        let card = DetectorCard {
            tracking: identity.as_ref().map(identity::IdentityReport::tracking),
            identity,
            format: CARD_FORMAT.into(),
            format_version: CARD_FORMAT_VERSION,
            domain: spec.name.clone(),
            domain_digest: spec.digest(),
            model: MODEL_FILE.into(),
            sha256,
            layout: OutputLayout::Yolov8,
            input: InputCard {
                name: export::INPUT_NAME.into(),
                shape: vec![1, 3, height, width],
                width,
                height,
                preprocessing: format!(
                    "letterbox (aspect kept, centred, padded with {LETTERBOX_PAD}), RGB, NCHW, value / 255 \
                 (mvsa_model::detect::Letterbox)"
                ),
            },
            output: OutputCard {
                name: export::OUTPUT_NAME.into(),
                shape: vec![1, arch.channels(), arch.candidates()],
                rows: format!(
                    "cx, cy, w, h in network input pixels, then {} class scores in [0, 1] (no objectness); \
                 candidate n is grid cell (row n / {gw}, column n % {gw}) of stride {}",
                    classes.len(),
                    arch.stride(),
                    gw = arch.grid()[1],
                ),
            },
            detect_config: recommended_config(classes.len()),
            architecture: arch,
            metrics,
            training: DetectorTraining {
                dataset: cfg.dataset.clone(),
                episodes: ids(&train_eps),
                images: train_images,
                boxes,
                config: cfg.train.clone(),
                stats,
                command: cfg.command.clone(),
            },
            classes,
        };
        let text = serde_json::to_string_pretty(&card)?;
        std::fs::write(&card_path, text + "\n").map_err(|source| DetectorError::Io {
            path: card_path.clone(),
            source,
        })?;
        Ok(card)
    })();
    crate::export::settle_staged(out, &[MODEL_FILE, CARD_FILE], result)
        .map_err(|(path, source)| DetectorError::Io { path, source })?
}
