//! A dataset in memory as network inputs: per episode, per step, one preprocessed frame per view
//! (zeros where the camera gave none), which views are present, and the labels.
//!
//! Domains with several experts (patrol) use the paper's masking paradigm: every expert becomes
//! its own episode (`<episode>/<expert>`) whose frames keep only that expert's box; a view where
//! the expert has no box is absent for it. The boxes come from [`Masking`]: the simulator's
//! ground truth (`BoxLabel::id` = expert name), or the detector and trackers the fusion server
//! runs ([`mvsa_model::experts::ExpertSplitter`], the same code), so that training and scoring
//! see the frames the server will see, identity mistakes included.

use mvsa_domain::{Dataset, DatasetError, DomainSpec};
use mvsa_model::detect::iou;
use mvsa_model::experts::{ExpertSplitter, ExpertsConfig, ExpertsError, Masked};
use mvsa_model::manifest::Preprocessing;
use mvsa_model::runtime::{RuntimeError, SessionOptions};
use serde::{Deserialize, Serialize};

/// Where a multi-expert domain's per-expert boxes come from.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Masking {
    /// The simulator's ground-truth boxes (labels only a simulator has).
    #[default]
    GroundTruth,
    /// A YOLO-format detector and one tracker per view, as the fusion server runs them.
    Detector(ExpertsConfig),
}

impl Masking {
    /// One line for reports and manifests.
    pub fn describe(&self) -> String {
        match self {
            Masking::GroundTruth => "the simulator's ground-truth boxes".to_owned(),
            Masking::Detector(c) => format!(
                "the detector {} (class {:?}) and one tracker per view, as the fusion server runs them",
                c.detector.display(),
                c.class
            ),
        }
    }
}

/// Why a dataset cannot be used for training.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(
        "the dataset is for domain {dataset:?} (digest {dataset_digest}), the model for {model:?} (digest {model_digest})"
    )]
    Domain {
        dataset: String,
        dataset_digest: String,
        model: String,
        model_digest: String,
    },
    #[error("step {step} of episode {episode:?} has bad labels: {reason}")]
    Labels {
        episode: String,
        step: u64,
        reason: String,
    },
    #[error("the dataset has no episode with at least {window} labelled steps")]
    TooShort { window: usize },
    #[error(transparent)]
    Experts(Box<ExpertsError>),
    #[error(transparent)]
    Runtime(Box<RuntimeError>),
}

impl From<ExpertsError> for DataError {
    fn from(e: ExpertsError) -> Self {
        Self::Experts(Box::new(e))
    }
}

impl From<RuntimeError> for DataError {
    fn from(e: RuntimeError) -> Self {
        Self::Runtime(Box::new(e))
    }
}

/// How well the per-expert boxes of one [`load`] match the simulator's ground truth, over the
/// (expert, step, view) triples whose frame was present.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MaskingStats {
    pub frames: usize,
    /// Triples where the ground truth has a box of the expert.
    pub truth: usize,
    /// Triples where the masking found the expert.
    pub found: usize,
    /// Found, and the box overlaps the expert's own ground-truth box (IoU >= 0.5).
    pub correct: usize,
    /// Found, and the box overlaps another expert's ground-truth box instead (IoU >= 0.5): an
    /// identity swap.
    pub swapped: usize,
    /// Detector or tracker failures (those frames count as not found).
    pub errors: usize,
}

/// One episode's inputs and labels.
#[derive(Debug, Clone)]
pub struct EpisodeData {
    pub id: String,
    /// Index of the dataset episode it comes from (experts of one recording share it, and
    /// cross-validation keeps them in one fold).
    pub source: usize,
    /// Per view: `steps * frame_len` values.
    pub frames: Vec<Vec<f32>>,
    /// `[step][view]`.
    pub present: Vec<Vec<bool>>,
    /// `[step]`: class index per state variable, `None` if unlabelled.
    pub state: Vec<Option<Vec<usize>>>,
    /// `[step]`.
    pub action: Vec<Option<usize>>,
}

impl EpisodeData {
    pub fn len(&self) -> usize {
        self.present.len()
    }

    pub fn is_empty(&self) -> bool {
        self.present.is_empty()
    }

    /// Whether steps `start..start+len` are all labelled.
    pub fn labelled(&self, start: usize, len: usize) -> bool {
        (start..start + len).all(|t| {
            self.state.get(t).is_some_and(Option::is_some)
                && self.action.get(t).is_some_and(Option::is_some)
        })
    }
}

/// A whole dataset in memory.
#[derive(Debug, Clone)]
pub struct Loaded {
    pub preprocessing: Preprocessing,
    /// Views of the model, as indices into the domain's views.
    pub views: Vec<usize>,
    pub episodes: Vec<EpisodeData>,
    /// Zero for single-expert domains.
    pub masking: MaskingStats,
}

impl Loaded {
    pub fn frame_len(&self) -> usize {
        self.preprocessing.frame_len()
    }

    pub fn steps(&self) -> usize {
        self.episodes.iter().map(EpisodeData::len).sum()
    }

    /// Indices of the episodes whose source (dataset episode) satisfies `pick`.
    pub fn select(&self, pick: impl Fn(usize) -> bool) -> Vec<usize> {
        (0..self.episodes.len())
            .filter(|&i| pick(self.episodes[i].source))
            .collect()
    }
}

/// Reads and preprocesses every step of every episode for the given views of `spec`; a
/// multi-expert domain is masked as `masking` says (single-expert domains ignore it).
pub fn load(
    dataset: &Dataset,
    spec: &DomainSpec,
    views: &[usize],
    preprocessing: &Preprocessing,
    masking: &Masking,
) -> Result<Loaded, DataError> {
    let ds_spec = dataset.spec();
    if ds_spec.digest() != spec.digest() {
        return Err(DataError::Domain {
            dataset: ds_spec.name.clone(),
            dataset_digest: ds_spec.digest(),
            model: spec.name.clone(),
            model_digest: spec.digest(),
        });
    }
    let frame_len = preprocessing.frame_len();
    let experts = spec.n_experts();
    let split = experts > 1;
    let cameras = dataset.meta().camera_names();
    // Trackers are per view and independent, so every domain view gets one and `split` is
    // indexed by the domain's view index whichever views this model uses.
    let mut splitter = match masking {
        Masking::Detector(config) if split => {
            let env = mvsa_model::runtime::environment(None)?;
            let names: Vec<String> = spec.views.iter().map(|v| v.name.clone()).collect();
            Some(ExpertSplitter::open(
                config,
                spec,
                &names,
                env,
                SessionOptions::default(),
            )?)
        }
        _ => None,
    };
    let mut stats = MaskingStats::default();
    let mut episodes = Vec::with_capacity(dataset.episodes().len() * experts);
    for (e, episode) in dataset.episodes().iter().enumerate() {
        if let Some(s) = splitter.as_mut() {
            s.reset();
        }
        let mut per_expert: Vec<EpisodeData> = (0..experts)
            .map(|k| EpisodeData {
                id: if split {
                    format!("{}/{}", episode.id, spec.experts.names[k])
                } else {
                    episode.id.clone()
                },
                source: e,
                frames: vec![Vec::new(); views.len()],
                present: Vec::new(),
                state: Vec::new(),
                action: Vec::new(),
            })
            .collect();
        for step in dataset.steps(e) {
            let step = step?;
            let classes = step
                .record
                .classes(spec)
                .map_err(|reason| DataError::Labels {
                    episode: episode.id.clone(),
                    step: step.record.step,
                    reason,
                })?;
            // Per model view: per expert, the detector's masked frame (detector masking only).
            let detected: Vec<Vec<Option<Masked>>> = match splitter.as_mut() {
                Some(s) => views
                    .iter()
                    .map(
                        |&view| match step.frames.get(view).and_then(Option::as_ref) {
                            Some(frame) => {
                                let (inputs, error) = s.split(view, frame, preprocessing);
                                if let Some(err) = error {
                                    stats.errors += 1;
                                    tracing::warn!(episode = %episode.id, view, "detector: {err}");
                                }
                                inputs
                            }
                            None => vec![None; experts],
                        },
                    )
                    .collect(),
                None => Vec::new(),
            };
            for (k, (data, expert)) in per_expert.iter_mut().zip(classes).enumerate() {
                data.state.push(expert.state);
                data.action.push(expert.action);
                let name = &spec.experts.names[k];
                let mut present = Vec::with_capacity(views.len());
                for (slot, &view) in views.iter().enumerate() {
                    let start = data.frames[slot].len();
                    data.frames[slot].resize(start + frame_len, 0.0);
                    let Some(frame) = step.frames.get(view).and_then(Option::as_ref) else {
                        present.push(false);
                        continue;
                    };
                    let out = &mut data.frames[slot][start..];
                    if !split {
                        preprocessing.apply(frame, out);
                        present.push(true);
                        continue;
                    }
                    stats.frames += 1;
                    let truth_boxes = cameras
                        .get(view)
                        .and_then(|c| step.record.cameras.get(c))
                        .map(|c| c.boxes.as_slice())
                        .unwrap_or_default();
                    let expert_box = truth_boxes
                        .iter()
                        .find(|b| b.id.as_deref() == Some(name))
                        .map(|b| [b.x0, b.y0, b.x1, b.y1]);
                    if expert_box.is_some() {
                        stats.truth += 1;
                    }
                    if let Some(per_view) = detected.get(slot) {
                        match per_view.get(k).and_then(Option::as_ref) {
                            Some(masked) => {
                                out.copy_from_slice(&masked.input);
                                stats.found += 1;
                                let overlaps = |b: &mvsa_domain::BoxLabel| {
                                    let t = [b.x0, b.y0, b.x1, b.y1].map(|v| v as f32);
                                    iou(&t, &masked.bbox) >= 0.5
                                };
                                let experts_boxes = truth_boxes.iter().filter(|b| {
                                    b.id.as_deref().is_some_and(|id| {
                                        spec.experts.names.iter().any(|n| n == id)
                                    })
                                });
                                for b in experts_boxes {
                                    if overlaps(b) {
                                        if b.id.as_deref() == Some(name) {
                                            stats.correct += 1;
                                        } else {
                                            stats.swapped += 1;
                                        }
                                        break;
                                    }
                                }
                                present.push(true);
                            }
                            None => present.push(false),
                        }
                        continue;
                    }
                    match expert_box {
                        Some(bbox) => {
                            preprocessing.apply_masked(frame, Some(bbox), out);
                            stats.found += 1;
                            stats.correct += 1;
                            present.push(true);
                        }
                        None => present.push(false),
                    }
                }
                data.present.push(present);
            }
        }
        episodes.extend(per_expert);
    }
    Ok(Loaded {
        preprocessing: preprocessing.clone(),
        views: views.to_vec(),
        episodes,
        masking: stats,
    })
}
