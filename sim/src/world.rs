//! The simulated world: every frame and label is a pure function of (domain, seed, params,
//! camera, time), so separate processes rendering separate cameras see one consistent world.

use std::sync::{Arc, Mutex};

use mvsa_domain::{DomainSpec, RgbdFrame, SpecError};

use crate::math::{Vec3, v3};
use crate::occluder::{self, OccluderKind, OccluderPath};
use crate::onion::{self, OnionEpisode};
use crate::patrol::{self, RobotScript};
use crate::render::{self, Camera, ObjectKind, RenderOpts, Scene};
use crate::rng::{self, stream};

/// Why a world could not be built or asked something.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error("the simulator has no world for domain {0:?}; it simulates onion_sorting and patrol")]
    UnknownDomain(String),
    #[error("domain spec {domain:?} does not match the simulated world: {reason}")]
    Incompatible { domain: String, reason: String },
    #[error("camera index {index} out of range (the world has {cameras} cameras)")]
    CameraIndex { index: usize, cameras: usize },
    #[error("unknown camera {name:?}; cameras: {known}")]
    UnknownCamera { name: String, known: String },
    #[error("invalid world parameter {name}: {reason}")]
    Param { name: &'static str, reason: String },
    #[error(
        "invalid degradation {spec:?}: {reason} (expected CAMERA:KIND[=VALUE]@TIME, e.g. front:noise=25@5s, side:dead@+10s)"
    )]
    Degradation { spec: String, reason: String },
}

/// When a degradation starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DegradeFrom {
    /// World time in nanoseconds since the epoch (`@5s`).
    World(i64),
    /// Offset into every episode (`@+5s`).
    EpisodeOffset(i64),
}

/// What goes wrong with a camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DegradationKind {
    /// Extra gaussian RGB noise, standard deviation in 8-bit levels (default 25).
    Noise { sigma: f32 },
    /// Exposure gain (default 3): bad lighting washes the image out.
    Overexposure { gain: f32 },
    /// No frames at all.
    Dead,
    /// Each frame is lost with this probability (default 0.3).
    Drops { probability: f64 },
    /// Capture time shifted uniformly within +-max_ns (default 30 ms).
    Jitter { max_ns: i64 },
    /// Every frame shows, bit for bit, the picture of the instant the freeze began (a camera
    /// or driver handing out its last buffer again); frames still come, newly stamped.
    Freeze,
}

/// A degradation of one camera from a given time on.
#[derive(Debug, Clone, PartialEq)]
pub struct Degradation {
    pub camera: String,
    pub kind: DegradationKind,
    pub from: DegradeFrom,
}

/// The largest capture-time jitter `--degrade CAMERA:jitter=MS` takes: a stamp a second off is
/// a clock fault, not jitter.
const MAX_JITTER_NS: i64 = 1_000_000_000;

fn parse_duration_ns(s: &str) -> Option<i64> {
    let s = s.trim();
    let (num, scale) = if let Some(n) = s.strip_suffix("ms") {
        (n, 1e6)
    } else if let Some(n) = s.strip_suffix("ns") {
        (n, 1.0)
    } else if let Some(n) = s.strip_suffix('s') {
        (n, 1e9)
    } else {
        (s, 1e9)
    };
    let v: f64 = num.parse().ok()?;
    (v.is_finite() && v >= 0.0).then(|| (v * scale).round() as i64)
}

impl std::str::FromStr for Degradation {
    type Err = SimError;

    /// `CAMERA:KIND[=VALUE][@TIME]`; KIND is noise, overexpose, dead, drop, jitter or freeze; TIME is
    /// world time (`5s`, `500ms`) or, with a leading `+`, an offset into every episode.
    fn from_str(spec: &str) -> Result<Self, SimError> {
        let bad = |reason: &str| SimError::Degradation {
            spec: spec.to_owned(),
            reason: reason.to_owned(),
        };
        let (camera, rest) = spec.split_once(':').ok_or_else(|| bad("missing ':'"))?;
        let (what, at) = match rest.split_once('@') {
            Some((w, a)) => (w, a),
            None => (rest, "0s"),
        };
        let from = if let Some(off) = at.strip_prefix('+') {
            DegradeFrom::EpisodeOffset(parse_duration_ns(off).ok_or_else(|| bad("bad time"))?)
        } else {
            DegradeFrom::World(parse_duration_ns(at).ok_or_else(|| bad("bad time"))?)
        };
        let (kind, value) = match what.split_once('=') {
            Some((k, v)) => (k, Some(v)),
            None => (what, None),
        };
        let num = |default: f64| -> Result<f64, SimError> {
            match value {
                None => Ok(default),
                Some(v) => v
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite() && *x >= 0.0)
                    .ok_or_else(|| bad("bad value")),
            }
        };
        // Past 255 either saturates every pixel: a larger figure is a slip (and past f32's
        // range it would make every pixel NaN).
        let level = |default: f64, what: &str| -> Result<f32, SimError> {
            let v = num(default)?;
            if v > 255.0 {
                return Err(bad(&format!("{what} must be in 0..255")));
            }
            Ok(v as f32)
        };
        let kind = match kind {
            "noise" => DegradationKind::Noise {
                sigma: level(25.0, "noise sigma (8-bit levels)")?,
            },
            "overexpose" | "overexposure" => DegradationKind::Overexposure {
                gain: level(3.0, "exposure gain")?,
            },
            "dead" => DegradationKind::Dead,
            "freeze" | "frozen" => DegradationKind::Freeze,
            "drop" | "drops" => {
                let p = num(0.3)?;
                if p > 1.0 {
                    return Err(bad("drop probability must be in 0..1"));
                }
                DegradationKind::Drops { probability: p }
            }
            "jitter" => DegradationKind::Jitter {
                max_ns: match value {
                    None => 30_000_000,
                    Some(v) => {
                        let with_unit = if v.ends_with('s') {
                            v.to_owned()
                        } else {
                            format!("{v}ms")
                        };
                        parse_duration_ns(&with_unit)
                            .filter(|&ns| ns <= MAX_JITTER_NS)
                            .ok_or_else(|| bad("bad jitter (at most 1000 ms)"))?
                    }
                },
            },
            _ => {
                return Err(bad(
                    "unknown kind; use noise, overexpose, dead, drop, jitter or freeze",
                ));
            }
        };
        if camera.is_empty() {
            return Err(bad("empty camera"));
        }
        Ok(Degradation {
            camera: camera.to_owned(),
            kind,
            from,
        })
    }
}

/// World parameters; everything not here derives from the seed.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldParams {
    /// Camera resolution.
    pub width: u32,
    pub height: u32,
    /// Target fraction of time each camera's view of the task is blocked by an occluder;
    /// `None` = domain default (onion 0.22, patrol 0.1).
    pub occlusion_rate: Option<f64>,
    /// Episode length; `None` = domain default (onion 40 s, patrol 60 s).
    pub episode_s: Option<f64>,
    /// Sensor RGB noise (8-bit levels).
    pub rgb_noise_sigma: f32,
    /// Range-dependent depth noise.
    pub depth_noise: bool,
    /// Random depth holes per pixel.
    pub hole_rate: f32,
    /// Holes on the far side of depth discontinuities.
    pub edge_hole_rate: f32,
    pub degradations: Vec<Degradation>,
    /// Changes to the default camera rigs (pose, field of view, exposure), by camera id.
    pub cameras: Vec<CameraOverride>,
}

/// Overrides of one camera's default pose and optics; `None` keeps the default.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraOverride {
    pub camera: String,
    pub position_m: Option<[f32; 3]>,
    pub look_at_m: Option<[f32; 3]>,
    pub hfov_deg: Option<f32>,
    pub exposure: Option<f32>,
}

impl Default for WorldParams {
    fn default() -> Self {
        WorldParams {
            width: 160,
            height: 96,
            occlusion_rate: None,
            episode_s: None,
            rgb_noise_sigma: 2.0,
            depth_noise: true,
            hole_rate: 0.004,
            edge_hole_rate: 0.35,
            degradations: Vec::new(),
            cameras: Vec::new(),
        }
    }
}

impl WorldParams {
    /// Exact geometry and colours: no sensor noise, no holes (for tests that compare depth).
    pub fn clean(width: u32, height: u32) -> Self {
        WorldParams {
            width,
            height,
            rgb_noise_sigma: 0.0,
            depth_noise: false,
            hole_rate: 0.0,
            edge_hole_rate: 0.0,
            ..WorldParams::default()
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Onion,
    Patrol,
}

/// One camera of the world with the path its occluders take.
#[derive(Debug, Clone)]
pub struct CameraRig {
    pub name: String,
    pub camera: Camera,
    pub occluders: OccluderPath,
}

/// Whether and when a camera delivers the frame it would capture at a nominal time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capture {
    pub dead: bool,
    pub dropped: bool,
    /// Actual capture time (nominal + jitter); render at this time.
    pub capture_ns: i64,
}

impl Capture {
    /// Whether a frame exists.
    pub fn delivered(&self) -> bool {
        !self.dead && !self.dropped
    }
}

/// Ground truth of one expert.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertTruth {
    /// Class indices in spec state-variable order.
    pub state: Vec<usize>,
    pub action: usize,
    /// End-effector (onion) or robot position, world metres.
    pub position: Vec3,
}

/// Onion-specific ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct OnionTruth {
    /// Onion handled in the current cycle.
    pub target: usize,
    pub target_blemished: bool,
    pub target_position: Vec3,
    /// Index of the current claim-inspect-place cycle in the episode.
    pub cycle: usize,
}

/// World-level ground truth at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Labels {
    pub t_ns: i64,
    pub episode: u64,
    /// Time since the episode's start.
    pub episode_t_ns: i64,
    /// One per expert of the spec.
    pub experts: Vec<ExpertTruth>,
    pub onion: Option<OnionTruth>,
}

/// Detector class of an image box.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoxClass {
    Hand,
    OnionBlemished,
    OnionUnblemished,
    Robot,
}

impl BoxClass {
    pub fn name(self) -> &'static str {
        match self {
            BoxClass::Hand => "hand",
            BoxClass::OnionBlemished => "onion_blemished",
            BoxClass::OnionUnblemished => "onion_unblemished",
            BoxClass::Robot => "robot",
        }
    }
}

/// An object's box in one camera image: visible pixels' bounds `[x0, y0, x1, y1)`.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectBox {
    pub class: BoxClass,
    /// `onion3`, `robot_a`, or `None` for the hand.
    pub id: Option<String>,
    pub bbox: [u32; 4],
    pub visible_px: u32,
    /// Pixels the object would cover with nothing in front of it.
    pub covered_px: u32,
}

/// Per-camera labels at one instant (needs a render: visibility is measured on pixels).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraLabels {
    pub camera: usize,
    /// Objects with at least one visible pixel.
    pub boxes: Vec<ObjectBox>,
    /// Whether the end-effector (onion) or each robot (patrol) projects inside the image.
    pub in_view: Vec<bool>,
    /// Whether it is actually seen: at least 4 pixels and 30 % of its unoccluded extent.
    pub visible: Vec<bool>,
    /// Onion: whether the target onion's blemish shows (>= 2 pixels); `None` if unblemished.
    pub blemish_visible: Option<bool>,
    /// Whether this camera's occluder is in the scene.
    pub occluder_active: bool,
    /// Onion: an occluder (of any camera) is the surface seen at the end-effector's centre.
    pub eef_behind_occluder: bool,
}

const MIN_VISIBLE_PX: u32 = 4;
const MIN_VISIBLE_FRACTION: f32 = 0.3;

/// A simulated world of one domain.
#[derive(Debug, Clone)]
pub struct World {
    spec: DomainSpec,
    kind: Kind,
    seed: u64,
    params: WorldParams,
    rigs: Vec<CameraRig>,
    occlusion_rate: f64,
    episode_ns: i64,
    /// Degradations resolved to camera indices.
    degr: Vec<(usize, DegradationKind, DegradeFrom)>,
    onion_cache: ScriptCache<OnionEpisode>,
    robot_cache: ScriptCache<Vec<RobotScript>>,
}

/// One cached script: episode index and script.
type CacheEntry<T> = (u64, Arc<T>);

/// The last few episode scripts, so rendering frame after frame does not regenerate (and
/// allocate) the script each time. Scripts are pure functions of (seed, episode): the cache
/// changes nothing but speed.
#[derive(Debug, Clone)]
struct ScriptCache<T> {
    entries: Arc<Mutex<Vec<CacheEntry<T>>>>,
}

impl<T> ScriptCache<T> {
    const CAPACITY: usize = 4;

    fn new() -> Self {
        ScriptCache {
            entries: Arc::new(Mutex::new(Vec::with_capacity(Self::CAPACITY))),
        }
    }

    fn get(&self, k: u64, make: impl FnOnce() -> T) -> Arc<T> {
        let mut entries = match self.entries.lock() {
            Ok(g) => g,
            Err(poisoned) => poisoned.into_inner(),
        };
        if let Some(pos) = entries.iter().position(|(key, _)| *key == k) {
            let e = entries.remove(pos);
            let v = Arc::clone(&e.1);
            entries.push(e);
            return v;
        }
        let v = Arc::new(make());
        if entries.len() >= Self::CAPACITY {
            entries.remove(0);
        }
        entries.push((k, Arc::clone(&v)));
        v
    }
}

fn check_compatible(spec: &DomainSpec, reference: &DomainSpec) -> Result<(), SimError> {
    let bad = |reason: String| SimError::Incompatible {
        domain: spec.name.clone(),
        reason,
    };
    if spec.views.len() != reference.views.len() {
        return Err(bad(format!(
            "{} views, the world has {}",
            spec.views.len(),
            reference.views.len()
        )));
    }
    if spec.state != reference.state {
        return Err(bad(
            "state variables or classes differ from the built-in spec".into(),
        ));
    }
    if spec.action != reference.action {
        return Err(bad("action classes differ from the built-in spec".into()));
    }
    if spec.experts.names.len() != reference.experts.names.len() {
        return Err(bad(
            "number of experts differs from the built-in spec".into()
        ));
    }
    Ok(())
}

impl World {
    /// A world for a built-in domain name or a spec file path.
    pub fn from_name(domain: &str, seed: u64, params: WorldParams) -> Result<Self, SimError> {
        World::new(DomainSpec::builtin_or_path(domain)?, seed, params)
    }

    /// A world for `spec`, which must be one of the simulated domains (by name) with the same
    /// views count, state variables, classes and actions; camera ids come from the spec.
    pub fn new(spec: DomainSpec, seed: u64, params: WorldParams) -> Result<Self, SimError> {
        spec.validate()?;
        let kind = match spec.name.as_str() {
            "onion_sorting" => Kind::Onion,
            "patrol" => Kind::Patrol,
            other => return Err(SimError::UnknownDomain(other.to_owned())),
        };
        check_compatible(&spec, &DomainSpec::builtin(&spec.name)?)?;
        if params.width == 0 || params.height == 0 || params.width > 4096 || params.height > 4096 {
            return Err(SimError::Param {
                name: "resolution",
                reason: format!("{}x{} is not within 1..=4096", params.width, params.height),
            });
        }
        let occlusion_rate = params.occlusion_rate.unwrap_or(match kind {
            Kind::Onion => 0.22,
            Kind::Patrol => 0.1,
        });
        if !(0.0..=0.6).contains(&occlusion_rate) {
            return Err(SimError::Param {
                name: "occlusion_rate",
                reason: format!("{occlusion_rate} is not within 0..=0.6"),
            });
        }
        let episode_s = params.episode_s.unwrap_or(match kind {
            Kind::Onion => 40.0,
            Kind::Patrol => 60.0,
        });
        // An onion episode sorts at most MAX_ONIONS onions at about 9.5 s each; longer
        // episodes would only slow the expert down.
        let max_episode_s = match kind {
            Kind::Onion => 90.0,
            Kind::Patrol => 3600.0,
        };
        if !(5.0..=max_episode_s).contains(&episode_s) {
            return Err(SimError::Param {
                name: "episode_s",
                reason: format!(
                    "{episode_s} is not within 5..={max_episode_s} seconds for this domain"
                ),
            });
        }
        let (w, h) = (params.width, params.height);
        let names: Vec<String> = spec.views.iter().map(|v| v.camera.clone()).collect();
        let rig = |i: usize,
                   pos: Vec3,
                   at: Vec3,
                   hfov: f32,
                   exposure: f32,
                   target: Vec3,
                   dist: f32,
                   kinds: Vec<OccluderKind>| {
            let o = params.cameras.iter().find(|o| o.camera == names[i]);
            let v = |a: [f32; 3]| v3(a[0], a[1], a[2]);
            let pos = o.and_then(|o| o.position_m).map_or(pos, v);
            let at = o.and_then(|o| o.look_at_m).map_or(at, v);
            let hfov = o.and_then(|o| o.hfov_deg).unwrap_or(hfov);
            let mut camera = Camera::look_at(pos, at, hfov, w, h);
            camera.exposure = o.and_then(|o| o.exposure).unwrap_or(exposure);
            camera.max_range_m = 12.0;
            CameraRig {
                name: names[i].clone(),
                camera,
                occluders: OccluderPath::across(pos, target, dist, kinds),
            }
        };
        use OccluderKind::{Cart, Overhead, Walker};
        let rigs = match kind {
            Kind::Onion => {
                let t = onion::TASK_CENTER;
                vec![
                    rig(
                        0,
                        v3(0.1, 2.3, 1.55),
                        v3(0.1, 0.2, 0.95),
                        52.0,
                        1.0,
                        t,
                        0.8,
                        vec![Walker, Walker, Cart],
                    ),
                    rig(
                        1,
                        v3(-2.1, -0.1, 1.7),
                        v3(0.25, 0.15, 0.9),
                        55.0,
                        0.9,
                        t,
                        0.8,
                        vec![Walker, Cart],
                    ),
                    rig(
                        2,
                        v3(-0.6, -0.45, 2.2),
                        v3(0.05, 0.45, 0.95),
                        55.0,
                        1.1,
                        t,
                        0.5,
                        vec![Overhead],
                    ),
                ]
            }
            Kind::Patrol => vec![
                rig(
                    0,
                    v3(4.5, 2.35, 0.45),
                    v3(5.3, 0.5, 0.25),
                    60.0,
                    0.85,
                    v3(5.0, 1.0, 0.3),
                    1.2,
                    vec![Walker],
                ),
                rig(
                    1,
                    v3(11.8, 0.2, 0.6),
                    v3(9.34, 1.92, 0.3),
                    70.0,
                    1.0,
                    v3(9.5, 1.5, 0.3),
                    1.3,
                    vec![Walker],
                ),
            ],
        };
        for o in &params.cameras {
            if !names.contains(&o.camera) {
                return Err(SimError::UnknownCamera {
                    name: o.camera.clone(),
                    known: names.join(", "),
                });
            }
            let bad_hfov = o.hfov_deg.is_some_and(|f| !(1.0..=170.0).contains(&f));
            let bad_exp = o.exposure.is_some_and(|e| !(e.is_finite() && e > 0.0));
            let same = o.position_m.is_some() && o.position_m == o.look_at_m;
            if bad_hfov || bad_exp || same {
                return Err(SimError::Param {
                    name: "cameras",
                    reason: format!(
                        "camera {:?}: hfov must be 1..=170 degrees, exposure > 0, look_at away from position",
                        o.camera
                    ),
                });
            }
        }
        let mut degr = Vec::new();
        for d in &params.degradations {
            let index = names.iter().position(|n| *n == d.camera).ok_or_else(|| {
                SimError::UnknownCamera {
                    name: d.camera.clone(),
                    known: names.join(", "),
                }
            })?;
            degr.push((index, d.kind, d.from));
        }
        Ok(World {
            spec,
            kind,
            seed,
            params,
            rigs,
            occlusion_rate,
            episode_ns: (episode_s * 1e9).round() as i64,
            degr,
            onion_cache: ScriptCache::new(),
            robot_cache: ScriptCache::new(),
        })
    }

    pub fn spec(&self) -> &DomainSpec {
        &self.spec
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn params(&self) -> &WorldParams {
        &self.params
    }

    /// Occlusion rate in effect (after the domain default).
    pub fn occlusion_rate(&self) -> f64 {
        self.occlusion_rate
    }

    /// Cameras in spec view order.
    pub fn cameras(&self) -> &[CameraRig] {
        &self.rigs
    }

    /// Camera ids in spec view order.
    pub fn camera_names(&self) -> Vec<&str> {
        self.rigs.iter().map(|r| r.name.as_str()).collect()
    }

    pub fn camera_index(&self, name: &str) -> Result<usize, SimError> {
        self.rigs
            .iter()
            .position(|r| r.name == name)
            .ok_or_else(|| SimError::UnknownCamera {
                name: name.to_owned(),
                known: self.camera_names().join(", "),
            })
    }

    /// A frame buffer of the right size for camera output.
    pub fn new_frame(&self) -> RgbdFrame {
        RgbdFrame::new(
            self.params.width,
            self.params.height,
            self.spec.depth_units_per_m,
        )
    }

    /// Episode length; episodes follow each other back to back from t = 0.
    pub fn episode_duration_ns(&self) -> i64 {
        self.episode_ns
    }

    /// Episode index and time into it.
    pub fn episode_of(&self, t_ns: i64) -> (u64, i64) {
        let k = t_ns.div_euclid(self.episode_ns);
        (k as u64, t_ns.rem_euclid(self.episode_ns))
    }

    /// Start time of episode `k`; `k` must start within the clock's range (see
    /// [`Self::checked_episode_start_ns`] for an index from outside).
    pub fn episode_start_ns(&self, k: u64) -> i64 {
        k as i64 * self.episode_ns
    }

    /// Start time of episode `k`, or `None` when it lies past the clock's range.
    pub fn checked_episode_start_ns(&self, k: u64) -> Option<i64> {
        i64::try_from(k).ok()?.checked_mul(self.episode_ns)
    }

    fn rig(&self, camera: usize) -> Result<&CameraRig, SimError> {
        self.rigs.get(camera).ok_or(SimError::CameraIndex {
            index: camera,
            cameras: self.rigs.len(),
        })
    }

    fn degradation_active(&self, from: DegradeFrom, t_ns: i64) -> bool {
        match from {
            DegradeFrom::World(t0) => t_ns >= t0,
            DegradeFrom::EpisodeOffset(off) => self.episode_of(t_ns).1 >= off,
        }
    }

    /// The instant camera `camera`'s picture shows at `t_ns`: `t_ns`, or the start of a freeze
    /// under way (the earliest, if several).
    pub fn shown_at(&self, camera: usize, t_ns: i64) -> i64 {
        self.degr
            .iter()
            .filter(|(c, k, f)| {
                *c == camera
                    && matches!(k, DegradationKind::Freeze)
                    && self.degradation_active(*f, t_ns)
            })
            .map(|(_, _, f)| match *f {
                DegradeFrom::World(t0) => t0,
                DegradeFrom::EpisodeOffset(off) => t_ns - self.episode_of(t_ns).1 + off,
            })
            .min()
            .unwrap_or(t_ns)
    }

    /// Whether camera `camera` is dead at `t_ns`.
    pub fn is_dead(&self, camera: usize, t_ns: i64) -> bool {
        self.degr.iter().any(|(c, k, f)| {
            *c == camera && matches!(k, DegradationKind::Dead) && self.degradation_active(*f, t_ns)
        })
    }

    /// What camera `camera` delivers for the frame it would take at `nominal_ns`.
    pub fn capture(&self, camera: usize, nominal_ns: i64) -> Capture {
        let mut cap = Capture {
            dead: self.is_dead(camera, nominal_ns),
            dropped: false,
            capture_ns: nominal_ns,
        };
        for (c, k, f) in &self.degr {
            if *c != camera || !self.degradation_active(*f, nominal_ns) {
                continue;
            }
            match *k {
                DegradationKind::Drops { probability } => {
                    let h = rng::hash(&[self.seed, stream::DROP, camera as u64, nominal_ns as u64]);
                    cap.dropped |= f64::from(rng::unit_f32(h)) < probability;
                }
                DegradationKind::Jitter { max_ns } => {
                    let h =
                        rng::hash(&[self.seed, stream::JITTER, camera as u64, nominal_ns as u64]);
                    let u = f64::from(rng::unit_f32(h)) * 2.0 - 1.0;
                    cap.capture_ns = nominal_ns.saturating_add((u * max_ns as f64).round() as i64);
                }
                _ => {}
            }
        }
        cap
    }

    fn render_opts(&self, camera: usize, t_ns: i64) -> RenderOpts {
        let mut opts = RenderOpts {
            rgb_noise_sigma: self.params.rgb_noise_sigma,
            gain: 1.0,
            depth_noise: self.params.depth_noise,
            hole_rate: self.params.hole_rate,
            edge_hole_rate: self.params.edge_hole_rate,
            depth_units_per_m: self.spec.depth_units_per_m,
            noise_key: rng::hash(&[self.seed, stream::CAMERA, camera as u64, t_ns as u64]),
        };
        for (c, k, f) in &self.degr {
            if *c != camera || !self.degradation_active(*f, t_ns) {
                continue;
            }
            match *k {
                DegradationKind::Noise { sigma } => {
                    opts.rgb_noise_sigma = (opts.rgb_noise_sigma.powi(2) + sigma * sigma).sqrt();
                }
                DegradationKind::Overexposure { gain } => opts.gain *= gain,
                _ => {}
            }
        }
        opts
    }

    fn onion_episode(&self, k: u64) -> Arc<OnionEpisode> {
        self.onion_cache.get(k, || {
            OnionEpisode::generate(self.seed, k, self.episode_ns as f64 * 1e-9)
        })
    }

    fn robot_scripts(&self, k: u64) -> Arc<Vec<RobotScript>> {
        self.robot_cache.get(k, || {
            (0..2)
                .map(|r| RobotScript::generate(self.seed, k, r, self.episode_ns as f64 * 1e-9))
                .collect()
        })
    }

    /// Ground truth at world time `t_ns` (no rendering).
    pub fn labels_at(&self, t_ns: i64) -> Labels {
        let (k, off) = self.episode_of(t_ns);
        let t = off as f64 * 1e-9;
        match self.kind {
            Kind::Onion => {
                let ep = self.onion_episode(k);
                let (state, action, pose) = ep.labels_at(t);
                let cycle = &ep.cycles[pose.cycle.min(ep.cycles.len() - 1)];
                Labels {
                    t_ns,
                    episode: k,
                    episode_t_ns: off,
                    experts: vec![ExpertTruth {
                        state: state.to_vec(),
                        action,
                        position: pose.hand,
                    }],
                    onion: Some(OnionTruth {
                        target: cycle.onion,
                        target_blemished: ep.onions[cycle.onion].blemished,
                        target_position: pose.onions[cycle.onion].0,
                        cycle: pose.cycle,
                    }),
                }
            }
            Kind::Patrol => {
                let experts = self
                    .robot_scripts(k)
                    .iter()
                    .map(|s| {
                        let p = s.pose_at(t);
                        ExpertTruth {
                            state: p.state.to_vec(),
                            action: p.action,
                            position: p.position,
                        }
                    })
                    .collect();
                Labels {
                    t_ns,
                    episode: k,
                    episode_t_ns: off,
                    experts,
                    onion: None,
                }
            }
        }
    }

    /// The occluder of camera `camera` at `t_ns`, if one is passing.
    pub fn occluder_at(&self, camera: usize, t_ns: i64) -> Option<occluder::OccluderInstance> {
        let rig = self.rigs.get(camera)?;
        occluder::occluder_at(
            self.seed,
            camera,
            t_ns as f64 * 1e-9,
            self.occlusion_rate,
            &rig.occluders,
        )
    }

    /// The full scene at `t_ns` (every camera sees the same one).
    pub fn scene_at(&self, t_ns: i64) -> Scene {
        let mut scene = Scene::new();
        let (k, off) = self.episode_of(t_ns);
        let t = off as f64 * 1e-9;
        match self.kind {
            Kind::Onion => {
                let ep = self.onion_episode(k);
                let pose = ep.pose_at(t);
                ep.add_to_scene(&pose, &mut scene);
            }
            Kind::Patrol => {
                patrol::add_map(&mut scene);
                for (i, s) in self.robot_scripts(k).iter().enumerate() {
                    patrol::add_robot(&mut scene, i, &s.pose_at(t));
                }
            }
        }
        for c in 0..self.rigs.len() {
            if let Some(o) = self.occluder_at(c, t_ns) {
                occluder::add_to_scene(&mut scene, c, &o);
            }
        }
        scene
    }

    /// Renders camera `camera` alone at `t_ns` into `frame` (resized on first use). Always
    /// renders, even if the camera is dead or drops this frame: ask [`World::capture`].
    pub fn render(&self, camera: usize, t_ns: i64, frame: &mut RgbdFrame) -> Result<(), SimError> {
        let rig = self.rig(camera)?;
        let t_ns = self.shown_at(camera, t_ns);
        let scene = self.scene_at(t_ns);
        render::render(&scene, &rig.camera, &self.render_opts(camera, t_ns), frame);
        Ok(())
    }

    /// Renders like [`World::render`] and measures the per-camera labels on the pixels.
    pub fn render_labelled(
        &self,
        camera: usize,
        t_ns: i64,
        frame: &mut RgbdFrame,
    ) -> Result<CameraLabels, SimError> {
        let rig = self.rig(camera)?;
        // The pixels (and what is measured on them) of the instant shown; the truth of now.
        let shown = self.shown_at(camera, t_ns);
        let scene = self.scene_at(shown);
        let stats =
            render::render_labelled(&scene, &rig.camera, &self.render_opts(camera, shown), frame);
        let labels = self.labels_at(t_ns);
        let mut boxes = Vec::new();
        let mut in_view = Vec::new();
        let mut visible = Vec::new();
        let mut blemish_visible = None;
        let mut occluder_active = false;
        let mut eef_behind_occluder = false;
        if self.kind == Kind::Onion
            && let Some((u, v, _)) = rig.camera.project(labels.experts[0].position)
            && u >= 0.0
            && v >= 0.0
            && u < rig.camera.width as f32
            && v < rig.camera.height as f32
            && let Some((id, _)) = render::pick(&scene, &rig.camera, u, v)
        {
            eef_behind_occluder =
                matches!(scene.objects()[id as usize], ObjectKind::Occluder { .. });
        }
        let seen = |s: &render::ObjectStats| {
            s.visible_px >= MIN_VISIBLE_PX
                && s.visible_px as f32 >= MIN_VISIBLE_FRACTION * s.covered_px as f32
        };
        for (kind, s) in &stats.objects {
            match *kind {
                ObjectKind::Hand => {
                    in_view.push(rig.camera.in_view(labels.experts[0].position));
                    visible.push(seen(s));
                }
                ObjectKind::Robot { index } => {
                    let p = labels.experts[index as usize].position + v3(0.0, 0.0, 0.2);
                    in_view.push(rig.camera.in_view(p));
                    visible.push(seen(s));
                }
                ObjectKind::Onion { index, blemished } => {
                    if let Some(o) = &labels.onion
                        && o.target == index as usize
                        && blemished
                    {
                        blemish_visible = Some(s.blemish_px >= 2);
                    }
                }
                ObjectKind::Occluder { camera: c } if c as usize == camera => {
                    occluder_active = true
                }
                _ => {}
            }
            if s.visible_px == 0 {
                continue;
            }
            let (class, id) = match *kind {
                ObjectKind::Hand => (BoxClass::Hand, None),
                ObjectKind::Onion {
                    index,
                    blemished: true,
                } => (BoxClass::OnionBlemished, Some(format!("onion{index}"))),
                ObjectKind::Onion {
                    index,
                    blemished: false,
                } => (BoxClass::OnionUnblemished, Some(format!("onion{index}"))),
                ObjectKind::Robot { index } => (
                    BoxClass::Robot,
                    self.spec.experts.names.get(index as usize).cloned(),
                ),
                _ => continue,
            };
            boxes.push(ObjectBox {
                class,
                id,
                bbox: s.bbox,
                visible_px: s.visible_px,
                covered_px: s.covered_px,
            });
        }
        Ok(CameraLabels {
            camera,
            boxes,
            in_view,
            visible,
            blemish_visible,
            occluder_active,
            eef_behind_occluder,
        })
    }

    /// Nearest surface through pixel centre (u, v) of a camera at `t_ns`: what it is and its
    /// z-depth in metres (exact, without sensor noise).
    pub fn pick(
        &self,
        camera: usize,
        t_ns: i64,
        u: f32,
        v: f32,
    ) -> Result<Option<(ObjectKind, f32)>, SimError> {
        let rig = self.rig(camera)?;
        let scene = self.scene_at(t_ns);
        Ok(
            render::pick(&scene, &rig.camera, u, v)
                .map(|(id, t)| (scene.objects()[id as usize], t)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degradation_syntax() {
        let d: Degradation = "front:noise@5s".parse().unwrap();
        assert_eq!(d.camera, "front");
        assert_eq!(d.kind, DegradationKind::Noise { sigma: 25.0 });
        assert_eq!(d.from, DegradeFrom::World(5_000_000_000));
        let d: Degradation = "side:overexpose=2.5@+1500ms".parse().unwrap();
        assert_eq!(d.kind, DegradationKind::Overexposure { gain: 2.5 });
        assert_eq!(d.from, DegradeFrom::EpisodeOffset(1_500_000_000));
        let d: Degradation = "top:dead".parse().unwrap();
        assert_eq!(
            (d.kind, d.from),
            (DegradationKind::Dead, DegradeFrom::World(0))
        );
        let d: Degradation = "cam1:jitter=40@0s".parse().unwrap();
        assert_eq!(d.kind, DegradationKind::Jitter { max_ns: 40_000_000 });
        let d: Degradation = "cam1:jitter=1s".parse().unwrap();
        assert_eq!(
            d.kind,
            DegradationKind::Jitter {
                max_ns: MAX_JITTER_NS
            }
        );
        let d: Degradation = "cam1:drop=0.5@2".parse().unwrap();
        assert_eq!(d.kind, DegradationKind::Drops { probability: 0.5 });
        let d: Degradation = "cam1:freeze@+2s".parse().unwrap();
        assert_eq!(
            (d.kind, d.from),
            (
                DegradationKind::Freeze,
                DegradeFrom::EpisodeOffset(2_000_000_000)
            )
        );
        for bad in [
            "cam1:jitter=1001",
            "cam1:jitter=1e30@0s",
            "front",
            "front:melt@1s",
            "front:noise@x",
            "front:drop=2",
            ":dead",
            "front:noise=-1",
            "front:noise=1e30",
            "front:overexpose=1e39",
            "front:overexpose=256",
        ] {
            assert!(bad.parse::<Degradation>().is_err(), "{bad}");
        }
        let d: Degradation = "front:noise=255".parse().unwrap();
        assert_eq!(d.kind, DegradationKind::Noise { sigma: 255.0 });
        let e = "front:overexpose=1e39".parse::<Degradation>().unwrap_err();
        assert!(
            e.to_string().contains("exposure gain must be in 0..255"),
            "{e}"
        );
    }

    #[test]
    fn unknown_domain_and_camera_are_errors() {
        let mut spec = DomainSpec::builtin("onion_sorting").unwrap();
        spec.name = "juggling".into();
        assert!(matches!(
            World::new(spec, 0, WorldParams::default()),
            Err(SimError::UnknownDomain(_))
        ));
        let mut spec = DomainSpec::builtin("onion_sorting").unwrap();
        spec.action.classes.pop();
        assert!(matches!(
            World::new(spec, 0, WorldParams::default()),
            Err(SimError::Incompatible { .. })
        ));
        let params = WorldParams {
            degradations: vec!["back:dead".parse().unwrap()],
            ..WorldParams::default()
        };
        let err = World::from_name("onion_sorting", 0, params).unwrap_err();
        assert!(err.to_string().contains("front, side, top"), "{err}");
        let w = World::from_name("patrol", 0, WorldParams::default()).unwrap();
        assert!(w.render(2, 0, &mut w.new_frame()).is_err());
    }

    #[test]
    fn camera_overrides_change_only_their_camera() {
        let base = World::from_name("onion_sorting", 1, WorldParams::clean(64, 40)).unwrap();
        let mut params = WorldParams::clean(64, 40);
        params.cameras.push(CameraOverride {
            camera: "top".into(),
            position_m: Some([0.0, 0.3, 3.0]),
            look_at_m: Some([0.0, 0.35, 0.8]),
            hfov_deg: Some(40.0),
            exposure: Some(1.5),
        });
        let moved = World::from_name("onion_sorting", 1, params.clone()).unwrap();
        let cam = &moved.cameras()[2].camera;
        assert_eq!(cam.position, v3(0.0, 0.3, 3.0));
        assert!((cam.fx - 32.0 / 20f32.to_radians().tan()).abs() < 1e-3);
        let (mut a, mut b) = (base.new_frame(), moved.new_frame());
        for c in 0..2 {
            base.render(c, SEC, &mut a).unwrap();
            moved.render(c, SEC, &mut b).unwrap();
            assert_eq!(a, b);
        }
        base.render(2, SEC, &mut a).unwrap();
        moved.render(2, SEC, &mut b).unwrap();
        assert_ne!(a, b);
        params.cameras[0].camera = "roof".into();
        assert!(matches!(
            World::from_name("onion_sorting", 1, params.clone()),
            Err(SimError::UnknownCamera { .. })
        ));
        params.cameras[0].camera = "top".into();
        params.cameras[0].hfov_deg = Some(0.0);
        assert!(matches!(
            World::from_name("onion_sorting", 1, params),
            Err(SimError::Param { .. })
        ));
    }

    const SEC: i64 = 1_000_000_000;

    #[test]
    fn degradations_apply_from_their_time() {
        let params = WorldParams {
            degradations: vec![
                "front:dead@+10s".parse().unwrap(),
                "side:drop=0.5@0s".parse().unwrap(),
                "top:jitter=30@0s".parse().unwrap(),
            ],
            ..WorldParams::default()
        };
        let w = World::from_name("onion_sorting", 1, params).unwrap();
        assert!(w.capture(0, 9_000_000_000).delivered());
        assert!(w.capture(0, 11_000_000_000).dead);
        assert!(
            w.capture(0, w.episode_duration_ns() + 1_000_000_000)
                .delivered()
        );
        let drops = (0..1000)
            .filter(|i| w.capture(1, i * 100_000_000).dropped)
            .count();
        assert!((400..600).contains(&drops), "{drops}");
        let jit: Vec<i64> = (0..100)
            .map(|i| w.capture(2, i * 100_000_000).capture_ns - i * 100_000_000)
            .collect();
        assert!(jit.iter().all(|j| j.abs() <= 30_000_000));
        assert!(jit.iter().any(|j| *j != 0));
        assert_eq!(w.capture(2, 5), w.capture(2, 5));
    }

    /// A frozen camera shows the picture of the freeze's start, bit for bit (its own noise
    /// included); before it, and in the other cameras, the frames change.
    #[test]
    fn a_frozen_camera_repeats_the_picture_of_the_freeze_start() {
        let params = WorldParams {
            width: 64,
            height: 40,
            degradations: vec!["front:freeze@1s".parse().unwrap()],
            ..WorldParams::default()
        };
        let world = World::from_name("onion_sorting", 3, params).unwrap();
        let shot = |camera: usize, t_ms: i64| {
            let mut f = world.new_frame();
            world.render(camera, t_ms * 1_000_000, &mut f).unwrap();
            f
        };
        let front = world.camera_index("front").unwrap();
        let side = world.camera_index("side").unwrap();
        assert_ne!(shot(front, 800).rgb, shot(front, 900).rgb);
        let frozen = shot(front, 1_000);
        for t in [1_100, 1_500, 4_000] {
            let f = shot(front, t);
            assert_eq!(
                (f.rgb == frozen.rgb, f.depth == frozen.depth),
                (true, true),
                "{t}"
            );
        }
        assert_ne!(shot(side, 1_100).rgb, shot(side, 1_500).rgb);
        assert_eq!(world.shown_at(front, 4_000_000_000), 1_000_000_000);
        assert_eq!(world.shown_at(side, 4_000_000_000), 4_000_000_000);
    }
}

#[cfg(test)]
mod send_sync {
    /// Edge agents share one world across threads.
    #[test]
    fn world_is_send_and_sync() {
        fn check<T: Send + Sync>() {}
        check::<super::World>();
    }
}
