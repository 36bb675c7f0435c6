//! Writing results: `.npy` arrays ([`npy`]), PLY point clouds and meshes ([`ply`]), PNG images
//! ([`image`]), the colour maps they use, and the query outputs as files. Every file is written
//! whole or not at all ([`write_atomic`]: a temporary sibling, then a rename). Every failure is
//! a [`WriteError`] naming the file (reading files is `scene`'s, with its own `SceneError`).
//!
//! **May import:** `kernel` (the query outputs, error kinds), `scene` (the `.npy` dtypes),
//! `camera`. Capabilities and applications write through here.

pub mod image;
pub mod npy;
pub mod ply;

use std::io::Write;
use std::path::Path;

pub use image::Image;

use crate::kernel::FieldOutput;

/// Why a file could not be written; each variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WriteError {
    /// The file system refused (a missing folder, permissions, a full disk).
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// What was to be written cannot be encoded (an array whose shape does not hold its data,
    /// colours not one per vertex).
    #[error("{}: {problem}", path.display())]
    Content {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        problem: String,
    },
}

impl WriteError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io { path: path.to_path_buf(), source }
    }

    /// A content error for `path`.
    pub fn content(path: &Path, problem: impl Into<String>) -> Self {
        Self::Content { path: path.to_path_buf(), problem: problem.into() }
    }

    /// Its [`ErrorKind`](crate::kernel::ErrorKind): the caller's input (where to write, what).
    pub fn kind(&self) -> crate::kernel::ErrorKind {
        crate::kernel::ErrorKind::Input
    }
}

/// Writes bytes to `path` through a temporary sibling and a rename: the file is complete or
/// absent, never half-written.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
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
        WriteError::io(path, e)
    })
}

/// The temporary files [`write_atomic`] is writing right now.
static PARTIAL: std::sync::Mutex<Vec<std::path::PathBuf>> = std::sync::Mutex::new(Vec::new());

fn partial_files() -> std::sync::MutexGuard<'static, Vec<std::path::PathBuf>> {
    PARTIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Removes every temporary file a [`write_atomic`] in flight is writing and returns with the
/// registry locked, so no write can start or finish (rename) until the guard is dropped: for a
/// process about to exit on a signal (the command line's SIGINT/SIGTERM thread), which then
/// leaves only complete files behind.
pub fn remove_partial_files() -> std::sync::MutexGuard<'static, Vec<std::path::PathBuf>> {
    let guard = partial_files();
    for p in guard.iter() {
        let _ = std::fs::remove_file(p);
    }
    guard
}

/// Writes a JSON value, pretty-printed, to `path` (atomically).
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<(), WriteError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| WriteError::content(path, e.to_string()))?;
    write_atomic(path, text.as_bytes())
}

/// Creates a folder (and its parents) for outputs, and removes the temporary files a killed
/// writer left there ([`remove_stale_partials`]).
pub fn create_dir(dir: &Path) -> Result<(), WriteError> {
    std::fs::create_dir_all(dir).map_err(|e| WriteError::io(dir, e))?;
    remove_stale_partials(dir);
    Ok(())
}

/// Removes the `.NAME.partial-PID` files in `dir` whose writer is gone: a process killed
/// outright (SIGKILL, a power cut) cannot remove its temporary files, so the next run that
/// writes to the folder does. A file whose PID is alive (another writer, or a reused PID) is
/// left alone; where the OS has no `/proc` nothing is removed. Returns the files removed.
pub fn remove_stale_partials(dir: &Path) -> Vec<std::path::PathBuf> {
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

/// Writes the outputs present in `out` to `dir` as `dist.npy`, `valid.npy`, `features.npy`,
/// `instance.npy` and `color.npy`, each with `shape` as the leading dimensions (`[N]` for
/// points, `[nx, ny, nz]` for a grid). Returns the files written.
pub fn write_outputs(dir: &Path, out: &FieldOutput, shape: &[usize]) -> Result<Vec<String>, WriteError> {
    create_dir(dir)?;
    let with = |c: usize| shape.iter().copied().chain(std::iter::once(c)).collect::<Vec<_>>();
    let mut written = Vec::new();
    let mut put = |name: &str, f: &dyn Fn(&Path) -> Result<(), WriteError>| -> Result<(), WriteError> {
        f(&dir.join(name))?;
        written.push(name.to_string());
        Ok(())
    };
    if let Some(d) = &out.dist {
        put("dist.npy", &|p| npy::write(p, shape, d))?;
    }
    if let Some(v) = &out.valid {
        put("valid.npy", &|p| npy::write(p, shape, v))?;
    }
    if let Some(f) = &out.features {
        put("features.npy", &|p| npy::write(p, &with(out.feature_channels), f))?;
    }
    if let Some(i) = &out.instance {
        put("instance.npy", &|p| npy::write(p, &with(out.instance_channels), i))?;
    }
    if let Some(c) = &out.color {
        put("color.npy", &|p| npy::write(p, &with(3), c))?;
    }
    Ok(written)
}

/// An RGB colour in [0, 1] as bytes (missing channels are 0).
pub fn to_rgb8(c: &[f32]) -> [u8; 3] {
    [0, 1, 2].map(|i| (c.get(i).copied().unwrap_or(0.0).clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// A distinct colour per instance id (0, background, is grey).
pub fn instance_color(id: usize) -> [u8; 3] {
    const PALETTE: [[u8; 3]; 10] = [
        [230, 25, 75],
        [60, 180, 75],
        [0, 130, 200],
        [245, 130, 48],
        [145, 30, 180],
        [70, 240, 240],
        [240, 50, 230],
        [210, 245, 60],
        [250, 190, 212],
        [0, 128, 128],
    ];
    if id == 0 {
        [128, 128, 128]
    } else {
        PALETTE[(id - 1) % PALETTE.len()]
    }
}

/// Min-max normalises each of the first three components of `channels`-wide rows over all rows
/// into RGB bytes (grey where a component is constant or missing).
pub fn pca_colors(values: &[f32], channels: usize) -> Vec<[u8; 3]> {
    if channels == 0 {
        return Vec::new();
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for row in values.chunks_exact(channels) {
        for k in 0..3.min(channels) {
            lo[k] = lo[k].min(row[k]);
            hi[k] = hi[k].max(row[k]);
        }
    }
    values
        .chunks_exact(channels)
        .map(|row| {
            [0, 1, 2].map(|k| {
                if k >= channels || hi[k] <= lo[k] {
                    return 128;
                }
                ((row[k] - lo[k]) / (hi[k] - lo[k]) * 255.0).round() as u8
            })
        })
        .collect()
}

/// A heat-map colour for a similarity in [-1, 1]: dark blue through cyan and yellow to red.
pub fn heat_color(s: f32) -> [u8; 3] {
    let t = ((s + 1.0) * 0.5).clamp(0.0, 1.0);
    let stops = [[20.0, 20.0, 90.0], [0.0, 160.0, 220.0], [250.0, 220.0, 40.0], [220.0, 30.0, 20.0]];
    let x = t * 3.0;
    let i = (x.floor() as usize).min(2);
    let f = x - i as f32;
    let (a, b) = (stops[i], stops[i + 1]);
    [0, 1, 2].map(|c| (a[c] + (b[c] - a[c]) * f).round() as u8)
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
