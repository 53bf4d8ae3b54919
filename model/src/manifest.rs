//! The model directory's manifest (`manifest.json`): which domain a trained model is for, how to
//! preprocess its inputs, and every ONNX graph's file, inputs and outputs.
//!
//! The trainer writes it; the fusion server reads it with [`ModelDir::open`], refuses a model for
//! another domain with [`Manifest::check_against`], and checks each opened session's real inputs
//! and outputs against it with [`GraphSpec::verify_session`], so a mismatch fails at start with a
//! message naming what differs rather than as a shape error mid-stream.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use mvsa_domain::DomainSpec;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// File name of the manifest inside a model directory.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Current manifest format version; readers refuse any other.
pub const FORMAT_VERSION: u32 = 1;

/// Why a model directory or manifest was refused.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("cannot read the model directory's manifest; is this a model directory? {}", .path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write the manifest: {}", .path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("manifest is not valid JSON or misses a field: {source}: {}", .path.display())]
    Parse {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error(
        "manifest format version {found} is not supported (this build reads {FORMAT_VERSION}); re-export the model: {}",
        .path.display()
    )]
    Version { path: PathBuf, found: u32 },
    #[error("manifest is inconsistent: {0}")]
    Invalid(String),
    #[error("graph file {file:?} named by the manifest is missing: {}", .path.display())]
    MissingGraph { file: String, path: PathBuf },
    #[error("graph file {file:?} does not match the manifest's sha256 (expected {expected}, found {found}); the directory was modified after export: {}", .path.display())]
    GraphDigest {
        file: String,
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error("the model has no {role} graph")]
    NoSuchGraph { role: GraphRole },
    #[error("model was trained for a different domain spec: {}", join_differences(.differences))]
    SpecMismatch { differences: Vec<SpecDifference> },
    #[error("graph {file:?} does not match its manifest entry: {}", join_differences(.differences))]
    SessionMismatch {
        file: String,
        differences: Vec<String>,
    },
}

fn join_differences<T: fmt::Display>(items: &[T]) -> String {
    let shown: Vec<String> = items.iter().map(ToString::to_string).collect();
    shown.join("; ")
}

/// One way a model's domain differs from the running domain spec.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecDifference {
    /// Which part of the spec, e.g. `views`, `state variable "status" classes`.
    pub field: String,
    /// What the model was trained with.
    pub model: String,
    /// What the running spec says.
    pub spec: String,
}

impl fmt::Display for SpecDifference {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: model has {}, spec has {}",
            self.field, self.model, self.spec
        )
    }
}

/// Element type of a graph input or output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DType::F32 => f.write_str("f32"),
        }
    }
}

/// A named graph input or output. Every dimension is fixed (the batch too): the exporter bakes
/// the shape in, so the server must feed exactly this shape.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: DType,
}

impl TensorSpec {
    pub fn f32(name: impl Into<String>, shape: &[usize]) -> Self {
        Self {
            name: name.into(),
            shape: shape.to_vec(),
            dtype: DType::F32,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What a graph computes (see the trainer's README for the layouts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraphRole {
    /// Latest RGB-D frame of every view (+ view mask) -> state features, per-view state logits
    /// per variable, state gating logits.
    State,
    /// One RGB-D frame per view -> its action encoding; run once per frame and cached.
    ActionEncoder,
    /// `window` encodings per view (+ state features, view mask) -> per-view action logits and
    /// action gating logits.
    ActionHead,
}

impl fmt::Display for GraphRole {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            GraphRole::State => "state",
            GraphRole::ActionEncoder => "action encoder",
            GraphRole::ActionHead => "action head",
        })
    }
}

/// One ONNX graph of the model.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphSpec {
    pub role: GraphRole,
    /// File name inside the model directory.
    pub file: String,
    /// sha256 (lowercase hex) of the file.
    pub sha256: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
}

impl GraphSpec {
    pub fn input(&self, name: &str) -> Option<&TensorSpec> {
        self.inputs.iter().find(|t| t.name == name)
    }

    pub fn output(&self, name: &str) -> Option<&TensorSpec> {
        self.outputs.iter().find(|t| t.name == name)
    }

    /// Checks an opened session's inputs and outputs (names, order, element types, shapes)
    /// against this entry; every difference is listed in the error.
    pub fn verify_session(&self, session: &ort::session::Session) -> Result<(), ManifestError> {
        let mut differences = Vec::new();
        compare_outlets("input", &self.inputs, session.inputs(), &mut differences);
        compare_outlets("output", &self.outputs, session.outputs(), &mut differences);
        if differences.is_empty() {
            Ok(())
        } else {
            Err(ManifestError::SessionMismatch {
                file: self.file.clone(),
                differences,
            })
        }
    }
}

fn compare_outlets(
    kind: &str,
    expected: &[TensorSpec],
    actual: &[ort::value::Outlet],
    differences: &mut Vec<String>,
) {
    let names: Vec<&str> = actual.iter().map(|o| o.name()).collect();
    let want: Vec<&str> = expected.iter().map(|t| t.name.as_str()).collect();
    if names != want {
        differences.push(format!(
            "{kind}s are [{}], the manifest says [{}]",
            names.join(", "),
            want.join(", ")
        ));
        return;
    }
    for (spec, outlet) in expected.iter().zip(actual) {
        match outlet.dtype() {
            ort::value::ValueType::Tensor { ty, shape, .. } => {
                if *ty != ort::value::TensorElementType::Float32 {
                    differences.push(format!(
                        "{kind} {:?} has element type {ty:?}, the manifest says {}",
                        spec.name, spec.dtype
                    ));
                }
                let dims: Vec<i64> = shape.iter().copied().collect();
                let want: Vec<i64> = spec.shape.iter().map(|&d| d as i64).collect();
                if dims != want {
                    differences.push(format!(
                        "{kind} {:?} has shape {dims:?}, the manifest says {want:?}",
                        spec.name
                    ));
                }
            }
            other => differences.push(format!(
                "{kind} {:?} is not a tensor ({other:?})",
                spec.name
            )),
        }
    }
}

/// Which network was trained: MVSA-Net itself or one of the paper's baselines and ablations.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Variant {
    /// MVSA-Net: per-view classifiers with gating, RGB-D, state -> action connection.
    Mvsa,
    /// Single-view SA-Net on one view (logits have a view axis of length 1).
    SingleView { view: String },
    /// Concatenated features of all views into one classifier, no gating (view axis of length 1).
    NoGating,
    /// MVSA-Net on RGB only.
    NoDepth,
    /// MVSA-Net whose action branch does not see the state features.
    NoStateAction,
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Variant::Mvsa => f.write_str("mvsa"),
            Variant::SingleView { view } => write!(f, "single_view:{view}"),
            Variant::NoGating => f.write_str("no_gating"),
            Variant::NoDepth => f.write_str("no_depth"),
            Variant::NoStateAction => f.write_str("no_state_action"),
        }
    }
}

impl Variant {
    /// Whether the graphs output gating logits (otherwise the view axis has length 1 and the
    /// decision uses gating logits of zero).
    pub fn has_gating(&self) -> bool {
        !matches!(self, Variant::SingleView { .. } | Variant::NoGating)
    }

    pub fn uses_depth(&self) -> bool {
        !matches!(self, Variant::NoDepth)
    }
}

/// A state variable (or the action) with its classes in index order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadSpec {
    pub name: String,
    pub classes: Vec<String>,
}

/// The parts of the domain spec a model depends on, copied so a mismatch can be named.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DomainRef {
    pub name: String,
    /// [`DomainSpec::digest`] of the spec the model was trained for.
    pub spec_digest: String,
    /// All views of the domain, in view-index order.
    pub views: Vec<String>,
    pub state: Vec<HeadSpec>,
    pub action_classes: Vec<String>,
    pub window: usize,
    pub frame_rate_hz: f64,
    pub depth_units_per_m: u32,
    pub input_height: u32,
    pub input_width: u32,
    pub experts: Vec<String>,
}

impl DomainRef {
    pub fn from_spec(spec: &DomainSpec) -> Self {
        Self {
            name: spec.name.clone(),
            spec_digest: spec.digest(),
            views: spec.views.iter().map(|v| v.name.clone()).collect(),
            state: spec
                .state
                .iter()
                .map(|s| HeadSpec {
                    name: s.name.clone(),
                    classes: s.classes.clone(),
                })
                .collect(),
            action_classes: spec.action.classes.clone(),
            window: spec.window,
            frame_rate_hz: spec.frame_rate_hz,
            depth_units_per_m: spec.depth_units_per_m,
            input_height: spec.input.height,
            input_width: spec.input.width,
            experts: spec.experts.names.clone(),
        }
    }
}

/// One input channel of the network, in tensor order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Channel {
    R,
    G,
    B,
    Depth,
}

/// How a camera frame becomes a network input ([`Preprocessing::apply`], used by the trainer
/// and the server alike).
///
/// `x_rgb = rgb_u8 * rgb_scale`; `x_depth = min(depth_m, depth_clip_m) / depth_clip_m` where
/// `depth_m = depth_raw * depth_scale`, `depth_scale = 1 / depth_units_per_m` of the domain (a
/// frame that carries other units is converted with its own), and 0 (no return) stays 0. Frames
/// are resized to `height x width` (nearest neighbour, pixel centres) and laid out CHW in
/// `channels` order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preprocessing {
    pub height: u32,
    pub width: u32,
    pub layout: String,
    pub channels: Vec<Channel>,
    pub resize: String,
    pub rgb_scale: f32,
    pub depth_scale: f32,
    pub depth_clip_m: f32,
    /// The masking paradigm (domains with several experts): each expert gets its own input,
    /// the frame with everything outside that expert's box (grown by this many pixels, in
    /// camera pixels) zeroed; an expert without a box in a view makes that view absent for it.
    /// `None` for single-expert domains.
    #[serde(default)]
    pub expert_mask_margin_px: Option<u32>,
}

impl Preprocessing {
    /// RGB-D (or RGB only) at the spec's input resolution.
    pub fn for_spec(spec: &DomainSpec, with_depth: bool, depth_clip_m: f32) -> Self {
        let mut channels = vec![Channel::R, Channel::G, Channel::B];
        if with_depth {
            channels.push(Channel::Depth);
        }
        Self {
            height: spec.input.height,
            width: spec.input.width,
            layout: "nchw".into(),
            channels,
            resize: "nearest".into(),
            rgb_scale: 1.0 / 255.0,
            depth_scale: 1.0 / spec.depth_units_per_m as f32,
            depth_clip_m,
            expert_mask_margin_px: (spec.n_experts() > 1).then_some(EXPERT_MASK_MARGIN_PX),
        }
    }
}

impl Preprocessing {
    /// Values per frame: `channels * height * width`.
    pub fn frame_len(&self) -> usize {
        self.channels.len() * self.height as usize * self.width as usize
    }

    /// Writes one frame's network input (CHW) into `out` (`frame_len()` values). A frame with
    /// no pixels or inconsistent buffers gives zeros, as for an absent view.
    pub fn apply(&self, frame: &mvsa_domain::RgbdFrame, out: &mut [f32]) {
        self.apply_masked(frame, None, out);
    }

    /// [`Preprocessing::apply`] keeping only the camera pixels inside `expert_box`
    /// (`[x0, y0, x1, y1)`, grown by `expert_mask_margin_px`); `None` keeps everything.
    pub fn apply_masked(
        &self,
        frame: &mvsa_domain::RgbdFrame,
        expert_box: Option<[u32; 4]>,
        out: &mut [f32],
    ) {
        out.fill(0.0);
        let (sw, sh) = (frame.width as usize, frame.height as usize);
        let (dw, dh) = (self.width as usize, self.height as usize);
        let n = sw * sh;
        if n == 0
            || frame.rgb.len() != n * 3
            || frame.depth.len() != n
            || out.len() != self.frame_len()
        {
            return;
        }
        let plane = dw * dh;
        let metres_per_unit = if frame.depth_units_per_m > 0 {
            1.0 / frame.depth_units_per_m as f32
        } else {
            self.depth_scale
        };
        let margin = self.expert_mask_margin_px.unwrap_or(0) as usize;
        let keep = |x: usize, y: usize| match expert_box {
            None => true,
            Some([x0, y0, x1, y1]) => {
                x + margin >= x0 as usize
                    && x < x1 as usize + margin
                    && y + margin >= y0 as usize
                    && y < y1 as usize + margin
            }
        };
        let clip = if self.depth_clip_m > 0.0 {
            self.depth_clip_m
        } else {
            f32::INFINITY
        };
        for y in 0..dh {
            let sy = ((2 * y + 1) * sh / (2 * dh)).min(sh - 1);
            for x in 0..dw {
                let sx = ((2 * x + 1) * sw / (2 * dw)).min(sw - 1);
                let si = sy * sw + sx;
                let di = y * dw + x;
                if !keep(sx, sy) {
                    continue;
                }
                for (c, ch) in self.channels.iter().enumerate() {
                    out[c * plane + di] = match ch {
                        Channel::R => f32::from(frame.rgb[si * 3]) * self.rgb_scale,
                        Channel::G => f32::from(frame.rgb[si * 3 + 1]) * self.rgb_scale,
                        Channel::B => f32::from(frame.rgb[si * 3 + 2]) * self.rgb_scale,
                        Channel::Depth => {
                            let m = f32::from(frame.depth[si]) * metres_per_unit;
                            if clip.is_finite() {
                                m.min(clip) / clip
                            } else {
                                m
                            }
                        }
                    };
                }
            }
        }
    }
}

/// Default growth of an expert's box in the masking paradigm, in camera pixels.
pub const EXPERT_MASK_MARGIN_PX: u32 = 2;

/// Where the training data came from and how training went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct TrainingInfo {
    /// Human-readable description of the data (generator, seed, episodes, frames).
    pub data: String,
    pub episodes: usize,
    pub frames: usize,
    pub epochs: usize,
    pub steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    /// Probability of dropping each view in a training sample.
    pub view_dropout: f64,
    /// The command that produced the model.
    pub command: String,
    /// Every training option as the trainer ran it (its configuration, defaults included), so
    /// a model states its whole configuration after the defaults move on. Absent in manifests
    /// written before 2026-12-22, which state the fields above and their command only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub options: Option<serde_json::Value>,
    /// The machine it was trained on (CPU model name, family, model and stepping, vector
    /// extensions, cores, nice value): one command's training is reproducible on one machine
    /// but has differed between machines. Absent in manifests written before 2026-12-22.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub machine: Option<String>,
}

/// The manifest of a model directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    /// Digest of everything but itself and the metrics (see [`Manifest::compute_model_id`]).
    pub model_id: String,
    pub domain: DomainRef,
    pub variant: Variant,
    /// Views the model consumes, in the order of its view axis (all views, or the one view of a
    /// single-view model).
    pub views: Vec<String>,
    pub preprocessing: Preprocessing,
    /// Action window in frames (`frames t-window+1..=t`).
    pub window: usize,
    pub graphs: Vec<GraphSpec>,
    /// Network hyper-parameters (strides, pools, widths) as the trainer recorded them.
    pub architecture: serde_json::Value,
    pub seed: u64,
    pub training: TrainingInfo,
    /// Accuracies and other scores by name, e.g. `test/action` -> 0.97.
    pub metrics: BTreeMap<String, f64>,
}

impl Manifest {
    /// The graph of a role.
    pub fn graph(&self, role: GraphRole) -> Result<&GraphSpec, ManifestError> {
        self.graphs
            .iter()
            .find(|g| g.role == role)
            .ok_or(ManifestError::NoSuchGraph { role })
    }

    /// sha256 over the canonical JSON of the manifest with `model_id` blank and no metrics, so
    /// the id names the graphs (through their digests), domain, preprocessing and training setup.
    pub fn compute_model_id(&self) -> String {
        let mut core = self.clone();
        core.model_id = String::new();
        core.metrics.clear();
        let bytes = serde_json::to_vec(&core).unwrap_or_default();
        hex(&Sha256::digest(&bytes))
    }

    /// Checks internal consistency: version, id, views, unique graph roles and names.
    pub fn validate(&self) -> Result<(), ManifestError> {
        let invalid = |m: String| Err(ManifestError::Invalid(m));
        if self.model_id != self.compute_model_id() {
            return invalid(format!(
                "model_id {} does not match the manifest's content ({}); it was edited after export",
                self.model_id,
                self.compute_model_id()
            ));
        }
        if self.views.is_empty() {
            return invalid("the model consumes no views".into());
        }
        for v in &self.views {
            if !self.domain.views.contains(v) {
                return invalid(format!("view {v:?} is not a view of the domain"));
            }
        }
        if self.window != self.domain.window {
            return invalid(format!(
                "window {} differs from the domain's {}",
                self.window, self.domain.window
            ));
        }
        let mut roles: Vec<GraphRole> = self.graphs.iter().map(|g| g.role).collect();
        roles.sort();
        roles.dedup();
        if roles.len() != self.graphs.len() {
            return invalid("two graphs have the same role".into());
        }
        for role in [
            GraphRole::State,
            GraphRole::ActionEncoder,
            GraphRole::ActionHead,
        ] {
            self.graph(role)?;
        }
        for g in &self.graphs {
            let path = Path::new(&g.file);
            if path.components().count() != 1 || g.file.starts_with('.') {
                return invalid(format!(
                    "graph file {:?} must be a plain file name inside the model directory",
                    g.file
                ));
            }
        }
        Ok(())
    }

    /// Lists every way `spec` differs from the domain this model was trained for; an error if
    /// anything does. The digest is compared last so a changed description alone is still named.
    pub fn check_against(&self, spec: &DomainSpec) -> Result<(), ManifestError> {
        let differences = spec_differences(&self.domain, &DomainRef::from_spec(spec));
        if differences.is_empty() {
            Ok(())
        } else {
            Err(ManifestError::SpecMismatch { differences })
        }
    }

    /// Reads and validates `dir/manifest.json` (not the graph files; see [`ModelDir::open`]).
    pub fn read(path: &Path) -> Result<Self, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|source| ManifestError::Read {
            path: path.to_owned(),
            source,
        })?;
        // Check the version before the fields, so an old manifest gets the version message.
        #[derive(Deserialize)]
        struct Versioned {
            format_version: u32,
        }
        let version: Versioned =
            serde_json::from_str(&text).map_err(|source| ManifestError::Parse {
                path: path.to_owned(),
                source,
            })?;
        if version.format_version != FORMAT_VERSION {
            return Err(ManifestError::Version {
                path: path.to_owned(),
                found: version.format_version,
            });
        }
        let manifest: Manifest =
            serde_json::from_str(&text).map_err(|source| ManifestError::Parse {
                path: path.to_owned(),
                source,
            })?;
        manifest.validate()?;
        Ok(manifest)
    }

    /// Sets `model_id` and writes the manifest as pretty JSON to `dir/manifest.json`.
    pub fn write(&mut self, dir: &Path) -> Result<PathBuf, ManifestError> {
        let path = dir.join(MANIFEST_FILE);
        self.write_file(&path)?;
        Ok(path)
    }

    /// As [`Self::write`], to a file of any name (an exporter stages the manifest under another
    /// name and renames it into place).
    pub fn write_file(&mut self, path: &Path) -> Result<(), ManifestError> {
        self.model_id = self.compute_model_id();
        let path = path.to_owned();
        let mut text = serde_json::to_string_pretty(self)
            .map_err(|e| ManifestError::Invalid(format!("cannot serialise the manifest: {e}")))?;
        text.push('\n');
        std::fs::write(&path, text).map_err(|source| ManifestError::Write {
            path: path.clone(),
            source,
        })?;
        Ok(())
    }
}

fn spec_differences(model: &DomainRef, spec: &DomainRef) -> Vec<SpecDifference> {
    let mut out = Vec::new();
    let mut differ = |field: String, a: String, b: String| {
        if a != b {
            out.push(SpecDifference {
                field,
                model: a,
                spec: b,
            });
        }
    };
    differ("name".into(), q(&model.name), q(&spec.name));
    differ("views".into(), list(&model.views), list(&spec.views));
    let model_vars: Vec<String> = model.state.iter().map(|s| s.name.clone()).collect();
    let spec_vars: Vec<String> = spec.state.iter().map(|s| s.name.clone()).collect();
    if model_vars != spec_vars {
        differ(
            "state variables".into(),
            list(&model_vars),
            list(&spec_vars),
        );
    } else {
        for (m, s) in model.state.iter().zip(&spec.state) {
            differ(
                format!("classes of state variable {:?}", m.name),
                list(&m.classes),
                list(&s.classes),
            );
        }
    }
    differ(
        "action classes".into(),
        list(&model.action_classes),
        list(&spec.action_classes),
    );
    differ(
        "window".into(),
        model.window.to_string(),
        spec.window.to_string(),
    );
    differ(
        "input resolution".into(),
        format!("{}x{}", model.input_height, model.input_width),
        format!("{}x{}", spec.input_height, spec.input_width),
    );
    differ(
        "depth_units_per_m".into(),
        model.depth_units_per_m.to_string(),
        spec.depth_units_per_m.to_string(),
    );
    differ(
        "frame_rate_hz".into(),
        model.frame_rate_hz.to_string(),
        spec.frame_rate_hz.to_string(),
    );
    differ("experts".into(), list(&model.experts), list(&spec.experts));
    if out.is_empty() && model.spec_digest != spec.spec_digest {
        out.push(SpecDifference {
            field: "spec digest (a field not listed above, e.g. the description)".into(),
            model: model.spec_digest.clone(),
            spec: spec.spec_digest.clone(),
        });
    }
    out
}

fn q(s: &str) -> String {
    format!("{s:?}")
}

fn list(items: &[String]) -> String {
    format!("[{}]", items.join(", "))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// sha256 (lowercase hex) of a file.
pub fn file_sha256(path: &Path) -> Result<String, std::io::Error> {
    Ok(hex(&Sha256::digest(std::fs::read(path)?)))
}

/// A model directory whose manifest was read and whose graph files exist and match their digests.
#[derive(Debug, Clone)]
pub struct ModelDir {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl ModelDir {
    /// Reads the manifest and checks that every graph file exists with the recorded digest.
    pub fn open(dir: &Path) -> Result<Self, ManifestError> {
        let manifest = Manifest::read(&dir.join(MANIFEST_FILE))?;
        for g in &manifest.graphs {
            let path = dir.join(&g.file);
            if !path.is_file() {
                return Err(ManifestError::MissingGraph {
                    file: g.file.clone(),
                    path,
                });
            }
            let found = file_sha256(&path).map_err(|source| ManifestError::Read {
                path: path.clone(),
                source,
            })?;
            if found != g.sha256 {
                return Err(ManifestError::GraphDigest {
                    file: g.file.clone(),
                    path,
                    expected: g.sha256.clone(),
                    found,
                });
            }
        }
        Ok(Self {
            dir: dir.to_owned(),
            manifest,
        })
    }

    /// [`ModelDir::open`] and [`Manifest::check_against`] in one.
    pub fn open_for(dir: &Path, spec: &DomainSpec) -> Result<Self, ManifestError> {
        let model = Self::open(dir)?;
        model.manifest.check_against(spec)?;
        Ok(model)
    }

    /// Path of a graph's file.
    pub fn graph_path(&self, role: GraphRole) -> Result<PathBuf, ManifestError> {
        Ok(self.dir.join(&self.manifest.graph(role)?.file))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> DomainSpec {
        DomainSpec::builtin("onion_sorting").unwrap()
    }

    fn graph(role: GraphRole, file: &str, bytes: &[u8], dir: &Path) -> GraphSpec {
        std::fs::write(dir.join(file), bytes).unwrap();
        GraphSpec {
            role,
            file: file.into(),
            sha256: hex(&Sha256::digest(bytes)),
            inputs: vec![TensorSpec::f32("x", &[1, 4])],
            outputs: vec![TensorSpec::f32("y", &[1, 3])],
        }
    }

    fn manifest(dir: &Path) -> Manifest {
        let spec = spec();
        Manifest {
            format_version: FORMAT_VERSION,
            model_id: String::new(),
            domain: DomainRef::from_spec(&spec),
            variant: Variant::Mvsa,
            views: spec.views.iter().map(|v| v.name.clone()).collect(),
            preprocessing: Preprocessing::for_spec(&spec, true, 4.0),
            window: spec.window,
            graphs: vec![
                graph(GraphRole::State, "state.onnx", b"s", dir),
                graph(GraphRole::ActionEncoder, "action_encoder.onnx", b"e", dir),
                graph(GraphRole::ActionHead, "action_head.onnx", b"h", dir),
            ],
            architecture: serde_json::json!({"conv1_stride": [1, 1]}),
            seed: 7,
            training: TrainingInfo::default(),
            metrics: BTreeMap::from([("test/action".into(), 0.9)]),
        }
    }

    #[test]
    fn round_trips_and_opens() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = manifest(dir.path());
        m.write(dir.path()).unwrap();
        let opened = ModelDir::open_for(dir.path(), &spec()).unwrap();
        assert_eq!(opened.manifest, m);
        assert_eq!(
            opened.graph_path(GraphRole::ActionHead).unwrap(),
            dir.path().join("action_head.onnx")
        );
        assert_eq!(opened.manifest.preprocessing.depth_scale, 1.0 / 1000.0);
    }

    #[test]
    fn model_id_ignores_metrics_but_not_graphs() {
        let dir = tempfile::tempdir().unwrap();
        let m = manifest(dir.path());
        let mut other = m.clone();
        other.metrics.insert("x".into(), 1.0);
        assert_eq!(m.compute_model_id(), other.compute_model_id());
        other.graphs[0].sha256 = "00".into();
        assert_ne!(m.compute_model_id(), other.compute_model_id());
    }

    #[test]
    fn a_mismatched_spec_names_every_difference() {
        let dir = tempfile::tempdir().unwrap();
        let m = manifest(dir.path());
        let mut other = spec();
        other.views.pop();
        other.state[2].classes.push("rotten".into());
        other.window = 7;
        let err = m.check_against(&other).unwrap_err();
        let ManifestError::SpecMismatch { differences } = &err else {
            panic!("{err}");
        };
        let fields: Vec<&str> = differences.iter().map(|d| d.field.as_str()).collect();
        assert_eq!(
            fields,
            vec!["views", "classes of state variable \"status\"", "window"]
        );
        let text = err.to_string();
        assert!(
            text.contains("views: model has [front, side, top], spec has [front, side]"),
            "{text}"
        );
        assert!(
            DomainSpec::builtin("patrol")
                .map(|p| m.check_against(&p).is_err())
                .unwrap()
        );
    }

    #[test]
    fn a_description_change_is_caught_by_the_digest() {
        let dir = tempfile::tempdir().unwrap();
        let m = manifest(dir.path());
        let mut other = spec();
        other.description = "something else".into();
        let err = m.check_against(&other).unwrap_err();
        assert!(err.to_string().contains("spec digest"), "{err}");
    }

    #[test]
    fn missing_or_modified_graph_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = manifest(dir.path());
        m.write(dir.path()).unwrap();
        std::fs::write(dir.path().join("state.onnx"), b"tampered").unwrap();
        assert!(matches!(
            ModelDir::open(dir.path()),
            Err(ManifestError::GraphDigest { file, .. }) if file == "state.onnx"
        ));
        std::fs::remove_file(dir.path().join("state.onnx")).unwrap();
        assert!(matches!(
            ModelDir::open(dir.path()),
            Err(ManifestError::MissingGraph { file, .. }) if file == "state.onnx"
        ));
    }

    #[test]
    fn bad_manifests_are_refused_with_a_reason() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            ModelDir::open(dir.path()),
            Err(ManifestError::Read { .. })
        ));
        let path = dir.path().join(MANIFEST_FILE);
        std::fs::write(&path, "{\"format_version\": 99}").unwrap();
        assert!(matches!(
            ModelDir::open(dir.path()),
            Err(ManifestError::Version { found: 99, .. })
        ));
        std::fs::write(&path, "not json").unwrap();
        assert!(matches!(
            ModelDir::open(dir.path()),
            Err(ManifestError::Parse { .. })
        ));
        let mut m = manifest(dir.path());
        m.write(dir.path()).unwrap();
        let text = std::fs::read_to_string(&path)
            .unwrap()
            .replace("\"seed\": 7", "\"seed\": 8");
        std::fs::write(&path, text).unwrap();
        assert!(matches!(
            ModelDir::open(dir.path()),
            Err(ManifestError::Invalid(msg)) if msg.contains("model_id")
        ));
        let mut m = manifest(dir.path());
        m.graphs[1].file = "../escape.onnx".into();
        m.write(dir.path()).unwrap();
        assert!(matches!(
            ModelDir::open(dir.path()),
            Err(ManifestError::Invalid(msg)) if msg.contains("plain file name")
        ));
        let mut m = manifest(dir.path());
        m.graphs.pop();
        m.write(dir.path()).unwrap();
        assert!(matches!(
            ModelDir::open(dir.path()),
            Err(ManifestError::NoSuchGraph {
                role: GraphRole::ActionHead
            })
        ));
    }

    #[test]
    fn a_session_is_checked_against_its_entry() {
        use crate::onnx_writer::{Dim, GraphBuilder};
        use crate::runtime::{self, SessionOptions};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("id.onnx");
        let model = GraphBuilder::new("fixed")
            .input("x", &[Dim::Fixed(1), Dim::Fixed(4)])
            .output("y", &[Dim::Fixed(1), Dim::Fixed(4)])
            .node("Relu", &["x"], &["y"], &[]);
        std::fs::write(&path, model.to_bytes()).unwrap();
        let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
        let session = runtime::open_session(env, &path, SessionOptions::default()).unwrap();
        let mut entry = GraphSpec {
            role: GraphRole::State,
            file: "id.onnx".into(),
            sha256: String::new(),
            inputs: vec![TensorSpec::f32("x", &[1, 4])],
            outputs: vec![TensorSpec::f32("y", &[1, 4])],
        };
        entry.verify_session(&session).unwrap();
        entry.inputs[0].shape = vec![2, 4];
        entry.outputs[0].name = "logits".into();
        let err = entry.verify_session(&session).unwrap_err();
        let ManifestError::SessionMismatch { differences, .. } = &err else {
            panic!("{err}");
        };
        assert_eq!(differences.len(), 2, "{err}");
        assert!(
            differences[0].contains("shape [1, 4], the manifest says [2, 4]"),
            "{err}"
        );
        assert!(
            differences[1].contains("outputs are [y], the manifest says [logits]"),
            "{err}"
        );
    }

    #[test]
    fn preprocessing_scales_resizes_and_clips() {
        let spec = spec();
        let mut p = Preprocessing::for_spec(&spec, true, 2.0);
        p.height = 2;
        p.width = 2;
        let mut frame = mvsa_domain::RgbdFrame::new(4, 4, 1000);
        // Top-left quadrant: white, 1 m; bottom-right: depth 5 m (clipped to 2 m).
        for (y, x) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            let i = y * 4 + x;
            frame.rgb[i * 3..i * 3 + 3].copy_from_slice(&[255, 255, 255]);
            frame.depth[i] = 1000;
        }
        for (y, x) in [(2, 2), (2, 3), (3, 2), (3, 3)] {
            frame.depth[y * 4 + x] = 5000;
        }
        let mut out = vec![9.0; p.frame_len()];
        p.apply(&frame, &mut out);
        // Planes R, G, B, D; pixel order (0,0), (0,1), (1,0), (1,1).
        assert_eq!(&out[0..4], &[1.0, 0.0, 0.0, 0.0]);
        assert_eq!(&out[12..16], &[0.5, 0.0, 0.0, 1.0]);
        // A frame in other depth units is converted with its own.
        frame.depth_units_per_m = 5000;
        p.apply(&frame, &mut out);
        assert!((out[12] - 0.1).abs() < 1e-6 && (out[15] - 0.5).abs() < 1e-6);
        // Inconsistent buffers give zeros rather than a panic.
        frame.depth.pop();
        p.apply(&frame, &mut out);
        assert!(out.iter().all(|v| *v == 0.0));
        let rgb_only = Preprocessing::for_spec(&spec, false, 2.0);
        assert_eq!(rgb_only.channels.len(), 3);
    }

    #[test]
    fn expert_masking_keeps_only_the_box() {
        let patrol = DomainSpec::builtin("patrol").unwrap();
        let mut p = Preprocessing::for_spec(&patrol, true, 4.0);
        assert_eq!(p.expert_mask_margin_px, Some(EXPERT_MASK_MARGIN_PX));
        p.expert_mask_margin_px = Some(0);
        p.height = 4;
        p.width = 4;
        let mut frame = mvsa_domain::RgbdFrame::new(4, 4, 1000);
        frame.rgb.fill(255);
        let mut out = vec![0.0; p.frame_len()];
        p.apply_masked(&frame, Some([1, 1, 3, 2]), &mut out);
        let red: Vec<f32> = out[..16].to_vec();
        let kept: Vec<usize> = (0..16).filter(|&i| red[i] > 0.0).collect();
        assert_eq!(kept, vec![5, 6]);
        p.apply(&frame, &mut out);
        assert!(out[..16].iter().all(|v| *v == 1.0));
        assert_eq!(
            Preprocessing::for_spec(&spec(), true, 4.0).expert_mask_margin_px,
            None
        );
    }
}
