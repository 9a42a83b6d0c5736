//! Image paths of records stay inside their root: `..`, absolute paths, symlinks out of the
//! root, backslashes, NUL bytes and FIFOs are refused, each with its own error.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use llarva_prompt::{resolve_image, ImagePathError};

/// A root with one image inside, and a secret file beside the root.
fn setup() -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("root");
    std::fs::create_dir_all(root.join("ep0/front_rgb")).unwrap();
    std::fs::write(root.join("ep0/front_rgb/0.png"), b"png").unwrap();
    std::fs::write(dir.path().join("secret.txt"), b"secret").unwrap();
    (dir, root)
}

#[test]
fn paths_inside_the_root_resolve_the_same_with_or_without_a_leading_slash() {
    let (_dir, root) = setup();
    let plain = resolve_image(&root, "ep0/front_rgb/0.png").unwrap();
    assert_eq!(resolve_image(&root, "/ep0/front_rgb/0.png").unwrap(), plain);
    assert_eq!(
        resolve_image(&root, "./ep0//front_rgb/0.png").unwrap(),
        plain
    );
    assert!(plain.starts_with(root.canonicalize().unwrap()));
}

#[test]
fn parent_segments_are_refused_before_anything_is_opened() {
    let (_dir, root) = setup();
    for path in [
        "../secret.txt",
        "ep0/../../secret.txt",
        "/../secret.txt",
        "..",
    ] {
        assert!(
            matches!(
                resolve_image(&root, path),
                Err(ImagePathError::ParentSegment(_))
            ),
            "{path}"
        );
    }
}

#[test]
fn an_absolute_path_is_read_inside_the_root_not_at_the_filesystem_root() {
    let (dir, root) = setup();
    let secret = dir.path().join("secret.txt");
    let absolute = secret.to_str().unwrap();
    // `/tmp/.../secret.txt` means `root/tmp/.../secret.txt`, which does not exist.
    let err = resolve_image(&root, absolute).unwrap_err();
    assert!(matches!(err, ImagePathError::Unreadable { .. }), "{err}");
    assert!(matches!(
        resolve_image(&root, "/etc/passwd"),
        Err(ImagePathError::Unreadable { .. })
    ));
}

#[test]
fn symlinks_out_of_the_root_are_refused_and_symlinks_inside_it_are_followed() {
    let (dir, root) = setup();
    std::os::unix::fs::symlink(dir.path().join("secret.txt"), root.join("out.png")).unwrap();
    std::os::unix::fs::symlink(dir.path(), root.join("up")).unwrap();
    std::os::unix::fs::symlink(root.join("ep0/front_rgb/0.png"), root.join("in.png")).unwrap();
    for path in ["out.png", "up/secret.txt"] {
        assert!(
            matches!(
                resolve_image(&root, path),
                Err(ImagePathError::EscapesRoot { .. })
            ),
            "{path}"
        );
    }
    assert_eq!(
        resolve_image(&root, "in.png").unwrap(),
        resolve_image(&root, "ep0/front_rgb/0.png").unwrap()
    );
}

#[test]
fn backslashes_nul_bytes_and_empty_paths_are_refused() {
    let (_dir, root) = setup();
    assert!(matches!(
        resolve_image(&root, "ep0\\front_rgb\\0.png"),
        Err(ImagePathError::Backslash(_))
    ));
    assert!(matches!(
        resolve_image(&root, "ep0/front_rgb/0.png\0.txt"),
        Err(ImagePathError::Nul(_))
    ));
    for path in ["", "/", "./"] {
        assert!(
            matches!(resolve_image(&root, path), Err(ImagePathError::Empty(_))),
            "{path:?}"
        );
    }
}

#[test]
fn folders_and_fifos_are_not_images() {
    let (_dir, root) = setup();
    assert!(matches!(
        resolve_image(&root, "ep0"),
        Err(ImagePathError::NotAFile(_))
    ));
    let fifo = root.join("pipe.png");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    assert!(
        made.is_ok_and(|s| s.success()),
        "this test needs `mkfifo` (coreutils) to make a FIFO"
    );
    // Refused without opening it (opening a FIFO with no writer would block).
    assert!(matches!(
        resolve_image(&root, "pipe.png"),
        Err(ImagePathError::NotAFile(_))
    ));
}

#[test]
fn an_empty_root_is_the_current_folder() {
    let err = resolve_image(Path::new(""), "no/such/frame.png").unwrap_err();
    assert!(matches!(err, ImagePathError::Unreadable { .. }), "{err}");
}
