//! MVSA-Net code shared by training and serving: the ONNX Runtime loader, the decision function,
//! the model manifest and ONNX fixtures.

pub mod decision;
pub mod detect;
pub mod experts;
pub mod health;
pub mod manifest;
pub mod onion_status;
pub mod onnx_writer;
pub mod runtime;
pub mod track;

pub use runtime::{
    LookupEnv, Optimization, RuntimeError, SessionOptions, environment, locate, locate_with,
    open_session,
};
