//! The exported graphs compute what the trainer computes: after a few Adam steps (so batch
//! norm statistics have moved), burn's forward pass and ONNX Runtime on the exported graphs agree
//! within 1e-4 with identical argmax, for every graph, with graph optimisation off and fully on.

// Helpers outside `#[test]` functions panic on failure just like the tests that call them.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};
use mvsa_domain::DomainSpec;
use mvsa_model::decision::{HeadShape, Presence, fuse_batch};
use mvsa_model::manifest::{GraphRole, TrainingInfo, Variant};
use mvsa_model::runtime::{self, Optimization, SessionOptions};
use mvsa_trainer::arch::Arch;
use mvsa_trainer::export::{ExportInfo, export_model_dir, split_window};
use mvsa_trainer::nets::{Fusion, MvsaNet, NetConfig};
use mvsa_trainer::run::{forward_run, fused_nll};

/// A named graph input: name, shape, values.
type Input = (String, Vec<usize>, Vec<f32>);
/// Output values by name.
type Outputs = BTreeMap<String, Vec<f32>>;

const TOLERANCE: f32 = 1e-4;
const BATCH: usize = 2;

/// A small deterministic generator, so both sides get the very same numbers.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32) / (1u64 << 24) as f32
    }

    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

fn tensor<const D: usize>(data: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(data.to_vec(), shape), device)
}

fn small_spec() -> DomainSpec {
    let mut spec = DomainSpec::builtin("onion_sorting").unwrap();
    spec.input.height = 36;
    spec.input.width = 60;
    spec
}

fn config(spec: &DomainSpec, fusion: Fusion, state_to_action: bool, views: usize) -> NetConfig {
    let mut arch = Arch::for_input(36, 60, 4).unwrap();
    arch.window = spec.window;
    NetConfig {
        arch,
        views,
        state_classes: spec.state.iter().map(|s| s.classes.len()).collect(),
        action_classes: spec.action.classes.len(),
        fusion,
        state_to_action,
        gate_per_variable: false,
    }
}

/// A few Adam steps on random runs, with view dropout in the mask.
fn train_a_little(cfg: &NetConfig, rng: &mut Lcg) -> MvsaNet {
    let device = Device::default().autodiff();
    let mut net = MvsaNet::new(cfg, &device);
    let mut optim = AdamConfig::new().init();
    let window = cfg.arch.window;
    let len = window + 3;
    let samples = len + 1 - window;
    let [h, w] = cfg.arch.input;
    for step in 0..3 {
        let frames: Vec<Tensor<4>> = (0..cfg.views)
            .map(|_| tensor(&rng.vec(len * 4 * h * w), [len, 4, h, w], &device))
            .collect();
        let mask: Vec<f32> = (0..samples * cfg.views)
            .map(|i| if (i + step) % 4 == 1 { 0.0 } else { 1.0 })
            .collect();
        let mask = tensor(&mask, [samples, cfg.views], &device);
        let out = forward_run(&net, frames, mask.clone(), window);
        let target = |classes: usize, salt: usize| -> Tensor<1, Int> {
            let t: Vec<i64> = (0..samples)
                .map(|i| ((i + salt) % classes) as i64)
                .collect();
            Tensor::from_data(TensorData::new(t, [samples]), &device)
        };
        let mut loss = fused_nll(
            out.action.logits,
            out.action.gating,
            mask.clone(),
            target(cfg.action_classes, 1),
        );
        for (v, logits) in out.state.logits.into_iter().enumerate() {
            loss = loss
                + fused_nll(
                    logits,
                    out.state.gating.clone(),
                    mask.clone(),
                    target(cfg.state_classes[v], v),
                );
        }
        let value: f32 = loss.clone().into_data().try_to_vec::<f32>().unwrap()[0];
        assert!(value.is_finite(), "loss {value} at step {step}");
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(1e-3, net, grads);
    }
    net
}

struct Compared {
    name: String,
    max_diff: f32,
}

/// Compares one output: values within tolerance, same argmax over the last axis.
fn compare(name: &str, burn: &[f32], ort: &[f32], last_axis: usize) -> Compared {
    assert_eq!(burn.len(), ort.len(), "{name}: lengths differ");
    let max_diff = burn
        .iter()
        .zip(ort)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(max_diff <= TOLERANCE, "{name}: max abs diff {max_diff}");
    // The comparison has teeth only if the output actually varies.
    let (lo, hi) = burn
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(*v), hi.max(*v))
        });
    assert!(
        hi - lo > 1e-3,
        "{name}: output is (nearly) constant: {lo}..{hi}"
    );
    if name.contains("logits") {
        for (a, b) in burn.chunks(last_axis).zip(ort.chunks(last_axis)) {
            assert_eq!(
                mvsa_model::decision::argmax(a),
                mvsa_model::decision::argmax(b),
                "{name}: argmax differs"
            );
        }
    }
    Compared {
        name: name.to_owned(),
        max_diff,
    }
}

fn values(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn values3(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn run_session(
    session: &mut ort::session::Session,
    inputs: &[(String, Vec<usize>, Vec<f32>)],
) -> BTreeMap<String, Vec<f32>> {
    let feed: Vec<(String, ort::value::DynTensor)> = inputs
        .iter()
        .map(|(name, shape, data)| {
            let t = ort::value::Tensor::from_array((shape.clone(), data.clone())).unwrap();
            (name.clone(), t.upcast())
        })
        .collect();
    let names: Vec<String> = session
        .outputs()
        .iter()
        .map(|o| o.name().to_owned())
        .collect();
    let outputs = session.run(feed).unwrap();
    names
        .into_iter()
        .map(|n| {
            let (_, data) = outputs[n.as_str()].try_extract_tensor::<f32>().unwrap();
            (n, data.to_vec())
        })
        .collect()
}

fn check_variant(
    fusion: Fusion,
    state_to_action: bool,
    variant: Variant,
    quality_features: bool,
) -> Vec<Compared> {
    let spec = small_spec();
    let views: Vec<String> = spec.views.iter().map(|v| v.name.clone()).collect();
    let mut cfg = config(&spec, fusion, state_to_action, views.len());
    cfg.arch.quality_features = quality_features;
    let mut rng = Lcg(42);
    let trained = train_a_little(&cfg, &mut rng);
    let net = trained.valid();

    let dir = tempfile::tempdir().unwrap();
    let info = ExportInfo {
        variant,
        views: views.clone(),
        seed: 42,
        training: TrainingInfo::default(),
        metrics: BTreeMap::new(),
        depth_clip_m: 4.0,
        batch: BATCH,
    };
    let model = export_model_dir(&trained, &cfg, &spec, &info, dir.path()).unwrap();
    // Each graph carries only its own weights: the encoder is a few convolutions per view.
    let encoder_bytes = std::fs::metadata(model.graph_path(GraphRole::ActionEncoder).unwrap())
        .unwrap()
        .len();
    let params = views.len() * (4 * 9 * 32 + 32 * 9 * 32 + 2 * 32);
    assert!(
        encoder_bytes < (params * 4 + 64 * 1024) as u64,
        "{encoder_bytes} bytes"
    );

    // Burn's side, on the validation module, with one view absent in one sample.
    let device = Device::default();
    let [h, w] = cfg.arch.input;
    let nv = views.len();
    let frame_len = BATCH * 4 * h * w;
    let frames: Vec<Vec<f32>> = (0..nv).map(|_| rng.vec(frame_len)).collect();
    let mask: Vec<f32> = (0..BATCH * nv)
        .map(|i| if i == 1 { 0.0 } else { 1.0 })
        .collect();
    let to_frames = |fs: &[Vec<f32>]| -> Vec<Tensor<4>> {
        fs.iter()
            .map(|f| tensor(f, [BATCH, 4, h, w], &device))
            .collect()
    };
    let mask_t = tensor(&mask, [BATCH, nv], &device);
    let state = net.state.forward(to_frames(&frames), mask_t.clone());
    let encodings = net.action.encode(to_frames(&frames));
    let shapes = cfg.arch.shapes().unwrap();
    let [ec, eh, ew] = shapes.encoding;
    let window = cfg.arch.window;
    let window_data: Vec<Vec<f32>> = (0..nv)
        .map(|_| rng.vec(BATCH * window * ec * eh * ew))
        .collect();
    let windows: Vec<Vec<Tensor<4>>> = window_data
        .iter()
        .map(|d| {
            split_window(Tensor::from_data(
                TensorData::new(d.clone(), [BATCH, window, ec, eh, ew]),
                &device,
            ))
        })
        .collect();
    let feats: Vec<Vec<f32>> = state.features.iter().map(|f| values(f.clone())).collect();
    let action = net.action.head(
        windows,
        if state_to_action {
            state.features.clone()
        } else {
            Vec::new()
        },
        mask_t,
    );

    let mut burn_state: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    for (v, f) in views.iter().zip(&feats) {
        burn_state.insert(format!("state_features_{v}"), f.clone());
    }
    for (var, l) in spec.state.iter().zip(&state.logits) {
        burn_state.insert(format!("state_logits_{}", var.name), values3(l.clone()));
    }
    if let Some(g) = &state.gating {
        burn_state.insert("state_gating_logits".into(), values(g.clone()));
    }
    let mut burn_encoder = BTreeMap::new();
    for (v, e) in views.iter().zip(encodings) {
        burn_encoder.insert(
            format!("encoding_{v}"),
            e.into_data().try_to_vec::<f32>().unwrap(),
        );
    }
    let mut burn_head = BTreeMap::new();
    burn_head.insert("action_logits".to_owned(), values3(action.logits.clone()));
    if let Some(g) = &action.gating {
        burn_head.insert("action_gating_logits".to_owned(), values(g.clone()));
    }

    let frame_inputs: Vec<(String, Vec<usize>, Vec<f32>)> = views
        .iter()
        .zip(&frames)
        .map(|(v, f)| (format!("rgbd_{v}"), vec![BATCH, 4, h, w], f.clone()))
        .collect();
    let mask_input = ("view_mask".to_owned(), vec![BATCH, nv], mask.clone());
    let mut state_inputs = frame_inputs.clone();
    state_inputs.push(mask_input.clone());
    let mut head_inputs: Vec<(String, Vec<usize>, Vec<f32>)> = views
        .iter()
        .zip(&window_data)
        .map(|(v, d)| {
            (
                format!("encodings_{v}"),
                vec![BATCH, window, ec, eh, ew],
                d.clone(),
            )
        })
        .collect();
    if state_to_action {
        for (v, f) in views.iter().zip(&feats) {
            head_inputs.push((
                format!("state_features_{v}"),
                vec![BATCH, f.len() / BATCH],
                f.clone(),
            ));
        }
    }
    head_inputs.push(mask_input);

    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    let mut compared = Vec::new();
    for optimization in [Optimization::Disabled, Optimization::All] {
        let options = SessionOptions {
            optimization,
            intra_threads: 1,
        };
        let cases: [(GraphRole, &[Input], &Outputs); 3] = [
            (GraphRole::State, &state_inputs, &burn_state),
            (GraphRole::ActionEncoder, &frame_inputs, &burn_encoder),
            (GraphRole::ActionHead, &head_inputs, &burn_head),
        ];
        for (role, inputs, expected) in cases {
            let entry = model.manifest.graph(role).unwrap();
            let path = model.graph_path(role).unwrap();
            let mut session = runtime::open_session(env, &path, options).unwrap();
            entry.verify_session(&session).unwrap();
            let got = run_session(&mut session, inputs);
            assert_eq!(
                got.keys().collect::<Vec<_>>(),
                expected.keys().collect::<Vec<_>>(),
                "{role} outputs"
            );
            for (name, want) in expected {
                let last = entry
                    .output(name)
                    .and_then(|o| o.shape.last().copied())
                    .unwrap();
                let mut c = compare(name, want, &got[name], last);
                c.name = format!("{role} {name} ({optimization:?})");
                compared.push(c);
            }
            // The decision made from either side's outputs is the same.
            if role == GraphRole::ActionHead {
                let lv = cfg.logit_views();
                let shape = HeadShape {
                    batch: BATCH,
                    views: lv,
                    classes: cfg.action_classes,
                };
                let zeros = vec![0.0; BATCH * lv];
                let decide = |outs: &BTreeMap<String, Vec<f32>>| {
                    let gating = outs.get("action_gating_logits").unwrap_or(&zeros);
                    let mask_bool: Vec<bool> = mask.iter().map(|m| *m > 0.5).collect();
                    let presence = if lv == nv {
                        Presence::PerSample(&mask_bool)
                    } else {
                        Presence::All
                    };
                    fuse_batch(&outs["action_logits"], gating, presence, shape)
                        .unwrap()
                        .into_iter()
                        .map(|f| f.label)
                        .collect::<Vec<_>>()
                };
                assert_eq!(decide(expected), decide(&got));
            }
        }
    }
    compared
}

fn report(compared: &[Compared]) {
    for c in compared {
        println!("{:<70} max abs diff {:.2e}", c.name, c.max_diff);
    }
}

/// An export that fails part-way (here its second graph cannot be written) leaves the model
/// already in the directory byte for byte as it was, loadable, and nothing staged behind it.
#[test]
fn a_failed_export_leaves_the_model_in_place() {
    use mvsa_trainer::export::{ACTION_ENCODER_FILE, STAGING_SUFFIX};
    let spec = small_spec();
    let views: Vec<String> = spec.views.iter().map(|v| v.name.clone()).collect();
    let cfg = config(&spec, Fusion::Gated, true, views.len());
    let info = ExportInfo {
        variant: Variant::Mvsa,
        views,
        seed: 42,
        training: TrainingInfo::default(),
        metrics: BTreeMap::new(),
        depth_clip_m: 4.0,
        batch: BATCH,
    };
    let dir = tempfile::tempdir().unwrap();
    let first = train_a_little(&cfg, &mut Lcg(42));
    let model = export_model_dir(&first, &cfg, &spec, &info, dir.path()).unwrap();
    let snapshot = |d: &std::path::Path| -> BTreeMap<String, Vec<u8>> {
        std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_file())
            .map(|p| {
                (
                    p.file_name().unwrap().to_string_lossy().into_owned(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect()
    };
    let before = snapshot(dir.path());
    assert_eq!(before.len(), 4, "{:?}", before.keys());

    // A directory where the encoder is staged: writing it fails after the state graph is staged.
    let blocker = dir
        .path()
        .join(format!("{ACTION_ENCODER_FILE}{STAGING_SUFFIX}"));
    std::fs::create_dir(&blocker).unwrap();
    let second = train_a_little(&cfg, &mut Lcg(7));
    let err = export_model_dir(&second, &cfg, &spec, &info, dir.path()).unwrap_err();
    assert!(
        err.to_string().contains("cannot write the model directory"),
        "{err}"
    );
    assert_eq!(
        snapshot(dir.path()),
        before,
        "the model in place is untouched"
    );
    let reopened = mvsa_model::manifest::ModelDir::open_for(dir.path(), &spec).unwrap();
    assert_eq!(reopened.manifest.model_id, model.manifest.model_id);

    // Once the blocker is gone the same export goes through and replaces the model.
    std::fs::remove_dir(&blocker).unwrap();
    let replaced = export_model_dir(&second, &cfg, &spec, &info, dir.path()).unwrap();
    assert_ne!(replaced.manifest.model_id, model.manifest.model_id);
    let after = snapshot(dir.path());
    assert_eq!(after.len(), 4, "{:?}", after.keys());
    assert_ne!(after, before);
}

#[test]
fn mvsa_graphs_match_onnx_runtime() {
    let compared = check_variant(Fusion::Gated, true, Variant::Mvsa, false);
    // state: 3 features + 3 logits + gating; encoder: 3; head: logits + gating; twice.
    assert_eq!(compared.len(), 2 * (7 + 3 + 2));
    report(&compared);
}

/// The experimental frame statistics (`--quality-features`) export too.
#[test]
fn quality_feature_graphs_match_onnx_runtime() {
    let compared = check_variant(Fusion::Gated, true, Variant::Mvsa, true);
    assert_eq!(compared.len(), 2 * (7 + 3 + 2));
    report(&compared);
}

#[test]
fn ablation_graphs_match_onnx_runtime() {
    let compared = check_variant(Fusion::Concat, false, Variant::NoGating, false);
    assert_eq!(compared.len(), 2 * (6 + 3 + 1));
    report(&compared);
}
