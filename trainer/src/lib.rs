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
