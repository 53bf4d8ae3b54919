//! Trains, evaluates and exports MVSA-Net (burn on the CPU) to the ONNX graphs and manifest the
//! fusion server loads.

pub mod arch;
pub mod checkpoint;
pub mod cli;
pub mod cv;
pub mod data;
pub mod detector;
pub mod export;
pub mod nets;
pub mod run;
pub mod seeding;
pub mod train;
pub mod variants;

/// `path` with `suffix` appended to its whole file name (`fold_0.3` + `.bpk` is `fold_0.3.bpk`,
/// where `with_extension` would give `fold_0.bpk`).
pub(crate) fn with_suffix(path: &std::path::Path, suffix: &str) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(suffix);
    name.into()
}
