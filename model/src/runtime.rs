//! Finding and loading the ONNX Runtime shared library, and opening sessions on it.
//!
//! The library is `libonnxruntime.so.1.31.1` from the PyPI `onnxruntime` wheel, fetched by
//! `scripts/setup-ort.sh` into the project's `.cache/onnxruntime/`. A binary looks, in order, at
//! the path it was given (a flag), `ORT_DYLIB_PATH`, `$MVSA_CACHE_DIR/onnxruntime/`, the
//! workspace's `.cache/onnxruntime/`, and beside its own executable.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;

/// The ONNX Runtime release `ort` 2.0.0-rc.15 is built against.
pub const ORT_VERSION: &str = "1.31.1";
/// The library's file name inside the wheel and in the cache.
pub const ORT_LIBRARY_FILE: &str = "libonnxruntime.so.1.31.1";
/// What a user runs to put the library in the cache.
pub const SETUP_COMMAND: &str = "bash scripts/setup-ort.sh";

/// Why ONNX Runtime or a model could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(
        "onnx runtime library not found; run `{SETUP_COMMAND}` or set ORT_DYLIB_PATH (looked in: {})",
        display_paths(.searched)
    )]
    NotFound { searched: Vec<PathBuf> },
    #[error(
        "onnx runtime library given by {source_name} does not exist; run `{SETUP_COMMAND}` or fix the path: {}",
        .path.display()
    )]
    GivenPathMissing {
        source_name: &'static str,
        path: PathBuf,
    },
    #[error("failed to load the onnx runtime library (is it ONNX Runtime {ORT_VERSION}?): {reason}: {}", .path.display())]
    Load { path: PathBuf, reason: String },
    #[error(
        "onnx runtime was already loaded from another library in this process: {}",
        .loaded.display()
    )]
    AlreadyLoaded { loaded: PathBuf },
    #[error("onnx runtime: {0}")]
    Ort(String),
    #[error("failed to load onnx model: {reason}: {}", .path.display())]
    Model { path: PathBuf, reason: String },
}

fn display_paths(paths: &[PathBuf]) -> String {
    let shown: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
    shown.join(", ")
}

impl<T> From<ort::Error<T>> for RuntimeError {
    fn from(e: ort::Error<T>) -> Self {
        Self::Ort(e.to_string())
    }
}

/// The environment variables [`locate`] reads, taken apart so tests can vary them.
#[derive(Debug, Clone, Default)]
pub struct LookupEnv {
    /// `ORT_DYLIB_PATH`: the library file itself.
    pub ort_dylib_path: Option<PathBuf>,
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
            ort_dylib_path: var("ORT_DYLIB_PATH"),
            cache_dir: var("MVSA_CACHE_DIR"),
        }
    }

    /// Where the library may be, in the order tried, when no file is named explicitly.
    pub fn search_paths(&self) -> Vec<PathBuf> {
        // The workspace this binary was built from is where the setup script puts it.
        let cache = self.cache_dir.clone().unwrap_or_else(|| {
            let model_crate = Path::new(env!("CARGO_MANIFEST_DIR"));
            model_crate.parent().unwrap_or(model_crate).join(".cache")
        });
        let mut paths = vec![cache.join("onnxruntime").join(ORT_LIBRARY_FILE)];
        if let Some(exe_dir) = std::env::current_exe()
            .ok()
            .and_then(|e| e.parent().map(Path::to_path_buf))
        {
            paths.push(exe_dir.join(ORT_LIBRARY_FILE));
            paths.push(exe_dir.join("../lib").join(ORT_LIBRARY_FILE));
        }
        paths
    }
}

/// Finds the library: `explicit` (a flag) first, then `ORT_DYLIB_PATH`, then the cache.
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf, RuntimeError> {
    locate_with(explicit, &LookupEnv::from_process())
}

/// [`locate`] with the environment given.
///
/// A path that was given but does not exist is an error even when the cache has a copy, so a
/// typo in a deployment is not papered over.
pub fn locate_with(explicit: Option<&Path>, env: &LookupEnv) -> Result<PathBuf, RuntimeError> {
    if let Some(path) = explicit {
        return exists_or(path, "the command line");
    }
    if let Some(path) = &env.ort_dylib_path {
        return exists_or(path, "ORT_DYLIB_PATH");
    }
    let searched = env.search_paths();
    searched
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or(RuntimeError::NotFound { searched })
}

fn exists_or(path: &Path, source_name: &'static str) -> Result<PathBuf, RuntimeError> {
    if path.is_file() {
        Ok(path.to_path_buf())
    } else {
        Err(RuntimeError::GivenPathMissing {
            source_name,
            path: path.to_path_buf(),
        })
    }
}

struct Loaded {
    path: PathBuf,
    env: Environment,
}

static LOADED: OnceLock<Loaded> = OnceLock::new();
static INIT: Mutex<()> = Mutex::new(());

/// Loads ONNX Runtime once per process and returns its environment.
///
/// Later calls return the same environment; one naming a different library is refused, since a
/// process can hold only one.
pub fn environment(explicit: Option<&Path>) -> Result<&'static Environment, RuntimeError> {
    if let Some(loaded) = LOADED.get() {
        return check_same(loaded, explicit);
    }
    let _guard = INIT
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some(loaded) = LOADED.get() {
        return check_same(loaded, explicit);
    }
    let path = locate(explicit)?;
    // `ort` panics rather than returning an error when the library lacks the API version it
    // needs (an older ONNX Runtime); turn that into an error naming the file.
    let built = std::panic::catch_unwind(|| -> Result<Environment, RuntimeError> {
        let builder = ort::init_from(&path).map_err(|e| RuntimeError::Load {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        Ok(builder.with_name("mvsa").build()?)
    })
    .map_err(|panic| RuntimeError::Load {
        path: path.clone(),
        reason: panic_message(&panic),
    })??;
    tracing::info!(path = %path.display(), "loaded onnx runtime");
    let loaded = LOADED.get_or_init(|| Loaded { path, env: built });
    Ok(&loaded.env)
}

fn check_same(
    loaded: &'static Loaded,
    explicit: Option<&Path>,
) -> Result<&'static Environment, RuntimeError> {
    match explicit {
        Some(path) if !same_file(path, &loaded.path) => Err(RuntimeError::AlreadyLoaded {
            loaded: loaded.path.clone(),
        }),
        _ => Ok(&loaded.env),
    }
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
        .unwrap_or_else(|| "onnx runtime panicked while loading".to_owned())
}

/// Graph optimisation for a session; parity tests run both ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Optimization {
    Disabled,
    All,
}

/// Options for [`open_session`].
#[derive(Debug, Clone, Copy)]
pub struct SessionOptions {
    pub optimization: Optimization,
    /// Threads ONNX Runtime may use inside one operator.
    pub intra_threads: usize,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            optimization: Optimization::All,
            intra_threads: 1,
        }
    }
}

/// Opens an ONNX model file on the process's ONNX Runtime.
pub fn open_session(
    env: &Environment,
    model: &Path,
    options: SessionOptions,
) -> Result<Session, RuntimeError> {
    let model_err = |reason: String| RuntimeError::Model {
        path: model.to_path_buf(),
        reason,
    };
    if !model.is_file() {
        return Err(model_err("no such file".into()));
    }
    let level = match options.optimization {
        Optimization::Disabled => GraphOptimizationLevel::Disable,
        Optimization::All => GraphOptimizationLevel::All,
    };
    Session::builder(env)
        .and_then(|b| b.with_optimization_level(level).map_err(Into::into))
        .and_then(|b| {
            b.with_intra_threads(options.intra_threads)
                .map_err(Into::into)
        })
        .and_then(|mut b| b.commit_from_file(model))
        .map_err(|e| model_err(e.to_string()))
}
