//! The files of a model folder: the one confinement rule every loader of a folder follows
//! (issue 42).
//!
//! A model folder (a checkpoint, an adapter, a keyframe model or ensemble) may come from
//! anyone, so what it holds is input, not trusted configuration:
//!
//! - a name the folder's own files give (a default adapter, an ensemble member) is relative to
//!   the folder: absolute names, `..` segments, NUL bytes and empty names are refused as
//!   written ([`inside_folder`]);
//! - every name is resolved with symlinks followed and refused when it leads out of the folder
//!   ([`inside_folder`]). A Hugging Face cache snapshot (`models--ORG--NAME/snapshots/REV`)
//!   links its files to the repository's `blobs/`: there the repository's folder is the one
//!   that confines;
//! - only regular files are opened, checked from their metadata before the open, so a FIFO
//!   never blocks and a device never streams ([`regular_file`]);
//! - a file read whole is read under a size cap suited to its kind (configs and manifests
//!   [`MAX_JSON_BYTES`], tokenizers [`MAX_TOKENIZER_BYTES`], one-line files
//!   [`MAX_NAME_FILE_BYTES`]) before it is parsed ([`read_text_capped`]).
//!
//! Errors name the file or name at fault and stay short: a name is shown cut to
//! [`MAX_SHOWN_NAME_CHARS`] characters, and a file's contents are never shown.
//!
//! Dataset records' image paths follow the same rule through `llarva_prompt::resolve_image`,
//! which also reads a leading `/` as the image root, as the release's records write it.

use std::io::Read;
use std::path::{Component, Path, PathBuf};

use crate::error::{NnError, Result};

/// The most bytes a JSON file of a model folder may hold: a configuration, a manifest,
/// normalisation statistics or prompt settings (16 MiB).
pub const MAX_JSON_BYTES: u64 = 16 << 20;

/// The most bytes a `tokenizer.json` may hold (64 MiB: large vocabularies' files run to tens
/// of megabytes).
pub const MAX_TOKENIZER_BYTES: u64 = 64 << 20;

/// The most bytes a one-line file naming another may hold, such as a model folder's
/// `default_adapter` (4 KiB).
pub const MAX_NAME_FILE_BYTES: u64 = 4 << 10;

/// The most characters of a name an error shows; longer names are cut, with `...` after.
pub const MAX_SHOWN_NAME_CHARS: usize = 120;

/// `name` as an error shows it: cut to [`MAX_SHOWN_NAME_CHARS`] characters, with `...` after
/// when cut, so that a name read from a file never makes a long message.
pub fn shown_name(name: &str) -> String {
    if name.chars().count() <= MAX_SHOWN_NAME_CHARS {
        return name.to_owned();
    }
    let cut: String = name.chars().take(MAX_SHOWN_NAME_CHARS).collect();
    format!("{cut}...")
}

/// The folder that confines the names of `real_dir` (a resolved folder): the folder itself,
/// or for a Hugging Face cache snapshot (`models--ORG--NAME/snapshots/REV`) the repository's
/// folder, whose `blobs/` its files link to.
fn confining_root(real_dir: &Path) -> &Path {
    let parent = real_dir.parent();
    let grandparent = parent.and_then(Path::parent);
    let named = |p: Option<&Path>, f: &dyn Fn(&str) -> bool| {
        p.and_then(Path::file_name)
            .and_then(|n| n.to_str())
            .is_some_and(f)
    };
    match grandparent {
        Some(repo)
            if named(parent, &|n| n == "snapshots")
                && named(grandparent, &|n| n.starts_with("models--")) =>
        {
            repo
        }
        _ => real_dir,
    }
}

/// The path of `name` inside the folder `dir`, by the one confinement rule of model folders
/// (this module's): `name` is relative to `dir` (`/` separators, `.` allowed), and once
/// symlinks are followed it must still lie inside `dir`. A name that does not exist is
/// returned unresolved (the caller's read then says it is missing). The path returned is `dir`
/// joined with `name`, as an error message should show it.
///
/// ```
/// use llarva_nn::{inside_folder, NnError};
///
/// let dir = tempfile::tempdir()?;
/// std::fs::write(dir.path().join("config.json"), "{}")?;
/// assert_eq!(inside_folder(dir.path(), "config.json")?, dir.path().join("config.json"));
/// assert!(matches!(inside_folder(dir.path(), "../x"), Err(NnError::NameOutsideFolder { .. })));
/// assert!(matches!(inside_folder(dir.path(), "/etc"), Err(NnError::NameOutsideFolder { .. })));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// # Errors
/// [`NnError::NameOutsideFolder`] for a name refused as written (nothing is looked at);
/// [`NnError::LeavesFolder`] for one that leads out through a symlink; [`NnError::Io`] when
/// the folder cannot be resolved.
pub fn inside_folder(dir: &Path, name: &str) -> Result<PathBuf> {
    let refuse = |why: &'static str| NnError::NameOutsideFolder {
        name: shown_name(name),
        folder: dir.to_path_buf(),
        why,
    };
    if name.contains('\0') {
        return Err(refuse("it holds a NUL byte"));
    }
    let mut inside = PathBuf::new();
    for component in Path::new(name).components() {
        match component {
            Component::Normal(part) => inside.push(part),
            Component::CurDir => {}
            Component::ParentDir => return Err(refuse("it has a `..` segment")),
            Component::RootDir | Component::Prefix(_) => return Err(refuse("it is absolute")),
        }
    }
    // `.` is the folder itself; a name with no component at all is empty.
    if Path::new(name).components().next().is_none() {
        return Err(refuse("it is empty"));
    }
    let joined = dir.join(&inside);
    // What an error shows: the name cut when long.
    let shown = || dir.join(shown_name(name));
    let real = match joined.canonicalize() {
        Ok(real) => real,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(joined),
        Err(e) => return Err(NnError::io(shown(), e)),
    };
    let real_dir = dir.canonicalize().map_err(|e| NnError::io(dir, e))?;
    if !real.starts_with(confining_root(&real_dir)) {
        return Err(NnError::LeavesFolder {
            path: shown(),
            folder: dir.to_path_buf(),
        });
    }
    Ok(joined)
}

/// The metadata of `path` when it is a regular file, read without opening it (following
/// symlinks), so that a FIFO or a device is refused before anything could block on it.
///
/// # Errors
/// [`NnError::NotAFile`] for a folder, FIFO, socket or device; [`NnError::Io`] when it cannot
/// be looked at (missing, say).
pub fn regular_file(path: &Path) -> Result<std::fs::Metadata> {
    let metadata = std::fs::metadata(path).map_err(|e| NnError::io(path, e))?;
    if !metadata.is_file() {
        return Err(NnError::NotAFile {
            path: path.to_path_buf(),
        });
    }
    Ok(metadata)
}

/// The bytes of the regular file `path`, refused when it holds more than `cap` bytes: the
/// size is checked from its metadata before the open, and the read stops one byte past the
/// cap whatever the metadata said.
///
/// # Errors
/// As [`regular_file`]; [`NnError::FileTooLarge`] naming the file, its size and the cap.
pub fn read_capped(path: &Path, cap: u64) -> Result<Vec<u8>> {
    let too_large = |bytes| NnError::FileTooLarge {
        path: path.to_path_buf(),
        bytes,
        cap,
    };
    let metadata = regular_file(path)?;
    if metadata.len() > cap {
        return Err(too_large(metadata.len()));
    }
    let file = std::fs::File::open(path).map_err(|e| NnError::io(path, e))?;
    // Checked again on the open file, in case the name changed since.
    let opened = file.metadata().map_err(|e| NnError::io(path, e))?;
    if !opened.is_file() {
        return Err(NnError::NotAFile {
            path: path.to_path_buf(),
        });
    }
    let mut bytes = Vec::with_capacity(usize::try_from(opened.len().min(cap)).unwrap_or(0));
    file.take(cap.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| NnError::io(path, e))?;
    if bytes.len() as u64 > cap {
        return Err(too_large(bytes.len() as u64));
    }
    Ok(bytes)
}

/// [`read_capped`] as UTF-8 text.
///
/// ```
/// use llarva_nn::{read_text_capped, NnError};
///
/// let dir = tempfile::tempdir()?;
/// let path = dir.path().join("default_adapter");
/// std::fs::write(&path, "x".repeat(5000))?;
/// let err = read_text_capped(&path, 4096).unwrap_err();
/// assert!(matches!(err, NnError::FileTooLarge { bytes: 5000, cap: 4096, .. }));
/// assert!(err.to_string().len() < 200);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// # Errors
/// As [`read_capped`]; [`NnError::Io`] naming the file when it is not UTF-8.
pub fn read_text_capped(path: &Path, cap: u64) -> Result<String> {
    String::from_utf8(read_capped(path, cap)?).map_err(|_| {
        NnError::io(
            path,
            std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "the file is not UTF-8 text",
            ),
        )
    })
}

/// The text of the file `name` inside the folder `dir`: [`inside_folder`], then
/// [`read_text_capped`].
///
/// # Errors
/// As [`inside_folder`] and [`read_text_capped`].
pub fn read_folder_text(dir: &Path, name: &str, cap: u64) -> Result<String> {
    read_text_capped(&inside_folder(dir, name)?, cap)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_resolve_inside_the_folder_and_symlinks_out_are_refused() {
        let outside = tempfile::tempdir().unwrap();
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("secret.json"), "{}").unwrap();
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        std::fs::write(dir.path().join("sub/a.json"), "{}").unwrap();
        std::os::unix::fs::symlink(
            outside.path().join("secret.json"),
            dir.path().join("out.json"),
        )
        .unwrap();
        std::os::unix::fs::symlink("sub/a.json", dir.path().join("in.json")).unwrap();
        assert!(inside_folder(dir.path(), "in.json").is_ok());
        assert!(inside_folder(dir.path(), "./sub/a.json").is_ok());
        assert!(inside_folder(dir.path(), ".").is_ok());
        let err = inside_folder(dir.path(), "out.json").unwrap_err();
        assert!(matches!(err, NnError::LeavesFolder { .. }), "{err}");
        assert!(err.to_string().contains("out.json"), "{err}");
        for name in ["", "/etc/passwd", "../x", "sub/../../x", "a\0b"] {
            let err = inside_folder(dir.path(), name).unwrap_err();
            assert!(
                matches!(err, NnError::NameOutsideFolder { .. }),
                "{name:?}: {err}"
            );
        }
        // A long name is cut in the message.
        let long = format!("/{}", "x".repeat(100_000));
        let err = inside_folder(dir.path(), &long).unwrap_err().to_string();
        assert!(err.len() < 400, "{} bytes", err.len());
    }

    #[test]
    fn a_hub_snapshot_may_link_into_its_repositorys_blobs() {
        let cache = tempfile::tempdir().unwrap();
        let repo = cache.path().join("models--org--clip");
        let snapshot = repo.join("snapshots/abc");
        std::fs::create_dir_all(&snapshot).unwrap();
        std::fs::create_dir_all(repo.join("blobs")).unwrap();
        std::fs::write(repo.join("blobs/123"), "{}").unwrap();
        std::os::unix::fs::symlink("../../blobs/123", snapshot.join("config.json")).unwrap();
        assert!(read_folder_text(&snapshot, "config.json", MAX_JSON_BYTES).is_ok());
        std::os::unix::fs::symlink("/etc/hostname", snapshot.join("other.json")).unwrap();
        assert!(matches!(
            inside_folder(&snapshot, "other.json"),
            Err(NnError::LeavesFolder { .. })
        ));
    }

    #[test]
    fn only_regular_files_under_their_cap_are_read() {
        let dir = tempfile::tempdir().unwrap();
        let err = read_capped(dir.path(), 10).unwrap_err();
        assert!(matches!(err, NnError::NotAFile { .. }), "{err}");
        let err = read_capped(Path::new("/dev/zero"), 10).unwrap_err();
        assert!(matches!(err, NnError::NotAFile { .. }), "{err}");
        let path = dir.path().join("a");
        std::fs::write(&path, "12345").unwrap();
        assert_eq!(read_capped(&path, 5).unwrap(), b"12345");
        let err = read_capped(&path, 4).unwrap_err();
        assert!(
            matches!(
                err,
                NnError::FileTooLarge {
                    bytes: 5,
                    cap: 4,
                    ..
                }
            ),
            "{err}"
        );
    }
}
