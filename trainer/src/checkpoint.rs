//! Trained weights on disk (burnpack) with what is needed to rebuild and re-export the network:
//! `<path>.bpk` holds the tensors, `<path>.json` the configuration, variant and training record.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::store::{BurnpackStore, ModuleSnapshot as _};
use burn::tensor::Device;
use mvsa_model::manifest::{TrainingInfo, Variant};
use serde::{Deserialize, Serialize};

use crate::nets::{MvsaNet, NetConfig};
use crate::train::TrainConfig;

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot write the checkpoint: {reason}: {}", .path.display())]
    Write { path: PathBuf, reason: String },
    #[error("cannot read the checkpoint: {reason}: {}", .path.display())]
    Read { path: PathBuf, reason: String },
    #[error("checkpoint weights do not fit the network (missing {missing:?}, unused {unused:?}): {}", .path.display())]
    Mismatch {
        path: PathBuf,
        missing: Vec<String>,
        unused: Vec<String>,
    },
}

/// The `.json` half of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Domain spec digest the network was trained for.
    pub spec_digest: String,
    pub config: NetConfig,
    pub variant: Variant,
    pub views: Vec<String>,
    pub seed: u64,
    pub depth_clip_m: f32,
    pub training: TrainingInfo,
    pub metrics: BTreeMap<String, f64>,
    /// The configuration it was trained with, so that `score --recalibrate-bn` re-estimates the
    /// batch norms as training did. Absent in checkpoints written before it was recorded
    /// (2026-12-20).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train: Option<TrainConfig>,
}

/// The two files of the checkpoint at `path`: `<path>.bpk` (weights) and `<path>.json`. The
/// suffixes are appended to the whole name, so `fold_0.3` and `fold_0.5` are two checkpoints;
/// a path naming either half (`ck.bpk`, `ck.json`) stands for the checkpoint `ck`.
pub(crate) fn paths(path: &Path) -> (PathBuf, PathBuf) {
    let stem = match path.extension().and_then(|e| e.to_str()) {
        Some("bpk" | "json") => path.with_extension(""),
        _ => path.to_owned(),
    };
    (
        crate::with_suffix(&stem, ".bpk"),
        crate::with_suffix(&stem, ".json"),
    )
}

/// Writes `net` and `meta` to `<path>.bpk` and `<path>.json`.
pub fn save(net: &MvsaNet, meta: &CheckpointMeta, path: &Path) -> Result<(), CheckpointError> {
    let (weights, json) = paths(path);
    let write_err = |path: &Path, reason: String| CheckpointError::Write {
        path: path.to_owned(),
        reason,
    };
    if let Some(dir) = weights.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| write_err(dir, e.to_string()))?;
    }
    // Each file whole or not at all: the weights are staged and synced, then renamed over the
    // old ones, then the metadata that describes them (`write_atomic`). A save that fails or is
    // stopped leaves a checkpoint already at `path` readable.
    crate::replace_atomically(&weights, |staged| {
        let mut store = BurnpackStore::from_file(staged)
            .auto_extension(false)
            .overwrite(true);
        net.save_into(&mut store).map_err(std::io::Error::other)
    })
    .map_err(|e| write_err(&weights, e.to_string()))?;
    let text = serde_json::to_string_pretty(meta).map_err(|e| write_err(&json, e.to_string()))?;
    crate::write_atomic(&json, text.as_bytes()).map_err(|e| write_err(&json, e.to_string()))
}

/// Reads a checkpoint written by [`save`] into a fresh network on the default device.
pub fn load(path: &Path) -> Result<(MvsaNet, CheckpointMeta), CheckpointError> {
    let (weights, json) = paths(path);
    let read_err = |path: &Path, reason: String| CheckpointError::Read {
        path: path.to_owned(),
        reason,
    };
    let text = std::fs::read_to_string(&json).map_err(|e| read_err(&json, e.to_string()))?;
    let meta: CheckpointMeta =
        serde_json::from_str(&text).map_err(|e| read_err(&json, e.to_string()))?;
    let mut net = MvsaNet::new(&meta.config, &Device::default());
    let mut store = BurnpackStore::from_file(&weights);
    let result = net
        .load_from(&mut store)
        .map_err(|e| read_err(&weights, e.to_string()))?;
    if !result.missing.is_empty() || !result.unused.is_empty() || !result.errors.is_empty() {
        return Err(CheckpointError::Mismatch {
            path: weights,
            missing: result.missing.into_iter().map(|(p, _)| p).collect(),
            unused: result.unused,
        });
    }
    Ok((net, meta))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The suffixes are appended, so names that differ after a dot stay two checkpoints; a
    /// path naming either half stands for the pair.
    #[test]
    fn checkpoint_files_keep_the_whole_name() {
        let pair = |p: &str| {
            let (w, j) = paths(Path::new(p));
            (
                w.to_str().unwrap().to_owned(),
                j.to_str().unwrap().to_owned(),
            )
        };
        let both = |stem: &str| (format!("{stem}.bpk"), format!("{stem}.json"));
        assert_eq!(pair("runs/ck"), both("runs/ck"));
        assert_eq!(pair("runs/fold_0.3"), both("runs/fold_0.3"));
        assert_eq!(pair("runs/fold_0.5"), both("runs/fold_0.5"));
        assert_eq!(pair("runs/ck.bpk"), both("runs/ck"));
        assert_eq!(pair("runs/ck.json"), both("runs/ck"));
        assert_eq!(pair("runs/v1.2/ck"), both("runs/v1.2/ck"));
    }
}
