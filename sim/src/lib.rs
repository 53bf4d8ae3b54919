//! Simulated multi-camera RGB-D worlds of the paper's onion-sorting and patrolling domains, with ground truth and a dataset generator.

pub mod font;
pub mod generate;
pub mod math;
pub mod occluder;
pub mod onion;
pub mod patrol;
pub mod preview;
pub mod render;
pub mod rng;
pub mod world;

pub use mvsa_domain::{DomainSpec, RgbdFrame};
pub use world::{
    BoxClass, CameraLabels, CameraRig, Capture, Degradation, DegradationKind, DegradeFrom,
    ExpertTruth, Labels, ObjectBox, OnionTruth, SimError, World, WorldParams,
};
