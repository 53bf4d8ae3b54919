//! `mvsa-trainer onion-status`: the onion status from the shipped detector by the paper's rules
//! (`mvsa_model::onion_status`), scored per step against the ground truth and set beside the
//! accuracy of MVSA-Net's status classifier head on the same steps.
//!
//! Per step of each chosen episode: every view's frame through `detector.onnx` (ONNX Runtime,
//! `mvsa_model::detect::Detector` with the card's recommended configuration), the view's status
//! by [`OnionStatusConfig::view_status`] (a view without a frame is `unknown`), the views by
//! [`combine`]. Counted over every step and over the steps the classifier head is scored on
//! (step index >= window - 1, a full window behind it). The head's figure is the model
//! manifest's `test/status` (the trainer's held-out score): the trainer has no ONNX Runtime
//! session API of its own beyond the detector's, so the head is not re-run here.

use std::path::{Path, PathBuf};

use mvsa_domain::{Dataset, DatasetError};
use mvsa_model::detect::{DetectError, Detector};
use mvsa_model::manifest::{ManifestError, ModelDir};
use mvsa_model::onion_status::{
    ConveyorEnd, OnionStatus, OnionStatusConfig, OnionStatusError, Rule, combine,
};
use mvsa_model::runtime::SessionOptions;
use serde::{Deserialize, Serialize};

use super::{DetectorCard, DetectorError};

/// File names in the output directory.
pub const JSON_FILE: &str = "status_rules.json";
pub const MD_FILE: &str = "status_rules.md";
/// `format` of `status_rules.json`.
pub const FORMAT: &str = "mvsa-status-rules";
pub const FORMAT_VERSION: u32 = 1;
/// The manifest metric of the classifier head's held-out status accuracy.
pub const HEAD_METRIC: &str = "test/status";
/// Statuses in the order of the confusion matrices' rows and columns (the spec's order).
pub const STATUSES: [OnionStatus; 3] = [
    OnionStatus::Blemished,
    OnionStatus::Unblemished,
    OnionStatus::Unknown,
];

/// Why the comparison could not be made.
#[derive(Debug, thiserror::Error)]
pub enum StatusError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Detector(#[from] DetectorError),
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Config(#[from] OnionStatusError),
    #[error("the dataset is for domain {domain:?}; onion status needs an onion_sorting dataset")]
    Domain { domain: String },
    #[error(
        "the detector was trained for another domain spec (digest {detector}, the dataset's is {dataset})"
    )]
    DetectorDomain { detector: String, dataset: String },
    #[error("the detector has no class {class:?} (its classes: {classes:?})")]
    DetectorClass { class: String, classes: Vec<String> },
    #[error("episode {id:?} is not in the dataset (episodes: {known})")]
    UnknownEpisode { id: String, known: String },
    #[error("no episode to score; pass --episodes")]
    NoEpisodes,
    #[error(
        "step {step} of episode {episode:?} labels status {class:?}, not one of blemished, unblemished, unknown"
    )]
    Label {
        episode: String,
        step: u64,
        class: String,
    },
    #[error("cannot read or write {}: {source}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot read or encode JSON: {source}: {}", .path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// Per-step status counts: accuracy and a confusion matrix.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StatusCounts {
    pub steps: usize,
    pub correct: usize,
    /// `confusion[truth][predicted]`, both in [`STATUSES`] order.
    pub confusion: [[usize; 3]; 3],
}

fn index(s: OnionStatus) -> usize {
    match s {
        OnionStatus::Blemished => 0,
        OnionStatus::Unblemished => 1,
        OnionStatus::Unknown => 2,
    }
}

impl StatusCounts {
    pub fn add(&mut self, truth: OnionStatus, predicted: OnionStatus) {
        self.steps += 1;
        if truth == predicted {
            self.correct += 1;
        }
        if let Some(c) = self
            .confusion
            .get_mut(index(truth))
            .and_then(|row| row.get_mut(index(predicted)))
        {
            *c += 1;
        }
    }

    /// Correct over counted steps; `None` without steps.
    pub fn accuracy(&self) -> Option<f64> {
        (self.steps > 0).then(|| self.correct as f64 / self.steps as f64)
    }

    /// Steps of each true status.
    pub fn truth_totals(&self) -> [usize; 3] {
        self.confusion.map(|row| row.iter().sum())
    }

    /// Steps predicted as each status.
    pub fn predicted_totals(&self) -> [usize; 3] {
        let mut t = [0; 3];
        for row in &self.confusion {
            for (t, c) in t.iter_mut().zip(row) {
                *t += c;
            }
        }
        t
    }

    /// Accuracy over the steps whose truth is not `unknown`.
    pub fn known_truth_accuracy(&self) -> Option<f64> {
        let known = self.confusion[0][0] + self.confusion[1][1];
        let steps = self.truth_totals()[0] + self.truth_totals()[1];
        (steps > 0).then(|| known as f64 / steps as f64)
    }

    /// Accuracy of always answering the most frequent true status.
    pub fn majority_accuracy(&self) -> Option<f64> {
        let best = self.truth_totals().into_iter().max().unwrap_or(0);
        (self.steps > 0).then(|| best as f64 / self.steps as f64)
    }
}

/// How often each rule decided one view's status.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RuleCounts {
    /// No onion with confidence >= 0.5: `unknown`.
    pub no_onion: usize,
    pub at_end_effector: usize,
    pub closest_to_conveyor_end: usize,
    /// The camera gave no frame (the view counts as `unknown`).
    pub no_frame: usize,
    /// The view's resulting status, in [`STATUSES`] order.
    pub status: [usize; 3],
    /// Steps whose labels have no onion box in this view that the detector is scored on
    /// (visible on at least 4 pixels and 30 % of its extent): `no_onion` near this is right.
    #[serde(default)]
    pub no_visible_onion_box: usize,
}

/// One view's rule counts.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ViewRules {
    pub view: String,
    #[serde(flatten)]
    pub counts: RuleCounts,
}

/// The counting of one run: every step and the steps the classifier head is scored on.
#[derive(Debug, Clone, PartialEq)]
pub struct Tally {
    window: usize,
    pub all: StatusCounts,
    pub scored: StatusCounts,
    /// Per view, over the scored steps.
    pub rules: Vec<ViewRules>,
    /// Steps without a status label (not counted).
    pub unlabelled: usize,
}

impl Tally {
    /// A tally for `views` (names, dataset order); steps with index >= `window - 1` are scored.
    pub fn new(views: &[String], window: usize) -> Self {
        Self {
            window,
            all: StatusCounts::default(),
            scored: StatusCounts::default(),
            rules: views
                .iter()
                .map(|v| ViewRules {
                    view: v.clone(),
                    counts: RuleCounts::default(),
                })
                .collect(),
            unlabelled: 0,
        }
    }

    /// Counts step `step` (index within its episode): `views[v]` is view `v`'s status and the
    /// rule that decided it, `None` when the camera gave no frame. Returns the combined status.
    pub fn record(
        &mut self,
        step: usize,
        truth: Option<OnionStatus>,
        views: &[Option<(OnionStatus, Rule)>],
    ) -> OnionStatus {
        let statuses: Vec<OnionStatus> = views
            .iter()
            .map(|v| v.map_or(OnionStatus::Unknown, |(s, _)| s))
            .collect();
        let predicted = combine(&statuses);
        let Some(truth) = truth else {
            self.unlabelled += 1;
            return predicted;
        };
        self.all.add(truth, predicted);
        if step + 1 >= self.window {
            self.scored.add(truth, predicted);
            for (slot, view) in self.rules.iter_mut().zip(views) {
                let c = &mut slot.counts;
                match view {
                    None => c.no_frame += 1,
                    Some((_, Rule::NoOnion)) => c.no_onion += 1,
                    Some((_, Rule::AtEndEffector)) => c.at_end_effector += 1,
                    Some((_, Rule::ClosestToConveyorEnd)) => c.closest_to_conveyor_end += 1,
                }
                let s = view.map_or(OnionStatus::Unknown, |(s, _)| s);
                if let Some(n) = c.status.get_mut(index(s)) {
                    *n += 1;
                }
            }
        }
        predicted
    }

    /// Counts, for a scored step, the views whose labels have no visible onion box.
    pub fn record_visibility(&mut self, step: usize, visible_onion: &[bool]) {
        if step + 1 < self.window {
            return;
        }
        for (slot, visible) in self.rules.iter_mut().zip(visible_onion) {
            if !visible {
                slot.counts.no_visible_onion_box += 1;
            }
        }
    }
}

/// The configuration of the rules for the simulated onion world (`mvsa-sim`, 160x96 cameras):
/// the paper's thresholds and the conveyor's end per view as the direction of the belt's `+x`
/// end in that view's image.
///
/// The expert handles the onions nearest the bin side (`+x`) first (`sim/src/onion.rs`: onions
/// spread along x, handled in descending x unless shuffled), so `+x` is the end the next onion is
/// taken from. The belt (y = 0.5, z = 0.85) projects through the rigs of `sim/src/world.rs`
/// (`Camera::look_at`) so that from x = 0 to x = 0.55 it runs, in pixels of a 160x96 image,
/// (-47, 0) in `front` (the camera faces the expert: +x is to the left), (+7.7, -11.0) in
/// `side` and (+35.5, -19.4) in `top`. A direction rather than a point: the belt's `+x` end is
/// outside the front image, and a direction holds at any resolution of the same aspect.
pub fn sim_config() -> OnionStatusConfig {
    let mut config = OnionStatusConfig::default();
    for (view, dx, dy) in [
        ("front", -1.0, 0.0),
        ("side", 7.7, -11.0),
        ("top", 35.5, -19.4),
    ] {
        config
            .conveyor_end
            .insert(view.to_owned(), ConveyorEnd::Direction { dx, dy });
    }
    config
}

/// What `mvsa-trainer onion-status` was asked to do.
#[derive(Debug, Clone, PartialEq)]
pub struct StatusRunConfig {
    /// Episode ids; `None` takes the detector card's held-out episodes, else every 5th.
    pub episodes: Option<Vec<String>>,
    /// The rules' configuration; `None` takes [`sim_config`]. The class indices are always
    /// taken from the detector card.
    pub rules: Option<OnionStatusConfig>,
    /// Where `rules` came from, for the report.
    pub rules_source: String,
    pub command: String,
    /// Description of the dataset, for the report.
    pub dataset: String,
}

/// The detector used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorInfo {
    pub dir: String,
    pub sha256: String,
    pub classes: Vec<String>,
    pub detect_config: mvsa_model::detect::DetectConfig,
    /// Held-out AP@0.5 per class from the card, in class order.
    pub ap50: Vec<Option<f64>>,
    pub class_agnostic_ap50: Option<f64>,
    /// Episodes the card's metrics were scored on.
    pub held_out: Vec<String>,
}

/// The classifier head's side of the comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassifierInfo {
    pub dir: String,
    pub model_id: String,
    pub variant: String,
    pub metric: String,
    /// The manifest's `test/status`.
    pub accuracy: Option<f64>,
    /// The manifest's `test/samples`.
    pub samples: Option<usize>,
    /// Episodes the model held out for its test scores, from its training description.
    pub held_out: Option<Vec<String>>,
    /// Whether the head was scored on the very steps counted here (same episodes, same count).
    pub same_steps: bool,
    pub training_data: String,
}

/// The whole result, `status_rules.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusRulesReport {
    pub format: String,
    pub format_version: u32,
    pub domain: String,
    pub dataset: String,
    pub episodes: Vec<String>,
    pub window: usize,
    /// Confusion-matrix order.
    pub statuses: Vec<String>,
    pub detector: DetectorInfo,
    pub config: OnionStatusConfig,
    pub config_source: String,
    /// Every labelled step.
    pub all: StatusCounts,
    /// The steps the classifier head is scored on (index >= window - 1).
    pub scored: StatusCounts,
    /// Per view, over the scored steps.
    pub rules: Vec<ViewRules>,
    pub unlabelled: usize,
    /// The rules on the same detections with other conveyor ends (scored steps).
    #[serde(default)]
    pub sensitivity: Vec<Alternative>,
    pub classifier: ClassifierInfo,
    pub command: String,
    pub seconds: f64,
}

/// The rules' accuracy with another conveyor end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alternative {
    pub conveyor_end: String,
    pub steps: usize,
    pub accuracy: Option<f64>,
    pub known_truth_accuracy: Option<f64>,
}

type Decided = Option<(OnionStatus, Rule)>;

fn view_statuses(
    config: &OnionStatusConfig,
    views: &[String],
    per_view: &[Option<(Vec<mvsa_model::detect::Detection>, u32, u32)>],
) -> Vec<Decided> {
    views
        .iter()
        .zip(per_view)
        .map(|(view, d)| {
            d.as_ref().map(|(dets, w, h)| {
                let s = config.view_status(view, dets, *w, *h);
                (s.status, s.rule)
            })
        })
        .collect()
}

/// `config` with every view's conveyor end reversed, and with no per-view end at all (the
/// library default, the middle of the right edge, in every view).
fn alternatives(config: &OnionStatusConfig) -> Vec<(String, OnionStatusConfig)> {
    let reverse = |e: &ConveyorEnd| match *e {
        ConveyorEnd::Direction { dx, dy } => ConveyorEnd::Direction { dx: -dx, dy: -dy },
        ConveyorEnd::Point { x, y } => ConveyorEnd::Point {
            x: 1.0 - x,
            y: 1.0 - y,
        },
    };
    let mut reversed = config.clone();
    for e in reversed.conveyor_end.values_mut() {
        *e = reverse(e);
    }
    reversed.default_conveyor_end = reverse(&config.default_conveyor_end);
    let mut default = config.clone();
    default.conveyor_end.clear();
    default.default_conveyor_end = ConveyorEnd::default();
    vec![
        ("every view's end reversed".to_owned(), reversed),
        (
            "the library default in every view (a point, the middle of the right edge)".to_owned(),
            default,
        ),
    ]
}

fn episode_ids(dataset: &Dataset, indices: &[usize]) -> Vec<String> {
    indices
        .iter()
        .filter_map(|&e| dataset.episodes().get(e).map(|ep| ep.id.clone()))
        .collect()
}

/// `K` of "held out every Kth episode" in a model's training description (the trainer's
/// wording).
fn holdout_every(training_data: &str) -> Option<usize> {
    let rest = training_data.split("held out every ").nth(1)?;
    let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
    digits.parse().ok().filter(|k| *k > 0)
}

fn truth_of(
    record: &mvsa_domain::StepRecord,
    episode: &str,
) -> Result<Option<OnionStatus>, StatusError> {
    let Some(class) = record.experts.first().and_then(|e| e.state.get("status")) else {
        return Ok(None);
    };
    STATUSES
        .into_iter()
        .find(|s| s.as_str() == class)
        .map(Some)
        .ok_or_else(|| StatusError::Label {
            episode: episode.to_owned(),
            step: record.step,
            class: class.clone(),
        })
}

/// Runs the detector rules on the chosen episodes and writes `status_rules.json` and
/// `status_rules.md` into `out`.
pub fn run(
    dataset: &Dataset,
    detector_dir: &Path,
    model_dir: &Path,
    cfg: &StatusRunConfig,
    out: &Path,
) -> Result<StatusRulesReport, StatusError> {
    let started = std::time::Instant::now();
    let spec = dataset.spec();
    if spec.name != "onion_sorting" {
        return Err(StatusError::Domain {
            domain: spec.name.clone(),
        });
    }
    let card = DetectorCard::read(detector_dir)?;
    if card.domain_digest != spec.digest() {
        return Err(StatusError::DetectorDomain {
            detector: card.domain_digest.clone(),
            dataset: spec.digest(),
        });
    }
    let class = |name: &str| {
        card.classes
            .iter()
            .position(|c| c == name)
            .ok_or_else(|| StatusError::DetectorClass {
                class: name.to_owned(),
                classes: card.classes.clone(),
            })
    };
    let mut config = cfg.rules.clone().unwrap_or_else(sim_config);
    config.blemished_class = class("onion_blemished")?;
    config.unblemished_class = class("onion_unblemished")?;
    config.eef_class = class("hand")?;
    config.validate()?;
    let model = ModelDir::open_for(model_dir, spec)?;

    let n = dataset.episodes().len();
    let episodes: Vec<usize> = match &cfg.episodes {
        Some(ids) => ids
            .iter()
            .map(|id| {
                dataset
                    .episodes()
                    .iter()
                    .position(|ep| ep.id == *id)
                    .ok_or_else(|| StatusError::UnknownEpisode {
                        id: id.clone(),
                        known: episode_ids(dataset, &(0..n).collect::<Vec<_>>()).join(", "),
                    })
            })
            .collect::<Result<_, _>>()?,
        None => {
            let held: Vec<String> = card
                .metrics
                .as_ref()
                .map(|m| m.episodes.clone())
                .unwrap_or_default();
            let from_card: Vec<usize> = (0..n)
                .filter(|&e| {
                    dataset
                        .episodes()
                        .get(e)
                        .is_some_and(|ep| held.contains(&ep.id))
                })
                .collect();
            if from_card.is_empty() {
                (0..n).filter(|e| (e + 1).is_multiple_of(5)).collect()
            } else {
                from_card
            }
        }
    };
    if episodes.is_empty() {
        return Err(StatusError::NoEpisodes);
    }

    let env = mvsa_model::runtime::environment(None).map_err(DetectError::from)?;
    let mut detector = Detector::open(
        env,
        &detector_dir.join(&card.model),
        SessionOptions::default(),
        card.detect_config.clone(),
    )?;
    let views: Vec<String> = dataset
        .meta()
        .cameras
        .iter()
        .map(|c| c.view.clone())
        .collect();
    let mut tally = Tally::new(&views, spec.window);
    // Per step: its index, truth and each view's detections with the image size.
    type ViewDets = Option<(Vec<mvsa_model::detect::Detection>, u32, u32)>;
    let mut kept: Vec<(usize, Option<OnionStatus>, Vec<ViewDets>)> = Vec::new();
    for &e in &episodes {
        let id = dataset
            .episodes()
            .get(e)
            .map(|ep| ep.id.clone())
            .unwrap_or_default();
        for (t, step) in dataset.steps(e).enumerate() {
            let step = step?;
            let truth = truth_of(step.record, &id)?;
            let mut per_view = Vec::with_capacity(views.len());
            for frame in &step.frames {
                per_view.push(match frame {
                    None => None,
                    Some(f) => Some((
                        detector.detect(&f.rgb, f.width, f.height)?,
                        f.width,
                        f.height,
                    )),
                });
            }
            let decided = view_statuses(&config, &views, &per_view);
            if truth.is_some() {
                let visible: Vec<bool> = dataset
                    .meta()
                    .cameras
                    .iter()
                    .map(|cam| {
                        step.record.cameras.get(&cam.camera).is_some_and(|c| {
                            c.boxes.iter().any(|b| {
                                b.class.starts_with("onion")
                                    && b.visible_px >= super::data::MIN_VISIBLE_PX
                                    && b.visible_fraction >= super::data::MIN_VISIBLE_FRACTION
                            })
                        })
                    })
                    .collect();
                tally.record_visibility(t, &visible);
            }
            tally.record(t, truth, &decided);
            kept.push((t, truth, per_view));
        }
    }
    // The conveyor end is the one free geometric choice: the same detections under others.
    let sensitivity = alternatives(&config)
        .into_iter()
        .map(|(conveyor_end, alt)| {
            let mut t = Tally::new(&views, spec.window);
            for (step, truth, per_view) in &kept {
                t.record(*step, *truth, &view_statuses(&alt, &views, per_view));
            }
            Alternative {
                conveyor_end,
                steps: t.scored.steps,
                accuracy: t.scored.accuracy(),
                known_truth_accuracy: t.scored.known_truth_accuracy(),
            }
        })
        .collect();

    let ids = episode_ids(dataset, &episodes);
    let m = &model.manifest;
    let held_out = holdout_every(&m.training.data).map(|k| {
        episode_ids(
            dataset,
            &(0..n)
                .filter(|e| (e + 1).is_multiple_of(k))
                .collect::<Vec<_>>(),
        )
    });
    let samples = m.metrics.get("test/samples").map(|s| *s as usize);
    let classifier = ClassifierInfo {
        dir: model_dir.display().to_string(),
        model_id: m.model_id.clone(),
        variant: m.variant.to_string(),
        metric: HEAD_METRIC.into(),
        accuracy: m.metrics.get(HEAD_METRIC).copied(),
        samples,
        same_steps: held_out.as_ref() == Some(&ids) && samples == Some(tally.scored.steps),
        held_out,
        training_data: m.training.data.clone(),
    };
    let detector_info = DetectorInfo {
        dir: detector_dir.display().to_string(),
        sha256: card.sha256.clone(),
        classes: card.classes.clone(),
        detect_config: card.detect_config.clone(),
        ap50: card
            .metrics
            .as_ref()
            .map(|m| m.per_class.iter().map(|c| c.metric.ap).collect())
            .unwrap_or_default(),
        class_agnostic_ap50: card.metrics.as_ref().and_then(|m| m.class_agnostic_ap50),
        held_out: card
            .metrics
            .as_ref()
            .map(|m| m.episodes.clone())
            .unwrap_or_default(),
    };
    let report = StatusRulesReport {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        domain: spec.name.clone(),
        dataset: cfg.dataset.clone(),
        episodes: ids,
        window: spec.window,
        statuses: STATUSES.iter().map(|s| s.as_str().to_owned()).collect(),
        detector: detector_info,
        config,
        config_source: cfg.rules_source.clone(),
        all: tally.all,
        scored: tally.scored,
        rules: tally.rules,
        unlabelled: tally.unlabelled,
        sensitivity,
        classifier,
        command: cfg.command.clone(),
        seconds: started.elapsed().as_secs_f64(),
    };
    write(&report, out)?;
    Ok(report)
}

/// Writes `status_rules.json` and `status_rules.md` into `out`.
pub fn write(report: &StatusRulesReport, out: &Path) -> Result<(), StatusError> {
    std::fs::create_dir_all(out).map_err(|source| StatusError::Io {
        path: out.to_owned(),
        source,
    })?;
    let json = out.join(JSON_FILE);
    let text = serde_json::to_string_pretty(report).map_err(|source| StatusError::Json {
        path: json.clone(),
        source,
    })?;
    crate::write_atomic(&json, (text + "\n").as_bytes())
        .map_err(|source| StatusError::Io { path: json, source })?;
    let md = out.join(MD_FILE);
    crate::write_atomic(&md, report.markdown().as_bytes())
        .map_err(|source| StatusError::Io { path: md, source })
}

/// Reads `status_rules.json` from `dir`.
pub fn read(dir: &Path) -> Result<StatusRulesReport, StatusError> {
    let path = dir.join(JSON_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| StatusError::Io {
        path: path.clone(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| StatusError::Json { path, source })
}

fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{:.1} %", 100.0 * v))
}

fn confusion_table(c: &StatusCounts) -> String {
    let mut s = String::from(
        "| truth \\ predicted | blemished | unblemished | unknown | total |\n| --- | --- | --- | --- | --- |\n",
    );
    for (status, row) in STATUSES.iter().zip(&c.confusion) {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            status.as_str(),
            row[0],
            row[1],
            row[2],
            row.iter().sum::<usize>()
        ));
    }
    let p = c.predicted_totals();
    s.push_str(&format!(
        "| total | {} | {} | {} | {} |\n",
        p[0], p[1], p[2], c.steps
    ));
    s
}

impl StatusRulesReport {
    /// The comparison table and the rules' confusion matrix, for the cross-validation report.
    pub fn summary_markdown(&self) -> String {
        let c = &self.scored;
        let head = &self.classifier;
        let mut s = format!(
            "Episodes {} of {}, the {} steps with a full {}-frame window (step index >= {}); \
             `mvsa-trainer onion-status` ({MD_FILE} beside this report has the details).\n\n",
            self.episodes.join(", "),
            self.dataset,
            c.steps,
            self.window,
            self.window.saturating_sub(1),
        );
        s.push_str("| status from | accuracy | steps | note |\n| --- | --- | --- | --- |\n");
        s.push_str(&format!(
            "| detector + the paper's rules | {} | {} | result `unknown` on {} steps; {} of the steps are truly `unknown` |\n",
            pct(c.accuracy()),
            c.steps,
            c.predicted_totals()[2],
            c.truth_totals()[2],
        ));
        s.push_str(&format!(
            "| MVSA-Net status classifier head ({}) | {} | {} | manifest `{}`{} |\n",
            head.variant,
            pct(head.accuracy),
            head.samples
                .map_or_else(|| "-".to_owned(), |n| n.to_string()),
            head.metric,
            if head.same_steps {
                ", the same episodes and steps"
            } else {
                "; NOT verified to be the same steps (other held-out episodes or count)"
            },
        ));
        s.push_str(&format!(
            "| always the most frequent true status | {} | {} | labels only |\n\n",
            pct(c.majority_accuracy()),
            c.steps
        ));
        s.push_str("Detector rules, truth against predicted:\n\n");
        s.push_str(&confusion_table(c));
        s
    }

    /// The whole `status_rules.md`.
    pub fn markdown(&self) -> String {
        let c = &self.scored;
        let d = &self.detector;
        let mut s =
            String::from("# Onion status: detector rules against MVSA-Net's classifier head\n\n");
        s.push_str(&self.summary_markdown());
        s.push_str(&format!(
            "\nOn every labelled step of those episodes (including the first {} without a full \
             window): rules {} over {} steps. Rules on the steps whose truth is not `unknown`: {}. \
             Unlabelled steps skipped: {}.\n\n",
            self.window.saturating_sub(1),
            pct(self.all.accuracy()),
            self.all.steps,
            pct(c.known_truth_accuracy()),
            self.unlabelled,
        ));
        s.push_str("## Which rule decided each view (scored steps)\n\n");
        s.push_str(
            "| view | no onion >= 0.5 (unknown) | onion at the end-effector | onion nearest the conveyor end | no frame | -> blemished | -> unblemished | -> unknown | labels: no visible onion box |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
        );
        for v in &self.rules {
            let r = &v.counts;
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                v.view,
                r.no_onion,
                r.at_end_effector,
                r.closest_to_conveyor_end,
                r.no_frame,
                r.status[0],
                r.status[1],
                r.status[2],
                r.no_visible_onion_box,
            ));
        }
        let ap = |k: usize| {
            d.ap50
                .get(k)
                .copied()
                .flatten()
                .map_or_else(|| "-".to_owned(), |a| format!("{a:.3}"))
        };
        if !self.sensitivity.is_empty() {
            s.push_str(&format!(
                "\n## Sensitivity to the conveyor end\n\nThe same detections, other conveyor \
                 ends (the configured one: {}):\n\n| conveyor end | accuracy | on known-status \
                 steps | steps |\n| --- | --- | --- | --- |\n",
                pct(c.accuracy())
            ));
            for a in &self.sensitivity {
                s.push_str(&format!(
                    "| {} | {} | {} | {} |\n",
                    a.conveyor_end,
                    pct(a.accuracy),
                    pct(a.known_truth_accuracy),
                    a.steps
                ));
            }
        }
        s.push_str(&format!(
            "\n## Configuration\n\n- detector: `{}` (sha256 `{}`), classes {:?}, confidence {} \
             and NMS IoU {} (the card's recommended `DetectConfig`); held-out AP@0.5 on {}: {} \
             {}, {} {}, {} {}, class-agnostic {}.\n",
            d.dir,
            d.sha256,
            d.classes,
            d.detect_config.confidence_threshold,
            d.detect_config.iou_threshold,
            d.held_out.join(", "),
            d.classes.first().map_or("", String::as_str),
            ap(0),
            d.classes.get(1).map_or("", String::as_str),
            ap(1),
            d.classes.get(2).map_or("", String::as_str),
            ap(2),
            d.class_agnostic_ap50
                .map_or_else(|| "-".to_owned(), |a| format!("{a:.3}")),
        ));
        let cfg = &self.config;
        s.push_str(&format!(
            "- rules ({}): onion confidence >= {}, end-effector = the most confident `hand` with \
             confidence >= {}, at the end-effector when closer than {} px at {} px width \
             ({} px at the cameras' {} px), distance {:?}; conveyor end per view: {}.\n",
            self.config_source,
            cfg.min_onion_confidence,
            cfg.min_eef_confidence,
            cfg.eef_distance_px,
            cfg.reference_width_px,
            cfg.eef_distance_for_width(160),
            160,
            cfg.eef_distance,
            cfg.conveyor_end
                .iter()
                .map(|(v, e)| format!("{v} {e:?}"))
                .collect::<Vec<_>>()
                .join(", "),
        ));
        s.push_str(&format!(
            "- classifier head: `{}` (model {}, variant {}), `{}` = {} on {} samples; it held \
             out {} (its training data: {}).\n",
            self.classifier.dir,
            self.classifier.model_id,
            self.classifier.variant,
            self.classifier.metric,
            pct(self.classifier.accuracy),
            self.classifier
                .samples
                .map_or_else(|| "-".to_owned(), |n| n.to_string()),
            self.classifier
                .held_out
                .as_ref()
                .map_or_else(|| "unknown episodes".to_owned(), |h| h.join(", ")),
            self.classifier.training_data,
        ));
        s.push_str(&format!(
            "- command: `{}` ({:.1} s)\n\n",
            self.command, self.seconds
        ));
        s.push_str(&self.explanation());
        s
    }

    /// What the numbers mean, from the counts themselves.
    fn explanation(&self) -> String {
        let c = &self.scored;
        let truth = c.truth_totals();
        let predicted = c.predicted_totals();
        let mut s = String::from("## Reading the result\n\n");
        let per_view = |f: fn(&RuleCounts) -> usize| {
            self.rules
                .iter()
                .map(|v| format!("{} {}", v.view, f(&v.counts)))
                .collect::<Vec<_>>()
                .join(", ")
        };
        s.push_str(&format!(
            "- The rules and the labels mean different things by `unknown`. The simulator labels \
             the status `unknown` while the expert claims an onion, until inspection starts \
             (the expert's own knowledge, `sim/src/onion.rs`); the rules answer `unknown` only \
             when no view has an onion detected at >= 0.5. A view finds no onion ({} of the {} \
             steps) about as often as its labels have no visible onion box ({}), but every view \
             at once only on {} steps, while {} steps ({}) are truly `unknown`: the rules lose \
             {} of those by construction.\n",
            per_view(|r| r.no_onion),
            c.steps,
            per_view(|r| r.no_visible_onion_box),
            predicted[2],
            truth[2],
            pct((c.steps > 0).then(|| truth[2] as f64 / c.steps as f64)),
            truth[2].saturating_sub(c.confusion[2][2]),
        ));
        s.push_str(&format!(
            "- On the {} steps with a known status the rules get {} right. Their label is the \
             detector's onion class, and the detector mixes the two onion classes up: its \
             held-out class APs are {} (blemished) and {} (unblemished) while its class-agnostic \
             AP is {}. That is mostly the simulator's labels: a blemished onion's box is \
             `onion_blemished` in every frame, but its blemish, a patch on one side, is visible \
             in only 17-29 % of a view's frames, so most blemished boxes look exactly like \
             unblemished ones. The combination across views then makes any one view's \
             `blemished` win: {} steps were predicted blemished against {} truly blemished.\n",
            truth[0] + truth[1],
            pct(c.known_truth_accuracy()),
            self.detector
                .ap50
                .first()
                .copied()
                .flatten()
                .map_or_else(|| "-".to_owned(), |a| format!("{a:.2}")),
            self.detector
                .ap50
                .get(1)
                .copied()
                .flatten()
                .map_or_else(|| "-".to_owned(), |a| format!("{a:.2}")),
            self.detector
                .class_agnostic_ap50
                .map_or_else(|| "-".to_owned(), |a| format!("{a:.2}")),
            predicted[0],
            truth[0],
        ));
        s.push_str(
            "- The conveyor end was set from the geometry (the end the expert takes the next \
             onion from), not tuned on these steps; the sensitivity table shows how much the \
             choice moves the result. When no onion is in the hand, the label is `unknown` \
             (claiming) or the status of the onion just placed (in the bin, or back at the \
             belt's +x end), which the onion nearest any end of the belt need not share, so no \
             choice of end fits these labels well.\n",
        );
        s.push_str(
            "- The classifier head is trained on these very labels, the `unknown` of the claim \
             phase included, from whole RGB-D frames (hand and onion pose included), so it can \
             learn when the status becomes known; the rules cannot. The comparison is therefore \
             of the paper's pipeline as specified against the learned head on this simulator's \
             labelling, not of the detector's localisation (class-agnostic AP above). The head's \
             figure is its manifest's: its per-step predictions are not recomputed here, so it \
             has no confusion matrix and no accuracy on the known-status steps alone.\n",
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holdout_is_read_from_the_trainers_wording() {
        assert_eq!(
            holdout_every("x (5 episodes); held out every 5th episode for test"),
            Some(5)
        );
        assert_eq!(holdout_every("held out every 0th episode"), None);
        assert_eq!(holdout_every("nothing"), None);
    }

    #[test]
    fn the_sim_configuration_is_valid() {
        let c = sim_config();
        c.validate().unwrap();
        assert_eq!(c.conveyor_end.len(), 3);
    }
}
