//! Reading camera images from files: any PNG or JPEG, RGB, RGBA or grey, 8 or 16 bit, turned
//! into 8-bit RGB, with limits so that a hostile header cannot make us allocate gigabytes.

use std::path::Path;

use image::{ImageReader, Limits, RgbImage};

/// The largest side accepted, in pixels. A camera frame is far smaller; a header claiming more
/// is either broken or hostile.
pub const MAX_SIDE_PX: u32 = 8192;

/// Why an image could not be read. Each message names the file.
#[derive(Debug, thiserror::Error)]
pub enum ImageInputError {
    /// The file could not be opened or read.
    #[error("cannot read image {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file has no bytes.
    #[error("image {path} is an empty file")]
    Empty {
        /// The file.
        path: String,
    },
    /// The bytes are not a format we decode.
    #[error("{path} is not a PNG or JPEG image")]
    UnknownFormat {
        /// The file.
        path: String,
    },
    /// The header claims a size beyond [`MAX_SIDE_PX`].
    #[error("image {path} claims to be {width}x{height} pixels; the limit is {MAX_SIDE_PX} on each side")]
    TooLarge {
        /// The file.
        path: String,
        /// Claimed width in pixels.
        width: u32,
        /// Claimed height in pixels.
        height: u32,
    },
    /// The header or the pixel data is broken (a truncated file, say).
    #[error("image {path} cannot be decoded ({message}); is the file truncated or corrupt?")]
    Corrupt {
        /// The file.
        path: String,
        /// The decoder's message.
        message: String,
    },
}

fn reader(path: &Path) -> Result<ImageReader<std::io::BufReader<std::fs::File>>, ImageInputError> {
    let shown = path.display().to_string();
    let metadata = std::fs::metadata(path).map_err(|source| ImageInputError::Io {
        path: shown.clone(),
        source,
    })?;
    if metadata.len() == 0 {
        return Err(ImageInputError::Empty { path: shown });
    }
    let io = |source| ImageInputError::Io {
        path: shown.clone(),
        source,
    };
    // Trust the bytes, not the extension: a text file named .png is not a PNG.
    let mut magic = [0u8; 16];
    let mut file = std::fs::File::open(path).map_err(io)?;
    let read = std::io::Read::read(&mut file, &mut magic).map_err(io)?;
    let format = match image::guess_format(&magic[..read]) {
        Ok(format @ (image::ImageFormat::Png | image::ImageFormat::Jpeg)) => format,
        _ => return Err(ImageInputError::UnknownFormat { path: shown }),
    };
    let mut reader = ImageReader::open(path).map_err(io)?;
    reader.set_format(format);
    Ok(reader)
}

/// The size of the image in `path`, in pixels, read from its header only.
///
/// # Errors
/// As [`load_rgb`], without decoding the pixels.
pub fn dimensions(path: &Path) -> Result<(u32, u32), ImageInputError> {
    let shown = path.display().to_string();
    let (width, height) =
        reader(path)?
            .into_dimensions()
            .map_err(|e| ImageInputError::Corrupt {
                path: shown.clone(),
                message: e.to_string(),
            })?;
    if width > MAX_SIDE_PX || height > MAX_SIDE_PX {
        return Err(ImageInputError::TooLarge {
            path: shown,
            width,
            height,
        });
    }
    if width == 0 || height == 0 {
        return Err(ImageInputError::Corrupt {
            path: shown,
            message: format!("{width}x{height} pixels"),
        });
    }
    Ok((width, height))
}

/// Reads the image in `path` as 8-bit RGB (alpha dropped, grey replicated, 16-bit scaled).
///
/// # Errors
/// A clear [`ImageInputError`] for a missing, empty, unknown, oversized or corrupt file.
pub fn load_rgb(path: &Path) -> Result<RgbImage, ImageInputError> {
    let shown = path.display().to_string();
    // The header first, so that an absurd size is named as such before any allocation.
    dimensions(path)?;
    let mut reader = reader(path)?;
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_SIDE_PX);
    limits.max_image_height = Some(MAX_SIDE_PX);
    reader.limits(limits);
    let image = reader.decode().map_err(|e| ImageInputError::Corrupt {
        path: shown,
        message: e.to_string(),
    })?;
    Ok(image.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayImage, ImageBuffer, Luma, Rgba, RgbaImage};

    fn png_bytes(width: u32, height: u32) -> Vec<u8> {
        let img = RgbaImage::from_pixel(width, height, Rgba([10, 20, 30, 255]));
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
        bytes
    }

    #[test]
    fn reads_rgba_grey_16_bit_and_jpeg() {
        let dir = tempfile::tempdir().unwrap();
        let rgba = dir.path().join("rgba.png");
        std::fs::write(&rgba, png_bytes(7, 5)).unwrap();
        let img = load_rgb(&rgba).unwrap();
        assert_eq!(img.dimensions(), (7, 5));
        assert_eq!(img.get_pixel(0, 0).0, [10, 20, 30]);

        let grey = dir.path().join("grey16.png");
        let g: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_pixel(4, 4, Luma([65535]));
        g.save(&grey).unwrap();
        assert_eq!(load_rgb(&grey).unwrap().get_pixel(1, 1).0, [255, 255, 255]);

        let jpeg = dir.path().join("frame.jpg");
        GrayImage::from_pixel(16, 8, Luma([128]))
            .save(&jpeg)
            .unwrap();
        assert_eq!(load_rgb(&jpeg).unwrap().dimensions(), (16, 8));
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.png");
        std::fs::write(&empty, b"").unwrap();
        assert!(matches!(
            load_rgb(&empty),
            Err(ImageInputError::Empty { .. })
        ));

        let text = dir.path().join("notes.png");
        std::fs::write(&text, b"just some text, not a picture").unwrap();
        let err = load_rgb(&text).unwrap_err();
        assert!(
            matches!(err, ImageInputError::UnknownFormat { .. }),
            "{err}"
        );
        assert!(err.to_string().contains("notes.png"));

        let truncated = dir.path().join("truncated.png");
        let bytes = png_bytes(64, 64);
        std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
        assert!(matches!(
            load_rgb(&truncated),
            Err(ImageInputError::Corrupt { .. })
        ));

        // A 1x1 PNG whose header (with a valid CRC) claims 60000x60000.
        let huge = dir.path().join("huge.png");
        let mut header = png_bytes(1, 1);
        header[16..20].copy_from_slice(&60000u32.to_be_bytes());
        header[20..24].copy_from_slice(&60000u32.to_be_bytes());
        let crc = crc32fast::hash(&header[12..29]);
        header[29..33].copy_from_slice(&crc.to_be_bytes());
        std::fs::write(&huge, &header).unwrap();
        let err = load_rgb(&huge).unwrap_err();
        assert!(
            matches!(
                err,
                ImageInputError::TooLarge {
                    width: 60000,
                    height: 60000,
                    ..
                }
            ),
            "{err}"
        );

        let missing = dir.path().join("missing.png");
        assert!(matches!(
            load_rgb(&missing),
            Err(ImageInputError::Io { .. })
        ));
    }
}
