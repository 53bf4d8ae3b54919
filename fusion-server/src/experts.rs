//! The paper's masking paradigm for domains with several experts, shared with the trainer:
//! see [`mvsa_model::experts`]. The decode thread owns the [`ExpertSplitter`] (frames of a view
//! arrive in time order).

pub use mvsa_model::experts::{
    CARD_FILE, DEFAULT_EXPERT_CLASS, DETECTOR_FILE, DetectorCard, ExpertSplitter, ExpertsConfig,
    ExpertsError,
};
