//! A minimal binding to Intel RealSense's librealsense2 C API, loaded at run time, so that
//! building needs nothing: devices (name, serial), a pipeline streaming colour RGB8 and depth Z16,
//! depth aligned to colour, frames with their data, size, stride, stamp and intrinsics, and the
//! device's depth scale.
//!
//! Written against the headers of librealsense 2.59 (API version 2.59.1, the `pyrealsense2`
//! 2.59.1.11053 wheel that `scripts/setup-realsense.sh` unpacks). The library is looked for, in
//! order, at a path given by the caller (a flag), `REALSENSE_DYLIB_PATH`, the project cache
//! (`$MVSA_CACHE_DIR/realsense/` or the workspace's `.cache/realsense/`), then the system's
//! `librealsense2.so.2.59` / `librealsense2.so` on the loader's search path.
//!
//! Every librealsense object is owned by one Rust value that releases it on drop; every call's
//! `rs2_error` becomes [`Error::Call`] naming the call.

mod ffi;

use std::ffi::{CStr, CString, c_char, c_int};
use std::path::{Path, PathBuf};
use std::ptr::{NonNull, null_mut};
use std::sync::Arc;

use ffi::{Api, Rs2Error};

/// The librealsense release the cache holds and the headers this binding follows.
pub const REALSENSE_VERSION: &str = "2.59.1";
/// `RS2_API_VERSION` of that release: major * 10000 + minor * 100 + patch. `rs2_create_context`
/// refuses a library of another major version or an older minor one.
pub const API_VERSION: i32 = 2 * 10000 + 59 * 100 + 1;
/// The library's file name in the cache.
pub const LIBRARY_FILE: &str = "librealsense2.so.2.59.1";
/// What a user runs to put the library in the cache.
pub const SETUP_COMMAND: &str = "bash scripts/setup-realsense.sh";
/// Names tried on the loader's search path when no file is found: an installed librealsense.
const SYSTEM_NAMES: [&str; 2] = ["librealsense2.so.2.59", "librealsense2.so"];
/// Libraries the cached copy needs, loaded from beside it first (see the setup script): libusb,
/// which the module names as a dependency, and inert stand-ins for the CPython symbols it refers
/// to. Only the stub goes in the global scope, where the module's references resolve.
const COMPANIONS: [(&str, bool); 2] = [("libusb-1.0.so.0", false), ("libmvsa-pystub.so", true)];

/// Why librealsense could not be loaded or a call failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(
        "librealsense2 not found; run `{SETUP_COMMAND}` or set REALSENSE_DYLIB_PATH (looked at: {})",
        .looked_at.join(", ")
    )]
    NotFound { looked_at: Vec<String> },
    #[error(
        "librealsense2 given by {source_name} does not exist; run `{SETUP_COMMAND}` or fix the path: {}",
        .path.display()
    )]
    GivenPathMissing {
        source_name: &'static str,
        path: PathBuf,
    },
    #[error(
        "cannot load librealsense2 (run `{SETUP_COMMAND}` for {REALSENSE_VERSION}): {reason}: {path}"
    )]
    Load { path: String, reason: String },
    #[error("{call}: {message}")]
    Call { call: &'static str, message: String },
    #[error("no RealSense device found")]
    NoDevice,
    #[error("no RealSense device has serial number {serial} (connected: {connected})")]
    NoSuchDevice { serial: String, connected: String },
    #[error("unexpected frame from the pipeline: {0}")]
    Frame(String),
}

/// The environment variables [`locate`] reads, taken apart so tests can vary them.
#[derive(Debug, Clone, Default)]
pub struct LookupEnv {
    /// `REALSENSE_DYLIB_PATH`: the library file itself.
    pub dylib_path: Option<PathBuf>,
    /// `MVSA_CACHE_DIR`: the project cache, in place of the workspace's `.cache`.
    pub cache_dir: Option<PathBuf>,
}

impl LookupEnv {
    /// The process's own environment; empty values count as unset.
    pub fn from_process() -> Self {
        let var = |name: &str| {
            std::env::var_os(name)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
        };
        Self {
            dylib_path: var("REALSENSE_DYLIB_PATH"),
            cache_dir: var("MVSA_CACHE_DIR"),
        }
    }

    /// Where the setup script puts the library.
    pub fn cache_path(&self) -> PathBuf {
        let cache = self.cache_dir.clone().unwrap_or_else(|| {
            let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
            crate_dir.parent().unwrap_or(crate_dir).join(".cache")
        });
        cache.join("realsense").join(LIBRARY_FILE)
    }
}

/// Where the library will be loaded from: a file, or a name for the system loader.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    File(PathBuf),
    System,
}

/// Finds the library file: `explicit` first, then `REALSENSE_DYLIB_PATH`, then the cache; a
/// path that was given but does not exist is an error even when the cache has a copy.
pub fn locate(explicit: Option<&Path>, env: &LookupEnv) -> Result<Location, Error> {
    let given = |path: &Path, source_name| {
        if path.is_file() {
            Ok(Location::File(path.to_path_buf()))
        } else {
            Err(Error::GivenPathMissing {
                source_name,
                path: path.to_path_buf(),
            })
        }
    };
    if let Some(path) = explicit {
        return given(path, "the command line");
    }
    if let Some(path) = &env.dylib_path {
        return given(path, "REALSENSE_DYLIB_PATH");
    }
    let cache = env.cache_path();
    Ok(if cache.is_file() {
        Location::File(cache)
    } else {
        Location::System
    })
}

struct Loaded {
    api: Api,
    path: String,
    // Kept loaded for as long as `api`'s pointers may be called; dropped after it.
    _libs: Vec<libloading::os::unix::Library>,
}

impl Loaded {
    /// Turns a call's error out-parameter into a result, freeing the error object.
    fn check(&self, call: &'static str, err: *mut Rs2Error) -> Result<(), Error> {
        if err.is_null() {
            return Ok(());
        }
        // SAFETY: `err` was just set by the library and is freed once, here; the message it
        // points to is copied before the free.
        let message = unsafe {
            let message = cstr((self.api.rs2_get_error_message)(err));
            (self.api.rs2_free_error)(err);
            message
        };
        Err(Error::Call { call, message })
    }
}

/// Copies a C string the library returned; null reads as empty.
///
/// # Safety
/// `p` is null or a NUL-terminated string valid for the duration of the call.
unsafe fn cstr(p: *const c_char) -> String {
    if p.is_null() {
        return String::new();
    }
    // SAFETY: non-null and NUL-terminated per the caller.
    unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
}

/// Calls `api.$f(args.., &mut err)` and checks `err`, naming `$f` in the error.
macro_rules! rs2 {
    ($lib:expr, $f:ident($($arg:expr),* $(,)?)) => {{
        let lib: &Loaded = &$lib;
        let mut err: *mut Rs2Error = null_mut();
        // SAFETY: `$f` was resolved from librealsense with its header's signature (ffi.rs), the
        // library stays loaded while `lib` lives, and every handle passed is a live object owned
        // by the caller (a `Handle` or a borrowed frame), per the header's contract for `$f`.
        let out = unsafe { (lib.api.$f)($($arg,)* &mut err) };
        lib.check(stringify!($f), err).map(|()| out)
    }};
}

/// One librealsense object, released with its `rs2_delete_*` / `rs2_release_*` on drop.
struct Handle<T> {
    ptr: NonNull<T>,
    release: unsafe extern "C" fn(*mut T),
    lib: Arc<Loaded>,
}

// SAFETY: librealsense objects are reference-counted C++ objects with no thread affinity; a
// handle is used from one thread at a time (it is not `Sync`), and moving it moves ownership.
unsafe impl<T> Send for Handle<T> {}

impl<T> Handle<T> {
    fn new(
        lib: &Arc<Loaded>,
        call: &'static str,
        ptr: *mut T,
        release: unsafe extern "C" fn(*mut T),
    ) -> Result<Self, Error> {
        let ptr = NonNull::new(ptr).ok_or_else(|| Error::Call {
            call,
            message: "returned null".into(),
        })?;
        Ok(Self {
            ptr,
            release,
            lib: lib.clone(),
        })
    }

    fn get(&self) -> *mut T {
        self.ptr.as_ptr()
    }

    /// Gives up ownership (to a call that takes it, such as `rs2_process_frame`).
    fn into_raw(self) -> *mut T {
        let ptr = self.ptr.as_ptr();
        std::mem::forget(self);
        ptr
    }
}

impl<T> Drop for Handle<T> {
    fn drop(&mut self) {
        // SAFETY: the handle owns the object, which nothing else releases; `release` is the
        // header's matching release function.
        unsafe { (self.release)(self.ptr.as_ptr()) };
    }
}

/// The loaded library.
#[derive(Clone)]
pub struct Library {
    lib: Arc<Loaded>,
}

impl std::fmt::Debug for Library {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Library")
            .field("path", &self.lib.path)
            .finish_non_exhaustive()
    }
}

impl Library {
    /// Loads librealsense from `explicit`, `REALSENSE_DYLIB_PATH`, the cache or the system.
    pub fn load(explicit: Option<&Path>) -> Result<Self, Error> {
        Self::load_with(explicit, &LookupEnv::from_process())
    }

    /// [`Library::load`] with the environment given.
    pub fn load_with(explicit: Option<&Path>, env: &LookupEnv) -> Result<Self, Error> {
        match locate(explicit, env)? {
            Location::File(path) => Self::open_file(&path),
            Location::System => {
                let mut looked_at = vec![env.cache_path().display().to_string()];
                for name in SYSTEM_NAMES {
                    // SAFETY: as in `open_file`: a library installed under librealsense's own
                    // name is librealsense.
                    let opened = unsafe { open(name.as_ref(), false) };
                    match opened {
                        Ok(lib) => return Self::finish(name.to_string(), vec![lib]),
                        Err(e) => looked_at.push(format!("{name} ({e})")),
                    }
                }
                Err(Error::NotFound { looked_at })
            }
        }
    }

    fn open_file(path: &Path) -> Result<Self, Error> {
        let load_err = |reason: String| Error::Load {
            path: path.display().to_string(),
            reason,
        };
        let mut libs = Vec::new();
        let dir = path.parent().unwrap_or(Path::new("."));
        for (name, global) in COMPANIONS {
            let companion = dir.join(name);
            if companion.is_file() {
                // SAFETY: these are the setup script's own files (libusb, an object-only stub):
                // loading them runs no code but libusb's initialisers.
                let lib = unsafe { open(companion.as_os_str(), global) }
                    .map_err(|e| load_err(format!("{name}: {e}")))?;
                libs.push(lib);
            }
        }
        // SAFETY: the file is librealsense (the cache's copy or one the user named); loading
        // runs its static initialisers, which is what loading it means.
        let main = unsafe { open(path.as_os_str(), false) }.map_err(|e| load_err(e.to_string()))?;
        libs.push(main);
        Self::finish(path.display().to_string(), libs)
    }

    fn finish(path: String, libs: Vec<libloading::os::unix::Library>) -> Result<Self, Error> {
        let main = libs.last().ok_or_else(|| Error::Load {
            path: path.clone(),
            reason: "nothing loaded".into(),
        })?;
        // SAFETY: `main` is librealsense 2.x, whose symbols have ffi.rs's signatures; `libs` is
        // kept in `Loaded` beside the table, so the library outlives it.
        let api = unsafe { Api::resolve(main) }.map_err(|(name, e)| Error::Load {
            path: path.clone(),
            reason: format!("missing {name} (not librealsense2?): {e}"),
        })?;
        Ok(Self {
            lib: Arc::new(Loaded {
                api,
                path,
                _libs: libs,
            }),
        })
    }

    /// Where the library was loaded from.
    pub fn path(&self) -> &str {
        &self.lib.path
    }

    /// The library's own `RS2_API_VERSION`, e.g. 25901 for 2.59.1.
    pub fn api_version(&self) -> Result<i32, Error> {
        rs2!(self.lib, rs2_get_api_version())
    }

    /// The library's names for the enum values this crate uses, in the order stream depth,
    /// stream colour, format Z16, format RGB8, camera info name, camera info serial, extension
    /// depth sensor: lets a test check the transcribed values against the library.
    pub fn enum_names(&self) -> Vec<String> {
        let api = &self.lib.api;
        let names = [
            (api.rs2_stream_to_string, ffi::RS2_STREAM_DEPTH),
            (api.rs2_stream_to_string, ffi::RS2_STREAM_COLOR),
            (api.rs2_format_to_string, ffi::RS2_FORMAT_Z16),
            (api.rs2_format_to_string, ffi::RS2_FORMAT_RGB8),
            (api.rs2_camera_info_to_string, ffi::RS2_CAMERA_INFO_NAME),
            (
                api.rs2_camera_info_to_string,
                ffi::RS2_CAMERA_INFO_SERIAL_NUMBER,
            ),
            (
                api.rs2_extension_type_to_string,
                ffi::RS2_EXTENSION_DEPTH_SENSOR,
            ),
        ];
        names
            .iter()
            // SAFETY: the `*_to_string` functions take any enum value and return a static string.
            .map(|(f, v)| unsafe { cstr(f(*v)) })
            .collect()
    }

    /// Creates a context (the device hub), asking for [`API_VERSION`].
    pub fn context(&self) -> Result<Context, Error> {
        let ptr = rs2!(self.lib, rs2_create_context(API_VERSION))?;
        Ok(Context {
            ctx: Handle::new(
                &self.lib,
                "rs2_create_context",
                ptr,
                self.lib.api.rs2_delete_context,
            )?,
        })
    }
}

/// # Safety
/// `name` must be a library whose initialisers are safe to run.
unsafe fn open(
    name: &std::ffi::OsStr,
    global: bool,
) -> Result<libloading::os::unix::Library, libloading::Error> {
    use libloading::os::unix::{RTLD_GLOBAL, RTLD_LOCAL, RTLD_NOW};
    let scope = if global { RTLD_GLOBAL } else { RTLD_LOCAL };
    // SAFETY: per the caller.
    unsafe { libloading::os::unix::Library::open(Some(name), RTLD_NOW | scope) }
}

/// A connected device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    pub name: String,
    pub serial: String,
}

/// What to stream: colour RGB8 and depth Z16, both at this size and rate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamRequest {
    /// The device's serial number; `None` takes the first device.
    pub serial: Option<String>,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

/// A librealsense context.
pub struct Context {
    ctx: Handle<ffi::Rs2Context>,
}

impl std::fmt::Debug for Context {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Context").finish_non_exhaustive()
    }
}

fn to_int(v: u32, what: &str) -> Result<c_int, Error> {
    c_int::try_from(v).map_err(|_| Error::Frame(format!("{what} {v} is out of range")))
}

impl Context {
    /// The connected devices, in librealsense's order.
    pub fn devices(&self) -> Result<Vec<DeviceInfo>, Error> {
        let lib = &self.ctx.lib;
        let list = rs2!(lib, rs2_query_devices(self.ctx.get()))?;
        let list = Handle::new(
            lib,
            "rs2_query_devices",
            list,
            lib.api.rs2_delete_device_list,
        )?;
        let count = rs2!(lib, rs2_get_device_count(list.get()))?;
        let mut devices = Vec::new();
        for i in 0..count {
            let dev = rs2!(lib, rs2_create_device(list.get(), i))?;
            let dev = Handle::new(lib, "rs2_create_device", dev, lib.api.rs2_delete_device)?;
            let info = |what| -> Result<String, Error> {
                if rs2!(lib, rs2_supports_device_info(dev.get(), what))? == 0 {
                    return Ok(String::new());
                }
                let s = rs2!(lib, rs2_get_device_info(dev.get(), what))?;
                // SAFETY: the string belongs to the device, alive here.
                Ok(unsafe { cstr(s) })
            };
            devices.push(DeviceInfo {
                name: info(ffi::RS2_CAMERA_INFO_NAME)?,
                serial: info(ffi::RS2_CAMERA_INFO_SERIAL_NUMBER)?,
            });
        }
        Ok(devices)
    }

    /// Starts a pipeline on the requested device with colour RGB8 and depth Z16, depth aligned
    /// to colour. Fails with [`Error::NoDevice`] when nothing is connected.
    pub fn start(&self, request: &StreamRequest) -> Result<Pipeline, Error> {
        let lib = &self.ctx.lib;
        let devices = self.devices()?;
        let device = match &request.serial {
            None => devices.first().ok_or(Error::NoDevice)?,
            Some(serial) => {
                if devices.is_empty() {
                    return Err(Error::NoDevice);
                }
                devices
                    .iter()
                    .find(|d| &d.serial == serial)
                    .ok_or_else(|| Error::NoSuchDevice {
                        serial: serial.clone(),
                        connected: devices
                            .iter()
                            .map(|d| format!("{} {}", d.name, d.serial))
                            .collect::<Vec<_>>()
                            .join(", "),
                    })?
            }
        };
        let (w, h, fps) = (
            to_int(request.width, "width")?,
            to_int(request.height, "height")?,
            to_int(request.fps, "fps")?,
        );
        let config = rs2!(lib, rs2_create_config())?;
        let config = Handle::new(lib, "rs2_create_config", config, lib.api.rs2_delete_config)?;
        for (stream, format) in [
            (ffi::RS2_STREAM_COLOR, ffi::RS2_FORMAT_RGB8),
            (ffi::RS2_STREAM_DEPTH, ffi::RS2_FORMAT_Z16),
        ] {
            // Index -1: any stream of that kind.
            rs2!(
                lib,
                rs2_config_enable_stream(config.get(), stream, -1, w, h, format, fps)
            )?;
        }
        let serial = CString::new(device.serial.as_str())
            .map_err(|_| Error::Frame(format!("serial {:?} holds a NUL", device.serial)))?;
        rs2!(lib, rs2_config_enable_device(config.get(), serial.as_ptr()))?;

        let pipe = rs2!(lib, rs2_create_pipeline(self.ctx.get()))?;
        let pipe = Handle::new(
            lib,
            "rs2_create_pipeline",
            pipe,
            lib.api.rs2_delete_pipeline,
        )?;
        let profile = rs2!(
            lib,
            rs2_pipeline_start_with_config(pipe.get(), config.get())
        )?;
        let profile = Handle::new(
            lib,
            "rs2_pipeline_start_with_config",
            profile,
            lib.api.rs2_delete_pipeline_profile,
        )?;
        // From here the pipeline streams: `Pipeline`'s drop stops it on any early return.
        let align = rs2!(lib, rs2_create_align(ffi::RS2_STREAM_COLOR))?;
        let queue = rs2!(lib, rs2_create_frame_queue(1))?;
        let mut pipeline = Pipeline {
            pipe,
            profile,
            align: Handle::new(
                lib,
                "rs2_create_align",
                align,
                lib.api.rs2_delete_processing_block,
            )?,
            queue: Handle::new(
                lib,
                "rs2_create_frame_queue",
                queue,
                lib.api.rs2_delete_frame_queue,
            )?,
            device: device.clone(),
            depth_scale_m: 0.0,
            _ctx: self.ctx.lib.clone(),
        };
        rs2!(
            lib,
            rs2_start_processing_queue(pipeline.align.get(), pipeline.queue.get())
        )?;
        pipeline.depth_scale_m = pipeline.read_depth_scale()?;
        Ok(pipeline)
    }
}

/// A started pipeline; stopped and released on drop.
pub struct Pipeline {
    pipe: Handle<ffi::Rs2Pipeline>,
    profile: Handle<ffi::Rs2PipelineProfile>,
    align: Handle<ffi::Rs2ProcessingBlock>,
    queue: Handle<ffi::Rs2FrameQueue>,
    device: DeviceInfo,
    depth_scale_m: f32,
    _ctx: Arc<Loaded>,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("device", &self.device)
            .field("depth_scale_m", &self.depth_scale_m)
            .finish_non_exhaustive()
    }
}

impl Pipeline {
    /// The device streaming.
    pub fn device(&self) -> &DeviceInfo {
        &self.device
    }

    /// Metres per depth unit (0.001 on D400 cameras).
    pub fn depth_scale_m(&self) -> f32 {
        self.depth_scale_m
    }

    fn read_depth_scale(&self) -> Result<f32, Error> {
        let lib = &self.pipe.lib;
        let dev = rs2!(lib, rs2_pipeline_profile_get_device(self.profile.get()))?;
        let dev = Handle::new(
            lib,
            "rs2_pipeline_profile_get_device",
            dev,
            lib.api.rs2_delete_device,
        )?;
        let sensors = rs2!(lib, rs2_query_sensors(dev.get()))?;
        let sensors = Handle::new(
            lib,
            "rs2_query_sensors",
            sensors,
            lib.api.rs2_delete_sensor_list,
        )?;
        for i in 0..rs2!(lib, rs2_get_sensors_count(sensors.get()))? {
            let s = rs2!(lib, rs2_create_sensor(sensors.get(), i))?;
            let s = Handle::new(lib, "rs2_create_sensor", s, lib.api.rs2_delete_sensor)?;
            if rs2!(
                lib,
                rs2_is_sensor_extendable_to(s.get(), ffi::RS2_EXTENSION_DEPTH_SENSOR)
            )? != 0
            {
                return rs2!(lib, rs2_get_depth_scale(s.get()));
            }
        }
        Err(Error::Frame(format!(
            "device {} has no depth sensor",
            self.device.serial
        )))
    }

    /// Waits up to `timeout_ms` for the next frame set and aligns its depth to colour;
    /// `Ok(None)` on time-out.
    pub fn wait(&mut self, timeout_ms: u32) -> Result<Option<FrameSet>, Error> {
        let lib = self.pipe.lib.clone();
        let mut raw = null_mut();
        let got = rs2!(
            lib,
            rs2_pipeline_try_wait_for_frames(self.pipe.get(), &mut raw, timeout_ms)
        )?;
        if got == 0 || raw.is_null() {
            return Ok(None);
        }
        let frames = Handle::new(
            &lib,
            "rs2_pipeline_try_wait_for_frames",
            raw,
            lib.api.rs2_release_frame,
        )?;
        // The block takes the reference and puts the aligned set on the queue before returning.
        rs2!(lib, rs2_process_frame(self.align.get(), frames.into_raw()))?;
        let mut aligned = null_mut();
        if rs2!(lib, rs2_poll_for_frame(self.queue.get(), &mut aligned))? == 0 || aligned.is_null()
        {
            return Err(Error::Frame("alignment produced no frame set".into()));
        }
        let aligned = Handle::new(
            &lib,
            "rs2_poll_for_frame",
            aligned,
            lib.api.rs2_release_frame,
        )?;
        FrameSet::split(&lib, &aligned).map(Some)
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        // A failure to stop (a device already gone) leaves nothing to do but release.
        let _ = rs2!(self.pipe.lib, rs2_pipeline_stop(self.pipe.get()));
    }
}

/// A colour frame and its aligned depth frame.
#[derive(Debug)]
pub struct FrameSet {
    pub color: VideoFrame,
    pub depth: VideoFrame,
}

impl FrameSet {
    fn split(lib: &Arc<Loaded>, set: &Handle<ffi::Rs2Frame>) -> Result<Self, Error> {
        let (mut color, mut depth) = (None, None);
        for i in 0..rs2!(lib, rs2_embedded_frames_count(set.get()))? {
            let f = rs2!(lib, rs2_extract_frame(set.get(), i))?;
            let f = Handle::new(lib, "rs2_extract_frame", f, lib.api.rs2_release_frame)?;
            let frame = VideoFrame::read(f)?;
            match (frame.stream, frame.format) {
                (ffi::RS2_STREAM_COLOR, ffi::RS2_FORMAT_RGB8) => color = Some(frame),
                (ffi::RS2_STREAM_DEPTH, ffi::RS2_FORMAT_Z16) => depth = Some(frame),
                _ => {}
            }
        }
        match (color, depth) {
            (Some(color), Some(depth)) => Ok(Self { color, depth }),
            (c, d) => {
                let missing: Vec<&str> = [(c.is_none(), "colour RGB8"), (d.is_none(), "depth Z16")]
                    .iter()
                    .filter(|(absent, _)| *absent)
                    .map(|(_, name)| *name)
                    .collect();
                Err(Error::Frame(format!(
                    "frame set lacks {}",
                    missing.join(" and ")
                )))
            }
        }
    }
}

/// The intrinsics of a frame's stream (`rs2_intrinsics`): pixels, principal point and focal
/// lengths in pixels, the distortion model's number and coefficients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub ppx: f32,
    pub ppy: f32,
    pub fx: f32,
    pub fy: f32,
    pub model: i32,
    pub coeffs: [f32; 5],
}

/// One video frame, held until dropped.
pub struct VideoFrame {
    frame: Handle<ffi::Rs2Frame>,
    stream: c_int,
    format: c_int,
    pub width: u32,
    pub height: u32,
    pub stride_bytes: usize,
    /// The device's stamp in ms (not the host clock).
    pub timestamp_ms: f64,
    data: *const u8,
    len: usize,
}

impl std::fmt::Debug for VideoFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoFrame")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("stride_bytes", &self.stride_bytes)
            .field("timestamp_ms", &self.timestamp_ms)
            .finish_non_exhaustive()
    }
}

// SAFETY: `data` points into the frame `frame` owns (which is `Send`); it is only read.
unsafe impl Send for VideoFrame {}

impl VideoFrame {
    fn read(frame: Handle<ffi::Rs2Frame>) -> Result<Self, Error> {
        let lib = frame.lib.clone();
        let f = frame.get();
        let profile = rs2!(lib, rs2_get_frame_stream_profile(f))?;
        let (mut stream, mut format, mut index, mut uid, mut fps) = (0, 0, 0, 0, 0);
        rs2!(
            lib,
            rs2_get_stream_profile_data(
                profile,
                &mut stream,
                &mut format,
                &mut index,
                &mut uid,
                &mut fps
            )
        )?;
        let dim = |v: c_int, what| {
            usize::try_from(v).map_err(|_| Error::Frame(format!("negative {what} {v}")))
        };
        let width = dim(rs2!(lib, rs2_get_frame_width(f))?, "width")?;
        let height = dim(rs2!(lib, rs2_get_frame_height(f))?, "height")?;
        let stride_bytes = dim(rs2!(lib, rs2_get_frame_stride_in_bytes(f))?, "stride")?;
        let len = dim(rs2!(lib, rs2_get_frame_data_size(f))?, "data size")?;
        let timestamp_ms = rs2!(lib, rs2_get_frame_timestamp(f))?;
        let data = rs2!(lib, rs2_get_frame_data(f))?.cast::<u8>();
        if data.is_null() || len < stride_bytes * height {
            return Err(Error::Frame(format!(
                "{len} bytes for {height} rows of {stride_bytes}"
            )));
        }
        Ok(Self {
            frame,
            stream,
            format,
            width: width as u32,
            height: height as u32,
            stride_bytes,
            timestamp_ms,
            data,
            len,
        })
    }

    /// The frame's bytes: `height` rows of `stride_bytes`, RGB8 or little-endian u16 depth.
    pub fn data(&self) -> &[u8] {
        // SAFETY: `data` and `len` come from the library for this frame, which `self.frame`
        // keeps alive (and unmodified) at least as long as the borrow of `self`.
        unsafe { std::slice::from_raw_parts(self.data, self.len) }
    }

    /// The intrinsics of the frame's stream (for aligned depth: the colour camera's).
    pub fn intrinsics(&self) -> Result<Intrinsics, Error> {
        let lib = &self.frame.lib;
        let profile = rs2!(lib, rs2_get_frame_stream_profile(self.frame.get()))?;
        let mut i = ffi::Rs2Intrinsics::default();
        rs2!(lib, rs2_get_video_stream_intrinsics(profile, &mut i))?;
        Ok(Intrinsics {
            width: i.width.max(0) as u32,
            height: i.height.max(0) as u32,
            ppx: i.ppx,
            ppy: i.ppy,
            fx: i.fx,
            fy: i.fy,
            model: i.model,
            coeffs: i.coeffs,
        })
    }
}
