//! State-action steps: what the fusion server serves to planners and IRL learners.
//!
//! These travel as JSON (`mvsa/trajectory`, `mvsa/state_action/<expert>`), so they are plain
//! serde structs with named fields; bincode is offered too for bulk transfers.

use serde::{Deserialize, Serialize};

use crate::ids::ExpertId;

/// The fused prediction for one state variable or for the action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// Variable name from the domain spec (`onion_loc`, `action`, ...).
    pub name: String,
    /// Class name from the domain spec; `unknown` where the expert was not found.
    pub label: String,
    /// Class index in the domain spec's order, `None` for `unknown` where the spec has no such class.
    pub index: Option<u32>,
    /// Fused probability of `label`, in [0, 1].
    pub prob: f32,
}

/// What one view contributed to a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewContribution {
    /// View name from the domain spec.
    pub view: String,
    /// Whether a usable frame of this view was in the synchronized set (a frame the view-health
    /// check judged unfit, blown out or flat, counts as absent).
    pub present: bool,
    /// Gating weight of this view for the state variables (0 when absent).
    pub state_weight: f32,
    /// Gating weight of this view for the action (0 when absent).
    pub action_weight: f32,
    /// Capture time of the view's frame in the set, ns since the Unix epoch.
    pub capture_ns: Option<u64>,
}

/// The version of [`Step`]'s bincode encoding (bincode 2, standard configuration: field
/// order, integer encoding, every type inside it). The fusion server's step store records it
/// with the steps it keeps and refuses to open a store of another version, rather than read
/// every step in it as damaged and cut the newest segment. Bump it with any change to `Step`,
/// [`Prediction`] or [`ViewContribution`] (a golden test, `proto/tests/step_record.rs`, fails
/// until then), and give the store a way to read the old one.
pub const STEP_RECORD_VERSION: u32 = 1;

/// The Zenoh encoding of a `mvsa/trajectory` reply in `format=bincode`: a [`TrajectoryPage`]
/// in bincode 2's standard configuration, its steps as [`STEP_RECORD_VERSION`] encodes them
/// (the schema's last number; a test keeps the two equal). A client can check it before it
/// decodes.
pub const TRAJECTORY_PAGE_BINCODE_ENCODING: &str =
    "application/octet-stream;mvsa.trajectory_page.v1";

/// One state-action step of one expert.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub expert: ExpertId,
    /// Per-expert step number, increasing by one per step the server emits.
    pub seq: u64,
    /// Time of the step: the newest capture time in its synchronized set, ns since the Unix epoch.
    pub time_ns: u64,
    /// Spread of capture times in the set, ns.
    pub span_ns: u64,
    /// One per state variable, in domain spec order.
    pub states: Vec<Prediction>,
    pub action: Prediction,
    /// One per view, in domain spec order.
    pub views: Vec<ViewContribution>,
    /// The model directory's id (its manifest digest).
    pub model_id: String,
}

/// One reply of `mvsa/trajectory`: a page of steps in time order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryPage {
    pub domain: String,
    /// `None` when the page mixes every expert (the bare `mvsa/trajectory` key).
    pub expert: Option<ExpertId>,
    pub steps: Vec<Step>,
    /// True when `limit` cut the page: ask again with `from_seq` = the last step's seq + 1.
    pub truncated: bool,
}
