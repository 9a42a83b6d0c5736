//! Reading camera images from files for training and prediction: any PNG or JPEG, RGB, RGBA
//! or grey, 8 or 16 bit, turned into 8-bit RGB, with limits so that a hostile header cannot
//! make the reader allocate gigabytes.
//!
//! It reads files only; preprocessing for the vision encoder (padding, resizing,
//! normalising) is [`crate::Llarva::preprocess`]'s job.

use std::path::Path;

use image::{ImageReader, Limits, RgbImage};

use crate::error::{ModelError, Result};

/// The largest image side accepted, in pixels. A camera frame is far smaller; a header
/// claiming more is either broken or hostile.
pub const MAX_IMAGE_SIDE_PX: u32 = 8192;

fn reader(path: &Path) -> Result<ImageReader<std::io::BufReader<std::fs::File>>> {
    let io = |source| ModelError::ImageUnreadable {
        path: path.to_path_buf(),
        source,
    };
    let metadata = std::fs::metadata(path).map_err(io)?;
    if metadata.len() == 0 {
        return Err(ModelError::ImageEmpty {
            path: path.to_path_buf(),
        });
    }
    // Trust the bytes, not the extension: a text file named .png is not a PNG.
    let mut magic = [0u8; 16];
    let mut file = std::fs::File::open(path).map_err(io)?;
    let read = std::io::Read::read(&mut file, &mut magic).map_err(io)?;
    let format = match image::guess_format(&magic[..read]) {
        Ok(format @ (image::ImageFormat::Png | image::ImageFormat::Jpeg)) => format,
        _ => {
            return Err(ModelError::ImageFormat {
                path: path.to_path_buf(),
            })
        }
    };
    let mut reader = ImageReader::open(path).map_err(io)?;
    reader.set_format(format);
    Ok(reader)
}

/// The size of the image in `path`, in pixels, read from its header only.
///
/// # Errors
/// As [`read_rgb`], without decoding the pixels.
pub fn image_dimensions(path: &Path) -> Result<(u32, u32)> {
    let corrupt = |message: String| ModelError::ImageCorrupt {
        path: path.to_path_buf(),
        message,
    };
    let (width, height) = reader(path)?
        .into_dimensions()
        .map_err(|e| corrupt(e.to_string()))?;
    if width > MAX_IMAGE_SIDE_PX || height > MAX_IMAGE_SIDE_PX {
        return Err(ModelError::ImageTooLarge {
            path: path.to_path_buf(),
            width,
            height,
        });
    }
    if width == 0 || height == 0 {
        return Err(corrupt(format!("{width}x{height} pixels")));
    }
    Ok((width, height))
}

/// Reads the image in `path` as 8-bit RGB (alpha dropped, grey replicated, 16-bit scaled).
///
/// # Errors
/// [`ModelError::ImageUnreadable`], [`ModelError::ImageEmpty`], [`ModelError::ImageFormat`],
/// [`ModelError::ImageTooLarge`] or [`ModelError::ImageCorrupt`], each naming the file.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    // The header first, so that an absurd size is named as such before any allocation.
    image_dimensions(path)?;
    let mut reader = reader(path)?;
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE_PX);
    limits.max_image_height = Some(MAX_IMAGE_SIDE_PX);
    reader.limits(limits);
    let image = reader.decode().map_err(|e| ModelError::ImageCorrupt {
        path: path.to_path_buf(),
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
        .unwrap_or_else(|e| panic!("{e}"));
        bytes
    }

    #[test]
    fn reads_rgba_grey_16_bit_and_jpeg() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| ModelError::io("tempdir", e))?;
        let rgba = dir.path().join("rgba.png");
        std::fs::write(&rgba, png_bytes(7, 5)).map_err(|e| ModelError::io(&rgba, e))?;
        let img = read_rgb(&rgba)?;
        assert_eq!(img.dimensions(), (7, 5));
        assert_eq!(img.get_pixel(0, 0).0, [10, 20, 30]);

        let grey = dir.path().join("grey16.png");
        let g: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_pixel(4, 4, Luma([65535]));
        g.save(&grey).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(read_rgb(&grey)?.get_pixel(1, 1).0, [255, 255, 255]);

        let jpeg = dir.path().join("frame.jpg");
        GrayImage::from_pixel(16, 8, Luma([128]))
            .save(&jpeg)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(read_rgb(&jpeg)?.dimensions(), (16, 8));
        Ok(())
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let write = |name: &str, bytes: &[u8]| {
            let path = dir.path().join(name);
            std::fs::write(&path, bytes).unwrap_or_else(|e| panic!("{e}"));
            path
        };
        let empty = write("empty.png", b"");
        assert!(matches!(
            read_rgb(&empty),
            Err(ModelError::ImageEmpty { .. })
        ));

        let text = write("notes.png", b"just some text, not a picture");
        let err = read_rgb(&text)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            err.contains("notes.png") && err.contains("not a PNG or JPEG"),
            "{err}"
        );

        let bytes = png_bytes(64, 64);
        let truncated = write("truncated.png", &bytes[..bytes.len() / 2]);
        assert!(matches!(
            read_rgb(&truncated),
            Err(ModelError::ImageCorrupt { .. })
        ));

        let missing = dir.path().join("missing.png");
        assert!(matches!(
            read_rgb(&missing),
            Err(ModelError::ImageUnreadable { .. })
        ));
    }
}
