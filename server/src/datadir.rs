//! [`DataDirLock`]: one daemon per data folder. Two daemons on one job store would both resume
//! the same RUNNING jobs and write the same model versions.
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use rustix::fs::{FlockOperation, flock};

use crate::config::ConfigError;

/// File name of the lock in the data folder; it holds the holder's pid.
pub const LOCK_FILE: &str = "prrd.lock";

/// An exclusive advisory lock (`flock`) on `<data-dir>/prrd.lock`, held while this value lives
/// (the kernel releases it when the process ends, even by `kill -9`).
#[derive(Debug)]
pub struct DataDirLock {
    _file: File,
    path: PathBuf,
}

impl DataDirLock {
    /// Takes the lock of `data_dir` and writes this process's pid into it; a [`ConfigError`]
    /// naming the holder's pid when another process holds it.
    pub fn acquire(data_dir: &Path) -> Result<DataDirLock, ConfigError> {
        let path = data_dir.join(LOCK_FILE);
        let cannot = |e: &dyn std::fmt::Display| ConfigError(format!("cannot lock {}: {e}", path.display()));
        // No truncation before the lock is ours: the file says who holds it.
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| cannot(&e))?;
        match flock(&file, FlockOperation::NonBlockingLockExclusive) {
            Ok(()) => {}
            Err(rustix::io::Errno::WOULDBLOCK) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = match holder.trim() {
                    "" => "a process whose pid is not written yet".to_string(),
                    pid => format!("pid {pid}"),
                };
                return Err(ConfigError(format!(
                    "the data folder {} is in use by another prrd ({holder}; lock {})",
                    data_dir.display(),
                    path.display()
                )));
            }
            Err(e) => return Err(cannot(&e)),
        }
        let pid = std::process::id();
        file.set_len(0)
            .and_then(|()| file.seek(SeekFrom::Start(0)))
            .and_then(|_| writeln!(file, "{pid}"))
            .and_then(|()| file.flush())
            .map_err(|e| cannot(&e))?;
        Ok(DataDirLock { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_one_folder_is_refused_and_names_the_holder() {
        let dir = std::env::temp_dir().join(format!("prrd-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let first = DataDirLock::acquire(&dir).unwrap();
        let text = std::fs::read_to_string(first.path()).unwrap();
        assert_eq!(text.trim(), std::process::id().to_string());
        // flock locks belong to the open file: a second open in this process conflicts too.
        let err = DataDirLock::acquire(&dir).unwrap_err();
        assert!(err.0.contains(&format!("pid {}", std::process::id())), "{}", err.0);
        drop(first);
        DataDirLock::acquire(&dir).unwrap();
        std::fs::remove_dir_all(dir).unwrap();
    }
}
