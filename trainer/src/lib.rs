//! Trains, evaluates and exports MVSA-Net (burn on the CPU) to the ONNX graphs and manifest the
//! fusion server loads.

pub mod arch;
pub mod checkpoint;
pub mod cli;
pub mod cv;
pub mod data;
pub mod detector;
pub mod export;
pub mod nets;
pub mod run;
pub mod seeding;
pub mod train;
pub mod variants;

/// `path` with `suffix` appended to its whole file name (`fold_0.3` + `.bpk` is `fold_0.3.bpk`,
/// where `with_extension` would give `fold_0.bpk`).
pub(crate) fn with_suffix(path: &std::path::Path, suffix: &str) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(suffix);
    name.into()
}

/// Writes `bytes` to `path` whole or not at all: into `<path>.partial`, synced, then renamed
/// over `path`. A run stopped mid-write (Ctrl-C, out of memory, a full disk, a power cut)
/// leaves the file as it was or absent, never torn: `evaluate` resumes from its fold results
/// and `runs.json`, and a torn one stopped the resume at a JSON error.
pub(crate) fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    replace_atomically(path, |tmp| std::fs::write(tmp, bytes))
}

/// Replaces `path` whole or not at all with what `write` puts at the staging path it is given
/// (`<path>.partial`): synced, then renamed over `path`; on any error the staged file is removed.
pub(crate) fn replace_atomically(
    path: &std::path::Path,
    write: impl FnOnce(&std::path::Path) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let tmp = with_suffix(path, export::STAGING_SUFFIX);
    let written = write(&tmp)
        .and_then(|()| std::fs::File::open(&tmp)?.sync_all())
        .and_then(|()| std::fs::rename(&tmp, path));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// The file a trainer command locks in its output folder while it writes there.
pub const OUTPUT_LOCK: &str = ".mvsa-trainer.lock";

/// A trainer command's hold on its output folder; released when dropped, and by the system
/// when the process ends however it ends (so never stale).
#[derive(Debug)]
pub struct OutputLock {
    _file: std::fs::File,
}

/// Why an output folder could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(
        "{} is in use by another mvsa-trainer command{}: two writing one folder would race on \
         its files and on what a resumed run reuses; wait for it to finish or choose another \
         --out",
        dir.display(),
        pid.map(|p| format!(" (pid {p})")).unwrap_or_default()
    )]
    Busy {
        dir: std::path::PathBuf,
        pid: Option<u32>,
    },
    #[error("cannot lock the output folder: {}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Takes the output folder `dir` (created if missing) for this command, or says which process
/// has it: `evaluate` resumes from the fold results in its folder, so a second run on the same
/// folder (a resume started while the first still runs) would train the same folds and write
/// the same files. The lock is the folder's [`OUTPUT_LOCK`] file, holding the owner's pid.
pub fn lock_output(dir: &std::path::Path) -> Result<OutputLock, LockError> {
    use std::io::Write as _;
    let path = dir.join(OUTPUT_LOCK);
    let io = |source| LockError::Io {
        path: path.clone(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io)?;
    match file.try_lock() {
        Ok(()) => {
            file.set_len(0).map_err(io)?;
            writeln!(file, "{}", std::process::id()).map_err(io)?;
            Ok(OutputLock { _file: file })
        }
        Err(std::fs::TryLockError::WouldBlock) => Err(LockError::Busy {
            dir: dir.to_owned(),
            pid: std::fs::read_to_string(&path)
                .ok()
                .and_then(|t| t.trim().parse().ok()),
        }),
        Err(std::fs::TryLockError::Error(e)) => Err(io(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_folder_is_held_by_one_command_at_a_time() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("report");
        let held = lock_output(&dir).unwrap();
        let err = lock_output(&dir).unwrap_err();
        assert!(
            matches!(err, LockError::Busy { pid: Some(p), .. } if p == std::process::id()),
            "{err:?}"
        );
        assert!(
            err.to_string().starts_with(&format!(
                "{} is in use by another mvsa-trainer command (pid ",
                dir.display()
            )),
            "{err}"
        );
        drop(held);
        let again = lock_output(&dir).unwrap();
        drop(again);
        // A folder that cannot be made is an i/o error naming the lock file.
        let file = tmp.path().join("file");
        std::fs::write(&file, "x").unwrap();
        let err = lock_output(&file.join("out")).unwrap_err();
        assert!(matches!(err, LockError::Io { .. }), "{err:?}");
    }

    /// The file [`a_write_the_disk_cuts_short_leaves_the_old_file_whole`]'s child writes.
    const CHILD: &str = "MVSA_TRAINER_WRITE_ATOMIC_CHILD";

    /// Under a 512-byte file size limit (a full disk's short write and error, for real), a
    /// 4 KiB write fails and the file keeps its old content; `std::fs::write` would have left
    /// its first 512 bytes.
    #[test]
    fn a_write_the_disk_cuts_short_leaves_the_old_file_whole() {
        if let Some(path) = std::env::var_os(CHILD) {
            let err = write_atomic(std::path::Path::new(&path), &[b'x'; 4096]).unwrap_err();
            assert!(err.to_string().contains("os error 27"), "{err}");
            println!("refused: {err}");
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fold0.json");
        std::fs::write(&path, "{\"old\": true}").unwrap();
        let name = "tests::a_write_the_disk_cuts_short_leaves_the_old_file_whole";
        let out = mvsa_tests::with_file_size_limit(1, std::env::current_exe().unwrap())
            .args(["--exact", name, "--nocapture"])
            .env(CHILD, &path)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && stdout.contains("refused: "),
            "child:\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\"old\": true}");
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "the staging file is removed");
        write_atomic(&path, b"{\"new\": true}").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\"new\": true}");
    }
}
