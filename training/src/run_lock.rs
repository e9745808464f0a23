//! A run directory's lock: the learner that trains a run holds an exclusive `flock` on its
//! `learner.lock` for its whole life, so that a second learner, or a second `--resume` of
//! the same directory, is refused before it writes anything, naming the holder. The kernel
//! drops the lock when the holder exits, however it exits (`kill -9` included): a stale
//! file never blocks a resume.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The lock file's name in a run directory.
pub const LOCK_FILE: &str = "learner.lock";

#[derive(Debug, thiserror::Error)]
pub enum RunLockError {
    #[error(
        "{}: this run is in use by another learner ({holder}); wait for it to end or stop \
         it first",
        dir.display()
    )]
    InUse { dir: PathBuf, holder: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Held while the run trains; dropping it (or the process ending) releases the lock.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

impl RunLock {
    /// Take `dir`'s lock, which must be free, and write this process's id in it (for the
    /// message another learner then shows).
    pub fn acquire(dir: &Path) -> Result<Self, RunLockError> {
        let path = dir.join(LOCK_FILE);
        let io = |source| RunLockError::Io {
            path: path.clone(),
            source,
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let holder = match text.trim().parse::<u32>() {
                    Ok(pid) => format!("pid {pid}"),
                    Err(_) => "a process that has not written its pid yet".into(),
                };
                return Err(RunLockError::InUse {
                    dir: dir.to_path_buf(),
                    holder,
                });
            }
            Err(TryLockError::Error(e)) => return Err(io(e)),
        }
        file.set_len(0).map_err(io)?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        writeln!(file, "{}", std::process::id()).map_err(io)?;
        file.flush().map_err(io)?;
        Ok(Self { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_until_it_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let first = RunLock::acquire(dir.path()).unwrap();
        // Another open file description, as another process would have: refused.
        let err = RunLock::acquire(dir.path()).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains(&format!("pid {}", std::process::id())) && text.contains("in use"),
            "{text}"
        );
        drop(first);
        // Released: the next learner takes it, over the stale file.
        let again = RunLock::acquire(dir.path()).unwrap();
        drop(again);
    }
}
