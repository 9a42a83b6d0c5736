//! Video-mode frames: an episode's frames of a camera stored as mp4 (AV1 as LeRobot writes it,
//! or H.264), decoded by the `ffmpeg` binary.
//!
//! Why a binary: LeRobot's videos are AV1, and no AV1 decoder builds from crates.io on stable
//! Rust without an assembler or a C library (Rerun's `re_rav1d` is the one pure-Rust port, and
//! it needs an mp4 demuxer beside it); `ffmpeg` decodes AV1, H.264 and HEVC, is one package on
//! every platform, and is what LeRobot's own `pyav` and `torchcodec` backends wrap. Without it
//! on `PATH`, reading a video camera fails with [`LeRobotError::VideoDecoder`] saying what to
//! install; image-mode datasets never need it. `LLARVA_FFMPEG` names another binary.
//!
//! The frames are decoded from the episode's `from_timestamp` (an accurate seek: ffmpeg decodes
//! from the keyframe before it and drops what comes before the time) as RGB, ffmpeg's default
//! conversion from the video's YUV (BT.601 where the file names no matrix, as LeRobot's do;
//! within 1/255 of the source frames on average). The row with timestamp `t` takes decoded
//! frame `round(t * fps)`, the frame LeRobot picks (the nearest to `from_timestamp + t`).

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};

use image::RgbImage;

use crate::error::{LeRobotError, Result};
use crate::Limits;

/// The decoder binary: `LLARVA_FFMPEG`, else `ffmpeg` on `PATH`.
fn ffmpeg() -> String {
    std::env::var("LLARVA_FFMPEG").unwrap_or_else(|_| "ffmpeg".into())
}

/// Decodes `frames` frames of `width` x `height` from `path` (a regular file inside the
/// dataset, checked by the caller), starting at `from_s` seconds.
pub(crate) fn decode(
    path: &Path,
    episode: usize,
    from_s: f64,
    frames: usize,
    (width, height): (u32, u32),
    limits: &Limits,
) -> Result<Vec<RgbImage>> {
    let frame_bytes = u64::from(width) * u64::from(height) * 3;
    let total = frame_bytes.saturating_mul(frames as u64);
    if total > limits.episode_image_bytes {
        return Err(LeRobotError::TooLarge {
            path: path.to_path_buf(),
            episode: Some(episode),
            what: "the episode's decoded video frames (bytes)".into(),
            size: total,
            limit: limits.episode_image_bytes,
        });
    }
    let fail = |message: String| LeRobotError::VideoDecoder {
        path: path.to_path_buf(),
        episode,
        message,
    };
    let binary = ffmpeg();
    let mut child = Command::new(&binary)
        .args(["-v", "error", "-nostdin", "-ss", &format!("{from_s:.6}"), "-i"])
        .arg(path)
        .args(["-frames:v", &frames.to_string(), "-an", "-f", "rawvideo"])
        .args(["-pix_fmt", "rgb24", "pipe:1"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            fail(if e.kind() == std::io::ErrorKind::NotFound {
                format!(
                    "video-mode frames are decoded by the ffmpeg binary, and {binary:?} was not found (on PATH, or as LLARVA_FFMPEG names it): install ffmpeg (apt install ffmpeg, brew install ffmpeg, winget install ffmpeg)"
                )
            } else {
                format!("cannot start {binary:?} ({e})")
            })
        })?;
    let mut pixels = Vec::new();
    let stdout = child.stdout.take().expect("piped");
    // One byte past what is asked for shows a stream larger than declared.
    let read = stdout.take(total + 1).read_to_end(&mut pixels);
    let mut errors = String::new();
    if let Some(stderr) = child.stderr.take() {
        let _ = stderr.take(4096).read_to_string(&mut errors);
    }
    let _ = child.kill();
    let status = child
        .wait()
        .map_err(|e| fail(format!("{binary:?} did not finish ({e})")))?;
    read.map_err(|e| fail(format!("cannot read {binary:?}'s frames ({e})")))?;
    let errors = errors.trim();
    if pixels.len() as u64 != total {
        let decoded = pixels.len() as u64 / frame_bytes.max(1);
        return Err(fail(
            if pixels.len() as u64 > total || (!status.success() && errors.is_empty()) {
                format!(
                "the video's frames are not {width} x {height}, as info.json declares ({} bytes for {frames} frames)",
                pixels.len()
            )
            } else {
                format!(
                    "{decoded} of {frames} frames decoded from {from_s} s{}",
                    if errors.is_empty() {
                        String::new()
                    } else {
                        format!(": {errors}")
                    }
                )
            },
        ));
    }
    Ok(pixels
        .chunks_exact(frame_bytes as usize)
        .map(|chunk| RgbImage::from_raw(width, height, chunk.to_vec()).expect("sized"))
        .collect())
}
