//! Export of a trained network to the three ONNX graphs and the manifest of a model directory.
//!
//! Graphs (all shapes fixed, batch `b` included; `V` = views of the model, `v` = length of the
//! logits' view axis, `V` with gating and 1 without):
//!
//! | file | inputs | outputs |
//! | --- | --- | --- |
//! | `state.onnx` | `rgbd_<view>` `[b, C, H, W]` per view, `view_mask` `[b, V]` | `state_features_<view>` `[b, F]` per view, `state_logits_<var>` `[b, v, classes]` per state variable, `state_gating_logits` `[b, V]` (with gating) |
//! | `action_encoder.onnx` | `rgbd_<view>` `[b, C, H, W]` per view | `encoding_<view>` `[b, 32, h, w]` per view |
//! | `action_head.onnx` | `encodings_<view>` `[b, window, 32, h, w]` per view (oldest first), `state_features_<view>` `[b, F]` per view (with the state -> action connection), `view_mask` `[b, V]` | `action_logits` `[b, v, actions]`, `action_gating_logits` `[b, V]` (with gating) |
//!
//! `burn-onnx` names graph inputs and outputs `tensor_N`; they are renamed here so the server
//! can address them by role.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use burn_onnx::export::OnnxExporter;
use mvsa_domain::DomainSpec;
use mvsa_model::manifest::{
    DomainRef, FORMAT_VERSION, GraphRole, GraphSpec, MANIFEST_FILE, Manifest, ManifestError,
    ModelDir, Preprocessing, TensorSpec, TrainingInfo, Variant, file_sha256,
};
use onnx_ir::{Message, ModelProto};

use crate::nets::{ActionHead, FrameEncoder, MvsaNet, NetConfig, StateNet, encode};

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("burn-onnx could not export the {graph} graph: {source}")]
    Onnx {
        graph: &'static str,
        #[source]
        source: burn_onnx::export::ExportError,
    },
    #[error("the exported {graph} graph cannot be re-encoded: {reason}")]
    Protobuf { graph: &'static str, reason: String },
    #[error("the exported {graph} graph has {got} {what}, expected {expected}")]
    Arity {
        graph: &'static str,
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("cannot write the model directory: {}", .path.display())]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error("model views {views:?} are not views of domain {domain:?}")]
    Views { views: Vec<String>, domain: String },
    #[error(
        "per-variable gating is an evaluation experiment: the exported graphs and the fusion \
         server have one state gate; train without --per-variable-gating to export"
    )]
    PerVariableGating,
}

/// File names of the graphs.
pub const STATE_FILE: &str = "state.onnx";
pub const ACTION_ENCODER_FILE: &str = "action_encoder.onnx";
pub const ACTION_HEAD_FILE: &str = "action_head.onnx";

/// Input and output names and shapes of the three graphs for a configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphIo {
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
}

/// What the graphs of `cfg` take and give at batch `batch`; `views` are the model's view names,
/// `vars` the state variable names.
pub fn graph_io(cfg: &NetConfig, views: &[String], vars: &[String], batch: usize) -> [GraphIo; 3] {
    let shapes = cfg.arch.shapes().ok();
    let f = shapes.as_ref().map(|s| s.state_features).unwrap_or(0);
    let enc = shapes.as_ref().map(|s| s.encoding).unwrap_or([0; 3]);
    let [h, w] = cfg.arch.input;
    let c = cfg.arch.in_channels;
    let nv = views.len();
    let lv = cfg.logit_views();
    let frames: Vec<TensorSpec> = views
        .iter()
        .map(|v| TensorSpec::f32(format!("rgbd_{v}"), &[batch, c, h, w]))
        .collect();
    let mask = TensorSpec::f32("view_mask", &[batch, nv]);
    let features: Vec<TensorSpec> = views
        .iter()
        .map(|v| TensorSpec::f32(format!("state_features_{v}"), &[batch, f]))
        .collect();

    let mut state_out = features.clone();
    for (var, classes) in vars.iter().zip(&cfg.state_classes) {
        state_out.push(TensorSpec::f32(
            format!("state_logits_{var}"),
            &[batch, lv, *classes],
        ));
    }
    if cfg.has_gating() {
        state_out.push(TensorSpec::f32("state_gating_logits", &[batch, nv]));
    }
    let mut state_in = frames.clone();
    state_in.push(mask.clone());

    let encodings: Vec<TensorSpec> = views
        .iter()
        .map(|v| TensorSpec::f32(format!("encoding_{v}"), &[batch, enc[0], enc[1], enc[2]]))
        .collect();
    let mut head_in: Vec<TensorSpec> = views
        .iter()
        .map(|v| {
            TensorSpec::f32(
                format!("encodings_{v}"),
                &[batch, cfg.arch.window, enc[0], enc[1], enc[2]],
            )
        })
        .collect();
    if cfg.state_to_action {
        head_in.extend(features);
    }
    head_in.push(mask);
    let mut head_out = vec![TensorSpec::f32(
        "action_logits",
        &[batch, lv, cfg.action_classes],
    )];
    if cfg.has_gating() {
        head_out.push(TensorSpec::f32("action_gating_logits", &[batch, nv]));
    }
    [
        GraphIo {
            inputs: state_in,
            outputs: state_out,
        },
        GraphIo {
            inputs: frames,
            outputs: encodings,
        },
        GraphIo {
            inputs: head_in,
            outputs: head_out,
        },
    ]
}

/// Renames the graph's inputs and outputs, in order, and everything that refers to them.
pub fn rename_io(
    bytes: &[u8],
    graph: &'static str,
    inputs: &[&str],
    outputs: &[&str],
) -> Result<Vec<u8>, ExportError> {
    let mut model = ModelProto::parse_from_bytes(bytes).map_err(|e| ExportError::Protobuf {
        graph,
        reason: e.to_string(),
    })?;
    let Some(g) = model.graph.as_mut() else {
        return Err(ExportError::Protobuf {
            graph,
            reason: "the model has no graph".into(),
        });
    };
    if g.input.len() != inputs.len() {
        return Err(ExportError::Arity {
            graph,
            what: "inputs",
            got: g.input.len(),
            expected: inputs.len(),
        });
    }
    if g.output.len() != outputs.len() {
        return Err(ExportError::Arity {
            graph,
            what: "outputs",
            got: g.output.len(),
            expected: outputs.len(),
        });
    }
    let mut map: HashMap<String, String> = HashMap::new();
    for (vi, new) in g.input.iter_mut().zip(inputs) {
        map.insert(
            std::mem::replace(&mut vi.name, (*new).to_owned()),
            (*new).to_owned(),
        );
    }
    for (vi, new) in g.output.iter_mut().zip(outputs) {
        // A graph output that is also a graph input keeps one name; the exporter never emits
        // that for these networks, and the arity check above would not notice it either way.
        let old = std::mem::replace(&mut vi.name, (*new).to_owned());
        map.insert(old, (*new).to_owned());
    }
    for node in g.node.iter_mut() {
        for name in node.input.iter_mut().chain(node.output.iter_mut()) {
            if let Some(new) = map.get(name.as_str()) {
                *name = new.clone();
            }
        }
    }
    for vi in g.value_info.iter_mut() {
        if let Some(new) = map.get(vi.name.as_str()) {
            vi.name = new.clone();
        }
    }
    model.write_to_bytes().map_err(|e| ExportError::Protobuf {
        graph,
        reason: e.to_string(),
    })
}

fn names(specs: &[TensorSpec]) -> Vec<&str> {
    specs.iter().map(|t| t.name.as_str()).collect()
}

/// Whether the exported graphs can carry a network of `cfg` (they have one state gate): the
/// one rule [`export_graphs`] and `train` (before it loads any data) both apply.
pub fn exportable(cfg: &NetConfig) -> Result<(), ExportError> {
    if cfg.gate_per_variable {
        return Err(ExportError::PerVariableGating);
    }
    Ok(())
}

/// The three exported graphs as ONNX bytes, in [`graph_io`] order.
pub fn export_graphs(
    net: &MvsaNet,
    cfg: &NetConfig,
    views: &[String],
    vars: &[String],
    batch: usize,
) -> Result<[Vec<u8>; 3], ExportError> {
    exportable(cfg)?;
    let device = Device::default();
    let net = net.valid();
    let io = graph_io(cfg, views, vars, batch);
    let [h, w] = cfg.arch.input;
    let c = cfg.arch.in_channels;
    let nv = views.len();
    let frames = || -> Vec<Tensor<4>> {
        (0..nv)
            .map(|_| Tensor::zeros([batch, c, h, w], &device))
            .collect()
    };
    let mask = || Tensor::<2>::ones([batch, nv], &device);
    let exporter = OnnxExporter::new();

    let state = exporter
        .export(&net.state, (frames(), mask()), |m: &StateNet, (x, mask)| {
            let out = m.forward(x, mask);
            (
                out.features,
                out.logits,
                out.gating.into_iter().collect::<Vec<_>>(),
            )
        })
        .map_err(|source| ExportError::Onnx {
            graph: "state",
            source,
        })?;
    let encoder = exporter
        .export(
            &net.action.encoders,
            frames(),
            |m: &Vec<FrameEncoder>, x| encode(m, x),
        )
        .map_err(|source| ExportError::Onnx {
            graph: "action encoder",
            source,
        })?;

    let enc = cfg.arch.shapes().map(|s| s.encoding).unwrap_or([0; 3]);
    let window = cfg.arch.window;
    let encodings: Vec<Tensor<5>> = (0..nv)
        .map(|_| Tensor::zeros([batch, window, enc[0], enc[1], enc[2]], &device))
        .collect();
    let f = cfg.arch.shapes().map(|s| s.state_features).unwrap_or(0);
    let features: Vec<Tensor<2>> = if cfg.state_to_action {
        (0..nv)
            .map(|_| Tensor::zeros([batch, f], &device))
            .collect()
    } else {
        Vec::new()
    };
    let head = exporter
        .export(
            &net.action.head,
            (encodings, features, mask()),
            |m: &ActionHead, (enc, feats, mask)| {
                let windows = enc.into_iter().map(split_window).collect();
                let out = m.forward(windows, feats, mask);
                (vec![out.logits], out.gating.into_iter().collect::<Vec<_>>())
            },
        )
        .map_err(|source| ExportError::Onnx {
            graph: "action head",
            source,
        })?;

    let rename = |bytes: &[u8], graph: &'static str, io: &GraphIo| {
        rename_io(bytes, graph, &names(&io.inputs), &names(&io.outputs))
    };
    Ok([
        rename(state.as_bytes(), "state", &io[0])?,
        rename(encoder.as_bytes(), "action encoder", &io[1])?,
        rename(head.as_bytes(), "action head", &io[2])?,
    ])
}

/// `[b, window, c, h, w]` -> `window` maps `[b, c, h, w]`, oldest first.
pub fn split_window(x: Tensor<5>) -> Vec<Tensor<4>> {
    let [b, t, c, h, w] = x.dims();
    (0..t)
        .map(|k| x.clone().narrow(1, k, 1).reshape([b, c, h, w]))
        .collect()
}

/// Everything the manifest needs besides the graphs.
#[derive(Debug, Clone)]
pub struct ExportInfo {
    pub variant: Variant,
    /// The model's views, in view-axis order.
    pub views: Vec<String>,
    pub seed: u64,
    pub training: TrainingInfo,
    pub metrics: BTreeMap<String, f64>,
    /// Depth beyond this is clipped (metres).
    pub depth_clip_m: f32,
    /// Fixed batch size of the graphs.
    pub batch: usize,
}

/// What an export's files are written as before they are renamed into place.
pub const STAGING_SUFFIX: &str = ".partial";

/// Where `file` of `dir` is staged.
pub(crate) fn staged(dir: &Path, file: &str) -> std::path::PathBuf {
    dir.join(format!("{file}{STAGING_SUFFIX}"))
}

/// Settles files staged in `dir` (see [`staged`]): when staging succeeded, renames each into
/// place in the order given (the file that names the others last); when it failed, removes
/// what was staged. A failed rename is `(path, error)`.
pub(crate) fn settle_staged<T, E>(
    dir: &Path,
    files: &[&str],
    staging: Result<T, E>,
) -> Result<Result<T, E>, (std::path::PathBuf, std::io::Error)> {
    if staging.is_err() {
        for file in files {
            let _ = std::fs::remove_file(staged(dir, file));
        }
        return Ok(staging);
    }
    for file in files {
        let to = dir.join(file);
        std::fs::rename(staged(dir, file), &to).map_err(|e| (to, e))?;
    }
    Ok(staging)
}

/// Writes the three graphs and `manifest.json` into `dir` (created if missing) and reopens it
/// as the fusion server would. Every file is written under a staging name first and renamed
/// into place only once all four are written, the manifest last: an export that fails (a full
/// disk, say) leaves a model already in `dir` as it was, and removes what it staged.
pub fn export_model_dir(
    net: &MvsaNet,
    cfg: &NetConfig,
    spec: &DomainSpec,
    info: &ExportInfo,
    dir: &Path,
) -> Result<ModelDir, ExportError> {
    let known: Vec<String> = spec.views.iter().map(|v| v.name.clone()).collect();
    if info.views.is_empty() || info.views.iter().any(|v| !known.contains(v)) {
        return Err(ExportError::Views {
            views: info.views.clone(),
            domain: spec.name.clone(),
        });
    }
    std::fs::create_dir_all(dir).map_err(|source| ExportError::Io {
        path: dir.to_owned(),
        source,
    })?;
    let vars: Vec<String> = spec.state.iter().map(|s| s.name.clone()).collect();
    let graphs = export_graphs(net, cfg, &info.views, &vars, info.batch)?;
    let io = graph_io(cfg, &info.views, &vars, info.batch);
    let roles = [
        (GraphRole::State, STATE_FILE),
        (GraphRole::ActionEncoder, ACTION_ENCODER_FILE),
        (GraphRole::ActionHead, ACTION_HEAD_FILE),
    ];
    let stage = || -> Result<(), ExportError> {
        let mut specs = Vec::new();
        for ((bytes, io), (role, file)) in graphs.iter().zip(io).zip(roles) {
            let path = staged(dir, file);
            std::fs::write(&path, bytes).map_err(|source| ExportError::Io {
                path: path.clone(),
                source,
            })?;
            let sha256 = file_sha256(&path).map_err(|source| ExportError::Io { path, source })?;
            specs.push(GraphSpec {
                role,
                file: file.to_owned(),
                sha256,
                inputs: io.inputs,
                outputs: io.outputs,
            });
        }
        manifest_of(cfg, spec, info, specs).write_file(&staged(dir, MANIFEST_FILE))?;
        Ok(())
    };
    let files: Vec<&str> = roles
        .iter()
        .map(|&(_, f)| f)
        .chain([MANIFEST_FILE])
        .collect();
    settle_staged(dir, &files, stage())
        .map_err(|(path, source)| ExportError::Io { path, source })??;
    Ok(ModelDir::open_for(dir, spec)?)
}

fn manifest_of(
    cfg: &NetConfig,
    spec: &DomainSpec,
    info: &ExportInfo,
    specs: Vec<GraphSpec>,
) -> Manifest {
    Manifest {
        format_version: FORMAT_VERSION,
        model_id: String::new(),
        domain: DomainRef::from_spec(spec),
        variant: info.variant.clone(),
        views: info.views.clone(),
        preprocessing: Preprocessing::for_spec(spec, cfg.arch.in_channels == 4, info.depth_clip_m),
        window: cfg.arch.window,
        graphs: specs,
        architecture: serde_json::to_value(cfg).unwrap_or_default(),
        seed: info.seed,
        training: info.training.clone(),
        metrics: info.metrics.clone(),
    }
}
