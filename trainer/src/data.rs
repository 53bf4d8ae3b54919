//! A dataset in memory as network inputs: per episode, per step, one preprocessed frame per view
//! (zeros where the camera gave none), which views are present, and the labels.
//!
//! Domains with several experts (patrol) use the paper's masking paradigm: every expert becomes
//! its own episode (`<episode>/<expert>`) whose frames keep only that expert's box (the
//! simulator's ground-truth boxes, `BoxLabel::id` = expert name, until the detector lands); a
//! view where the expert has no box is absent for it.

use mvsa_domain::{Dataset, DatasetError, DomainSpec};
use mvsa_model::manifest::Preprocessing;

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

/// Reads and preprocesses every step of every episode for the given views of `spec`.
pub fn load(
    dataset: &Dataset,
    spec: &DomainSpec,
    views: &[usize],
    preprocessing: &Preprocessing,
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
    let masking = experts > 1;
    let cameras: Vec<String> = dataset
        .meta()
        .cameras
        .iter()
        .map(|c| c.camera.clone())
        .collect();
    let mut episodes = Vec::with_capacity(dataset.episodes().len() * experts);
    for (e, episode) in dataset.episodes().iter().enumerate() {
        let mut per_expert: Vec<EpisodeData> = (0..experts)
            .map(|k| EpisodeData {
                id: if masking {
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
                    if !masking {
                        preprocessing.apply(frame, out);
                        present.push(true);
                        continue;
                    }
                    let expert_box = cameras
                        .get(view)
                        .and_then(|c| step.record.cameras.get(c))
                        .and_then(|c| c.boxes.iter().find(|b| b.id.as_deref() == Some(name)))
                        .map(|b| [b.x0, b.y0, b.x1, b.y1]);
                    match expert_box {
                        Some(bbox) => {
                            preprocessing.apply_masked(frame, Some(bbox), out);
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
    })
}
