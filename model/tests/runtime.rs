//! ONNX Runtime through `ort`: locating the library and running a model the project wrote.

// Outside #[test] functions too, a test or benchmark should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use mvsa_model::onnx_writer::tiny_mlp;
use mvsa_model::runtime::{self, LookupEnv, Optimization, RuntimeError, SessionOptions};
use ort::value::Tensor;

const INPUTS: usize = 4;
const OUTPUTS: usize = 3;

fn weights() -> (Vec<f32>, Vec<f32>) {
    let w: Vec<f32> = (0..INPUTS * OUTPUTS)
        .map(|i| (i as f32 - 5.0) * 0.25)
        .collect();
    (w, vec![0.5, -1.0, 0.0])
}

/// The same MLP computed directly.
fn expected(x: &[[f32; INPUTS]]) -> Vec<f32> {
    let (w, b) = weights();
    x.iter()
        .flat_map(|row| {
            (0..OUTPUTS).map(|o| {
                let s: f32 = (0..INPUTS)
                    .map(|i| row[i] * w[i * OUTPUTS + o])
                    .sum::<f32>()
                    + b[o];
                s.max(0.0)
            })
        })
        .collect::<Vec<_>>()
        .into_iter()
        .collect()
}

#[test]
fn runs_a_model_the_project_wrote_at_every_optimization_level() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.onnx");
    let (w, b) = weights();
    std::fs::write(&path, tiny_mlp(INPUTS, OUTPUTS, &w, &b).to_bytes()).unwrap();

    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    let x = [[1.0, 2.0, -3.0, 0.5], [0.0, -1.0, 4.0, 2.0]];
    for optimization in [Optimization::Disabled, Optimization::All] {
        let options = SessionOptions {
            optimization,
            ..SessionOptions::default()
        };
        let mut session = runtime::open_session(env, &path, options).unwrap();
        assert_eq!(session.inputs()[0].name(), "x");
        assert_eq!(session.outputs()[0].name(), "y");
        let input = Tensor::from_array(([2usize, INPUTS], x.concat())).unwrap();
        let outputs = session.run(ort::inputs![input]).unwrap();
        let (shape, y) = outputs["y"].try_extract_tensor::<f32>().unwrap();
        assert_eq!(shape.to_vec(), vec![2, OUTPUTS as i64]);
        let want = expected(&x);
        for (got, want) in y.iter().zip(&want) {
            assert!(
                (got - want).abs() < 1e-6,
                "{got} vs {want} ({optimization:?})"
            );
        }
        // ReLU clipped something and passed something: the check has teeth.
        assert!(want.contains(&0.0) && want.iter().any(|v| *v > 0.0));
    }
}

#[test]
fn a_second_load_naming_another_library_is_refused() {
    runtime::environment(None).expect("run scripts/setup-ort.sh first");
    let dir = tempfile::tempdir().unwrap();
    let other = dir.path().join("libonnxruntime.so.1.31.1");
    std::fs::write(&other, b"not a library").unwrap();
    assert!(matches!(
        runtime::environment(Some(&other)),
        Err(RuntimeError::AlreadyLoaded { .. })
    ));
}

#[test]
fn a_missing_model_file_is_named() {
    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    let err = runtime::open_session(
        env,
        Path::new("/nonexistent/model.onnx"),
        SessionOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("/nonexistent/model.onnx"), "{err}");
}

#[test]
fn a_corrupt_model_file_is_an_error_not_a_panic() {
    let env = runtime::environment(None).expect("run scripts/setup-ort.sh first");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.onnx");
    std::fs::write(&path, b"\x08\x07garbage").unwrap();
    let err = runtime::open_session(env, &path, SessionOptions::default()).unwrap_err();
    assert!(matches!(err, RuntimeError::Model { .. }), "{err}");
}

#[test]
fn an_empty_cache_gives_the_one_clear_error() {
    let empty = tempfile::tempdir().unwrap();
    let env = LookupEnv {
        ort_dylib_path: None,
        cache_dir: Some(empty.path().to_path_buf()),
    };
    let err = runtime::locate_with(None, &env).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, RuntimeError::NotFound { .. }));
    assert!(
        msg.starts_with("onnx runtime library not found; run `bash scripts/setup-ort.sh`"),
        "{msg}"
    );
    assert!(msg.contains(&empty.path().display().to_string()), "{msg}");
}

#[test]
fn a_given_path_that_does_not_exist_is_not_papered_over() {
    let env = LookupEnv {
        ort_dylib_path: Some("/nope/libonnxruntime.so".into()),
        cache_dir: None,
    };
    let err = runtime::locate_with(None, &env).unwrap_err().to_string();
    assert!(
        err.contains("ORT_DYLIB_PATH") && err.contains("/nope/libonnxruntime.so"),
        "{err}"
    );
    let err = runtime::locate_with(Some(Path::new("/x/y.so")), &env)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("command line") && err.contains("/x/y.so"),
        "{err}"
    );
}
