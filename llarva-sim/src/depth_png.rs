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

/// Reads a depth PNG (16-bit grey, millimetres) as metres, row-major, `f32::INFINITY` where it
/// holds 0. The image must be `width x height`, the size of the colour frame it belongs to.
/// Everything is checked from the file's metadata and the PNG header before a pixel is
/// decoded: only a regular file is opened (a FIFO would block), its size and its colour type
/// come from the header (a 16 000² file is refused without decoding it), and an 8-bit or
/// colour PNG is refused rather than read as millimetres up to 255.
///
/// # Errors
/// [`SimError::DepthFormat`] for a file that is not a regular file or not 16-bit grey;
/// [`SimError::DepthSize`] for another size; [`SimError::Png`] for a file that cannot be
/// read or decoded; each naming the file.
pub fn read_depth_png(path: &Path, width: u32, height: u32) -> Result<Vec<f32>, SimError> {
    let format = |found: &str| SimError::DepthFormat {
        path: path.to_path_buf(),
        found: found.to_string(),
    };
    let png = |source| SimError::Png {
        action: "decode",
        path: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(|source| SimError::Io {
        action: "read",
        path: path.to_path_buf(),
        source,
    })?;
    if !meta.is_file() {
        return Err(format("not a regular file"));
    }
    let file = std::fs::File::open(path).map_err(|source| SimError::Io {
        action: "open",
        path: path.to_path_buf(),
        source,
    })?;
    let decoder =
        image::codecs::png::PngDecoder::new(std::io::BufReader::new(file)).map_err(png)?;
    let found = image::ImageDecoder::dimensions(&decoder);
    if found != (width, height) {
        return Err(SimError::DepthSize {
            path: path.to_path_buf(),
            found,
            expected: (width, height),
        });
    }
    let colour = image::ImageDecoder::color_type(&decoder);
    if colour != image::ColorType::L16 {
        return Err(format(&format!("{colour:?}")));
    }
    let depth = image::DynamicImage::from_decoder(decoder)
        .map_err(png)?
        .into_luma16();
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

    fn temp_dir() -> Result<tempfile::TempDir, SimError> {
        tempfile::tempdir().map_err(|source| SimError::Io {
            action: "create",
            path: "a temporary folder".into(),
            source,
        })
    }

    #[test]
    fn depth_round_trips_to_the_millimetre_and_keeps_misses() -> Result<(), SimError> {
        let dir = temp_dir()?;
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

    /// Issue 42: an 8-bit depth PNG was read silently as millimetres up to 255, a huge one was
    /// decoded (520 MB for 16 000²) before its size was checked, and a FIFO blocked.
    #[test]
    fn a_depth_png_of_another_kind_or_size_is_refused_from_its_header() -> Result<(), SimError> {
        let dir = temp_dir()?;
        let grey8 = dir.path().join("grey8.png");
        image::GrayImage::from_pixel(3, 2, Luma([200]))
            .save(&grey8)
            .map_err(|source| SimError::Png {
                action: "encode",
                path: grey8.clone(),
                source,
            })?;
        let err = read_depth_png(&grey8, 3, 2).unwrap_err().to_string();
        assert!(
            err.contains("is L8, not a 16-bit grey PNG") && err.contains("grey8.png"),
            "{err}"
        );
        // A PNG header claiming 16 000 x 16 000, with no pixel data behind it: refused on the
        // header's size, so nothing is decoded.
        let mut header = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&16_000u32.to_be_bytes());
        ihdr.extend_from_slice(&16_000u32.to_be_bytes());
        ihdr.extend_from_slice(&[16, 0, 0, 0, 0]);
        for (kind, data) in [(&b"IHDR"[..], &ihdr[..]), (b"IDAT", &[]), (b"IEND", &[])] {
            let chunk = [kind, data].concat();
            header.extend_from_slice(&(data.len() as u32).to_be_bytes());
            header.extend_from_slice(&chunk);
            header.extend_from_slice(&crc32fast::hash(&chunk).to_be_bytes());
        }
        let huge = dir.path().join("huge.png");
        std::fs::write(&huge, &header).map_err(|source| SimError::Io {
            action: "write",
            path: huge.clone(),
            source,
        })?;
        let err = read_depth_png(&huge, 128, 128).unwrap_err().to_string();
        assert!(
            err.contains("is 16000 x 16000, the frame 128 x 128"),
            "{err}"
        );
        #[cfg(unix)]
        {
            let fifo = dir.path().join("fifo.png");
            let made = std::process::Command::new("mkfifo").arg(&fifo).status();
            if made.is_ok_and(|s| s.success()) {
                let err = read_depth_png(&fifo, 3, 2).unwrap_err().to_string();
                assert!(err.contains("not a regular file"), "{err}");
            }
        }
        Ok(())
    }
}
