//! MVSA fusion server: subscribes to every camera's frames, synchronizes them, runs MVSA-Net
//! (ONNX Runtime through `ort`) and serves the state-action trajectory over Zenoh.
//!
//! - [`intake`]: bounded per-camera queues, wire and image decode, validation.
//! - [`sync`]: approximate-time synchronization with a maximum wait.
//! - [`experts`]: detector, trackers and per-expert masking for domains with several experts.
//! - [`engine`]: the state graph, the cached action encoder, the temporal head, the decision.
//! - [`store`]: the durable step store; [`scrub`]: its background verification; [`audit`]:
//!   its offline check (`mvsa verify-store`).
//! - [`query`]: `mvsa/trajectory` parameters and formats.
//! - [`metrics`]: counters and the Prometheus text.
//! - [`server`]: the running server; [`args`]: its command line; [`client`]: paging through
//!   `mvsa/trajectory` from Rust.

pub mod args;
pub mod audit;
pub mod client;
pub mod engine;
pub mod experts;
pub mod intake;
pub mod metrics;
pub mod query;
pub mod scrub;
pub mod server;
pub mod store;
pub mod sync;

pub use server::{Config, Server, Summary, run};
