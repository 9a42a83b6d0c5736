//! Episode media, as `llarva eval --save-episodes DIR` writes them: per played episode an
//! animated GIF of the camera frames and a PNG of the first frame with the executed trace
//! (ground truth, solid) against the model's first predicted trace (dashed). A played episode
//! is llarva-sim's and the predicted trace a model policy's ([`ModelEpisodeStats`]), so the
//! two meet here.
//!
//! Layout: `DIR/<task>/seed<s>_ep<e>.gif` and `DIR/<task>/seed<s>_ep<e>_trace.png`. Both are
//! written to a temporary sibling and renamed, so a reader never sees half a file. Drawing is
//! llarva-trace's; this module only picks sizes and file names.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::Context;
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, DynamicImage, RgbImage};
use llarva_prompt::Point;
use llarva_sim::{Camera, PlayedEpisode};
use llarva_trace::draw::{overlay, upscale, OverlayStyle};
use llarva_trace::{IntPixel, Trace};

use crate::ModelEpisodeStats;

/// Output pixels per camera pixel in the GIF (a 128x128 frame becomes 256x256).
pub const GIF_SCALE: u32 = 2;
/// Output pixels per camera pixel in the trace PNG.
pub const TRACE_SCALE: u32 = 4;
/// Frames per second of the GIF. The simulator runs at 20 Hz, so the GIF plays at half speed.
pub const GIF_FPS: u32 = 10;
/// The GIF quantizer's speed, 1 (best) to 30 (fastest): 10 is visually the same as 1 on
/// rendered scenes and several times faster.
const GIF_SPEED: i32 = 10;

/// The two files of one episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeMedia {
    /// The animated frames.
    pub gif: PathBuf,
    /// The first frame with the traces.
    pub trace_png: PathBuf,
}

/// Where episode `episode` of seed `seed_index` of `task` goes under `root`.
pub fn media_paths(root: &Path, task: &str, seed_index: usize, episode: usize) -> EpisodeMedia {
    let stem = format!("seed{seed_index}_ep{episode}");
    let folder = root.join(task);
    EpisodeMedia {
        gif: folder.join(format!("{stem}.gif")),
        trace_png: folder.join(format!("{stem}_trace.png")),
    }
}

fn temp_sibling(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map_or_else(|| "media".into(), |n| n.to_string_lossy().into_owned());
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

fn create_parent(path: &Path) -> anyhow::Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create the folder {}", parent.display()))?;
    }
    Ok(())
}

/// Writes `frames` as a looping GIF, each upscaled `scale` times, at `fps` frames per second.
///
/// # Errors
/// When there are no frames, or the file cannot be written; the message names the file.
pub fn save_gif(frames: &[RgbImage], path: &Path, scale: u32, fps: u32) -> anyhow::Result<()> {
    if frames.is_empty() {
        anyhow::bail!("no frames to write to {}", path.display());
    }
    create_parent(path)?;
    let temp = temp_sibling(path);
    let write = || -> anyhow::Result<()> {
        let file = File::create(&temp)?;
        let mut encoder = GifEncoder::new_with_speed(BufWriter::new(file), GIF_SPEED);
        encoder.set_repeat(Repeat::Infinite)?;
        let delay = Delay::from_numer_denom_ms(1000, fps.max(1));
        for frame in frames {
            let big = upscale(frame, scale)?;
            let rgba = DynamicImage::ImageRgb8(big).into_rgba8();
            encoder.encode_frame(image::Frame::from_parts(rgba, 0, 0, delay))?;
        }
        Ok(())
    };
    if let Err(err) = write() {
        let _ = std::fs::remove_file(&temp);
        return Err(err.context(format!("cannot write the GIF {}", path.display())));
    }
    std::fs::rename(&temp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// The executed trace: the TCP positions (metres, world frame, one per frame) projected
/// through the episode's camera, as `Episode::trace` does; points outside the image skipped.
///
/// # Errors
/// When a position cannot be projected (a broken camera).
pub fn executed_trace(camera: &Camera, tcp_positions_m: &[[f64; 3]]) -> anyhow::Result<Trace> {
    Trace::from_positions(camera, tcp_positions_m).context("projecting the executed trace")
}

/// A predicted trace (integer pixels of the frame) as a [`Trace`].
pub fn predicted_trace(points: &[Point]) -> Trace {
    let pixels: Vec<IntPixel> = points.iter().map(|p| IntPixel::new(p.x, p.y)).collect();
    Trace::from_int_pixels(&pixels)
}

/// Draws `executed` (solid) and `predicted` (dashed, when given) over `first_frame`,
/// upscaled `scale` times, and saves it as a PNG.
///
/// # Errors
/// When drawing fails or the file cannot be written; the message names the file.
pub fn save_trace_png(
    first_frame: &RgbImage,
    executed: &Trace,
    predicted: Option<&Trace>,
    path: &Path,
    scale: u32,
) -> anyhow::Result<()> {
    create_parent(path)?;
    let figure = overlay(
        first_frame,
        Some(executed),
        predicted,
        &OverlayStyle::scaled(scale),
    )
    .with_context(|| format!("cannot draw {}", path.display()))?;
    let temp = temp_sibling(path);
    let written = figure
        .save_with_format(&temp, image::ImageFormat::Png)
        .with_context(|| format!("cannot write the PNG {}", path.display()));
    if let Err(err) = written {
        let _ = std::fs::remove_file(&temp);
        return Err(err);
    }
    std::fs::rename(&temp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// Writes the GIF and the trace PNG of one played episode under `root` ([`media_paths`]),
/// the predicted trace from `stats` where a model policy played it. An episode played without
/// frames (`EvalOptions::keep_media` off) is an error, as [`save_gif`] says.
///
/// # Errors
/// When a file cannot be written or the trace cannot be projected; the message names the file.
pub fn save_episode_media(
    root: &Path,
    camera: &Camera,
    played: &PlayedEpisode,
    stats: Option<&ModelEpisodeStats>,
) -> anyhow::Result<EpisodeMedia> {
    let job = &played.job;
    let paths = media_paths(root, job.task.name(), job.seed_index, job.episode);
    save_gif(&played.frames, &paths.gif, GIF_SCALE, GIF_FPS)?;
    let Some(first) = played.frames.first() else {
        return Ok(paths);
    };
    let executed = executed_trace(camera, &played.tcp_positions_m)?;
    let predicted = stats
        .and_then(|s| s.first_trace.as_deref())
        .map(predicted_trace);
    save_trace_png(
        first,
        &executed,
        predicted.as_ref(),
        &paths.trace_png,
        TRACE_SCALE,
    )?;
    Ok(paths)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn paths_follow_the_documented_layout() {
        let media = media_paths(Path::new("out"), "reach_target", 2, 7);
        assert_eq!(media.gif, Path::new("out/reach_target/seed2_ep7.gif"));
        assert_eq!(
            media.trace_png,
            Path::new("out/reach_target/seed2_ep7_trace.png")
        );
    }

    #[test]
    fn a_gif_round_trips_its_frame_count_and_size() -> anyhow::Result<()> {
        let dir = tempfile::tempdir()?;
        let frames: Vec<RgbImage> = (0..3u8)
            .map(|i| RgbImage::from_pixel(8, 6, Rgb([80 * i, 40, 200])))
            .collect();
        let path = dir.path().join("a/b.gif");
        save_gif(&frames, &path, 2, 10)?;
        let decoder =
            image::codecs::gif::GifDecoder::new(std::io::BufReader::new(File::open(&path)?))?;
        let decoded = image::AnimationDecoder::into_frames(decoder).collect_frames()?;
        assert_eq!(decoded.len(), 3);
        assert_eq!(decoded[0].buffer().dimensions(), (16, 12));
        assert!(save_gif(&[], &path, 2, 10).is_err());
        Ok(())
    }
}
