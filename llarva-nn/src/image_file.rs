//! Reading camera images from files for training and prediction: any PNG or JPEG, RGB, RGBA
//! or grey, 8 or 16 bit, turned into 8-bit RGB, with limits so that a hostile header cannot
//! make the reader allocate gigabytes.
//!
//! It reads files only; preprocessing for the vision encoder (padding, resizing,
//! normalising) is [`crate::Llarva::preprocess`]'s job.

use std::path::Path;

use image::{ImageReader, Limits, RgbImage};

use crate::error::{NnError, Result};

/// The largest image side accepted, in pixels. A camera frame is far smaller; a header
/// claiming more is either broken or hostile.
pub const MAX_IMAGE_SIDE_PX: u32 = 8192;

/// The most pixels a header may claim per byte of its file. PNG's deflate cannot squeeze
/// more than about 350 RGB pixels into a byte, nor JPEG more than a few hundred even for one
/// flat colour; a small file that claims a huge image is refused before any allocation.
pub const MAX_PIXELS_PER_FILE_BYTE: u64 = 2000;

/// One line of an error message: a decoder's message may hold newlines.
fn one_line(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}

fn reader(path: &Path) -> Result<ImageReader<std::io::BufReader<std::fs::File>>> {
    let io = |source| NnError::ImageUnreadable {
        path: path.to_path_buf(),
        source,
    };
    let metadata = std::fs::metadata(path).map_err(io)?;
    if metadata.len() == 0 {
        return Err(NnError::ImageEmpty {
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
            return Err(NnError::ImageFormat {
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
    let corrupt = |message: String| NnError::ImageCorrupt {
        path: path.to_path_buf(),
        message,
    };
    let (width, height) = reader(path)?
        .into_dimensions()
        .map_err(|e| corrupt(one_line(&e.to_string())))?;
    if width > MAX_IMAGE_SIDE_PX || height > MAX_IMAGE_SIDE_PX {
        return Err(NnError::ImageTooLarge {
            path: path.to_path_buf(),
            width,
            height,
        });
    }
    if width == 0 || height == 0 {
        return Err(corrupt(format!("{width}x{height} pixels")));
    }
    let bytes = std::fs::metadata(path)
        .map_err(|source| NnError::ImageUnreadable {
            path: path.to_path_buf(),
            source,
        })?
        .len();
    if u64::from(width) * u64::from(height) > MAX_PIXELS_PER_FILE_BYTE * bytes {
        return Err(corrupt(format!(
            "the header claims {width}x{height} pixels in a file of {bytes} bytes"
        )));
    }
    Ok((width, height))
}

/// Reads the image in `path` as 8-bit RGB (alpha dropped, grey replicated, 16-bit scaled).
///
/// # Errors
/// [`NnError::ImageUnreadable`], [`NnError::ImageEmpty`], [`NnError::ImageFormat`],
/// [`NnError::ImageTooLarge`] or [`NnError::ImageCorrupt`], each naming the file.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    // The header first, so that an absurd size is named as such before any allocation.
    image_dimensions(path)?;
    let mut reader = reader(path)?;
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE_PX);
    limits.max_image_height = Some(MAX_IMAGE_SIDE_PX);
    reader.limits(limits);
    let corrupt = |message: String| NnError::ImageCorrupt {
        path: path.to_path_buf(),
        message,
    };
    if reader.format() == Some(image::ImageFormat::Jpeg) {
        // The JPEG decoder fills a cut-off scan with grey and says nothing: the data must end
        // with its end-of-image marker (after the scan), or the file is short.
        let bytes = std::fs::read(path).map_err(|source| NnError::ImageUnreadable {
            path: path.to_path_buf(),
            source,
        })?;
        let scan = bytes.windows(2).position(|w| w == [0xFF, 0xDA]);
        let end = bytes.windows(2).rposition(|w| w == [0xFF, 0xD9]);
        if !matches!((scan, end), (Some(s), Some(e)) if e > s) {
            return Err(corrupt(
                "the JPEG data ends before its end-of-image marker".into(),
            ));
        }
    }
    let image = reader
        .decode()
        .map_err(|e| corrupt(one_line(&e.to_string())))?;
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
        let dir = tempfile::tempdir().map_err(|e| NnError::io("tempdir", e))?;
        let rgba = dir.path().join("rgba.png");
        std::fs::write(&rgba, png_bytes(7, 5)).map_err(|e| NnError::io(&rgba, e))?;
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
        assert!(matches!(read_rgb(&empty), Err(NnError::ImageEmpty { .. })));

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
            Err(NnError::ImageCorrupt { .. })
        ));

        // A JPEG cut short decodes to grey without a word from the decoder: refused.
        let mut jpeg = Vec::new();
        image::RgbImage::from_fn(64, 64, |x, y| image::Rgb([(x * 4) as u8, (y * 4) as u8, 9]))
            .write_to(
                &mut std::io::Cursor::new(&mut jpeg),
                image::ImageFormat::Jpeg,
            )
            .unwrap_or_else(|e| panic!("{e}"));
        let whole = write("whole.jpg", &jpeg);
        assert!(read_rgb(&whole).is_ok());
        let short = write("short.jpg", &jpeg[..jpeg.len() * 2 / 3]);
        let err = read_rgb(&short)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("end-of-image"), "{err}");
        // A JPEG header claiming 8000x8000 in a file of a few hundred bytes.
        let sof = jpeg
            .windows(2)
            .position(|w| w == [0xFF, 0xC0])
            .unwrap_or_else(|| panic!("a baseline JPEG has an SOF0 marker"));
        let mut huge = jpeg.clone();
        huge[sof + 5..sof + 7].copy_from_slice(&8000u16.to_be_bytes());
        huge[sof + 7..sof + 9].copy_from_slice(&8000u16.to_be_bytes());
        let huge = write("huge.jpg", &huge);
        let err = read_rgb(&huge)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("8000x8000") && err.contains("bytes"), "{err}");
        assert!(!err.contains('\n'), "{err}");

        let missing = dir.path().join("missing.png");
        assert!(matches!(
            read_rgb(&missing),
            Err(NnError::ImageUnreadable { .. })
        ));
    }
}
