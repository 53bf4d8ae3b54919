//! MVSA-Net inference on ONNX Runtime: the state graph on each synchronized set, the action
//! encoder once per frame (cached), the temporal head over the last `window` encodings, and
//! the shared decision function (`mvsa_model::decision`) over their logits.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;

use mvsa_domain::DomainSpec;
use mvsa_model::decision::{self, Fused};
use mvsa_model::manifest::{GraphRole, GraphSpec, Manifest, ModelDir};
use mvsa_model::runtime::{self, SessionOptions};
use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Manifest(#[from] mvsa_model::manifest::ManifestError),
    #[error(transparent)]
    Runtime(#[from] runtime::RuntimeError),
    #[error("model {dir}: {reason}")]
    Model { dir: String, reason: String },
    #[error("inference ({graph}): {reason}")]
    Run { graph: &'static str, reason: String },
    #[error("decision: {0}")]
    Decision(#[from] decision::DecisionError),
}

/// One view's preprocessed frame ([`Engine::frame_len`] values, CHW).
pub type Input = Arc<[f32]>;

/// What the networks decided for one synchronized set.
#[derive(Debug, Clone)]
pub struct Inference {
    /// One per state variable, in spec order.
    pub states: Vec<Fused>,
    /// `None` when no view has a full window of encodings yet.
    pub action: Option<Fused>,
    /// Per model view: its gating weight for the states / the action (0 when absent).
    pub state_weights: Vec<f32>,
    pub action_weights: Vec<f32>,
}

/// How the action branch gets its window of encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncoderMode {
    /// Each frame encoded once, the last `window` encodings reused (the server's way).
    Cached,
    /// Every frame of the window re-encoded at every step (the benchmark's baseline).
    RecomputeWindow,
}

struct Graph {
    spec: GraphSpec,
    session: Session,
}

impl std::fmt::Debug for Graph {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Graph")
            .field("file", &self.spec.file)
            .finish()
    }
}

/// One expert's action history: the last `window` sets, per model view its encoding (cached
/// mode) or its input (recompute mode). A domain with several experts keeps one per expert,
/// so each expert's action is recognised from its own masked frames.
#[derive(Debug, Clone, Default)]
pub struct ActionHistory(VecDeque<Vec<Option<Arc<[f32]>>>>);

impl ActionHistory {
    /// Forgets the history (e.g. after a gap in the stream longer than a window).
    pub fn clear(&mut self) {
        self.0.clear();
    }

    /// Records a set in which the expert was seen by no view: its window restarts.
    pub fn push_absent(&mut self, views: usize, window: usize) {
        if self.0.len() == window {
            self.0.pop_front();
        }
        self.0.push_back(vec![None; views]);
    }
}

/// The loaded model and the history of its first (or only) expert.
#[derive(Debug)]
pub struct Engine {
    manifest: Manifest,
    state: Graph,
    encoder: Graph,
    head: Graph,
    views: Vec<String>,
    frame_shape: Vec<usize>,
    encoding_shape: Vec<usize>,
    encoding_len: usize,
    feature_len: usize,
    gated: bool,
    head_takes_features: bool,
    /// State variable names and class counts, spec order.
    heads: Vec<(String, usize)>,
    action_classes: usize,
    /// The history [`Engine::step`] uses.
    history: ActionHistory,
    mode: EncoderMode,
    zeros_frame: Vec<f32>,
    zeros_features: Vec<f32>,
    window_buf: Vec<Vec<f32>>,
}

fn graph(
    model: &ModelDir,
    role: GraphRole,
    env: &ort::environment::Environment,
    options: SessionOptions,
) -> Result<Graph, EngineError> {
    let spec = model.manifest.graph(role)?.clone();
    let session = runtime::open_session(env, &model.graph_path(role)?, options)?;
    spec.verify_session(&session)?;
    Ok(Graph { spec, session })
}

impl Engine {
    /// Loads and checks a model directory against the domain spec (manifest, digests, every
    /// graph's inputs and outputs); refuses any mismatch with a message naming it.
    pub fn load(
        dir: &Path,
        spec: &DomainSpec,
        env: &ort::environment::Environment,
        options: SessionOptions,
        mode: EncoderMode,
    ) -> Result<Self, EngineError> {
        let model = ModelDir::open_for(dir, spec)?;
        let model_err = |reason: String| EngineError::Model {
            dir: dir.display().to_string(),
            reason,
        };
        let state = graph(&model, GraphRole::State, env, options)?;
        let encoder = graph(&model, GraphRole::ActionEncoder, env, options)?;
        let head = graph(&model, GraphRole::ActionHead, env, options)?;
        let manifest = model.manifest;
        let views = manifest.views.clone();
        let first = views
            .first()
            .ok_or_else(|| model_err("the manifest lists no views".into()))?;
        let input = |g: &Graph, name: &str| -> Result<Vec<usize>, EngineError> {
            g.spec
                .input(name)
                .map(|t| t.shape.clone())
                .ok_or_else(|| model_err(format!("{} has no input {name:?}", g.spec.file)))
        };
        let output = |g: &Graph, name: &str| -> Result<Vec<usize>, EngineError> {
            g.spec
                .output(name)
                .map(|t| t.shape.clone())
                .ok_or_else(|| model_err(format!("{} has no output {name:?}", g.spec.file)))
        };
        let frame_shape = input(&state, &format!("rgbd_{first}"))?;
        if frame_shape.first() != Some(&1) {
            return Err(model_err(format!(
                "the server runs batch 1; {} takes {frame_shape:?} (re-export with --batch 1)",
                state.spec.file
            )));
        }
        let frame_len: usize = frame_shape.iter().product();
        if frame_len != manifest.preprocessing.frame_len() {
            return Err(model_err(format!(
                "rgbd input {frame_shape:?} does not match the preprocessing ({} values)",
                manifest.preprocessing.frame_len()
            )));
        }
        let mut encoding_shape = output(&encoder, &format!("encoding_{first}"))?;
        let encoding_len: usize = encoding_shape.iter().product();
        // [1, C, h, w] -> the head's [1, T, C, h, w].
        encoding_shape.insert(1, manifest.window);
        let feature_len: usize = output(&state, &format!("state_features_{first}"))?
            .iter()
            .product();
        let gated = manifest.variant.has_gating();
        let head_takes_features = head
            .spec
            .input(&format!("state_features_{first}"))
            .is_some();
        let heads: Vec<(String, usize)> = spec
            .state
            .iter()
            .map(|v| (v.name.clone(), v.classes.len()))
            .collect();
        let window = manifest.window;
        Ok(Self {
            action_classes: spec.action.classes.len(),
            zeros_frame: vec![0.0; frame_len],
            zeros_features: vec![0.0; feature_len],
            window_buf: vec![Vec::with_capacity(window * encoding_len); views.len()],
            history: ActionHistory(VecDeque::with_capacity(window)),
            manifest,
            state,
            encoder,
            head,
            views,
            frame_shape,
            encoding_shape,
            encoding_len,
            feature_len,
            gated,
            head_takes_features,
            heads,
            mode,
        })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The model's views, in its input order.
    pub fn views(&self) -> &[String] {
        &self.views
    }

    /// Values per preprocessed frame.
    pub fn frame_len(&self) -> usize {
        self.zeros_frame.len()
    }

    /// Runs the networks on one synchronized set: `frames[v]` is model view `v`'s
    /// preprocessed frame, `None` when the view is absent.
    pub fn step(&mut self, frames: &[Option<Input>]) -> Result<Inference, EngineError> {
        let mut history = std::mem::take(&mut self.history);
        let result = self.step_with(&mut history, frames);
        self.history = history;
        result
    }

    /// [`Engine::step`] with the action history of one expert, kept by the caller.
    pub fn step_with(
        &mut self,
        history: &mut ActionHistory,
        frames: &[Option<Input>],
    ) -> Result<Inference, EngineError> {
        let n = self.views.len();
        if frames.len() != n {
            return Err(EngineError::Run {
                graph: "state",
                reason: format!("{} frames for {n} views", frames.len()),
            });
        }
        if frames
            .iter()
            .any(|f| f.as_ref().is_some_and(|f| f.len() != self.frame_len()))
        {
            return Err(EngineError::Run {
                graph: "state",
                reason: format!("a frame is not {} values", self.frame_len()),
            });
        }
        let present: Vec<bool> = frames.iter().map(Option::is_some).collect();
        let mask: Vec<f32> = present.iter().map(|&p| if p { 1.0 } else { 0.0 }).collect();

        // State graph: every view (zeros for absent ones) and the mask.
        let mut feed: Vec<(String, SessionInputValue<'_>)> = Vec::with_capacity(n + 1);
        for (view, frame) in self.views.iter().zip(frames) {
            let data: &[f32] = frame.as_deref().unwrap_or(&self.zeros_frame);
            feed.push((
                format!("rgbd_{view}"),
                tensor(&self.frame_shape, data, "state")?,
            ));
        }
        feed.push(("view_mask".into(), tensor(&[1, n], &mask, "state")?));
        let outputs = self.state.session.run(feed).map_err(|e| EngineError::Run {
            graph: "state",
            reason: e.to_string(),
        })?;
        let mut features: Vec<Vec<f32>> = Vec::with_capacity(n);
        for view in &self.views {
            features.push(extract(
                &outputs,
                &format!("state_features_{view}"),
                "state",
            )?);
        }
        let state_gating = if self.gated {
            Some(extract(&outputs, "state_gating_logits", "state")?)
        } else {
            None
        };
        let mut states = Vec::with_capacity(self.heads.len());
        let mut state_weights = vec![0.0; n];
        for (name, classes) in &self.heads {
            let logits = extract(&outputs, &format!("state_logits_{name}"), "state")?;
            let fused = fuse(&logits, *classes, state_gating.as_deref(), &present)?;
            state_weights.clone_from(&fused.weights);
            states.push(fused);
        }
        drop(outputs);
        if !self.gated {
            state_weights = equal_weights(&present);
        }

        // Action encoder: once per present frame (cached) or the inputs kept for recompute.
        let slot: Vec<Option<Arc<[f32]>>> = match self.mode {
            EncoderMode::Cached => self.encode(frames)?,
            EncoderMode::RecomputeWindow => frames.to_vec(),
        };
        let history = &mut history.0;
        if history.len() == self.manifest.window {
            history.pop_front();
        }
        history.push_back(slot);
        if self.mode == EncoderMode::RecomputeWindow {
            // Re-encode every frame of the window, as a server without the cache would.
            let mut encoded = VecDeque::with_capacity(history.len());
            for set in history.iter() {
                encoded.push_back(self.encode(set)?);
            }
            return self.finish(states, state_weights, &features, &present, &encoded);
        }
        self.finish(states, state_weights, &features, &present, history)
    }

    fn encode(&mut self, frames: &[Option<Input>]) -> Result<Vec<Option<Arc<[f32]>>>, EngineError> {
        let n = self.views.len();
        let mut feed: Vec<(String, SessionInputValue<'_>)> = Vec::with_capacity(n);
        for (view, frame) in self.views.iter().zip(frames) {
            let data: &[f32] = frame.as_deref().unwrap_or(&self.zeros_frame);
            feed.push((
                format!("rgbd_{view}"),
                tensor(&self.frame_shape, data, "action_encoder")?,
            ));
        }
        let outputs = self
            .encoder
            .session
            .run(feed)
            .map_err(|e| EngineError::Run {
                graph: "action_encoder",
                reason: e.to_string(),
            })?;
        let mut out = Vec::with_capacity(n);
        for (view, frame) in self.views.iter().zip(frames) {
            if frame.is_some() {
                let e = extract(&outputs, &format!("encoding_{view}"), "action_encoder")?;
                out.push(Some(Arc::from(e)));
            } else {
                out.push(None);
            }
        }
        Ok(out)
    }

    fn finish(
        &mut self,
        states: Vec<Fused>,
        state_weights: Vec<f32>,
        features: &[Vec<f32>],
        present: &[bool],
        history: &VecDeque<Vec<Option<Arc<[f32]>>>>,
    ) -> Result<Inference, EngineError> {
        let n = self.views.len();
        let window = self.manifest.window;
        // A view takes part in the action when it is present now and in each of the last
        // `window` sets; otherwise it is absent for the action (zero weight).
        let action_present: Vec<bool> = (0..n)
            .map(|v| {
                present[v] && history.len() == window && history.iter().all(|set| set[v].is_some())
            })
            .collect();
        if !action_present.iter().any(|&p| p) {
            return Ok(Inference {
                states,
                action: None,
                state_weights,
                action_weights: vec![0.0; n],
            });
        }
        for (v, buf) in self.window_buf.iter_mut().enumerate() {
            buf.clear();
            for set in history {
                match (&set[v], action_present[v]) {
                    (Some(e), true) => buf.extend_from_slice(e),
                    _ => buf.resize(buf.len() + self.encoding_len, 0.0),
                }
            }
        }
        let mask: Vec<f32> = action_present
            .iter()
            .map(|&p| if p { 1.0 } else { 0.0 })
            .collect();
        let mut feed: Vec<(String, SessionInputValue<'_>)> = Vec::with_capacity(2 * n + 1);
        for (view, buf) in self.views.iter().zip(&self.window_buf) {
            feed.push((
                format!("encodings_{view}"),
                tensor(&self.encoding_shape, buf, "action_head")?,
            ));
        }
        if self.head_takes_features {
            for (v, view) in self.views.iter().enumerate() {
                let f: &[f32] = if action_present[v] {
                    &features[v]
                } else {
                    &self.zeros_features
                };
                feed.push((
                    format!("state_features_{view}"),
                    tensor(&[1, self.feature_len], f, "action_head")?,
                ));
            }
        }
        feed.push(("view_mask".into(), tensor(&[1, n], &mask, "action_head")?));
        let outputs = self.head.session.run(feed).map_err(|e| EngineError::Run {
            graph: "action_head",
            reason: e.to_string(),
        })?;
        let logits = extract(&outputs, "action_logits", "action_head")?;
        let gating = if self.gated {
            Some(extract(&outputs, "action_gating_logits", "action_head")?)
        } else {
            None
        };
        let action = fuse(
            &logits,
            self.action_classes,
            gating.as_deref(),
            &action_present,
        )?;
        let action_weights = if self.gated {
            action.weights.clone()
        } else {
            equal_weights(&action_present)
        };
        Ok(Inference {
            states,
            action: Some(action),
            state_weights,
            action_weights,
        })
    }
}

fn equal_weights(present: &[bool]) -> Vec<f32> {
    let k = present.iter().filter(|&&p| p).count().max(1) as f32;
    present
        .iter()
        .map(|&p| if p { 1.0 / k } else { 0.0 })
        .collect()
}

/// The shared decision; a model without gating has one "view" of logits that is always there.
fn fuse(
    logits: &[f32],
    classes: usize,
    gating: Option<&[f32]>,
    present: &[bool],
) -> Result<Fused, EngineError> {
    Ok(match gating {
        Some(g) => decision::fuse(logits, classes, g, present)?,
        None => decision::fuse(logits, classes, &[0.0], &[true])?,
    })
}

fn tensor<'a>(
    shape: &[usize],
    data: &'a [f32],
    graph: &'static str,
) -> Result<SessionInputValue<'a>, EngineError> {
    TensorRef::from_array_view((shape.to_vec(), data))
        .map(Into::into)
        .map_err(|e| EngineError::Run {
            graph,
            reason: e.to_string(),
        })
}

fn extract(
    outputs: &ort::session::SessionOutputs<'_>,
    name: &str,
    graph: &'static str,
) -> Result<Vec<f32>, EngineError> {
    let value = outputs.get(name).ok_or_else(|| EngineError::Run {
        graph,
        reason: format!("no output {name:?}"),
    })?;
    let (_, data) = value
        .try_extract_tensor::<f32>()
        .map_err(|e| EngineError::Run {
            graph,
            reason: format!("{name}: {e}"),
        })?;
    if data.iter().any(|x| !x.is_finite()) {
        return Err(EngineError::Run {
            graph,
            reason: format!("{name} has non-finite values"),
        });
    }
    Ok(data.to_vec())
}
