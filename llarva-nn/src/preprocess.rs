//! Image preprocessing as LLaVA-1.5 does it: pad to a square with the mean colour, resize,
//! normalise per channel. Plus the training-time augmentation of the default model.
use candle_core::{Device, Tensor};
use image::{imageops::FilterType, Rgb, RgbImage};

use crate::error::Result;
use crate::store::SplitMix64;

/// Pads `image` to a square with `mean` (0-1 per channel) as the fill, centred as LLaVA's
/// `expand2square`.
///
/// ```
/// use image::RgbImage;
/// let square = llarva_nn::expand_to_square(&RgbImage::new(4, 2), [0.5, 0.5, 0.5]);
/// assert_eq!(square.dimensions(), (4, 4));
/// assert_eq!(square.get_pixel(0, 0).0, [128, 128, 128]);
/// assert_eq!(square.get_pixel(0, 1).0, [0, 0, 0]);
/// ```
pub fn expand_to_square(image: &RgbImage, mean: [f32; 3]) -> RgbImage {
    let (w, h) = image.dimensions();
    if w == h {
        return image.clone();
    }
    let side = w.max(h);
    let fill = Rgb(mean.map(|m| (m * 255.0).round().clamp(0.0, 255.0) as u8));
    let mut out = RgbImage::from_pixel(side, side, fill);
    let (dx, dy) = ((side - w) / 2, (side - h) / 2);
    image::imageops::replace(&mut out, image, i64::from(dx), i64::from(dy));
    out
}

/// The model input for `image`: padded to a square, resized to `size x size` (bicubic, as
/// CLIP's processor), scaled to 0-1 and normalised with `mean` and `std`: a `3 x size x size`
/// f32 tensor.
///
/// ```
/// use candle_core::Device;
/// let image = image::RgbImage::from_pixel(20, 10, image::Rgb([255, 0, 0]));
/// let t = llarva_nn::preprocess(&image, 8, [0.5; 3], [0.5; 3], &Device::Cpu)?;
/// assert_eq!(t.dims(), &[3, 8, 8]);
/// let red = t.get(0)?.get(4)?.get(4)?.to_scalar::<f32>()?;
/// assert!((red - 1.0).abs() < 1e-6);
/// # Ok::<(), llarva_nn::NnError>(())
/// ```
///
/// # Errors
/// [`NnError::Data`](crate::NnError::Data) for an empty image.
pub fn preprocess(
    image: &RgbImage,
    size: u32,
    mean: [f32; 3],
    std: [f32; 3],
    device: &Device,
) -> Result<Tensor> {
    if image.width() == 0 || image.height() == 0 || size == 0 {
        return Err(crate::error::NnError::Data(format!(
            "cannot preprocess a {}x{} image to {size}x{size}",
            image.width(),
            image.height()
        )));
    }
    let square = expand_to_square(image, mean);
    let resized = if square.dimensions() == (size, size) {
        square
    } else {
        image::imageops::resize(&square, size, size, FilterType::CatmullRom)
    };
    Ok(to_tensor(&resized, mean, std, device)?)
}

fn to_tensor(
    image: &RgbImage,
    mean: [f32; 3],
    std: [f32; 3],
    device: &Device,
) -> candle_core::Result<Tensor> {
    let (w, h) = image.dimensions();
    let (w, h) = (w as usize, h as usize);
    let mut data = vec![0f32; 3 * w * h];
    for (x, y, pixel) in image.enumerate_pixels() {
        for c in 0..3 {
            let v = f32::from(pixel.0[c]) / 255.0;
            data[c * w * h + y as usize * w + x as usize] = (v - mean[c]) / std[c];
        }
    }
    Tensor::from_vec(data, (3, h, w), device)
}

/// Training-time augmentation: a random shift of up to `max_shift_px` pixels (the border
/// repeats the edge, as a padded random crop) and colour jitter of brightness and contrast by up
/// to `jitter` (0.1 is 10 percent).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    /// Largest shift in pixels, in each direction.
    pub max_shift_px: u32,
    /// Largest relative change of brightness and of contrast.
    pub jitter: f32,
}

impl Default for Augment {
    fn default() -> Self {
        Augment {
            max_shift_px: 4,
            jitter: 0.1,
        }
    }
}

impl Augment {
    /// An augmented copy of `image`, drawn from `rng`.
    ///
    /// ```
    /// use llarva_nn::{Augment, SplitMix64};
    /// let image = image::RgbImage::from_pixel(16, 16, image::Rgb([100, 100, 100]));
    /// let out = Augment::default().apply(&image, &mut SplitMix64::new(3));
    /// assert_eq!(out.dimensions(), (16, 16));
    /// ```
    pub fn apply(&self, image: &RgbImage, rng: &mut SplitMix64) -> RgbImage {
        self.apply_with_shift(image, rng).0
    }

    /// [`Augment::apply`], also returning the shift `(dx, dy)` in pixels: what was at `(x, y)`
    /// is now at `(x + dx, y + dy)` (edges repeat), so labels in image coordinates, such as a
    /// trace, can move with the image.
    ///
    /// ```
    /// use llarva_nn::{Augment, SplitMix64};
    /// let mut image = image::RgbImage::new(16, 16);
    /// image.put_pixel(8, 8, image::Rgb([255, 255, 255]));
    /// let shift_only = Augment { max_shift_px: 3, jitter: 0.0 };
    /// let (out, (dx, dy)) = shift_only.apply_with_shift(&image, &mut SplitMix64::new(5));
    /// assert_eq!(out.get_pixel((8 + dx) as u32, (8 + dy) as u32).0, [255, 255, 255]);
    /// ```
    pub fn apply_with_shift(
        &self,
        image: &RgbImage,
        rng: &mut SplitMix64,
    ) -> (RgbImage, (i64, i64)) {
        let (w, h) = image.dimensions();
        let shift = i64::from(self.max_shift_px);
        let mut draw = |span: i64| {
            if span == 0 {
                0
            } else {
                (rng.next_u64() % (2 * span as u64 + 1)) as i64 - span
            }
        };
        let (dx, dy) = (draw(shift), draw(shift));
        let brightness = 1.0 + self.jitter * (2.0 * rng.next_f64() as f32 - 1.0);
        let contrast = 1.0 + self.jitter * (2.0 * rng.next_f64() as f32 - 1.0);
        let mean = {
            let sum: f64 = image.pixels().flat_map(|p| p.0).map(f64::from).sum();
            (sum / (3.0 * f64::from(w.max(1)) * f64::from(h.max(1)))) as f32
        };
        let out = RgbImage::from_fn(w, h, |x, y| {
            let sx = (i64::from(x) - dx).clamp(0, i64::from(w) - 1) as u32;
            let sy = (i64::from(y) - dy).clamp(0, i64::from(h) - 1) as u32;
            let p = image.get_pixel(sx, sy).0;
            Rgb(p.map(|v| {
                let v = (f32::from(v) - mean) * contrast + mean;
                (v * brightness).round().clamp(0.0, 255.0) as u8
            }))
        });
        (out, (dx, dy))
    }
}
