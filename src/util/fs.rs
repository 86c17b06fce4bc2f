//! Atomic file writes: a file is written under a temporary name in its own directory, fsynced,
//! renamed over the final name and the rename fsynced, so a crash leaves either the old file or
//! the complete new one, never a half-written file under the final name.
//!
//! Every file written this way gets the mode a plain `File::create` gives (0666 less the umask:
//! 0644 under the usual umask 022), weight files included; a temporary-file crate's 0600 would
//! make a checkpoint unreadable to the other users of a shared machine.

use crate::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Distinguishes temporary names of concurrent writes from one process (threads writing the
/// same cache entry, say).
static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `bytes` to `path` atomically (temporary file, fsync, rename, fsync of the directory).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|e| Error::io(tmp, e))
    })
}

/// Lets `write` fill a temporary file next to `path` (it receives the file's path, created
/// empty, e.g. for a safetensors writer that opens the path itself), then fsyncs it and renames
/// it over `path`. On error the temporary file is removed and `path` is left as it was.
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = create_tmp(path)?;
    let perms = std::fs::metadata(&tmp)
        .map_err(|e| Error::io(&tmp, e))?
        .permissions();
    let done = write(&tmp)
        .and_then(|()| restore_permissions(&tmp, perms))
        .and_then(|()| sync_file(&tmp))
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e)));
    if let Err(e) = done {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    sync_dir(parent_dir(path));
    Ok(())
}

/// Gives `tmp` back the permissions it was created with: a writer may have replaced it by a file
/// of its own (safetensors 0.8 writes a `tempfile` with mode 0600 and renames it over the path).
fn restore_permissions(tmp: &Path, perms: std::fs::Permissions) -> Result<()> {
    let now = std::fs::metadata(tmp).map_err(|e| Error::io(tmp, e))?;
    if now.permissions() != perms {
        std::fs::set_permissions(tmp, perms).map_err(|e| Error::io(tmp, e))?;
    }
    Ok(())
}

/// Writes named tensors as a safetensors file, atomically and with the usual file mode.
pub fn write_safetensors<K: AsRef<str> + Ord + std::fmt::Display>(
    path: &Path,
    tensors: &std::collections::HashMap<K, candle_core::Tensor>,
) -> Result<()> {
    write_atomic_with(path, |tmp| {
        Ok(candle_core::safetensors::save(tensors, tmp)?)
    })
}

/// A fresh, empty staging directory beside the output directory `dst` (`.tmp-<tag>-<dst name>-<pid>`),
/// for writing a directory whole and renaming it into place; returns `(dst's parent, staging dir)`.
pub fn staging_dir_beside(dst: &Path, tag: &str) -> Result<(PathBuf, PathBuf)> {
    let parent = match dst.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
    let name = dst
        .file_name()
        .ok_or_else(|| Error::checkpoint(dst, "output must name a directory"))?;
    let tmp = parent.join(format!(
        ".tmp-{tag}-{}-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    Ok((parent, tmp))
}

/// Copies the directory tree `from` into `to` (created), fsyncing every copied file; symlinks
/// are followed, so the copy holds the files themselves.
pub fn copy_dir_synced(from: &Path, to: &Path) -> Result<u64> {
    std::fs::create_dir_all(to).map_err(|e| Error::io(to, e))?;
    let mut bytes = 0;
    for entry in std::fs::read_dir(from).map_err(|e| Error::io(from, e))? {
        let entry = entry.map_err(|e| Error::io(from, e))?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if src.is_dir() {
            bytes += copy_dir_synced(&src, &dst)?;
        } else {
            bytes += copy_file_synced(&src, &dst)?;
        }
    }
    sync_dir(to);
    Ok(bytes)
}

/// Copies one file and fsyncs the copy; returns the bytes copied.
pub fn copy_file_synced(from: &Path, to: &Path) -> Result<u64> {
    let n = std::fs::copy(from, to).map_err(|e| Error::io(from, e))?;
    sync_file(to)?;
    Ok(n)
}

/// Flushes a written file to disk.
pub fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| Error::io(path, e))
}

/// Flushes a directory's entries (a rename into it) to disk; best effort, as not every
/// filesystem or platform can fsync a directory.
pub fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// The directory a file is written into (`.` for a bare file name).
fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Creates an empty, unique `.NAME.tmp-PID-N` next to `path`.
fn create_tmp(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| Error::msg(format!("{}: expected a file path", path.display())))?;
    loop {
        let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let tmp = parent_dir(path).join(format!(".{name}.tmp-{}-{n}", std::process::id()));
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
        {
            Ok(_) => return Ok(tmp),
            // A leftover of an earlier process with the same id: take the next name.
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(Error::io(&tmp, e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(unix)]
    fn mode(p: &Path) -> u32 {
        use std::os::unix::fs::PermissionsExt;
        std::fs::metadata(p).unwrap().permissions().mode() & 0o777
    }

    #[test]
    fn replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.safetensors");
        write_atomic(&p, b"old").unwrap();
        let err = write_atomic_with(&p, |tmp| {
            std::fs::write(tmp, b"half").unwrap();
            Err(Error::msg("disk full"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("disk full"), "{err}");
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[cfg(unix)]
    #[test]
    fn every_written_file_gets_the_mode_of_a_plain_create() {
        let dir = tempfile::tempdir().unwrap();
        let plain = dir.path().join("plain");
        std::fs::File::create(&plain).unwrap();
        let bytes = dir.path().join("bytes.json");
        write_atomic(&bytes, b"{}").unwrap();
        // A weight file written by a library that opens the path itself.
        let weights = dir.path().join("model.safetensors");
        write_atomic_with(&weights, |tmp| {
            let t =
                candle_core::Tensor::zeros(2, candle_core::DType::F32, &candle_core::Device::Cpu)?;
            Ok(candle_core::safetensors::save(
                &std::collections::HashMap::from([("w", t)]),
                tmp,
            )?)
        })
        .unwrap();
        let direct = dir.path().join("direct.safetensors");
        let t = candle_core::Tensor::ones(3, candle_core::DType::F32, &candle_core::Device::Cpu)
            .unwrap();
        write_safetensors(&direct, &std::collections::HashMap::from([("x", t)])).unwrap();
        assert_eq!(mode(&bytes), mode(&plain));
        assert_eq!(mode(&weights), mode(&plain));
        assert_eq!(mode(&direct), mode(&plain));
    }
}
