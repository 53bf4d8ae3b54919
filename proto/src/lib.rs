//! MVSA wire types: camera frames, state-action steps and every Zenoh key expression.
//!
//! This crate has no async runtime, Zenoh or ONNX Runtime dependency (CI checks it): every
//! process links it, and a robot's planner can use it to read what the fusion server serves.

pub mod clock;
mod frame;
mod ids;
pub mod image_header;
pub mod keys;
mod trajectory;

pub use frame::{
    DecodeLimits, Depth, DepthEncoding, Frame, Intrinsics, MAX_DIMENSION, RgbEncoding,
    WIRE_VERSION, WireError, decode_frame, encode_frame,
};
pub use ids::{CameraId, ExpertId, IdError, MAX_ID_LEN, validate_id};
pub use trajectory::{
    Prediction, STEP_RECORD_VERSION, Step, TRAJECTORY_PAGE_BINCODE_ENCODING, TrajectoryPage,
    ViewContribution,
};
