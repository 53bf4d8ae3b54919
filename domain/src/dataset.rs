//! The on-disk dataset format (see the crate README): writer, strict reader, step iterator.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use image::ImageEncoder;
use serde::{Deserialize, Serialize};

use crate::spec::{DomainSpec, SpecError, check_id};

/// Value of `format` in `dataset.toml`.
pub const FORMAT: &str = "mvsa-dataset";
/// Current value of `format_version` in `dataset.toml`.
pub const FORMAT_VERSION: u32 = 1;
/// Name of the dataset manifest at the dataset root.
pub const MANIFEST: &str = "dataset.toml";
/// Name of the per-episode label file.
pub const LABELS: &str = "labels.jsonl";
/// Name of the per-camera frame index.
pub const INDEX: &str = "index.csv";
const INDEX_HEADER: &str = "seq,capture_ns,rgb,depth";

/// Why a dataset could not be written or read; every variant names the file concerned.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("i/o error: {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("dataset manifest is not valid: {source}: {path}")]
    Manifest {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error("the embedded domain spec is not valid: {source}: {path}")]
    Spec {
        path: PathBuf,
        #[source]
        source: SpecError,
    },
    #[error("line {line} is not a valid label record: {source}: {path}")]
    Json {
        path: PathBuf,
        line: usize,
        #[source]
        source: serde_json::Error,
    },
    #[error("line {line} of the frame index is not valid: {reason}: {path}")]
    Index {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{reason}: {path}")]
    Invalid { path: PathBuf, reason: String },
    #[error("image cannot be decoded or encoded: {source}: {path}")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("refusing to write into a non-empty directory; choose a new one: {path}")]
    NotEmpty { path: PathBuf },
}

impl DatasetError {
    fn invalid(path: &Path, reason: impl Into<String>) -> Self {
        DatasetError::Invalid {
            path: path.to_owned(),
            reason: reason.into(),
        }
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_owned(),
        source,
    }
}

/// One RGB-D frame: rgb8 row-major, depth in `depth_units_per_m` units per metre, 0 = no return.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RgbdFrame {
    pub width: u32,
    pub height: u32,
    /// `width * height * 3` bytes, rows top to bottom, R G B.
    pub rgb: Vec<u8>,
    /// `width * height` values, same layout as `rgb`.
    pub depth: Vec<u16>,
    pub depth_units_per_m: u32,
}

impl RgbdFrame {
    /// A black frame with no depth returns.
    pub fn new(width: u32, height: u32, depth_units_per_m: u32) -> Self {
        let n = width as usize * height as usize;
        RgbdFrame {
            width,
            height,
            rgb: vec![0; n * 3],
            depth: vec![0; n],
            depth_units_per_m,
        }
    }

    /// Makes the buffers fit `width x height`, reallocating only when the size grows.
    pub fn ensure_size(&mut self, width: u32, height: u32) {
        let n = width as usize * height as usize;
        self.width = width;
        self.height = height;
        self.rgb.resize(n * 3, 0);
        self.depth.resize(n, 0);
    }

    /// Depth in metres at a pixel, `None` for no return or outside the image.
    pub fn depth_m(&self, x: u32, y: u32) -> Option<f32> {
        if x >= self.width || y >= self.height || self.depth_units_per_m == 0 {
            return None;
        }
        let d = *self.depth.get((y * self.width + x) as usize)?;
        (d != 0).then(|| f32::from(d) / self.depth_units_per_m as f32)
    }

    /// RGB at a pixel (black outside the image).
    pub fn rgb_at(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        match self.rgb.get(i..i + 3) {
            Some(p) if x < self.width => [p[0], p[1], p[2]],
            _ => [0, 0, 0],
        }
    }
}

/// How RGB images are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RgbFormat {
    /// Lossless PNG (default).
    #[default]
    Png,
    /// JPEG at quality 90 (smaller, lossy; for long real recordings).
    Jpeg,
}

impl RgbFormat {
    fn extension(self) -> &'static str {
        match self {
            RgbFormat::Png => "png",
            RgbFormat::Jpeg => "jpg",
        }
    }
}

/// Pinhole intrinsics in pixels (OpenCV convention: x right, y down, z forward).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Camera pose: `world_from_cam` as a position and a row-major rotation matrix.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub position_m: [f64; 3],
    pub rotation: [[f64; 3]; 3],
}

/// One camera of the dataset and the view it serves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraMeta {
    /// View name in the domain spec.
    pub view: String,
    /// Camera id; also the directory name under each episode.
    pub camera: String,
    pub width: u32,
    pub height: u32,
    pub depth_units_per_m: u32,
    #[serde(default)]
    pub rgb_format: RgbFormat,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intrinsics: Option<Intrinsics>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub world_from_cam: Option<Pose>,
}

/// Contents of `dataset.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetMeta {
    pub format: String,
    pub format_version: u32,
    /// Domain spec name, equal to `spec.name`.
    pub domain: String,
    /// `spec.digest()`; the reader refuses a dataset whose embedded spec does not match it.
    pub domain_digest: String,
    /// Program that wrote the dataset, e.g. `mvsa-sim 0.1.0`.
    pub created_by: String,
    /// Episode ids (directory names under `episodes/`), in order.
    pub episodes: Vec<String>,
    /// One entry per view of the spec, in view order.
    pub cameras: Vec<CameraMeta>,
    /// Free-form parameters of whatever produced the data (seed, occlusion rate, ...).
    #[serde(default)]
    pub generator: toml::Table,
    /// Copy of the domain spec the labels use.
    pub spec: DomainSpec,
}

impl DatasetMeta {
    /// The camera ids, in view order (view `v` is `camera_names()[v]`).
    pub fn camera_names(&self) -> Vec<String> {
        self.cameras.iter().map(|c| c.camera.clone()).collect()
    }
}

/// An image-space box of one object in one camera (pixels, `x0 <= x < x1`, `y0 <= y < y1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxLabel {
    /// Detector class, e.g. `hand`, `onion_blemished`, `onion_unblemished`, `robot`.
    pub class: String,
    /// Object identity, e.g. `onion3` or the robot's expert name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<String>,
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
    /// Pixels of the object visible in the image.
    pub visible_px: u32,
    /// Visible pixels over the pixels the object would cover without anything in front of it.
    pub visible_fraction: f32,
}

/// What one camera contributed to a synchronized step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct CameraStep {
    /// `seq` of the camera's frame in its `index.csv`; `None` if the camera gave no frame.
    #[serde(default)]
    pub frame: Option<u64>,
    #[serde(default)]
    pub capture_ns: Option<i64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub boxes: Vec<BoxLabel>,
    /// Diagnostics by name, e.g. `eef_visible`, `blemish_visible`, `occluded`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub flags: BTreeMap<String, bool>,
}

/// State and action of one expert at one step; empty `state` and no `action` = not labelled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ExpertLabel {
    pub name: String,
    /// Class name by state variable name.
    #[serde(default)]
    pub state: BTreeMap<String, String>,
    #[serde(default)]
    pub action: Option<String>,
    /// Whether each camera (by camera id) sees this expert.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub visible: BTreeMap<String, bool>,
}

/// One line of `labels.jsonl`: a synchronized step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct StepRecord {
    /// Step number within the episode, 0, 1, 2, ... without gaps.
    pub step: u64,
    /// Nominal time of the step, nanoseconds since the source's epoch.
    pub t_ns: i64,
    /// By camera id.
    pub cameras: BTreeMap<String, CameraStep>,
    /// One entry per expert of the spec, in spec order.
    pub experts: Vec<ExpertLabel>,
}

/// Class indices of one expert's labels, in spec order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExpertClasses {
    /// `None` when the step is not labelled.
    pub state: Option<Vec<usize>>,
    pub action: Option<usize>,
}

impl StepRecord {
    /// Class indices per expert (spec order); checks every name against the spec.
    pub fn classes(&self, spec: &DomainSpec) -> Result<Vec<ExpertClasses>, String> {
        if self.experts.len() != spec.experts.names.len() {
            return Err(format!(
                "step {} has {} experts, the domain has {}",
                self.step,
                self.experts.len(),
                spec.experts.names.len()
            ));
        }
        let mut out = Vec::with_capacity(self.experts.len());
        for (e, name) in self.experts.iter().zip(&spec.experts.names) {
            if &e.name != name {
                return Err(format!(
                    "step {}: expert {:?} where {name:?} was expected",
                    self.step, e.name
                ));
            }
            let state = if e.state.is_empty() {
                None
            } else {
                if e.state.len() != spec.state.len() {
                    return Err(format!(
                        "step {}: expert {name:?} labels {} state variables, the domain has {}",
                        self.step,
                        e.state.len(),
                        spec.state.len()
                    ));
                }
                let mut idx = Vec::with_capacity(spec.state.len());
                for (vi, var) in spec.state.iter().enumerate() {
                    let class = e.state.get(&var.name).ok_or_else(|| {
                        format!(
                            "step {}: expert {name:?} lacks state variable {:?}",
                            self.step, var.name
                        )
                    })?;
                    idx.push(spec.class_index(vi, class).ok_or_else(|| {
                        format!(
                            "step {}: {class:?} is not a class of {:?}",
                            self.step, var.name
                        )
                    })?);
                }
                Some(idx)
            };
            let action =
                match &e.action {
                    None => None,
                    Some(a) => Some(spec.action_index(a).ok_or_else(|| {
                        format!("step {}: {a:?} is not an action class", self.step)
                    })?),
                };
            out.push(ExpertClasses { state, action });
        }
        Ok(out)
    }
}

/// An empty template step for an unlabelled recording: every expert present, nothing labelled.
pub fn unlabelled_experts(spec: &DomainSpec) -> Vec<ExpertLabel> {
    spec.experts
        .names
        .iter()
        .map(|n| ExpertLabel {
            name: n.clone(),
            ..ExpertLabel::default()
        })
        .collect()
}

/// One row of a camera's `index.csv`, with paths resolved against the dataset root.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameEntry {
    pub seq: u64,
    pub capture_ns: i64,
    pub rgb: PathBuf,
    /// `None` for an RGB-only camera (its frames decode with all-zero depth).
    pub depth: Option<PathBuf>,
}

/// A validated episode: its steps and every camera's frame index.
#[derive(Debug, Clone)]
pub struct Episode {
    pub id: String,
    pub steps: Vec<StepRecord>,
    /// Frame index per camera, in the order of `DatasetMeta::cameras`.
    pub frames: Vec<Vec<FrameEntry>>,
    by_seq: Vec<HashMap<u64, usize>>,
}

impl Episode {
    /// Index entry of a camera's frame (camera by position in `DatasetMeta::cameras`).
    pub fn frame(&self, camera: usize, seq: u64) -> Option<&FrameEntry> {
        let i = *self.by_seq.get(camera)?.get(&seq)?;
        self.frames.get(camera)?.get(i)
    }
}

// ---------------------------------------------------------------------------------------------
// Writing.

/// Writes a dataset; episodes may be written concurrently from several threads.
#[derive(Debug)]
pub struct DatasetWriter {
    root: PathBuf,
    spec: DomainSpec,
    cameras: Vec<CameraMeta>,
    generator: toml::Table,
    created_by: String,
    finished: Mutex<BTreeSet<String>>,
}

impl DatasetWriter {
    /// Creates `root` (which must not exist or be empty). `cameras` must cover the spec's views.
    pub fn create(
        root: &Path,
        spec: &DomainSpec,
        cameras: Vec<CameraMeta>,
        generator: toml::Table,
        created_by: &str,
    ) -> Result<Self, DatasetError> {
        spec.validate().map_err(|source| DatasetError::Spec {
            path: root.join(MANIFEST),
            source,
        })?;
        check_cameras(spec, &cameras, &root.join(MANIFEST))?;
        Self::check_root(root)?;
        let episodes = root.join("episodes");
        std::fs::create_dir_all(&episodes).map_err(io(&episodes))?;
        Ok(DatasetWriter {
            root: root.to_owned(),
            spec: spec.clone(),
            cameras,
            generator,
            created_by: created_by.to_owned(),
            finished: Mutex::new(BTreeSet::new()),
        })
    }

    /// Refuses a `root` that exists and is not an empty folder, as [`DatasetWriter::create`]
    /// does: a recorder checks it before it waits for its cameras.
    pub fn check_root(root: &Path) -> Result<(), DatasetError> {
        if root.exists() {
            let mut entries = std::fs::read_dir(root).map_err(io(root))?;
            if entries.next().is_some() {
                return Err(DatasetError::NotEmpty {
                    path: root.to_owned(),
                });
            }
        }
        Ok(())
    }

    /// The spec labels are written against.
    pub fn spec(&self) -> &DomainSpec {
        &self.spec
    }

    /// Starts an episode; `id` becomes a directory name.
    pub fn episode(&self, id: &str) -> Result<EpisodeWriter<'_>, DatasetError> {
        let dir = self.root.join("episodes").join(id);
        check_id("episode id", id).map_err(|source| DatasetError::Spec {
            path: dir.clone(),
            source,
        })?;
        std::fs::create_dir(&dir).map_err(io(&dir))?;
        let mut cams = Vec::with_capacity(self.cameras.len());
        for c in &self.cameras {
            let cdir = dir.join(&c.camera);
            for sub in ["rgb", "depth"] {
                let d = cdir.join(sub);
                std::fs::create_dir_all(&d).map_err(io(&d))?;
            }
            let path = cdir.join(INDEX);
            let mut index = Lines::create(&path)?;
            index.push(INDEX_HEADER)?;
            cams.push(CamWriter {
                dir: cdir,
                index_path: path,
                index,
                last_seq: None,
            });
        }
        let labels_path = dir.join(LABELS);
        let labels = Lines::create(&labels_path)?;
        Ok(EpisodeWriter {
            owner: self,
            id: id.to_owned(),
            cams,
            labels_path,
            labels,
            next_step: 0,
            encode_buf: Vec::new(),
        })
    }

    /// Writes `dataset.toml` listing every finished episode (sorted by id) and returns it.
    pub fn finish(self) -> Result<DatasetMeta, DatasetError> {
        let episodes: Vec<String> = match self.finished.into_inner() {
            Ok(set) => set.into_iter().collect(),
            Err(poisoned) => poisoned.into_inner().into_iter().collect(),
        };
        let meta = DatasetMeta {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            domain: self.spec.name.clone(),
            domain_digest: self.spec.digest(),
            created_by: self.created_by,
            episodes,
            cameras: self.cameras,
            generator: self.generator,
            spec: self.spec,
        };
        let path = self.root.join(MANIFEST);
        let text = toml::to_string(&meta).map_err(|e| {
            DatasetError::invalid(&path, format!("cannot serialise the manifest: {e}"))
        })?;
        std::fs::write(&path, text).map_err(io(&path))?;
        Ok(meta)
    }
}

#[derive(Debug)]
struct CamWriter {
    dir: PathBuf,
    index_path: PathBuf,
    index: Lines,
    last_seq: Option<u64>,
}

/// An append-only file of whole lines: a line the disk refuses midway (a full disk writes part
/// of it first) is cut off again, so the file ends with the last line written whole and a
/// reader never meets a torn line before later ones.
#[derive(Debug)]
struct Lines {
    path: PathBuf,
    file: File,
    /// Bytes of the whole lines written.
    len: u64,
    /// The file may hold bytes past `len` (a refused line whose cut failed too): cut before
    /// the next line.
    torn: bool,
}

impl Lines {
    /// A new, empty file at `path` (it must not exist).
    fn create(path: &Path) -> Result<Self, DatasetError> {
        let file = std::fs::OpenOptions::new()
            .append(true)
            .create_new(true)
            .open(path)
            .map_err(io(path))?;
        Ok(Self {
            path: path.to_owned(),
            file,
            len: 0,
            torn: false,
        })
    }

    /// Appends `line` and a newline, whole or not at all.
    fn push(&mut self, line: &str) -> Result<(), DatasetError> {
        if self.torn {
            self.file.set_len(self.len).map_err(io(&self.path))?;
            self.torn = false;
        }
        let mut bytes = Vec::with_capacity(line.len() + 1);
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
        if let Err(e) = self.file.write_all(&bytes) {
            self.torn = self.file.set_len(self.len).is_err();
            return Err(io(&self.path)(e));
        }
        self.len += bytes.len() as u64;
        Ok(())
    }
}

/// Removes the frame files a refused frame wrote, so nothing is left that no index lists.
fn remove_all(paths: &[&Path]) {
    for path in paths {
        let _ = std::fs::remove_file(path);
    }
}

/// Writes one episode: frames per camera and one label record per step.
#[derive(Debug)]
pub struct EpisodeWriter<'a> {
    owner: &'a DatasetWriter,
    id: String,
    cams: Vec<CamWriter>,
    labels_path: PathBuf,
    labels: Lines,
    next_step: u64,
    encode_buf: Vec<u8>,
}

impl EpisodeWriter<'_> {
    /// Episode id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Writes a camera's frame; `seq` must increase per camera. Depth is written unless the
    /// frame has an empty depth buffer (an RGB-only camera).
    pub fn write_frame(
        &mut self,
        camera: &str,
        seq: u64,
        capture_ns: i64,
        frame: &RgbdFrame,
    ) -> Result<(), DatasetError> {
        let ci = self
            .owner
            .cameras
            .iter()
            .position(|c| c.camera == camera)
            .ok_or_else(|| {
                DatasetError::invalid(&self.labels_path, format!("unknown camera {camera:?}"))
            })?;
        let meta = &self.owner.cameras[ci];
        let cam = &mut self.cams[ci];
        if cam.last_seq.is_some_and(|last| seq <= last) {
            return Err(DatasetError::invalid(
                &cam.index_path,
                format!("frame seq {seq} does not increase"),
            ));
        }
        let n = frame.width as usize * frame.height as usize;
        if frame.width != meta.width || frame.height != meta.height || frame.rgb.len() != n * 3 {
            return Err(DatasetError::invalid(
                &cam.index_path,
                format!(
                    "frame is {}x{} with {} rgb bytes, the camera is declared {}x{}",
                    frame.width,
                    frame.height,
                    frame.rgb.len(),
                    meta.width,
                    meta.height
                ),
            ));
        }
        let rgb_rel = format!("rgb/{seq:06}.{}", meta.rgb_format.extension());
        let rgb_path = cam.dir.join(&rgb_rel);
        self.encode_buf.clear();
        let res = match meta.rgb_format {
            RgbFormat::Png => png_encoder(&mut self.encode_buf).write_image(
                &frame.rgb,
                frame.width,
                frame.height,
                image::ExtendedColorType::Rgb8,
            ),
            RgbFormat::Jpeg => {
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut self.encode_buf, 90)
                    .write_image(
                        &frame.rgb,
                        frame.width,
                        frame.height,
                        image::ExtendedColorType::Rgb8,
                    )
            }
        };
        res.map_err(|source| DatasetError::Image {
            path: rgb_path.clone(),
            source,
        })?;
        if frame.depth.len() != n && !frame.depth.is_empty() {
            return Err(DatasetError::invalid(
                &cam.index_path,
                format!("depth has {} values for {n} pixels", frame.depth.len()),
            ));
        }
        // A frame is whole (its files and its index line) or absent: what a refused write
        // (a full disk) leaves of it is removed.
        if let Err(e) = std::fs::write(&rgb_path, &self.encode_buf) {
            remove_all(&[&rgb_path]);
            return Err(io(&rgb_path)(e));
        }
        let (depth_rel, depth_path) = if frame.depth.is_empty() {
            (String::new(), None)
        } else {
            let rel = format!("depth/{seq:06}.png");
            let path = cam.dir.join(&rel);
            let bytes: Vec<u8> = frame.depth.iter().flat_map(|d| d.to_ne_bytes()).collect();
            self.encode_buf.clear();
            let written = png_encoder(&mut self.encode_buf)
                .write_image(
                    &bytes,
                    frame.width,
                    frame.height,
                    image::ExtendedColorType::L16,
                )
                .map_err(|source| DatasetError::Image {
                    path: path.clone(),
                    source,
                })
                .and_then(|()| std::fs::write(&path, &self.encode_buf).map_err(io(&path)));
            if let Err(e) = written {
                remove_all(&[&rgb_path, &path]);
                return Err(e);
            }
            (rel, Some(path))
        };
        if let Err(e) = cam
            .index
            .push(&format!("{seq},{capture_ns},{rgb_rel},{depth_rel}"))
        {
            let mut written = vec![rgb_path.as_path()];
            written.extend(depth_path.as_deref());
            remove_all(&written);
            return Err(e);
        }
        cam.last_seq = Some(seq);
        Ok(())
    }

    /// Appends a step's labels; steps must be numbered 0, 1, 2, ...
    pub fn write_step(&mut self, step: &StepRecord) -> Result<(), DatasetError> {
        if step.step != self.next_step {
            return Err(DatasetError::invalid(
                &self.labels_path,
                format!(
                    "step {} written where step {} was expected",
                    step.step, self.next_step
                ),
            ));
        }
        let line = serde_json::to_string(step).map_err(|source| DatasetError::Json {
            path: self.labels_path.clone(),
            line: self.next_step as usize + 1,
            source,
        })?;
        self.labels.push(&line)?;
        self.next_step += 1;
        Ok(())
    }

    /// Registers the episode with the dataset: its steps so far are whole (a step or frame
    /// whose write was refused left nothing), so an episode cut short by a write error is
    /// finished as it stands.
    pub fn finish(self) -> Result<(), DatasetError> {
        match self.owner.finished.lock() {
            Ok(mut set) => set.insert(self.id.clone()),
            Err(poisoned) => poisoned.into_inner().insert(self.id.clone()),
        };
        Ok(())
    }
}

fn png_encoder(buf: &mut Vec<u8>) -> image::codecs::png::PngEncoder<&mut Vec<u8>> {
    image::codecs::png::PngEncoder::new_with_quality(
        buf,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
}

fn check_cameras(
    spec: &DomainSpec,
    cameras: &[CameraMeta],
    path: &Path,
) -> Result<(), DatasetError> {
    if cameras.len() != spec.views.len() {
        return Err(DatasetError::invalid(
            path,
            format!("{} cameras for {} views", cameras.len(), spec.views.len()),
        ));
    }
    let mut seen = BTreeSet::new();
    for (c, v) in cameras.iter().zip(&spec.views) {
        if c.view != v.name {
            return Err(DatasetError::invalid(
                path,
                format!(
                    "camera {:?} serves view {:?} where view {:?} was expected",
                    c.camera, c.view, v.name
                ),
            ));
        }
        check_id("camera", &c.camera).map_err(|source| DatasetError::Spec {
            path: path.to_owned(),
            source,
        })?;
        if !seen.insert(c.camera.as_str()) {
            return Err(DatasetError::invalid(
                path,
                format!("camera {:?} listed twice", c.camera),
            ));
        }
        if c.width == 0 || c.height == 0 || c.depth_units_per_m == 0 {
            return Err(DatasetError::invalid(
                path,
                format!(
                    "camera {:?} needs width, height and depth_units_per_m >= 1",
                    c.camera
                ),
            ));
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Reading.

/// A dataset opened and checked: manifest, spec digest, every label record and frame index,
/// and the existence of every referenced image. Images are decoded on demand.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    meta: DatasetMeta,
    episodes: Vec<Episode>,
}

impl Dataset {
    /// Opens and validates a dataset; any defect is an error naming the file.
    pub fn open(root: &Path) -> Result<Self, DatasetError> {
        let manifest = root.join(MANIFEST);
        let text = std::fs::read_to_string(&manifest).map_err(|source| {
            // A wrong path, not a damaged dataset: say which.
            let reason = if !root.exists() {
                Some("no such dataset folder".to_owned())
            } else if !root.is_dir() {
                Some("not a dataset: a dataset is a folder".to_owned())
            } else if source.kind() == std::io::ErrorKind::NotFound {
                Some(format!(
                    "not a dataset: the folder has no {MANIFEST} (datasets are written by \
                     `mvsa-sim generate` and `mvsa record`)"
                ))
            } else {
                None
            };
            match reason {
                Some(reason) => DatasetError::invalid(root, reason),
                None => io(&manifest)(source),
            }
        })?;
        let meta: DatasetMeta = toml::from_str(&text).map_err(|source| DatasetError::Manifest {
            path: manifest.clone(),
            source,
        })?;
        if meta.format != FORMAT {
            return Err(DatasetError::invalid(
                &manifest,
                format!("format is {:?}, expected {FORMAT:?}", meta.format),
            ));
        }
        if meta.format_version != FORMAT_VERSION {
            return Err(DatasetError::invalid(
                &manifest,
                format!(
                    "format_version {} is not supported (this reader knows {FORMAT_VERSION})",
                    meta.format_version
                ),
            ));
        }
        meta.spec.validate().map_err(|source| DatasetError::Spec {
            path: manifest.clone(),
            source,
        })?;
        if meta.domain != meta.spec.name {
            return Err(DatasetError::invalid(
                &manifest,
                format!(
                    "domain {:?} but the embedded spec is {:?}",
                    meta.domain, meta.spec.name
                ),
            ));
        }
        let digest = meta.spec.digest();
        if meta.domain_digest != digest {
            return Err(DatasetError::invalid(
                &manifest,
                format!(
                    "domain_digest {} does not match the embedded spec ({digest})",
                    meta.domain_digest
                ),
            ));
        }
        check_cameras(&meta.spec, &meta.cameras, &manifest)?;
        let mut episodes = Vec::with_capacity(meta.episodes.len());
        for id in &meta.episodes {
            check_id("episode id", id).map_err(|source| DatasetError::Spec {
                path: manifest.clone(),
                source,
            })?;
            episodes.push(read_episode(root, &meta, id)?);
        }
        Ok(Dataset {
            root: root.to_owned(),
            meta,
            episodes,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn meta(&self) -> &DatasetMeta {
        &self.meta
    }

    pub fn spec(&self) -> &DomainSpec {
        &self.meta.spec
    }

    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Total number of steps over all episodes.
    pub fn n_steps(&self) -> usize {
        self.episodes.iter().map(|e| e.steps.len()).sum()
    }

    /// Decodes one frame (camera by position in `DatasetMeta::cameras`).
    pub fn load_frame(&self, entry: &FrameEntry, camera: usize) -> Result<RgbdFrame, DatasetError> {
        let meta = self.meta.cameras.get(camera).ok_or_else(|| {
            DatasetError::invalid(&self.root.join(MANIFEST), format!("no camera {camera}"))
        })?;
        load_frame(entry, meta)
    }

    /// Synchronized steps of an episode with their frames decoded, one per view (`None` where
    /// the camera gave no frame). Yields nothing for an episode index out of range.
    pub fn steps(&self, episode: usize) -> Steps<'_> {
        Steps {
            dataset: self,
            episode: self.episodes.get(episode),
            next: 0,
        }
    }
}

/// A synchronized step with decoded frames.
#[derive(Debug, Clone)]
pub struct Step<'a> {
    pub record: &'a StepRecord,
    /// One entry per view (spec order).
    pub frames: Vec<Option<RgbdFrame>>,
}

/// Iterator over an episode's steps; see [`Dataset::steps`].
#[derive(Debug)]
pub struct Steps<'a> {
    dataset: &'a Dataset,
    episode: Option<&'a Episode>,
    next: usize,
}

impl<'a> Iterator for Steps<'a> {
    type Item = Result<Step<'a>, DatasetError>;

    fn next(&mut self) -> Option<Self::Item> {
        let ep = self.episode?;
        let record = ep.steps.get(self.next)?;
        self.next += 1;
        let mut frames = Vec::with_capacity(self.dataset.meta.cameras.len());
        for (ci, cam) in self.dataset.meta.cameras.iter().enumerate() {
            let seq = record.cameras.get(&cam.camera).and_then(|c| c.frame);
            let frame = match seq.and_then(|s| ep.frame(ci, s)) {
                Some(entry) => match load_frame(entry, cam) {
                    Ok(f) => Some(f),
                    Err(e) => return Some(Err(e)),
                },
                None => None,
            };
            frames.push(frame);
        }
        Some(Ok(Step { record, frames }))
    }
}

fn load_frame(entry: &FrameEntry, meta: &CameraMeta) -> Result<RgbdFrame, DatasetError> {
    let decode = |path: &Path| -> Result<image::DynamicImage, DatasetError> {
        let reader = image::ImageReader::open(path)
            .map_err(io(path))?
            .with_guessed_format()
            .map_err(io(path))?;
        reader.decode().map_err(|source| DatasetError::Image {
            path: path.to_owned(),
            source,
        })
    };
    let img = decode(&entry.rgb)?;
    if img.width() != meta.width || img.height() != meta.height {
        return Err(DatasetError::invalid(
            &entry.rgb,
            format!(
                "image is {}x{}, the camera is declared {}x{}",
                img.width(),
                img.height(),
                meta.width,
                meta.height
            ),
        ));
    }
    let rgb = img.into_rgb8().into_raw();
    let n = meta.width as usize * meta.height as usize;
    let depth = match &entry.depth {
        None => vec![0; n],
        Some(path) => {
            let d = decode(path)?;
            if d.width() != meta.width || d.height() != meta.height {
                return Err(DatasetError::invalid(
                    path,
                    format!(
                        "depth image is {}x{}, expected {}x{}",
                        d.width(),
                        d.height(),
                        meta.width,
                        meta.height
                    ),
                ));
            }
            match d {
                image::DynamicImage::ImageLuma16(buf) => buf.into_raw(),
                other => {
                    return Err(DatasetError::invalid(
                        path,
                        format!("depth must be 16-bit grayscale, found {:?}", other.color()),
                    ));
                }
            }
        }
    };
    Ok(RgbdFrame {
        width: meta.width,
        height: meta.height,
        rgb,
        depth,
        depth_units_per_m: meta.depth_units_per_m,
    })
}

fn read_episode(root: &Path, meta: &DatasetMeta, id: &str) -> Result<Episode, DatasetError> {
    let dir = root.join("episodes").join(id);
    if !dir.is_dir() {
        return Err(DatasetError::invalid(
            &dir,
            "episode directory listed in dataset.toml is missing",
        ));
    }
    let mut frames = Vec::with_capacity(meta.cameras.len());
    let mut by_seq: Vec<HashMap<u64, usize>> = Vec::with_capacity(meta.cameras.len());
    for cam in &meta.cameras {
        let cdir = dir.join(&cam.camera);
        let entries = read_index(&cdir)?;
        by_seq.push(
            entries
                .iter()
                .enumerate()
                .map(|(i, e)| (e.seq, i))
                .collect(),
        );
        frames.push(entries);
    }
    let path = dir.join(LABELS);
    let file = File::open(&path).map_err(io(&path))?;
    let mut steps = Vec::new();
    for (n, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(io(&path))?;
        if line.trim().is_empty() {
            continue;
        }
        let rec: StepRecord = serde_json::from_str(&line).map_err(|source| DatasetError::Json {
            path: path.clone(),
            line: n + 1,
            source,
        })?;
        let bad =
            |reason: String| DatasetError::invalid(&path, format!("line {}: {reason}", n + 1));
        if rec.step != steps.len() as u64 {
            return Err(bad(format!(
                "step {} where step {} was expected",
                rec.step,
                steps.len()
            )));
        }
        rec.classes(&meta.spec).map_err(bad)?;
        for (cam_id, cs) in &rec.cameras {
            let ci = meta
                .cameras
                .iter()
                .position(|c| &c.camera == cam_id)
                .ok_or_else(|| bad(format!("unknown camera {cam_id:?}")))?;
            if let Some(seq) = cs.frame
                && !by_seq[ci].contains_key(&seq)
            {
                return Err(bad(format!(
                    "camera {cam_id:?} frame {seq} is not in its index.csv"
                )));
            }
            let cm = &meta.cameras[ci];
            for b in &cs.boxes {
                if b.x0 >= b.x1 || b.y0 >= b.y1 || b.x1 > cm.width || b.y1 > cm.height {
                    return Err(bad(format!(
                        "box {:?} ({},{})-({},{}) is empty or outside the {}x{} image of camera {cam_id:?}",
                        b.class, b.x0, b.y0, b.x1, b.y1, cm.width, cm.height
                    )));
                }
            }
        }
        steps.push(rec);
    }
    Ok(Episode {
        id: id.to_owned(),
        steps,
        frames,
        by_seq,
    })
}

fn read_index(cdir: &Path) -> Result<Vec<FrameEntry>, DatasetError> {
    let path = cdir.join(INDEX);
    let file = File::open(&path).map_err(io(&path))?;
    let mut out: Vec<FrameEntry> = Vec::new();
    for (n, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(io(&path))?;
        let bad = |reason: String| DatasetError::Index {
            path: path.clone(),
            line: n + 1,
            reason,
        };
        if n == 0 {
            if line.trim() != INDEX_HEADER {
                return Err(bad(format!("header must be {INDEX_HEADER:?}")));
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        let [seq, capture_ns, rgb, depth] = fields[..] else {
            return Err(bad(format!("expected 4 fields, found {}", fields.len())));
        };
        let seq: u64 = seq.trim().parse().map_err(|e| bad(format!("seq: {e}")))?;
        let capture_ns: i64 = capture_ns
            .trim()
            .parse()
            .map_err(|e| bad(format!("capture_ns: {e}")))?;
        if out.last().is_some_and(|last| seq <= last.seq) {
            return Err(bad(format!("seq {seq} does not increase")));
        }
        let resolve = |rel: &str| -> Result<PathBuf, DatasetError> {
            let rel = Path::new(rel.trim());
            if rel.is_absolute()
                || rel
                    .components()
                    .any(|c| !matches!(c, std::path::Component::Normal(_)))
            {
                return Err(bad(format!(
                    "{} must be a plain relative path",
                    rel.display()
                )));
            }
            let p = cdir.join(rel);
            if !p.is_file() {
                return Err(DatasetError::invalid(
                    &p,
                    format!("frame {seq} listed in index.csv is missing"),
                ));
            }
            Ok(p)
        };
        let rgb = resolve(rgb)?;
        let depth = if depth.trim().is_empty() {
            None
        } else {
            Some(resolve(depth)?)
        };
        out.push(FrameEntry {
            seq,
            capture_ns,
            rgb,
            depth,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cameras(spec: &DomainSpec, w: u32, h: u32) -> Vec<CameraMeta> {
        spec.views
            .iter()
            .map(|v| CameraMeta {
                view: v.name.clone(),
                camera: v.camera.clone(),
                width: w,
                height: h,
                depth_units_per_m: spec.depth_units_per_m,
                rgb_format: RgbFormat::Png,
                intrinsics: Some(Intrinsics {
                    fx: 10.0,
                    fy: 10.0,
                    cx: 2.0,
                    cy: 1.5,
                }),
                world_from_cam: None,
            })
            .collect()
    }

    fn frame(w: u32, h: u32, salt: u8) -> RgbdFrame {
        let mut f = RgbdFrame::new(w, h, 1000);
        for (i, b) in f.rgb.iter_mut().enumerate() {
            *b = (i as u8).wrapping_mul(7).wrapping_add(salt);
        }
        for (i, d) in f.depth.iter_mut().enumerate() {
            *d = (i as u16) * 1000 + u16::from(salt);
        }
        f
    }

    fn labelled_step(spec: &DomainSpec, step: u64, with_frames: bool) -> StepRecord {
        let mut cams = BTreeMap::new();
        for v in &spec.views {
            cams.insert(
                v.camera.clone(),
                CameraStep {
                    frame: with_frames.then_some(step),
                    capture_ns: with_frames.then_some(step as i64 * 100),
                    boxes: vec![BoxLabel {
                        class: "hand".into(),
                        id: None,
                        x0: 0,
                        y0: 0,
                        x1: 2,
                        y1: 2,
                        visible_px: 4,
                        visible_fraction: 1.0,
                    }],
                    flags: BTreeMap::from([("eef_visible".to_string(), true)]),
                },
            );
        }
        let experts = spec
            .experts
            .names
            .iter()
            .map(|n| ExpertLabel {
                name: n.clone(),
                state: spec
                    .state
                    .iter()
                    .map(|s| {
                        (
                            s.name.clone(),
                            s.classes[step as usize % s.classes.len()].clone(),
                        )
                    })
                    .collect(),
                action: Some(spec.action.classes[0].clone()),
                visible: BTreeMap::new(),
            })
            .collect();
        StepRecord {
            step,
            t_ns: step as i64 * 100,
            cameras: cams,
            experts,
        }
    }

    /// A writer for `spec` at `root`, every camera `w`x`h`.
    fn writer(root: &Path, spec: &DomainSpec, w: u32, h: u32) -> DatasetWriter {
        DatasetWriter::create(root, spec, cameras(spec, w, h), toml::Table::new(), "test").unwrap()
    }

    fn write_small(root: &Path) -> DomainSpec {
        let spec = DomainSpec::builtin("onion_sorting").unwrap();
        let w = writer(root, &spec, 4, 3);
        let mut ep = w.episode("ep000000").unwrap();
        for step in 0..3u64 {
            for (i, v) in spec.views.iter().enumerate() {
                if i == 1 && step == 1 {
                    continue; // a dropped frame
                }
                ep.write_frame(
                    &v.camera,
                    step,
                    step as i64 * 100,
                    &frame(4, 3, step as u8 + i as u8),
                )
                .unwrap();
            }
            let mut rec = labelled_step(&spec, step, true);
            if step == 1 {
                rec.cameras.get_mut("side").unwrap().frame = None;
            }
            ep.write_step(&rec).unwrap();
        }
        ep.finish().unwrap();
        w.finish().unwrap();
        spec
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let spec = write_small(dir.path());
        let ds = Dataset::open(dir.path()).unwrap();
        assert_eq!(ds.spec(), &spec);
        assert_eq!(ds.episodes().len(), 1);
        assert_eq!(ds.n_steps(), 3);
        let steps: Vec<_> = ds.steps(0).collect::<Result<_, _>>().unwrap();
        assert_eq!(steps.len(), 3);
        for (s, step) in steps.iter().enumerate() {
            assert_eq!(
                step.record,
                &labelled_step(&spec, s as u64, true).tap_drop(s)
            );
            for (i, f) in step.frames.iter().enumerate() {
                if i == 1 && s == 1 {
                    assert!(f.is_none());
                } else {
                    assert_eq!(f.as_ref().unwrap(), &frame(4, 3, s as u8 + i as u8));
                }
            }
        }
        let classes = steps[2].record.classes(&spec).unwrap();
        assert_eq!(classes[0].state, Some(vec![2, 2, 2]));
        assert_eq!(classes[0].action, Some(0));
        assert_eq!(ds.steps(7).count(), 0);
    }

    /// A frame whose write fails midway (its depth file cannot be written) leaves neither its
    /// RGB file nor an index line, and the same frame can be written again once it can.
    #[test]
    fn a_frame_whose_write_fails_leaves_nothing_behind() {
        let dir = tempfile::tempdir().unwrap();
        let spec = DomainSpec::builtin("onion_sorting").unwrap();
        let w = writer(dir.path(), &spec, 4, 3);
        let mut ep = w.episode("ep000000").unwrap();
        let write_views = |ep: &mut EpisodeWriter<'_>, step: u64| {
            for v in &spec.views {
                ep.write_frame(&v.camera, step, step as i64 * 100, &frame(4, 3, step as u8))
                    .unwrap();
            }
        };
        write_views(&mut ep, 0);
        ep.write_step(&labelled_step(&spec, 0, true)).unwrap();
        let cam = dir
            .path()
            .join("episodes/ep000000")
            .join(&spec.views[0].camera);
        // A file where the depth folder was: the RGB file is written, the depth file is not.
        std::fs::rename(cam.join("depth"), cam.join("depth.away")).unwrap();
        std::fs::write(cam.join("depth"), b"").unwrap();
        let camera = &spec.views[0].camera;
        let err = ep.write_frame(camera, 1, 100, &frame(4, 3, 1)).unwrap_err();
        assert!(err.to_string().contains("depth/000001.png"), "{err}");
        assert!(
            !cam.join("rgb/000001.png").exists(),
            "an RGB file no index lists"
        );
        let index = std::fs::read_to_string(cam.join(INDEX)).unwrap();
        assert_eq!(index.lines().count(), 2, "{index}");
        std::fs::remove_file(cam.join("depth")).unwrap();
        std::fs::rename(cam.join("depth.away"), cam.join("depth")).unwrap();
        write_views(&mut ep, 1);
        ep.write_step(&labelled_step(&spec, 1, true)).unwrap();
        ep.finish().unwrap();
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let steps: Vec<_> = ds.steps(0).collect::<Result<_, _>>().unwrap();
        assert_eq!(steps.len(), 2);
        assert_eq!(steps[1].frames[0].as_ref().unwrap(), &frame(4, 3, 1));
    }

    trait TapDrop {
        fn tap_drop(self, s: usize) -> Self;
    }
    impl TapDrop for StepRecord {
        fn tap_drop(mut self, s: usize) -> Self {
            if s == 1 {
                self.cameras.get_mut("side").unwrap().frame = None;
            }
            self
        }
    }

    #[test]
    fn jpeg_rgb_round_trips_approximately() {
        let dir = tempfile::tempdir().unwrap();
        let spec = DomainSpec::builtin("patrol").unwrap();
        let mut cams = cameras(&spec, 16, 16);
        for c in &mut cams {
            c.rgb_format = RgbFormat::Jpeg;
        }
        let w = DatasetWriter::create(dir.path(), &spec, cams, toml::Table::new(), "t").unwrap();
        let mut ep = w.episode("e").unwrap();
        let mut f = RgbdFrame::new(16, 16, 1000);
        f.rgb
            .iter_mut()
            .enumerate()
            .for_each(|(i, b)| *b = ((i / 48) * 16) as u8);
        f.depth.iter_mut().for_each(|d| *d = 1234);
        ep.write_frame("cam1", 0, 0, &f).unwrap();
        ep.finish().unwrap();
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let entry = &ds.episodes()[0].frames[0][0];
        assert!(entry.rgb.to_string_lossy().ends_with("rgb/000000.jpg"));
        let g = ds.load_frame(entry, 0).unwrap();
        assert_eq!(g.depth, f.depth);
        let err: f64 = g
            .rgb
            .iter()
            .zip(&f.rgb)
            .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs())
            .sum::<f64>()
            / f.rgb.len() as f64;
        assert!(err < 6.0, "{err}");
    }

    #[test]
    fn unlabelled_template_is_accepted() {
        let dir = tempfile::tempdir().unwrap();
        let spec = DomainSpec::builtin("patrol").unwrap();
        let w = writer(dir.path(), &spec, 2, 2);
        let mut ep = w.episode("rec0").unwrap();
        ep.write_frame("cam1", 5, 10, &frame(2, 2, 0)).unwrap();
        let mut cams = BTreeMap::new();
        cams.insert(
            "cam1".to_string(),
            CameraStep {
                frame: Some(5),
                capture_ns: Some(10),
                ..CameraStep::default()
            },
        );
        ep.write_step(&StepRecord {
            step: 0,
            t_ns: 10,
            cameras: cams,
            experts: unlabelled_experts(&spec),
        })
        .unwrap();
        ep.finish().unwrap();
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let c = ds.episodes()[0].steps[0].classes(&spec).unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!(c[0].state, None);
        let step = ds.steps(0).next().unwrap().unwrap();
        assert!(step.frames[0].is_some() && step.frames[1].is_none());
    }

    #[test]
    fn writer_refuses_non_empty_dir_and_bad_input() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("x"), "x").unwrap();
        let spec = DomainSpec::builtin("onion_sorting").unwrap();
        let e = DatasetWriter::create(
            dir.path(),
            &spec,
            cameras(&spec, 4, 3),
            toml::Table::new(),
            "t",
        )
        .unwrap_err();
        assert!(matches!(e, DatasetError::NotEmpty { .. }));
        let dir = tempfile::tempdir().unwrap();
        let e = DatasetWriter::create(
            dir.path(),
            &spec,
            cameras(&spec, 4, 3)[..2].to_vec(),
            toml::Table::new(),
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("2 cameras for 3 views"), "{e}");
        let w = DatasetWriter::create(
            dir.path(),
            &spec,
            cameras(&spec, 4, 3),
            toml::Table::new(),
            "t",
        )
        .unwrap();
        let mut ep = w.episode("e").unwrap();
        assert!(ep.write_frame("front", 0, 0, &frame(5, 3, 0)).is_err());
        ep.write_frame("front", 1, 0, &frame(4, 3, 0)).unwrap();
        assert!(ep.write_frame("front", 1, 0, &frame(4, 3, 0)).is_err());
        assert!(ep.write_frame("back", 2, 0, &frame(4, 3, 0)).is_err());
        assert!(ep.write_step(&labelled_step(&spec, 1, false)).is_err());
        assert!(w.episode("a/b").is_err());
    }

    /// Applies `corrupt` to a fresh valid dataset and checks the reader names `file`.
    fn refuses(corrupt: impl FnOnce(&Path), file: &str) {
        let dir = tempfile::tempdir().unwrap();
        write_small(dir.path());
        corrupt(dir.path());
        let result = Dataset::open(dir.path()).and_then(|ds| {
            for s in ds.steps(0) {
                s?;
            }
            Ok(())
        });
        let err = result.expect_err("corrupt dataset accepted");
        let msg = err.to_string();
        assert!(msg.contains(file), "error {msg:?} does not name {file}");
    }

    #[test]
    fn a_path_that_is_no_dataset_is_named_as_such() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("notes.txt");
        std::fs::write(&file, "x").unwrap();
        for (path, says) in [
            (
                dir.path().to_owned(),
                "not a dataset: the folder has no dataset.toml",
            ),
            (dir.path().join("missing"), "no such dataset folder"),
            (file, "not a dataset: a dataset is a folder"),
        ] {
            let msg = Dataset::open(&path).unwrap_err().to_string();
            let named = format!(": {}", path.display());
            assert!(msg.starts_with(says) && msg.ends_with(&named), "{msg}");
        }
    }

    #[test]
    fn reader_refuses_corrupt_or_missing_files() {
        refuses(
            |r| std::fs::remove_file(r.join(MANIFEST)).unwrap(),
            "dataset.toml",
        );
        refuses(
            |r| std::fs::write(r.join(MANIFEST), "format = [").unwrap(),
            "dataset.toml",
        );
        refuses(
            |r| {
                let p = r.join(MANIFEST);
                let t = std::fs::read_to_string(&p)
                    .unwrap()
                    .replace("window = 5", "window = 4");
                std::fs::write(p, t).unwrap();
            },
            "dataset.toml",
        );
        refuses(
            |r| {
                let p = r.join(MANIFEST);
                let t = std::fs::read_to_string(&p)
                    .unwrap()
                    .replace("format_version = 1", "format_version = 9");
                std::fs::write(p, t).unwrap();
            },
            "dataset.toml",
        );
        refuses(
            |r| std::fs::remove_dir_all(r.join("episodes/ep000000")).unwrap(),
            "ep000000",
        );
        refuses(
            |r| std::fs::remove_file(r.join("episodes/ep000000/labels.jsonl")).unwrap(),
            "labels.jsonl",
        );
        refuses(
            |r| std::fs::write(r.join("episodes/ep000000/labels.jsonl"), "{\"step\": 0,").unwrap(),
            "labels.jsonl",
        );
        refuses(
            |r| {
                let p = r.join("episodes/ep000000/labels.jsonl");
                let t = std::fs::read_to_string(&p)
                    .unwrap()
                    .replace("\"in_front\"", "\"on_moon\"");
                std::fs::write(p, t).unwrap();
            },
            "labels.jsonl",
        );
        refuses(
            |r| std::fs::remove_file(r.join("episodes/ep000000/side/index.csv")).unwrap(),
            "side/index.csv",
        );
        refuses(
            |r| {
                let p = r.join("episodes/ep000000/front/index.csv");
                let t = std::fs::read_to_string(&p)
                    .unwrap()
                    .replace("0,0,", "0,zero,");
                std::fs::write(p, t).unwrap();
            },
            "front/index.csv",
        );
        refuses(
            |r| {
                let p = r.join("episodes/ep000000/front/index.csv");
                let t = std::fs::read_to_string(&p)
                    .unwrap()
                    .replace("rgb/000002.png", "../../x.png");
                std::fs::write(p, t).unwrap();
            },
            "front/index.csv",
        );
        refuses(
            |r| std::fs::remove_file(r.join("episodes/ep000000/top/depth/000001.png")).unwrap(),
            "top/depth/000001.png",
        );
        refuses(
            |r| {
                std::fs::write(r.join("episodes/ep000000/top/rgb/000002.png"), b"not a png")
                    .unwrap()
            },
            "top/rgb/000002.png",
        );
        refuses(
            |r| {
                // A valid PNG of the wrong kind: rgb where 16-bit depth is expected.
                let src = r.join("episodes/ep000000/top/rgb/000002.png");
                std::fs::copy(src, r.join("episodes/ep000000/top/depth/000002.png")).unwrap();
            },
            "top/depth/000002.png",
        );
        refuses(
            |r| {
                let p = r.join("episodes/ep000000/front/rgb/000000.png");
                let bytes = std::fs::read(&p).unwrap();
                std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
            },
            "front/rgb/000000.png",
        );
    }

    #[test]
    fn frame_accessors() {
        let f = frame(4, 3, 0);
        assert_eq!(f.depth_m(1, 0), Some(1.0));
        assert_eq!(f.depth_m(0, 0), None);
        assert_eq!(f.depth_m(4, 0), None);
        assert_eq!(f.rgb_at(9, 0), [0, 0, 0]);
        assert_eq!(f.rgb_at(0, 0), [0, 7, 14]);
    }
}
