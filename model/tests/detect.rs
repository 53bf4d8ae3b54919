//! The detector through ONNX Runtime: tiny YOLO-layout graphs written with the project's own
//! ONNX writer, letterboxed images in, boxes in image pixels out.

// Outside #[test] functions too, a test should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use mvsa_model::detect::{DetectConfig, DetectError, Detector, OutputLayout};
use mvsa_model::onnx_writer::{Attr, Dim, GraphBuilder, tiny_mlp};
use mvsa_model::runtime::{self, SessionOptions};

const NET: i64 = 64;

/// A detector graph whose output is the constant `raw` (of shape `out_dims`) plus
/// `0 * sum(images)`, so it consumes the letterboxed image like a real one.
fn constant_detector(
    input: &[Dim],
    out_dims: &[i64],
    declared: &[Dim],
    raw: Vec<f32>,
) -> GraphBuilder {
    GraphBuilder::new("tiny_yolo")
        .doc("mvsa detector test fixture")
        .input("images", input)
        .output("output0", declared)
        .initializer("raw", out_dims, raw)
        .initializer("zero", &[], vec![0.0])
        .node(
            "ReduceSum",
            &["images"],
            &["sum"],
            &[("keepdims", Attr::Int(0))],
        )
        .node("Mul", &["sum", "zero"], &["nothing"], &[])
        .node("Add", &["raw", "nothing"], &["output0"], &[])
}

fn fixed(dims: &[i64]) -> Vec<Dim> {
    dims.iter().map(|&d| Dim::Fixed(d)).collect()
}

fn write(dir: &Path, name: &str, graph: &GraphBuilder) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, graph.to_bytes()).unwrap();
    path
}

/// Candidates as rows `[cx, cy, w, h, score_0, score_1]` in network pixels of a 64x64 input.
const ROWS: [[f32; 6]; 3] = [
    [16.0, 32.0, 8.0, 8.0, 0.9, 0.1],
    // Same place and class, less confident: suppressed.
    [17.0, 32.0, 8.0, 8.0, 0.5, 0.0],
    [48.0, 32.0, 16.0, 8.0, 0.0, 0.8],
];

/// A 128x64 image letterboxes into 64x64 at scale 0.5 with 16 rows of padding on top, so the
/// boxes above come back as these, in image pixels.
const WANT: [(usize, [f32; 4]); 2] = [
    (0, [24.0, 24.0, 40.0, 40.0]),
    (1, [80.0, 24.0, 112.0, 40.0]),
];

fn image() -> (Vec<u8>, u32, u32) {
    let (w, h) = (128u32, 64u32);
    let rgb = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
    (rgb, w, h)
}

fn check(detections: &[mvsa_model::detect::Detection]) {
    assert_eq!(detections.len(), WANT.len(), "{detections:?}");
    for (d, (class, bbox)) in detections.iter().zip(WANT) {
        assert_eq!(d.class, class, "{d:?}");
        assert!(
            d.bbox.iter().zip(&bbox).all(|(a, b)| (a - b).abs() < 1e-4),
            "{d:?} vs {bbox:?}"
        );
    }
    assert!((detections[0].score - 0.9).abs() < 1e-6);
}

#[test]
fn a_yolov8_layout_detector_runs_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    // [1, 4 + C, N]: channel-major.
    let raw: Vec<f32> = (0..6)
        .flat_map(|k| ROWS.iter().map(move |r| r[k]))
        .collect();
    let graph = constant_detector(
        &fixed(&[1, 3, NET, NET]),
        &[1, 6, 3],
        &fixed(&[1, 6, 3]),
        raw,
    );
    let path = write(dir.path(), "v8.onnx", &graph);
    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    let mut detector = Detector::open(
        env,
        &path,
        SessionOptions::default(),
        DetectConfig::default(),
    )
    .unwrap();
    assert_eq!(detector.input_size(), [64, 64]);
    let shape = detector.output_shape().unwrap();
    assert_eq!(
        (shape.layout, shape.candidates, shape.classes),
        (OutputLayout::Yolov8, 3, 2)
    );
    let (rgb, w, h) = image();
    check(&detector.detect(&rgb, w, h).unwrap());
    // The same frame through the RGB-D entry point.
    let mut frame = mvsa_domain::RgbdFrame::new(w, h, 1000);
    frame.rgb = rgb;
    check(&detector.detect_frame(&frame).unwrap());
    let err = detector.detect(&frame.rgb[1..], w, h).unwrap_err();
    assert!(matches!(err, DetectError::ImageSize { .. }), "{err}");
}

#[test]
fn a_yolov5_layout_detector_with_a_free_input_size_runs_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    // [1, N, 5 + C], objectness 1 so the confidences are the class scores.
    let raw: Vec<f32> = ROWS
        .iter()
        .flat_map(|r| [&r[..4], &[1.0][..], &r[4..]].concat())
        .collect();
    let declared = [
        Dim::Fixed(1),
        Dim::Symbolic("candidates".into()),
        Dim::Symbolic("channels".into()),
    ];
    let input = [
        Dim::Fixed(1),
        Dim::Fixed(3),
        Dim::Symbolic("height".into()),
        Dim::Symbolic("width".into()),
    ];
    let graph = constant_detector(&input, &[1, 3, 7], &declared, raw);
    let path = write(dir.path(), "v5.onnx", &graph);
    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");

    // A free input size must be configured.
    let err = Detector::open(
        env,
        &path,
        SessionOptions::default(),
        DetectConfig::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("input_size") && err.contains("v5.onnx"),
        "{err}"
    );

    let config = DetectConfig {
        input_size: Some([64, 64]),
        ..DetectConfig::default()
    };
    let mut detector = Detector::open(env, &path, SessionOptions::default(), config).unwrap();
    // ONNX Runtime infers the constant output's shape despite the symbolic declaration, so the
    // layout is known before the first run.
    let shape = detector.output_shape().unwrap();
    assert_eq!(
        (shape.layout, shape.candidates, shape.classes),
        (OutputLayout::Yolov5, 3, 2)
    );
    let (rgb, w, h) = image();
    check(&detector.detect(&rgb, w, h).unwrap());

    // Forcing the wrong layout is refused with the shape named.
    let config = DetectConfig {
        input_size: Some([64, 64]),
        layout: Some(OutputLayout::Yolov8),
        ..DetectConfig::default()
    };
    let err = Detector::open(env, &path, SessionOptions::default(), config)
        .and_then(|mut d| d.detect(&rgb, w, h))
        .unwrap_err()
        .to_string();
    assert!(err.contains("[1, 3, 7]") && err.contains("Yolov8"), "{err}");
}

#[test]
fn a_model_that_is_not_a_detector_is_refused_at_open() {
    let dir = tempfile::tempdir().unwrap();
    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    let mlp = write(
        dir.path(),
        "mlp.onnx",
        &tiny_mlp(2, 2, &[1.0, 0.0, 0.0, 1.0], &[0.0, 0.0]),
    );
    let err = Detector::open(
        env,
        &mlp,
        SessionOptions::default(),
        DetectConfig::default(),
    )
    .unwrap_err();
    assert!(matches!(err, DetectError::Contract { .. }), "{err}");
    assert!(err.to_string().contains("[1, 3, height, width]"), "{err}");

    // Right input, but an output that fits neither layout.
    let graph = constant_detector(
        &fixed(&[1, 3, NET, NET]),
        &[1, 4, 3],
        &fixed(&[1, 4, 3]),
        vec![0.0; 12],
    );
    let path = write(dir.path(), "bad_out.onnx", &graph);
    let err = Detector::open(
        env,
        &path,
        SessionOptions::default(),
        DetectConfig::default(),
    )
    .unwrap_err();
    assert!(matches!(err, DetectError::OutputShape { .. }), "{err}");

    // A class count that disagrees with the model.
    let graph = constant_detector(
        &fixed(&[1, 3, NET, NET]),
        &[1, 6, 3],
        &fixed(&[1, 6, 3]),
        vec![0.0; 18],
    );
    let path = write(dir.path(), "v8.onnx", &graph);
    let config = DetectConfig {
        classes: Some(3),
        ..DetectConfig::default()
    };
    let err = Detector::open(env, &path, SessionOptions::default(), config).unwrap_err();
    assert!(err.to_string().contains("3 classes"), "{err}");
}
