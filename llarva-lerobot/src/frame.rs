//! One row of a dataset's data, and its camera image as the dataset stores it (encoded).

use std::io::Cursor;

use image::{ImageFormat, ImageReader, RgbImage};

/// One row of an episode: a frame of the camera and the robot's state and action at it.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The episode (`episode_index`).
    pub episode_index: usize,
    /// The frame's position in its episode, from 0 (`frame_index`).
    pub frame_index: usize,
    /// The row's index over the whole dataset (`index`).
    pub index: u64,
    /// Seconds since the episode's start (`timestamp`: `frame_index / fps` as LeRobot
    /// records it, a float32 widened exactly).
    pub timestamp_s: f64,
    /// The task of the row (`task_index`), a key of [`crate::Dataset::task`].
    pub task_index: usize,
    /// `observation.state`, widened exactly from the stored floats.
    pub state: Vec<f64>,
    /// `action`, widened exactly from the stored floats.
    pub action: Vec<f64>,
    /// The camera's image, when a camera was asked for.
    pub image: Option<EncodedImage>,
}

/// A camera frame as the dataset holds it: the encoded file's bytes (PNG for LeRobot's image
/// mode) and the size its header gives. Kept encoded: writing it out again is a copy of the
/// bytes, and decoding ([`EncodedImage::decode_rgb`]) happens only where pixels are needed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodedImage {
    /// The file's bytes, as stored.
    pub bytes: Vec<u8>,
    /// Their format (PNG or JPEG).
    pub format: ImageFormat,
    /// Width in pixels, from the header.
    pub width: u32,
    /// Height in pixels, from the header.
    pub height: u32,
}

impl EncodedImage {
    /// Reads the header of an encoded image (PNG or JPEG), refusing a side over `max_side`
    /// pixels before any pixel is decoded.
    ///
    /// ```
    /// use llarva_lerobot::EncodedImage;
    /// let mut png = Vec::new();
    /// image::RgbImage::new(4, 3)
    ///     .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
    ///     .unwrap();
    /// let encoded = EncodedImage::from_bytes(png, 8192)?;
    /// assert_eq!((encoded.width, encoded.height, encoded.extension()), (4, 3, "png"));
    /// assert_eq!(encoded.decode_rgb(8192)?.dimensions(), (4, 3));
    /// # Ok::<(), String>(())
    /// ```
    ///
    /// # Errors
    /// The reason, as text: an unknown format, a broken header, a side too large.
    pub fn from_bytes(bytes: Vec<u8>, max_side: u32) -> Result<EncodedImage, String> {
        let reader = ImageReader::new(Cursor::new(&bytes))
            .with_guessed_format()
            .map_err(|e| e.to_string())?;
        let format = match reader.format() {
            Some(format @ (ImageFormat::Png | ImageFormat::Jpeg)) => format,
            Some(other) => {
                return Err(format!("a {other:?} image; frames are read as PNG or JPEG"))
            }
            None => {
                return Err(format!(
                    "{} bytes that are not an image (no PNG or JPEG signature)",
                    bytes.len()
                ))
            }
        };
        let (width, height) = reader.into_dimensions().map_err(|e| e.to_string())?;
        if width > max_side || height > max_side {
            return Err(format!(
                "a {width} x {height} image, over the limit of {max_side} pixels a side"
            ));
        }
        Ok(EncodedImage {
            bytes,
            format,
            width,
            height,
        })
    }

    /// The file extension of its format: `png` or `jpg`.
    pub fn extension(&self) -> &'static str {
        match self.format {
            ImageFormat::Jpeg => "jpg",
            _ => "png",
        }
    }

    /// Decodes the pixels to 8-bit RGB (grey and RGBA converted, 16-bit scaled), refusing a
    /// side over `max_side` pixels.
    ///
    /// # Errors
    /// The decoder's reason, as text (a truncated or corrupt file).
    pub fn decode_rgb(&self, max_side: u32) -> Result<RgbImage, String> {
        let mut reader = ImageReader::with_format(Cursor::new(&self.bytes), self.format);
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(max_side);
        limits.max_image_height = Some(max_side);
        reader.limits(limits);
        Ok(reader.decode().map_err(|e| e.to_string())?.to_rgb8())
    }
}
