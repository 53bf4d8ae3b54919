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

/// The world seed the shipped models' datasets were rendered from (`scripts/reproduce-models.sh`).
pub const SHIPPED_SEED: u64 = 0;

/// The episode of those datasets that `mvsa-trainer train` held out of the shipped models
/// (`--holdout-every 5`: the fifth, `ep000004`) and scored them on: the manifests' `test/*`
/// figures. Episodes before it are their training data.
pub const SHIPPED_HELD_OUT_EPISODE: u64 = 4;

/// The episode length in seconds of the datasets the shipped models were trained on
/// (`scripts/reproduce-models.sh`, which must agree): the demo and the end-to-end tests play
/// episodes of the same kind: 60 s, so that a patrol episode sees every heading (at 20 s the
/// held-out one had no east at all) and an onion episode several onions. Domains without
/// shipped models get 20 s.
pub fn shipped_episode_s(domain: &str) -> f64 {
    match domain {
        "patrol" | "onion_sorting" => 60.0,
        _ => 20.0,
    }
}
