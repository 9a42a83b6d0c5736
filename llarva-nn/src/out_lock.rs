//! One writer per output folder: an advisory lock beside `--out` ([`OutLock`]), and the
//! process setting that lets a file-size limit surface as a write's error
//! ([`ignore_file_size_signal`]).
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use fs2::FileExt;

use crate::error::{NnError, Result};

/// An exclusive advisory lock on an output folder, held until it is dropped (or the process
/// ends, however it ends: the kernel releases the lock with the file).
///
/// The lock file is a hidden sibling of the folder, `PARENT/.NAME.lock` (the folder's own
/// listing stays the command's output, and a folder renamed into place keeps its lock), and
/// holds the holder's process id. The file is left behind on release: removing it could let
/// two processes lock two different files of one name.
#[derive(Debug)]
pub struct OutLock {
    _file: File,
    path: PathBuf,
}

impl OutLock {
    /// Locks `out` for this process, creating its parent folder if needed (not `out`
    /// itself). A second call for the same folder, from this or another process, fails
    /// while this lock is held.
    ///
    /// ```
    /// let dir = tempfile::tempdir()?;
    /// let out = dir.path().join("run");
    /// let lock = llarva_nn::OutLock::acquire(&out)?;
    /// let second = llarva_nn::OutLock::acquire(&out).unwrap_err();
    /// assert!(second.to_string().contains(&format!("pid {}", std::process::id())));
    /// drop(lock);
    /// llarva_nn::OutLock::acquire(&out)?;
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// # Errors
    /// [`NnError::OutputLocked`] naming the folder and the holder's pid while another holds
    /// it; [`NnError::Io`] naming the lock file when it cannot be made.
    pub fn acquire(out: &Path) -> Result<OutLock> {
        let path = OutLock::path_for(out);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| NnError::io(parent, e))?;
        }
        let io = |e| NnError::io(&path, e);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        if file.try_lock_exclusive().is_err() {
            let mut text = String::new();
            let pid = match (&file).take(64).read_to_string(&mut text) {
                Ok(_) if !text.trim().is_empty() => text.trim().to_string(),
                _ => "unknown".to_string(),
            };
            return Err(NnError::OutputLocked {
                out: out.to_path_buf(),
                lock: path,
                pid,
            });
        }
        file.set_len(0).map_err(io)?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        writeln!(file, "{}", std::process::id()).map_err(io)?;
        file.sync_data().map_err(io)?;
        Ok(OutLock { _file: file, path })
    }

    /// [`OutLock::acquire`] for a folder that may not be given (`llarva eval --save-episodes`).
    ///
    /// # Errors
    /// As [`OutLock::acquire`].
    pub fn acquire_some(out: Option<&Path>) -> Result<Option<OutLock>> {
        out.map(OutLock::acquire).transpose()
    }

    /// The lock file of `out`: `PARENT/.NAME.lock`, or `out/.llarva.lock` for a folder
    /// without a name (`/`).
    pub fn path_for(out: &Path) -> PathBuf {
        let named = match out.file_name() {
            Some(_) => out.to_path_buf(),
            // `.` or `..`: the folder's real name.
            None => std::path::absolute(out)
                .ok()
                .and_then(|p| p.canonicalize().ok())
                .unwrap_or_else(|| out.to_path_buf()),
        };
        match (named.parent(), named.file_name()) {
            (Some(parent), Some(name)) => parent.join(format!(".{}.lock", name.to_string_lossy())),
            _ => named.join(".llarva.lock"),
        }
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Ignores SIGXFSZ for this process, so that a write past a file-size limit (`ulimit -f`)
/// fails with its own error ("File too large") instead of killing the process silently
/// (the signal's default). Call it once, at the start of a command. Does nothing off unix.
#[allow(unsafe_code)]
pub fn ignore_file_size_signal() {
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to SIG_IGN installs no handler and touches no
    // memory of this process; it is sound at any time.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 42, item 5: two writers on one output folder interleaved their logs.
    #[test]
    fn a_second_writer_is_refused_naming_the_holders_pid() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let out = dir.path().join("run");
        let lock = OutLock::acquire(&out).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(lock.path(), dir.path().join(".run.lock"));
        let text = std::fs::read_to_string(lock.path()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(text.trim(), std::process::id().to_string());
        let err = OutLock::acquire(&out).unwrap_err();
        assert!(matches!(err, NnError::OutputLocked { .. }), "{err}");
        assert!(
            err.to_string()
                .contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(lock);
        OutLock::acquire(&out).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            OutLock::path_for(Path::new("/")),
            Path::new("/.llarva.lock")
        );
    }
}
