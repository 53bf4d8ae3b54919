//! MVSA fusion server: synchronizes the camera streams, runs MVSA-Net and serves state-action
//! trajectories over Zenoh. So far: the stream synchronizer (issue 6 builds the rest on it).

pub mod sync;
