//! The rendezvous file: how the ranks of a job agree on one NCCL id (the role of torchrun's
//! TCP store). Rank 0 creates the id and writes its bytes to a file every rank can read (a
//! shared filesystem across machines); the other ranks wait for it. The file is written
//! atomically, so a reader sees all of it or nothing, and rank 0 removes it once every rank
//! has joined. A file left by an earlier job would hand the ranks a dead id and hang them, so
//! rank 0 refuses to start while one exists.

use crate::{Error, Result};
use std::path::Path;
use std::time::{Duration, Instant};

/// How often a waiting rank looks for the file.
const POLL: Duration = Duration::from_millis(100);

/// Rank 0: writes `id` to `path`, which must not exist yet.
pub fn publish(path: &Path, id: &[u8]) -> Result<()> {
    if path.exists() {
        return Err(Error::msg(format!(
            "rendezvous file {} already exists (left by an earlier job?): remove it, or pass \
             another --rendezvous; its stale id would make the other ranks wait forever",
            path.display()
        )));
    }
    crate::util::fs::write_atomic(path, id)?;
    tracing::info!("rank 0: NCCL id written to {}", path.display());
    Ok(())
}

/// Ranks > 0: the `len` bytes rank 0 published at `path`, waiting up to `timeout` for them.
pub fn wait(path: &Path, len: usize, timeout: Duration, rank: usize) -> Result<Vec<u8>> {
    let t0 = Instant::now();
    loop {
        match std::fs::read(path) {
            Ok(b) if b.len() == len => return Ok(b),
            Ok(b) => {
                return Err(Error::msg(format!(
                    "rendezvous file {}: {} bytes, expected an NCCL id of {len}",
                    path.display(),
                    b.len()
                )))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(Error::io(path, e)),
        }
        if t0.elapsed() >= timeout {
            return Err(Error::msg(format!(
                "rank {rank}: no rendezvous file {} after {:.0} s: is rank 0 running, with the \
                 same --rendezvous path on a filesystem both can see?",
                path.display(),
                timeout.as_secs_f64()
            )));
        }
        std::thread::sleep(POLL);
    }
}

/// Rank 0, once every rank has joined: removes the file so the next job can use the path.
pub fn retire(path: &Path) {
    if let Err(e) = std::fs::remove_file(path) {
        tracing::warn!(
            "could not remove the rendezvous file {}: {e}",
            path.display()
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranks_read_what_rank_zero_published_once_and_refuse_stale_files() {
        let dir = std::env::temp_dir().join(format!("videovla-rdzv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("id");
        let _ = std::fs::remove_file(&path);
        let id: Vec<u8> = (0..128).map(|i| (i * 7) as u8).collect();
        let reader = {
            let path = path.clone();
            std::thread::spawn(move || wait(&path, 128, Duration::from_secs(20), 1))
        };
        std::thread::sleep(Duration::from_millis(250));
        publish(&path, &id).unwrap();
        assert_eq!(reader.join().unwrap().unwrap(), id);
        let e = publish(&path, &id).unwrap_err().to_string();
        assert!(e.contains("already exists"), "{e}");
        retire(&path);
        assert!(!path.exists());
        let e = wait(&path, 128, Duration::from_millis(150), 3)
            .unwrap_err()
            .to_string();
        assert!(e.contains("rank 3: no rendezvous file"), "{e}");
        std::fs::write(&path, [1u8; 5]).unwrap();
        let e = wait(&path, 128, Duration::from_secs(1), 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("5 bytes, expected an NCCL id of 128"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
