//! This host's own camera of a simulated world. Every agent of one world is given the same
//! domain, seed, parameters and epoch; each renders only its own camera at its own capture
//! instants, and because a frame is a pure function of those and the time, all agents show one
//! consistent world.

use mvsa_domain::dataset::RgbdFrame;
use mvsa_proto::CameraId;
use mvsa_sim::{Degradation, World, WorldParams};

use super::{Captured, Source, SourceError, SourceInfo};
use crate::{AgentError, Args};

/// The simulated world's settings (identical on every agent of one world).
#[derive(Debug, Clone)]
pub struct SimConfig {
    pub domain: String,
    pub seed: u64,
    pub params: WorldParams,
    /// World time zero, ns since the Unix epoch.
    pub epoch_ns: u64,
}

impl SimConfig {
    pub(crate) fn from_args(args: &Args) -> Result<Self, AgentError> {
        let flag = |flag: &'static str, reason: String| AgentError::Flag { flag, reason };
        let mut params = WorldParams {
            width: args.width,
            height: args.height,
            occlusion_rate: args.occlusion_rate,
            episode_s: args.episode_s,
            ..WorldParams::default()
        };
        for spec in &args.degrade {
            // The agent's flag names no camera: it degrades this one.
            let full = format!("{}:{spec}", args.camera);
            let d: Degradation = full
                .parse()
                .map_err(|e: mvsa_sim::SimError| flag("--degrade", e.to_string()))?;
            params.degradations.push(d);
        }
        let config = Self {
            domain: args.domain.clone(),
            seed: args.seed,
            params,
            epoch_ns: args.epoch_ns,
        };
        // Build the world once now so a bad domain, size or camera fails at start.
        let world = config
            .world()
            .map_err(|e| flag("--domain", e.to_string()))?;
        world
            .camera_index(&args.camera)
            .map_err(|e| flag("--camera", e.to_string()))?;
        Ok(config)
    }

    pub fn world(&self) -> Result<World, mvsa_sim::SimError> {
        World::from_name(&self.domain, self.seed, self.params.clone())
    }
}

pub struct SimSource {
    info: SourceInfo,
    world: World,
    camera_index: usize,
    epoch_ns: u64,
}

impl std::fmt::Debug for SimSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimSource")
            .field("camera", &self.info.camera)
            .field("camera_index", &self.camera_index)
            .finish_non_exhaustive()
    }
}

impl SimSource {
    pub fn open(config: &SimConfig, camera: &CameraId) -> Result<Self, SourceError> {
        let world = config
            .world()
            .map_err(|e| SourceError::Setup(e.to_string()))?;
        let camera_index = world
            .camera_index(camera.as_str())
            .map_err(|e| SourceError::Setup(e.to_string()))?;
        let rig = &world.cameras()[camera_index];
        let info = SourceInfo {
            camera: camera.clone(),
            width: config.params.width,
            height: config.params.height,
            has_depth: true,
            depth_units_per_m: world.spec().depth_units_per_m as f32,
            intrinsics: Some(mvsa_proto::Intrinsics {
                fx: rig.camera.fx,
                fy: rig.camera.fy,
                cx: rig.camera.cx,
                cy: rig.camera.cy,
            }),
            recorded_fps: None,
            recording: false,
        };
        Ok(Self {
            info,
            world,
            camera_index,
            epoch_ns: config.epoch_ns,
        })
    }

    /// World time of a host capture instant.
    fn world_ns(&self, capture_ns: u64) -> i64 {
        capture_ns
            .saturating_sub(self.epoch_ns)
            .min(i64::MAX as u64) as i64
    }
}

impl Source for SimSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn capture(&mut self, capture_ns: u64, frame: &mut RgbdFrame) -> Result<Captured, SourceError> {
        let nominal = self.world_ns(capture_ns);
        let cap = self.world.capture(self.camera_index, nominal);
        if cap.dead {
            return Ok(Captured::Skipped {
                cause: "dead",
                detail: "simulated camera failure".into(),
            });
        }
        if cap.dropped {
            return Ok(Captured::Skipped {
                cause: "dropped",
                detail: "simulated frame drop".into(),
            });
        }
        self.world
            .render(self.camera_index, cap.capture_ns, frame)
            .map_err(|e| SourceError::Setup(e.to_string()))?;
        // Jitter moves the stamp (and the instant rendered) as a real camera's would.
        let stamped = (capture_ns as i128 + i128::from(cap.capture_ns - nominal)).max(0) as u64;
        Ok(Captured::Frame {
            capture_ns: stamped,
        })
    }
}
