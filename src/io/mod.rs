//! Files, one format per module: NumPy `.npy` arrays ([`npy`]), PNG images ([`png`]), PLY
//! point clouds and meshes ([`ply`]), `safetensors` weights ([`safetensors`]) and JSON (here).
//! Each module reads and writes its format; what the content means (a scene's layout, a
//! camera, a descriptor map) is the caller's. Every failure is a [`FileError`] naming the file,
//! and every file is written whole or not at all ([`write_atomic`]: a temporary sibling, then a
//! rename).
//!
//! **May import:** nothing of this crate but the error kinds: the scene reader, the outputs,
//! the weights loaders and the applications read and write through here.

pub mod npy;
pub mod ply;
pub mod png;
pub mod safetensors;

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::kernel::ErrorKind;

/// Why a file could not be read or written; each variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FileError {
    /// The file system refused (a missing file or folder, permissions, a full disk).
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The content is malformed (reading), or what was to be written cannot be encoded (an
    /// array whose shape does not hold its data, colours not one per vertex).
    #[error("{}: {problem}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
}

impl FileError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io { path: path.to_path_buf(), source }
    }

    /// A missing file or folder: an I/O error of kind `NotFound` saying what it is needed for.
    pub fn not_found(path: &Path, what: &str) -> Self {
        Self::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, what.to_string()))
    }

    /// A content error in `path`.
    pub fn format(path: &Path, problem: impl Into<String>) -> Self {
        Self::Format { path: path.to_path_buf(), problem: problem.into() }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        match self {
            Self::Io { path, .. } | Self::Format { path, .. } => path,
        }
    }

    /// Its [`ErrorKind`]: the caller's input (which file, what is in it, where to write).
    pub fn kind(&self) -> ErrorKind {
        ErrorKind::Input
    }
}

/// Reads a whole file.
pub fn read(path: &Path) -> Result<Vec<u8>, FileError> {
    std::fs::read(path).map_err(|e| FileError::io(path, e))
}

/// Reads and parses a JSON file into `T` (a parse error names the file, line and column).
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, FileError> {
    let text = std::fs::read_to_string(path).map_err(|e| FileError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| FileError::format(path, e.to_string()))
}

/// Writes bytes to `path` through a temporary sibling and a rename: the file is complete or
/// absent, never half-written.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FileError> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.partial-{}", std::process::id()));
    partial_files().push(tmp.clone());
    let result = std::fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all()))
        .and_then(|_| std::fs::rename(&tmp, path));
    let mut partial = partial_files();
    if let Some(i) = partial.iter().position(|p| *p == tmp) {
        partial.swap_remove(i);
    }
    drop(partial);
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        FileError::io(path, e)
    })
}

/// The temporary files [`write_atomic`] is writing right now.
static PARTIAL: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

fn partial_files() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    PARTIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Removes every temporary file a [`write_atomic`] in flight is writing and returns with the
/// registry locked, so no write can start or finish (rename) until the guard is dropped: for a
/// process about to exit on a signal (the command line's SIGINT/SIGTERM thread), which then
/// leaves only complete files behind.
pub fn remove_partial_files() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    let guard = partial_files();
    for p in guard.iter() {
        let _ = std::fs::remove_file(p);
    }
    guard
}

/// Writes a JSON value, pretty-printed, to `path` (atomically).
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<(), FileError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| FileError::format(path, e.to_string()))?;
    write_atomic(path, text.as_bytes())
}

/// Creates a folder (and its parents) for outputs, and removes the temporary files a killed
/// writer left there ([`remove_stale_partials`]).
pub fn create_dir(dir: &Path) -> Result<(), FileError> {
    std::fs::create_dir_all(dir).map_err(|e| FileError::io(dir, e))?;
    remove_stale_partials(dir);
    Ok(())
}

/// Removes the `.NAME.partial-PID` files in `dir` whose writer is gone: a process killed
/// outright (SIGKILL, a power cut) cannot remove its temporary files, so the next run that
/// writes to the folder does. A file whose PID is alive (another writer, or a reused PID) is
/// left alone; where the OS has no `/proc` nothing is removed. Returns the files removed.
pub fn remove_stale_partials(dir: &Path) -> Vec<PathBuf> {
    let proc_root = Path::new("/proc");
    if !proc_root.join("self").exists() {
        return Vec::new();
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut removed = Vec::new();
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some((_, pid)) = name.strip_prefix('.').and_then(|n| n.rsplit_once(".partial-")) else { continue };
        let Ok(pid) = pid.parse::<u32>() else { continue };
        if pid != std::process::id() && !proc_root.join(pid.to_string()).exists() {
            let path = entry.path();
            if std::fs::remove_file(&path).is_ok() {
                removed.push(path);
            }
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_partial_files_of_dead_writers_are_removed() {
        let dir = std::env::temp_dir().join(format!("d3f-stale-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // A PID above the kernel's pid_max (2²²) is never alive.
        let dead = dir.join(".dist.npy.partial-4999999");
        let mine = dir.join(format!(".color.npy.partial-{}", std::process::id()));
        let other = dir.join(".notes.txt");
        for f in [&dead, &mine, &other] {
            std::fs::write(f, b"x").unwrap();
        }
        create_dir(&dir).unwrap();
        assert!(!dead.exists(), "a dead writer's partial file stays");
        assert!(mine.exists() && other.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_atomic_write_leaves_no_partial_file() {
        let dir = std::env::temp_dir().join(format!("d3fields-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.bin");
        write_atomic(&path, b"hello").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"hello");
        let missing = dir.join("no/such/dir/b.bin");
        assert!(write_atomic(&missing, b"x").is_err());
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().filter_map(|e| e.ok()).map(|e| e.file_name()).collect();
        assert_eq!(left.len(), 1, "{left:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
