//! Domain specifications and the on-disk dataset format shared by the simulator, recorders and the trainer.

pub mod dataset;
pub mod pixels;
pub mod report;
pub mod spec;

pub use dataset::{
    BoxLabel, CameraMeta, CameraStep, Dataset, DatasetError, DatasetMeta, DatasetWriter, Episode,
    EpisodeWriter, ExpertClasses, ExpertLabel, FrameEntry, Intrinsics, Pose, RgbFormat, RgbdFrame,
    Step, StepRecord, Steps, unlabelled_experts,
};
pub use report::error_chain;
pub use spec::{
    ActionSpec, BUILTIN_DOMAINS, DomainSpec, ExpertsSpec, InputSpec, MAX_ID_BYTES, SpecError,
    StateVar, ViewSpec, check_id,
};
