//! Every Zenoh key expression MVSA uses. Nothing else in the workspace formats a key.
//!
//! | key expression                   | kind        | payload                         |
//! |----------------------------------|-------------|---------------------------------|
//! | `<cams>/<camera>/rgbd`           | put         | [`crate::Frame`] (wire format)  |
//! | `<cams>/<camera>/alive`          | liveliness  | none: the token is the signal   |
//! | `<cams>/<camera>/clock`          | queryable   | the host clock, [`crate::clock`] |
//! | `mvsa/trajectory`                | queryable   | JSON trajectory (all experts)   |
//! | `mvsa/trajectory/<expert>`       | queryable   | JSON trajectory of one expert   |
//! | `mvsa/state_action/<expert>`     | put         | JSON [`crate::Step`], live      |
//! | `mvsa/status`                    | queryable   | JSON status                     |
//! | `mvsa/metrics`                   | queryable   | Prometheus text                 |
//!
//! `<cams>` is `cams` unless a deployment picks another [`CamPrefix`] (several lines on one
//! router, say `line1/cams`).

use std::fmt;

use crate::ids::{CameraId, ExpertId, IdError, validate_id};

pub const DEFAULT_CAMS_PREFIX: &str = "cams";
pub const TRAJECTORY: &str = "mvsa/trajectory";
pub const TRAJECTORY_ALL_EXPERTS: &str = "mvsa/trajectory/*";
pub const STATE_ACTION_ALL: &str = "mvsa/state_action/*";
pub const STATUS: &str = "mvsa/status";
pub const METRICS: &str = "mvsa/metrics";

const FRAME_LEAF: &str = "rgbd";
const ALIVE_LEAF: &str = "alive";
const CLOCK_LEAF: &str = "clock";

/// Why a key expression is not one of ours.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    #[error("invalid camera key prefix {prefix:?}: {why}")]
    BadPrefix { prefix: String, why: String },
    #[error("key {key:?} is not under the camera prefix {prefix:?}")]
    NotUnderPrefix { key: String, prefix: String },
    #[error("key {key:?} is not of the form {expected}")]
    Unexpected { key: String, expected: String },
    #[error(transparent)]
    Id(#[from] IdError),
}

/// The validated prefix under which cameras publish (`cams` by default).
#[derive(Clone, PartialEq, Eq, Hash)]
pub struct CamPrefix(String);

impl Default for CamPrefix {
    fn default() -> Self {
        Self(DEFAULT_CAMS_PREFIX.to_owned())
    }
}

impl fmt::Debug for CamPrefix {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(&self.0, f)
    }
}

impl fmt::Display for CamPrefix {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for CamPrefix {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, KeyError> {
        Self::new(s)
    }
}

impl CamPrefix {
    /// A prefix is one or more `/`-separated segments, each a valid id.
    pub fn new(prefix: &str) -> Result<Self, KeyError> {
        let bad = |why: String| KeyError::BadPrefix {
            prefix: prefix.to_owned(),
            why,
        };
        if prefix.is_empty() {
            return Err(bad("it is empty".into()));
        }
        for segment in prefix.split('/') {
            validate_id("prefix segment", segment).map_err(|e| bad(e.to_string()))?;
        }
        Ok(Self(prefix.to_owned()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// `<prefix>/<camera>/rgbd`: where a camera publishes its frames.
    pub fn frame(&self, camera: &CameraId) -> String {
        format!("{}/{camera}/{FRAME_LEAF}", self.0)
    }

    /// `<prefix>/<camera>/alive`: the camera host's liveliness token.
    pub fn liveliness(&self, camera: &CameraId) -> String {
        format!("{}/{camera}/{ALIVE_LEAF}", self.0)
    }

    /// `<prefix>/<camera>/clock`: the camera host's clock, queried.
    pub fn clock(&self, camera: &CameraId) -> String {
        format!("{}/{camera}/{CLOCK_LEAF}", self.0)
    }

    /// `<prefix>/*/clock`: every camera host's clock.
    pub fn all_clocks(&self) -> String {
        format!("{}/*/{CLOCK_LEAF}", self.0)
    }

    /// `<prefix>/**`: everything the fusion server subscribes to.
    pub fn all(&self) -> String {
        format!("{}/**", self.0)
    }

    /// `<prefix>/*/alive`: every camera's liveliness token.
    pub fn all_liveliness(&self) -> String {
        format!("{}/*/{ALIVE_LEAF}", self.0)
    }

    /// The camera of a frame key `<prefix>/<camera>/rgbd`.
    pub fn parse_frame(&self, key: &str) -> Result<CameraId, KeyError> {
        self.parse_leaf(key, FRAME_LEAF)
    }

    /// The camera of a liveliness key `<prefix>/<camera>/alive`.
    pub fn parse_liveliness(&self, key: &str) -> Result<CameraId, KeyError> {
        self.parse_leaf(key, ALIVE_LEAF)
    }

    /// The camera of a clock key `<prefix>/<camera>/clock`.
    pub fn parse_clock(&self, key: &str) -> Result<CameraId, KeyError> {
        self.parse_leaf(key, CLOCK_LEAF)
    }

    fn parse_leaf(&self, key: &str, leaf: &str) -> Result<CameraId, KeyError> {
        let rest = key
            .strip_prefix(self.0.as_str())
            .and_then(|r| r.strip_prefix('/'))
            .ok_or_else(|| KeyError::NotUnderPrefix {
                key: key.to_owned(),
                prefix: self.0.clone(),
            })?;
        let unexpected = || KeyError::Unexpected {
            key: key.to_owned(),
            expected: format!("{}/<camera>/{leaf}", self.0),
        };
        let (camera, tail) = rest.split_once('/').ok_or_else(unexpected)?;
        if tail != leaf {
            return Err(unexpected());
        }
        Ok(CameraId::new(camera)?)
    }
}

/// `mvsa/trajectory/<expert>`.
pub fn trajectory(expert: &ExpertId) -> String {
    format!("{TRAJECTORY}/{expert}")
}

/// `mvsa/state_action/<expert>`: each step, live.
pub fn state_action(expert: &ExpertId) -> String {
    format!("mvsa/state_action/{expert}")
}

/// The expert of `mvsa/trajectory/<expert>`, or `None` for the bare `mvsa/trajectory`.
pub fn parse_trajectory(key: &str) -> Result<Option<ExpertId>, KeyError> {
    if key == TRAJECTORY {
        return Ok(None);
    }
    let expert = key
        .strip_prefix(TRAJECTORY)
        .and_then(|r| r.strip_prefix('/'))
        .ok_or_else(|| KeyError::Unexpected {
            key: key.to_owned(),
            expected: format!("{TRAJECTORY} or {TRAJECTORY}/<expert>"),
        })?;
    Ok(Some(ExpertId::new(expert)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(id: &str) -> CameraId {
        CameraId::new(id).unwrap()
    }

    #[test]
    fn builds_and_parses_camera_keys() {
        let p = CamPrefix::default();
        assert_eq!(p.frame(&cam("front")), "cams/front/rgbd");
        assert_eq!(p.liveliness(&cam("front")), "cams/front/alive");
        assert_eq!(p.all(), "cams/**");
        assert_eq!(p.parse_frame("cams/front/rgbd"), Ok(cam("front")));
        assert_eq!(p.parse_liveliness("cams/side/alive"), Ok(cam("side")));
        assert_eq!(p.clock(&cam("top")), "cams/top/clock");
        assert_eq!(p.all_clocks(), "cams/*/clock");
        assert_eq!(p.parse_clock("cams/top/clock"), Ok(cam("top")));
        assert!(p.parse_clock("cams/top/alive").is_err());
        assert!(p.parse_clock("cams/top/clock/x").is_err());
    }

    #[test]
    fn custom_prefix() {
        let p = CamPrefix::new("line1/cams").unwrap();
        assert_eq!(p.frame(&cam("top")), "line1/cams/top/rgbd");
        assert_eq!(p.parse_frame("line1/cams/top/rgbd"), Ok(cam("top")));
        assert!(p.parse_frame("cams/top/rgbd").is_err());
        for bad in ["", "a//b", "/a", "a/", "a/*", "a/$b"] {
            assert!(CamPrefix::new(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn rejects_foreign_camera_keys() {
        let p = CamPrefix::default();
        for key in [
            "cams/front",
            "cams/front/depth",
            "cams/front/rgbd/extra",
            "camsx/front/rgbd",
            "cams//rgbd",
            "other/front/rgbd",
        ] {
            assert!(p.parse_frame(key).is_err(), "{key}");
        }
    }

    #[test]
    fn trajectory_keys() {
        let e = ExpertId::new("robot_a").unwrap();
        assert_eq!(trajectory(&e), "mvsa/trajectory/robot_a");
        assert_eq!(state_action(&e), "mvsa/state_action/robot_a");
        assert_eq!(parse_trajectory("mvsa/trajectory"), Ok(None));
        assert_eq!(parse_trajectory("mvsa/trajectory/robot_a"), Ok(Some(e)));
        assert!(parse_trajectory("mvsa/trajectoryx").is_err());
        assert!(parse_trajectory("mvsa/trajectory/a/b").is_err());
    }
}
