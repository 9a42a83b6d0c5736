//! The depth image as a file: a 16-bit grey PNG in millimetres, 0 where a ray hits nothing.
//! `samples/open_drawer_depth.png` is one, and `llarva predict --depth` reads them for a
//! keyframe model. Writer and reader are kept together so that the two ends agree on the
//! unit, the rounding and the meaning of 0.

use std::path::Path;

use image::{ImageBuffer, Luma};

use crate::SimError;

/// A 16-bit depth image in millimetres.
pub type DepthPng = ImageBuffer<Luma<u16>, Vec<u16>>;

/// `depth_m` (metres, row-major, `width x height`, `f32::INFINITY` where nothing is hit, as
/// [`crate::Frame::depth_m`]) as millimetres: rounded, at least 1 mm (0 means nothing hit) and
/// at most 65.535 m.
///
/// # Errors
/// When `depth_m` does not hold `width x height` values.
pub fn depth_to_png(width: u32, height: u32, depth_m: &[f32]) -> Result<DepthPng, SimError> {
    let mm: Vec<u16> = depth_m
        .iter()
        .map(|d| {
            if d.is_finite() {
                (d * 1000.0).round().clamp(1.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let found = mm.len();
    ImageBuffer::from_raw(width, height, mm).ok_or(SimError::WrongLength {
        what: "a depth image",
        expected: width as usize * height as usize,
        found,
    })
}

/// Writes `depth_m` (as [`depth_to_png`] takes it) to the PNG `path`.
///
/// # Errors
/// A depth of the wrong length, or a file that cannot be written.
pub fn write_depth_png(
    path: &Path,
    width: u32,
    height: u32,
    depth_m: &[f32],
) -> Result<(), SimError> {
    depth_to_png(width, height, depth_m)?
        .save(path)
        .map_err(|source| SimError::Png {
            action: "encode",
            path: path.to_path_buf(),
            source,
        })
}

/// Reads a depth PNG (16-bit grey, millimetres; a PNG of another depth is converted to 16
/// bits) as metres, row-major, `f32::INFINITY` where it holds 0. The image must be
/// `width x height`, the size of the colour frame it belongs to.
///
/// # Errors
/// A file that cannot be read or decoded, or of another size, naming the file.
pub fn read_depth_png(path: &Path, width: u32, height: u32) -> Result<Vec<f32>, SimError> {
    let depth = image::open(path)
        .map_err(|source| SimError::Png {
            action: "decode",
            path: path.to_path_buf(),
            source,
        })?
        .into_luma16();
    if depth.dimensions() != (width, height) {
        return Err(SimError::DepthSize {
            path: path.to_path_buf(),
            found: depth.dimensions(),
            expected: (width, height),
        });
    }
    Ok(depth
        .into_raw()
        .into_iter()
        .map(|mm| {
            if mm == 0 {
                f32::INFINITY
            } else {
                f32::from(mm) / 1000.0
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_round_trips_to_the_millimetre_and_keeps_misses() -> Result<(), SimError> {
        let dir = tempfile::tempdir().map_err(|source| SimError::Io {
            action: "create",
            path: "a temporary folder".into(),
            source,
        })?;
        let path = dir.path().join("depth.png");
        let depth = [0.5, 1.2344, f32::INFINITY, 0.0001, 70.0, 2.0];
        write_depth_png(&path, 3, 2, &depth)?;
        let read = read_depth_png(&path, 3, 2)?;
        assert_eq!(read, [0.5, 1.234, f32::INFINITY, 0.001, 65.535, 2.0]);
        let err = read_depth_png(&path, 2, 3).unwrap_err().to_string();
        assert!(err.contains("is 3 x 2, the frame 2 x 3"), "{err}");
        assert!(write_depth_png(&path, 4, 4, &depth).is_err());
        Ok(())
    }
}
