//! A safetensors header that names a tensor twice, or gives two tensors overlapping bytes, is
//! refused by name (issue 42). The loader reads the header itself, one tensor at a time, so the
//! safetensors crate's own checks (which refuse overlaps but keep the last of two equal
//! names) never saw it: both loaded.
#![allow(clippy::unwrap_used)]

use std::path::Path;

use candle_core::Device;

/// A safetensors file of `header` (JSON) and `data` bytes.
fn write(path: &Path, header: &str, data: &[u8]) {
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend_from_slice(data);
    std::fs::write(path, bytes).unwrap();
}

fn read(path: &Path) -> Result<usize, String> {
    llarva_nn::read_safetensors(path, &Device::Cpu)
        .map(|t| t.len())
        .map_err(|e| e.to_string())
}

#[test]
fn duplicate_names_and_overlapping_offsets_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let data: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    // Two tensors side by side: read.
    write(
        &path,
        r#"{"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}, "b": {"dtype": "F32", "shape": [2], "data_offsets": [8, 16]}}"#,
        &data,
    );
    assert_eq!(read(&path), Ok(2));
    // One name twice (the second entry silently won).
    write(
        &path,
        r#"{"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}, "a": {"dtype": "F32", "shape": [2], "data_offsets": [8, 16]}}"#,
        &data,
    );
    let err = read(&path).unwrap_err();
    assert!(
        err.contains("`a` is given twice") && err.contains("model.safetensors"),
        "{err}"
    );
    // Two tensors over the same bytes, or partly over each other's.
    for (a, b) in [([0, 8], [0, 8]), ([0, 12], [4, 16]), ([4, 16], [0, 12])] {
        let (a_len, b_len) = ((a[1] - a[0]) / 4, (b[1] - b[0]) / 4);
        let header = format!(
            r#"{{"a": {{"dtype": "F32", "shape": [{a_len}], "data_offsets": {a:?}}}, "b": {{"dtype": "F32", "shape": [{b_len}], "data_offsets": {b:?}}}}}"#
        );
        write(&path, &header, &data);
        let err = read(&path).unwrap_err();
        assert!(
            err.contains("overlap") && err.contains("`a`") && err.contains("`b`"),
            "{header}: {err}"
        );
    }
}
