//! A model folder's names stay inside it and only its regular files are read, each under a
//! cap (issue 42): a default adapter named by an absolute or `..` path, an adapter folder that
//! is a symlink out, a FIFO or a device as `config.json` or as the weights, and an oversized
//! `default_adapter` are refused, quickly and by name.
#![allow(clippy::unwrap_used)]
mod common;

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use candle_core::Device;
use llarva_model::{resolve_adapter, AdapterChoice, Llarva, DEFAULT_ADAPTER_FILE};

/// A model folder with an `adapters/rlbench` folder, and a folder beside it (outside it).
fn model_and_outside() -> (tempfile::TempDir, PathBuf, PathBuf) {
    let root = tempfile::tempdir().unwrap();
    let model = root.path().join("model");
    let outside = root.path().join("evil");
    std::fs::create_dir_all(model.join("adapters/rlbench")).unwrap();
    std::fs::create_dir_all(&outside).unwrap();
    (root, model, outside)
}

fn default_adapter(model: &Path) -> Result<Option<PathBuf>, String> {
    resolve_adapter(model, &AdapterChoice::Default).map_err(|e| e.to_string())
}

/// Runs `f` on a thread and panics if it has not returned within 5 s (the code before issue
/// 42 blocked for ever opening a FIFO).
fn within_5_s<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    let (send, receive) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = send.send(f());
    });
    receive
        .recv_timeout(Duration::from_secs(5))
        .unwrap_or_else(|_| panic!("still blocked after 5 s (a FIFO was opened)"))
}

fn mkfifo(path: &Path) {
    let status = std::process::Command::new("mkfifo")
        .arg(path)
        .status()
        .unwrap();
    assert!(status.success(), "mkfifo {}", path.display());
}

#[test]
fn a_default_adapter_named_by_an_absolute_or_parent_path_is_refused() {
    let (_root, model, outside) = model_and_outside();
    let file = model.join(DEFAULT_ADAPTER_FILE);
    for name in [outside.display().to_string(), "../../evil".to_string()] {
        std::fs::write(&file, format!("{name}\n")).unwrap();
        let err = default_adapter(&model).unwrap_err();
        assert!(
            err.contains("default_adapter") && err.contains(&name) && err.contains("not a name"),
            "{name}: {err}"
        );
    }
    // The folder's own adapter still resolves.
    std::fs::write(&file, "rlbench\n").unwrap();
    assert_eq!(
        default_adapter(&model),
        Ok(Some(model.join("adapters/rlbench")))
    );
}

#[test]
fn an_adapter_folder_that_is_a_symlink_out_of_the_model_folder_is_refused() {
    let (_root, model, outside) = model_and_outside();
    std::os::unix::fs::symlink(&outside, model.join("adapters/evil")).unwrap();
    std::fs::write(model.join(DEFAULT_ADAPTER_FILE), "evil").unwrap();
    let err = default_adapter(&model).unwrap_err();
    assert!(err.contains("symlink") && err.contains("evil"), "{err}");
    let given = resolve_adapter(&model, &AdapterChoice::Given("evil".into()))
        .unwrap_err()
        .to_string();
    assert!(given.contains("symlink"), "{given}");
}

#[test]
fn an_oversized_default_adapter_file_is_refused_in_a_short_message() {
    let (_root, model, _outside) = model_and_outside();
    let file = model.join(DEFAULT_ADAPTER_FILE);
    std::fs::write(&file, "a".repeat(5 << 20)).unwrap();
    let err = default_adapter(&model).unwrap_err();
    assert!(err.len() < 300, "a message of {} bytes", err.len());
    assert!(
        err.contains("default_adapter") && err.contains("5242880") && err.contains("4096"),
        "{err}"
    );
    // Under the cap, a long name that is not there is still shown cut.
    std::fs::write(&file, "a".repeat(4000)).unwrap();
    let err = default_adapter(&model).unwrap_err();
    assert!(err.len() < 600, "a message of {} bytes", err.len());
}

#[test]
fn a_fifo_as_config_json_is_refused_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    mkfifo(&dir.path().join("config.json"));
    let path = dir.path().to_path_buf();
    let start = Instant::now();
    let err = within_5_s(move || Llarva::load(&path, &Device::Cpu).map(|_| ()))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("config.json") && err.contains("not a regular file"),
        "{err}"
    );
    assert!(start.elapsed() < Duration::from_secs(1));
}

#[test]
fn a_config_json_linked_to_dev_zero_is_refused_before_a_byte_is_read() {
    let dir = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink("/dev/zero", dir.path().join("config.json")).unwrap();
    let start = Instant::now();
    let err = Llarva::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("config.json") && err.contains("symlink"),
        "{err}"
    );
    assert!(start.elapsed() < Duration::from_secs(1));
}

#[test]
fn a_fifo_as_the_weights_is_refused_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    common::micro_model(3, false).save(dir.path()).unwrap();
    let weights = dir.path().join("model.safetensors");
    std::fs::remove_file(&weights).unwrap();
    mkfifo(&weights);
    let path = dir.path().to_path_buf();
    let err = within_5_s(move || Llarva::load(&path, &Device::Cpu).map(|_| ()))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.safetensors") && err.contains("not a regular file"),
        "{err}"
    );
}
