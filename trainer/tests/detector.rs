//! The detector: mAP@0.5 on hand-built cases; on tiny generated datasets, the exported ONNX graph
//! against burn's forward pass (graph optimisation off and fully on) and through
//! `mvsa_model::detect::Detector`; the `detector` command's files and refusals; and a learning
//! check that fails when the detector does not learn.

// Helpers outside `#[test]` functions panic on failure just like the tests that call them.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use clap::Parser as _;
use mvsa_domain::{Dataset, DomainSpec};
use mvsa_model::detect::{
    DetectConfig, Detection, Detector, Letterbox, OutputLayout, OutputShape, iou,
};
use mvsa_model::runtime::{self, Optimization, SessionOptions};
use mvsa_sim::generate::{GenerateConfig, generate};
use mvsa_sim::{World, WorldParams};
use mvsa_trainer::cli::{Cli, run};
use mvsa_trainer::detector::map::{
    ClassAp, GroundTruth, ImageResult, all_point_ap, average_precision, mean_ap,
};
use mvsa_trainer::detector::net::DetectorArch;
use mvsa_trainer::detector::train::{DetTrainConfig, detect_burn, network_input, train};
use mvsa_trainer::detector::{
    self, CARD_FILE, DetectorCard, DetectorError, MODEL_FILE, data, eval_config, export,
};

// ---------------------------------------------------------------------------------------------
// mAP on hand-built cases.

fn det(class: usize, score: f32, bbox: [f32; 4]) -> Detection {
    Detection { class, score, bbox }
}

fn gt(class: usize, bbox: [f32; 4]) -> GroundTruth {
    GroundTruth {
        class,
        bbox,
        difficult: false,
    }
}

fn image(detections: Vec<Detection>, truth: Vec<GroundTruth>) -> ImageResult {
    ImageResult { detections, truth }
}

fn ap_of(images: &[ImageResult], classes: usize) -> Vec<ClassAp> {
    average_precision(images, classes, 0.5, 0.25)
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

const A: [f32; 4] = [10.0, 10.0, 20.0, 20.0];
const B: [f32; 4] = [40.0, 10.0, 50.0, 30.0];

#[test]
fn perfect_detections_score_one() {
    let images = vec![
        image(
            vec![det(0, 0.9, A), det(1, 0.8, B)],
            vec![gt(0, A), gt(1, B)],
        ),
        image(vec![det(0, 0.7, B)], vec![gt(0, B)]),
    ];
    let aps = ap_of(&images, 2);
    assert_eq!(aps[0].ap, Some(1.0));
    assert_eq!(aps[1].ap, Some(1.0));
    assert_eq!(aps[0].ground_truth, 2);
    assert_eq!((aps[0].precision, aps[0].recall), (Some(1.0), Some(1.0)));
    assert_eq!(mean_ap(&aps), Some(1.0));
}

#[test]
fn a_missed_box_halves_recall_and_ap() {
    let images = vec![image(vec![det(0, 0.9, A)], vec![gt(0, A), gt(0, B)])];
    let aps = ap_of(&images, 1);
    // Precision 1 up to recall 0.5, nothing after: AP = 0.5.
    assert!(close(aps[0].ap.unwrap(), 0.5), "{aps:?}");
    assert_eq!(aps[0].recall, Some(0.5));
}

#[test]
fn a_false_positive_costs_only_when_it_outranks_the_true_one() {
    let fp = [100.0, 100.0, 110.0, 110.0];
    let above = vec![image(vec![det(0, 0.9, fp), det(0, 0.8, A)], vec![gt(0, A)])];
    let aps = ap_of(&above, 1);
    // The curve: (r 0, p 0), (r 1, p 0.5): AP 0.5.
    assert!(close(aps[0].ap.unwrap(), 0.5), "{aps:?}");
    assert_eq!(aps[0].precision, Some(0.5));
    let below = vec![image(vec![det(0, 0.9, A), det(0, 0.8, fp)], vec![gt(0, A)])];
    assert_eq!(ap_of(&below, 1)[0].ap, Some(1.0));
    // A false positive below the operating point lowers neither its precision nor its recall.
    let low = vec![image(vec![det(0, 0.9, A), det(0, 0.1, fp)], vec![gt(0, A)])];
    let aps = ap_of(&low, 1);
    assert_eq!((aps[0].precision, aps[0].recall), (Some(1.0), Some(1.0)));
}

#[test]
fn a_duplicate_detection_is_a_false_positive() {
    let images = vec![image(
        vec![det(0, 0.9, A), det(0, 0.8, [10.5, 10.0, 20.5, 20.0])],
        vec![gt(0, A)],
    )];
    let aps = ap_of(&images, 1);
    assert_eq!(aps[0].ap, Some(1.0));
    assert_eq!(aps[0].precision, Some(0.5));
    assert_eq!(aps[0].detections, 2);
}

#[test]
fn a_class_mix_up_scores_zero_and_a_class_without_truth_has_no_ap() {
    // The right box, labelled with the wrong class.
    let images = vec![image(vec![det(1, 0.9, A)], vec![gt(0, A)])];
    let aps = ap_of(&images, 2);
    assert_eq!(aps[0].ap, Some(0.0));
    assert_eq!(aps[0].recall, Some(0.0));
    assert_eq!(aps[1].ap, None, "class 1 has no ground truth");
    assert_eq!(aps[1].detections, 1);
    assert_eq!(mean_ap(&aps), Some(0.0));
    assert_eq!(mean_ap(&ap_of(&[], 3)), None);
}

#[test]
fn iou_just_below_half_misses_and_just_above_hits() {
    // Same height, shifted right: IoU = (10 - dx) / (10 + dx); 0.5 at dx = 10/3.
    for (dx, want) in [(3.4f32, 0.0), (3.3, 1.0)] {
        let shifted = [A[0] + dx, A[1], A[2] + dx, A[3]];
        let o = iou(&shifted, &A);
        assert!((o - 0.5).abs() < 0.01, "{o}");
        let aps = ap_of(&[image(vec![det(0, 0.9, shifted)], vec![gt(0, A)])], 1);
        assert_eq!(aps[0].ap, Some(want), "dx {dx}: IoU {o}");
    }
    // Exactly 0.5 counts (IoU >= 0.5).
    let half = [10.0, 10.0, 20.0, 30.0];
    assert_eq!(iou(&half, &[10.0, 10.0, 20.0, 20.0]), 0.5);
    let aps = ap_of(&[image(vec![det(0, 0.9, half)], vec![gt(0, A)])], 1);
    assert_eq!(aps[0].ap, Some(1.0));
}

#[test]
fn difficult_boxes_are_neither_missed_nor_matched() {
    let hard = GroundTruth {
        difficult: true,
        ..gt(0, B)
    };
    let images = vec![
        image(vec![det(0, 0.95, B), det(0, 0.9, A)], vec![gt(0, A), hard]),
        // A difficult box nobody detects does not lower recall.
        image(vec![], vec![hard]),
    ];
    let aps = ap_of(&images, 1);
    assert_eq!(aps[0].ap, Some(1.0));
    assert_eq!(aps[0].ground_truth, 1);
    let only_hard = vec![image(vec![det(0, 0.9, B)], vec![hard])];
    assert_eq!(ap_of(&only_hard, 1)[0].ap, None);
}

#[test]
fn all_point_interpolation_takes_the_best_precision_to_the_right() {
    // TP, FP, TP over 2 positives: (0.5, 1), (0.5, 0.5), (1, 2/3): AP = 0.5 * 1 + 0.5 * 2/3.
    let ap = all_point_ap(&[0.5, 0.5, 1.0], &[1.0, 0.5, 2.0 / 3.0]);
    assert!(close(ap, 0.5 + 1.0 / 3.0), "{ap}");
    let images = vec![image(
        vec![
            det(0, 0.9, A),
            det(0, 0.8, [0.0, 60.0, 5.0, 70.0]),
            det(0, 0.7, B),
        ],
        vec![gt(0, A), gt(0, B)],
    )];
    assert!(close(ap_of(&images, 1)[0].ap.unwrap(), 0.5 + 1.0 / 3.0));
    assert_eq!(all_point_ap(&[], &[]), 0.0);
}

// ---------------------------------------------------------------------------------------------
// On generated data.

/// A tiny clean dataset of `domain` with cameras of the spec's input size (100x60).
fn tiny_dataset(domain: &str, dir: &Path, episodes: u64, episode_s: f64, seed: u64) -> DomainSpec {
    let spec = DomainSpec::builtin(domain).unwrap();
    let params = WorldParams {
        episode_s: Some(episode_s),
        ..WorldParams::clean(spec.input.width, spec.input.height)
    };
    let world = World::new(spec.clone(), seed, params).unwrap();
    let cfg = GenerateConfig {
        episodes,
        ..GenerateConfig::default()
    };
    generate(&world, dir, &cfg).unwrap();
    spec
}

fn values(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn ort_output(session: &mut ort::session::Session, input: &[f32], shape: [usize; 4]) -> Vec<f32> {
    let t = ort::value::Tensor::from_array((shape.to_vec(), input.to_vec())).unwrap();
    let outputs = session
        .run(vec![(export::INPUT_NAME.to_owned(), t.upcast())])
        .unwrap();
    let (dims, data) = outputs[export::OUTPUT_NAME]
        .try_extract_tensor::<f32>()
        .unwrap();
    assert_eq!(dims.len(), 3);
    data.to_vec()
}

/// Every ONNX detection has a burn detection of its class on (nearly) the same box and score.
fn same_detections(onnx: &[Detection], burn: &[Detection]) {
    assert_eq!(onnx.len(), burn.len(), "{onnx:?}\n{burn:?}");
    for d in onnx {
        assert!(
            burn.iter().any(|b| b.class == d.class
                && (b.score - d.score).abs() < 1e-5
                && iou(&b.bbox, &d.bbox) > 0.999),
            "{d:?} not among burn's detections"
        );
    }
}

#[test]
fn exported_graph_matches_burn_and_decodes_through_the_detector() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tiny_dataset("onion_sorting", &tmp.path().join("data"), 1, 5.0, 11);
    let dataset = Dataset::open(&tmp.path().join("data")).unwrap();
    let classes = detector::classes(&spec, None).unwrap();
    assert_eq!(classes, ["onion_blemished", "onion_unblemished", "hand"]);
    let images = data::load_images(&dataset, &classes, &[0]).unwrap();
    assert!(images.iter().any(|im| !im.truth.is_empty()));
    // 100x60 cameras into a 104x64 input: the letterbox scales and pads.
    let arch = DetectorArch::new(104, 64, classes.len()).unwrap();
    let tc = DetTrainConfig {
        steps: 3,
        batch: 4,
        ..DetTrainConfig::default()
    };
    let (net, stats) = train(&arch, &images, &tc, false).unwrap();
    assert_eq!(stats.steps, 3);
    assert!(stats.first_loss.is_finite() && stats.first_loss > 0.0);
    let path = tmp.path().join(MODEL_FILE);
    std::fs::write(&path, export::export_onnx(&net, &arch).unwrap()).unwrap();
    let valid = net.valid();

    // The same input on both sides: a real letterboxed frame.
    let [h, w] = arch.input;
    let sample = images.iter().find(|im| !im.truth.is_empty()).unwrap();
    let mut input = vec![0.0; 3 * h * w];
    network_input(&arch, sample, &mut input).unwrap();
    let x = Tensor::<4>::from_data(
        TensorData::new(input.clone(), [1, 3, h, w]),
        &Device::default(),
    );
    let burn_out = values(valid.predict(x));
    let n = arch.candidates();
    assert_eq!(n, 8 * 13);
    assert_eq!(burn_out.len(), (4 + classes.len()) * n);
    // The decoded rows are what the layout promises: positive sizes, scores in (0, 1).
    assert!(burn_out[2 * n..4 * n].iter().all(|v| *v > 0.0));
    assert!(burn_out[4 * n..].iter().all(|v| *v > 0.0 && *v < 1.0));

    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    let config = DetectConfig {
        max_detections: None,
        ..eval_config(classes.len())
    };
    let burn_dets = detect_burn(&valid, &arch, std::slice::from_ref(sample), &config).unwrap();
    for optimization in [Optimization::Disabled, Optimization::All] {
        let options = SessionOptions {
            optimization,
            intra_threads: 1,
        };
        let mut session = runtime::open_session(env, &path, options).unwrap();
        let ort_out = ort_output(&mut session, &input, [1, 3, h, w]);
        assert_eq!(ort_out.len(), burn_out.len());
        let max_diff = burn_out
            .iter()
            .zip(&ort_out)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        println!("{optimization:?}: max abs diff {max_diff}");
        assert!(
            max_diff <= 1e-4,
            "{optimization:?}: max abs diff {max_diff}"
        );

        let mut detector = Detector::open(env, &path, options, config.clone()).unwrap();
        assert_eq!(detector.input_size(), [w as u32, h as u32]);
        assert_eq!(
            detector.output_shape(),
            Some(OutputShape {
                layout: OutputLayout::Yolov8,
                candidates: n,
                classes: classes.len(),
            })
        );
        let dets = detector
            .detect(&sample.rgb, sample.width, sample.height)
            .unwrap();
        // An untrained detector's scores sit near the 0.01 prior, above 0.001.
        assert!(!dets.is_empty());
        for d in &dets {
            let [x0, y0, x1, y1] = d.bbox;
            assert!(
                d.class < classes.len() && d.score > 0.001 && d.score < 1.0,
                "{d:?}"
            );
            assert!(0.0 <= x0 && x0 < x1 && x1 <= sample.width as f32, "{d:?}");
            assert!(0.0 <= y0 && y0 < y1 && y1 <= sample.height as f32, "{d:?}");
        }
        same_detections(&dets, &burn_dets[0]);
    }
    // Boxes come back in image pixels: the letterbox maps a network box back to the image.
    let lb = Letterbox::new(sample.width, sample.height, w as u32, h as u32).unwrap();
    assert!((lb.scale()[0] - 1.04).abs() < 1e-6 && lb.pad_top == 1);
}

#[test]
fn detector_command_writes_the_model_and_card_and_refuses_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("data");
    let spec = tiny_dataset("patrol", &data_dir, 2, 5.0, 5);
    let out = tmp.path().join("det");
    let args = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "mvsa-trainer",
            "detector",
            "--domain",
            "patrol",
            "--data",
            data_dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            "2",
            "--batch",
            "2",
            "--quiet",
        ]
        .iter()
        .map(|s| (*s).to_owned())
        .collect();
        v.extend(extra.iter().map(|s| (*s).to_owned()));
        if !extra.contains(&"--holdout-every") {
            v.extend(["--holdout-every".to_owned(), "2".to_owned()]);
        }
        v
    };
    run(Cli::try_parse_from(args(&[])).unwrap()).unwrap();
    let card = DetectorCard::read(&out).unwrap();
    assert_eq!(card.classes, ["robot"]);
    assert_eq!(card.layout, OutputLayout::Yolov8);
    assert_eq!((card.input.width, card.input.height), (104, 64));
    assert_eq!(card.input.shape, [1, 3, 64, 104]);
    assert_eq!(card.output.shape, [1, 5, 8 * 13]);
    assert_eq!(card.detect_config.classes, Some(1));
    assert_eq!(card.detect_config.layout, Some(OutputLayout::Yolov8));
    assert_eq!(card.domain_digest, spec.digest());
    assert_eq!(card.training.episodes, ["ep000000"]);
    assert_eq!(card.training.stats.steps, 2);
    // The process's own command line (here the test harness's).
    assert!(card.training.command.starts_with("mvsa-trainer"));
    let metrics = card.metrics.as_ref().unwrap();
    assert_eq!(metrics.episodes, ["ep000001"]);
    assert_eq!(metrics.per_class.len(), 1);
    assert_eq!(metrics.per_class[0].class, "robot");
    assert!(metrics.images > 0);
    if let Some(ap) = metrics.per_class[0].metric.ap {
        assert!((0.0..=1.0).contains(&ap));
    }
    let sha = mvsa_model::manifest::file_sha256(&out.join(MODEL_FILE)).unwrap();
    assert_eq!(card.sha256, sha);
    // The card's recommended configuration opens the model as is.
    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    Detector::open(
        env,
        &out.join(MODEL_FILE),
        SessionOptions::default(),
        card.detect_config.clone(),
    )
    .unwrap();
    assert!(out.join(CARD_FILE).is_file());

    // A run that fails at its last write (the card's staging path is a directory) leaves the
    // detector in place byte for byte, and its staged model is removed.
    let files = || {
        (
            std::fs::read(out.join(MODEL_FILE)).unwrap(),
            std::fs::read(out.join(CARD_FILE)).unwrap(),
        )
    };
    let before = files();
    let suffix = mvsa_trainer::export::STAGING_SUFFIX;
    let blocker = out.join(format!("{CARD_FILE}{suffix}"));
    std::fs::create_dir(&blocker).unwrap();
    let err = run(Cli::try_parse_from(args(&["--seed", "9"])).unwrap()).unwrap_err();
    assert!(err.to_string().contains(CARD_FILE), "{err}");
    assert!(files() == before, "the detector in place is untouched");
    assert!(!out.join(format!("{MODEL_FILE}{suffix}")).exists());
    std::fs::remove_dir(&blocker).unwrap();
    DetectorCard::read(&out).unwrap();

    // Refusals: wrong domain, unknown class list, no training episode left.
    let bad = |extra: &[&str], domain: &str| {
        let mut a = args(extra);
        a[3] = domain.to_owned();
        run(Cli::try_parse_from(a).unwrap())
            .unwrap_err()
            .to_string()
    };
    let err = bad(&[], "onion_sorting");
    assert!(
        err.contains("the dataset is for domain \"patrol\""),
        "{err}"
    );
    let err = bad(&["--classes", "onion_blemished"], "patrol");
    assert!(err.contains("box class \"robot\""), "{err}");
    let err = bad(&["--holdout-every", "1"], "patrol");
    assert!(err.contains("no training episodes left"), "{err}");
    let err = bad(&["--input", "100x60"], "patrol");
    assert!(err.contains("multiple of the stride 8"), "{err}");
    let err = bad(&[], "no_such_domain");
    assert!(!err.is_empty());

    // A dataset without box labels is refused before training.
    for episode in ["ep000000", "ep000001"] {
        let labels = data_dir.join("episodes").join(episode).join("labels.jsonl");
        let text = std::fs::read_to_string(&labels).unwrap();
        let stripped: Vec<String> = text
            .lines()
            .map(|line| {
                let mut v: serde_json::Value = serde_json::from_str(line).unwrap();
                for cam in v["cameras"].as_object_mut().unwrap().values_mut() {
                    cam["boxes"] = serde_json::json!([]);
                }
                v.to_string()
            })
            .collect();
        std::fs::write(&labels, stripped.join("\n") + "\n").unwrap();
    }
    let err = bad(&[], "patrol");
    assert!(err.contains("no usable ground-truth box"), "{err}");
}

#[test]
fn unknown_domains_and_bad_class_lists_are_refused() {
    let mut spec = DomainSpec::builtin("patrol").unwrap();
    spec.name = "warehouse".into();
    let err = detector::classes(&spec, None).unwrap_err();
    assert!(matches!(err, DetectorError::UnknownDomain { .. }), "{err}");
    assert!(err.to_string().contains("pass --classes"), "{err}");
    let given = vec!["crate".to_owned()];
    assert_eq!(detector::classes(&spec, Some(&given)).unwrap(), given);
    for bad in [
        vec![],
        vec!["a".to_owned(), "a".to_owned()],
        vec![String::new()],
    ] {
        let err = detector::classes(&spec, Some(&bad)).unwrap_err();
        assert!(matches!(err, DetectorError::Classes { .. }), "{err}");
    }
    assert!(DetectorArch::new(100, 64, 1).is_err());
    assert!(DetectorArch::new(104, 64, 0).is_err());
}

/// Robot AP@0.5 on the training images of a small clean patrol dataset: near zero untrained,
/// high after 150 steps. The threshold is well below what the test measured (0.9-1.0) and far
/// above what the untrained network scores (under 0.05), so a detector that does not learn, a
/// box decoding that is off by a cell, or targets assigned to the wrong cells fail it.
#[test]
fn the_detector_learns_robots() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tiny_dataset("patrol", &tmp.path().join("data"), 1, 6.0, 21);
    let dataset = Dataset::open(&tmp.path().join("data")).unwrap();
    let classes = detector::classes(&spec, None).unwrap();
    let images = data::load_images(&dataset, &classes, &[0]).unwrap();
    let boxes = data::box_counts(&images, 1)[0];
    assert!(boxes >= 30, "only {boxes} robot boxes");
    let arch = DetectorArch::new(104, 64, 1).unwrap();
    let config = eval_config(1);
    let robot_ap = |steps: usize| {
        let tc = DetTrainConfig {
            steps,
            ..DetTrainConfig::default()
        };
        let (net, stats) = train(&arch, &images, &tc, false).unwrap();
        let dets = detect_burn(&net.valid(), &arch, &images, &config).unwrap();
        let aps = detector::score(&images, dets, 1);
        (aps[0].ap.unwrap(), stats)
    };
    let (untrained, _) = robot_ap(0);
    let (trained, stats) = robot_ap(150);
    println!("robot AP@0.5: untrained {untrained:.3}, after 150 steps {trained:.3}; {stats:?}");
    assert!(untrained < 0.1, "untrained AP {untrained}");
    assert!(stats.last_loss < stats.first_loss, "{stats:?}");
    assert!(trained > 0.6, "robot AP@0.5 {trained} after 150 steps");
}

/// `detector` on a multi-expert dataset recommends the trackers' appearance rule, and
/// `expert-colours` rewrites it: the robots' reference colours (the simulator paints robot_a red
/// and robot_b blue) name the held-out episode's robot boxes, read back through the card the
/// fusion server and the trainer's masking read.
#[test]
fn expert_colours_name_the_robots_and_land_in_the_card() {
    use mvsa_model::track::InitialAssignment;
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("data");
    tiny_dataset("patrol", &data_dir, 2, 20.0, 0);
    let out = tmp.path().join("det");
    let s = |v: &[&str]| -> Vec<String> { v.iter().map(|s| (*s).to_owned()).collect() };
    let data = data_dir.to_str().unwrap();
    let det = out.to_str().unwrap();
    run(Cli::try_parse_from(s(&[
        "mvsa-trainer",
        "detector",
        "--domain",
        "patrol",
        "--data",
        data,
        "--out",
        det,
        "--steps",
        "2",
        "--batch",
        "2",
        "--holdout-every",
        "2",
        "--quiet",
    ]))
    .unwrap())
    .unwrap();
    let card = DetectorCard::read(&out).unwrap();
    let identity = card
        .identity
        .clone()
        .expect("both robots are in the training episode");
    let colours = &identity.colours;
    let (a, b) = (colours["robot_a"], colours["robot_b"]);
    assert!(a[0] > a[2] + 0.1, "robot_a is red: {a:?}");
    assert!(b[2] > b[0] + 0.1, "robot_b is blue: {b:?}");
    assert!(identity.held_out_boxes > 20, "{identity:?}");
    assert_eq!(identity.held_out_other, 0, "{identity:?}");
    assert!(
        identity.held_out_own as f64 >= 0.95 * identity.held_out_boxes as f64,
        "{identity:?}"
    );

    // The card as the runtime reads it recommends exactly those colours.
    let runtime_card = mvsa_model::experts::DetectorCard::read(&out).unwrap();
    let tracking = runtime_card.tracking.expect("a tracking recommendation");
    match &tracking.default.initial {
        InitialAssignment::Appearance {
            colours: c,
            max_distance,
        } => {
            assert_eq!(c, colours);
            assert!((max_distance - identity.max_distance).abs() < 1e-6);
        }
        other => panic!("expected the appearance rule, got {other:?}"),
    }

    // expert-colours measured on every episode (no hold-out) rewrites both fields and keeps
    // the rest of the card.
    run(Cli::try_parse_from(s(&[
        "mvsa-trainer",
        "expert-colours",
        "--domain",
        "patrol",
        "--data",
        data,
        "--detector",
        det,
        "--holdout-every",
        "0",
    ]))
    .unwrap())
    .unwrap();
    let again = DetectorCard::read(&out).unwrap();
    let measured = again.identity.clone().unwrap();
    assert_eq!(measured.held_out_boxes, 0);
    assert!(measured.training_boxes > identity.training_boxes);
    assert_eq!(
        (again.sha256.as_str(), &again.classes),
        (card.sha256.as_str(), &card.classes)
    );

    // A single-expert domain has no identity to measure: a clear error, not a card change.
    let err = run(Cli::try_parse_from(s(&[
        "mvsa-trainer",
        "expert-colours",
        "--domain",
        "onion_sorting",
        "--data",
        data,
        "--detector",
        det,
    ]))
    .unwrap())
    .unwrap_err()
    .to_string();
    assert!(err.contains("dataset is for domain"), "{err}");
}
