//! Where a record's image is: the one rule every reader of a dataset follows.
//!
//! An annotation file is third-party input, so the image path a record names is resolved
//! inside an image root (the dataset's folder, or `--image-root`) and refused when it would
//! leave it. [`resolve_image`] is that rule:
//!
//! - the path is relative to the root, with `/` separators; a leading `/` is allowed and means
//!   the root too (the release's records write `/episode0/front_rgb/0.png`), never the
//!   filesystem's root;
//! - `..` segments, backslashes, NUL bytes and empty paths are refused as written, before
//!   anything is opened;
//! - the path is then resolved with symlinks followed, and refused unless it still lies inside
//!   the (likewise resolved) root, exists, and is a regular file (not a folder, a FIFO or a
//!   device, which could block or stream forever).
//!
//! An error names the record's path as written and says which rule it broke; for a path
//! refused as written it says nothing about the filesystem outside the root.

use std::path::{Component, Path, PathBuf};

/// Why a record's image path was refused.
#[derive(Debug, thiserror::Error)]
pub enum ImagePathError {
    /// The path is empty (or only slashes).
    #[error("the image path {0:?} is empty")]
    Empty(String),
    /// The path holds a NUL byte.
    #[error("the image path {0:?} holds a NUL byte")]
    Nul(String),
    /// The path holds a backslash (paths use `/`).
    #[error("the image path {0:?} holds a backslash; image paths use `/` separators")]
    Backslash(String),
    /// The path climbs out of the root with `..`.
    #[error("the image path {0:?} has a `..` segment; image paths stay inside the image root")]
    ParentSegment(String),
    /// The path, or the root, does not exist or cannot be read.
    #[error("the image {path:?} cannot be opened under {root}: {source}")]
    Unreadable {
        /// The path as the record names it.
        path: String,
        /// The image root.
        root: PathBuf,
        /// What the filesystem said.
        source: std::io::Error,
    },
    /// The path leads out of the root through a symlink.
    #[error("the image path {path:?} leads out of the image root {root} through a symlink")]
    EscapesRoot {
        /// The path as the record names it.
        path: String,
        /// The image root.
        root: PathBuf,
    },
    /// The path names something other than a regular file.
    #[error("the image path {0:?} is not a regular file (a folder, a FIFO or a device)")]
    NotAFile(String),
}

/// The file a record's image path names under `root`, by the rules of the [module](self).
/// An empty `root` is the current folder.
///
/// ```
/// use llarva_prompt::{resolve_image, ImagePathError};
///
/// let root = tempfile::tempdir()?;
/// std::fs::create_dir_all(root.path().join("ep0"))?;
/// std::fs::write(root.path().join("ep0/0.png"), b"png")?;
/// let a = resolve_image(root.path(), "ep0/0.png")?;
/// // A leading `/` is the root, as the release writes it.
/// assert_eq!(resolve_image(root.path(), "/ep0/0.png")?, a);
/// assert!(matches!(resolve_image(root.path(), "../etc/passwd"), Err(ImagePathError::ParentSegment(_))));
/// assert!(matches!(resolve_image(root.path(), "ep0"), Err(ImagePathError::NotAFile(_))));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// # Errors
/// An [`ImagePathError`] naming the rule the path breaks.
pub fn resolve_image(root: &Path, relative: &str) -> Result<PathBuf, ImagePathError> {
    let owned = || relative.to_owned();
    if relative.contains('\0') {
        return Err(ImagePathError::Nul(owned()));
    }
    if relative.contains('\\') {
        return Err(ImagePathError::Backslash(owned()));
    }
    let mut inside = PathBuf::new();
    for component in Path::new(relative.trim_start_matches('/')).components() {
        match component {
            Component::Normal(name) => inside.push(name),
            Component::CurDir => {}
            Component::ParentDir => return Err(ImagePathError::ParentSegment(owned())),
            // Leading slashes were stripped; a prefix exists only on Windows.
            Component::RootDir | Component::Prefix(_) => {
                return Err(ImagePathError::EscapesRoot {
                    path: owned(),
                    root: root.to_path_buf(),
                })
            }
        }
    }
    if inside.as_os_str().is_empty() {
        return Err(ImagePathError::Empty(owned()));
    }
    let root = if root.as_os_str().is_empty() {
        Path::new(".")
    } else {
        root
    };
    let unreadable = |source| ImagePathError::Unreadable {
        path: owned(),
        root: root.to_path_buf(),
        source,
    };
    let real_root = root.canonicalize().map_err(unreadable)?;
    let real = real_root.join(&inside).canonicalize().map_err(unreadable)?;
    if !real.starts_with(&real_root) {
        return Err(ImagePathError::EscapesRoot {
            path: owned(),
            root: root.to_path_buf(),
        });
    }
    let metadata = std::fs::metadata(&real).map_err(unreadable)?;
    if !metadata.is_file() {
        return Err(ImagePathError::NotAFile(owned()));
    }
    Ok(real)
}
