//! Files replaced whole: a reader, or a crash, sees the old file or the new one, never half
//! of either. The one way the learner writes its run directory's whole files.

use std::io::{self, Write};
use std::path::Path;

/// Replace `path` with `bytes`: a temporary file of a unique name in the same directory
/// (so a writer thread and the training thread never share one), synced, then renamed over
/// the old one. The rename itself survives a killed process; [`sync_dir`] makes it survive
/// a crash of the machine.
pub fn replace(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{}.", name.unwrap_or_default()))
        .suffix(".tmp")
        .tempfile_in(parent(path))?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// [`replace`], then [`sync_dir`] of its directory.
pub fn write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    replace(path, bytes)?;
    sync_dir(parent(path))
}

/// Remove the temporary files a [`replace`] killed before its rename left in `dir`
/// (`.<name>.<random>.tmp`); returns how many. Only for a directory no writer uses: the
/// caller holds the run's lock ([`crate::run_lock`]).
pub fn remove_leftovers(dir: &Path) -> io::Result<usize> {
    let mut removed = 0;
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with('.') && name.ends_with(".tmp") && entry.file_type()?.is_file() {
            std::fs::remove_file(entry.path())?;
            removed += 1;
        }
    }
    Ok(removed)
}

/// Sync a directory, so that the renames into it are on disk.
pub fn sync_dir(dir: &Path) -> io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

fn parent(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_is_replaced_whole_and_no_temporary_is_left() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("state.bin");
        write(&path, b"old").expect("write");
        write(&path, b"new contents").expect("write");
        assert_eq!(std::fs::read(&path).expect("read"), b"new contents");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("read_dir")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, ["state.bin"]);
        // A directory that is not there: an error, not a panic or a stray file elsewhere.
        assert!(write(&dir.path().join("missing/state.bin"), b"x").is_err());
    }

    #[test]
    fn leftovers_of_a_killed_replace_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().expect("tempdir");
        write(&dir.path().join("state.bin"), b"kept").expect("write");
        // What a writer killed between its temporary file and the rename leaves.
        let stale = tempfile::Builder::new()
            .prefix(".state.bin.")
            .suffix(".tmp")
            .tempfile_in(dir.path())
            .expect("temporary");
        let (_, stale_path) = stale.keep().expect("keep");
        std::fs::write(dir.path().join("notes.tmp"), b"not ours").expect("write");
        assert_eq!(remove_leftovers(dir.path()).expect("remove"), 1);
        assert!(!stale_path.exists());
        assert!(dir.path().join("state.bin").exists() && dir.path().join("notes.tmp").exists());
    }
}
