//! The datasets LeRobot itself wrote (`tests/fixtures/`, copied unchanged from the project's
//! `shared/lerobot/`): every image-mode one reads with the frames, states, actions, tasks and
//! indices its `EXPECTED.json` gives, pixel for pixel.
// The helpers outside the #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use llarva_lerobot::{CodebaseVersion, Dataset, LeRobotError};
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// What `make_fixtures.py` put into each dataset, from its `EXPECTED.json`.
struct Expected {
    fps: f64,
    episodes: usize,
    frames: usize,
    camera: String,
    size: (u32, u32),
    tasks: Vec<String>,
    square: u32,
    corner: [u32; 4],
    colours: Vec<[u8; 3]>,
    backgrounds: Vec<[u8; 3]>,
}

fn rgb(value: &Value) -> [u8; 3] {
    let c: Vec<u8> = serde_json::from_value(value.clone()).unwrap();
    [c[0], c[1], c[2]]
}

fn expected(path: &Path) -> Expected {
    let json: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let square = &json["square"];
    let int = |v: &Value| v.as_u64().unwrap() as u32;
    Expected {
        fps: json["fps"].as_f64().unwrap(),
        episodes: json["episodes"].as_u64().unwrap() as usize,
        frames: json["frames_per_episode"].as_u64().unwrap() as usize,
        camera: json["camera"].as_str().unwrap().to_string(),
        size: (int(&json["width"]), int(&json["height"])),
        tasks: serde_json::from_value(json["tasks_by_episode"].clone()).unwrap(),
        square: int(&square["size"]),
        corner: [
            int(&square["X0"]),
            int(&square["DX"]),
            int(&square["Y0"]),
            int(&square["DY"]),
        ],
        colours: square["colour_by_episode"]
            .as_array()
            .unwrap()
            .iter()
            .map(rgb)
            .collect(),
        backgrounds: json["background_by_episode"]
            .as_array()
            .unwrap()
            .iter()
            .map(rgb)
            .collect(),
    }
}

/// Checks one dataset against its expectations: image mode pixel for pixel; video mode
/// (`video`) by each frame's mean error, at most 3/255 as LeRobot's own reader gives. Returns
/// the largest mean error of a frame.
fn check_dataset(dir: &Path, expected: &Expected, version: CodebaseVersion, video: bool) -> f64 {
    let dataset = Dataset::open(dir).unwrap();
    assert_eq!(dataset.version(), version, "{}", dir.display());
    assert_eq!(dataset.info().fps, expected.fps);
    assert_eq!(dataset.episodes().len(), expected.episodes);
    assert_eq!(dataset.camera(None).unwrap(), expected.camera);
    assert_eq!(dataset.cameras(), vec![expected.camera.as_str()]);
    let [x0, dx, y0, dy] = expected.corner;
    let mut worst = 0.0f64;
    for (e, episode) in dataset.episodes().iter().enumerate() {
        assert_eq!(episode.index, e);
        assert_eq!(episode.task(), expected.tasks[e]);
        assert_eq!(episode.length, expected.frames);
        let frames = dataset.read_episode(e, Some(&expected.camera)).unwrap();
        assert_eq!(frames.len(), expected.frames);
        for (f, frame) in frames.iter().enumerate() {
            let base = (1000 * e + 10 * f) as f64;
            let state: Vec<f64> = (0..8).map(|j| base + j as f64).collect();
            let action: Vec<f64> = state.iter().map(|s| -s).collect();
            assert_eq!(frame.state, state, "episode {e} frame {f}");
            assert_eq!(frame.action, action, "episode {e} frame {f}");
            assert_eq!(frame.episode_index, e);
            assert_eq!(frame.frame_index, f);
            assert_eq!(frame.index, (e * expected.frames + f) as u64);
            assert_eq!(frame.timestamp_s as f32, f as f32 / expected.fps as f32);
            assert_eq!(
                dataset.task(frame.task_index),
                Some(expected.tasks[e].as_str())
            );
            let encoded = frame.image.as_ref().unwrap();
            assert_eq!(encoded.format, image::ImageFormat::Png);
            assert_eq!((encoded.width, encoded.height), expected.size);
            let image = encoded.decode_rgb(8192).unwrap();
            let (sx, sy) = (x0 + dx * f as u32, y0 + dy * e as u32);
            let mut error = 0.0;
            for (x, y, pixel) in image.enumerate_pixels() {
                let inside = (sx..sx + expected.square).contains(&x)
                    && (sy..sy + expected.square).contains(&y);
                let want = if inside {
                    expected.colours[e]
                } else {
                    expected.backgrounds[e]
                };
                if video {
                    error += pixel
                        .0
                        .iter()
                        .zip(want)
                        .map(|(&a, b)| f64::from(a.abs_diff(b)))
                        .sum::<f64>();
                } else {
                    assert_eq!(pixel.0, want, "episode {e} frame {f} pixel ({x}, {y})");
                }
            }
            let mean = error / f64::from(image.width() * image.height() * 3);
            assert!(
                mean <= 3.0,
                "episode {e} frame {f}: mean error {mean:.2}/255"
            );
            worst = worst.max(mean);
        }
    }
    worst
}

#[test]
fn lerobot_0_4_4_image_mode_v3_0_reads_exactly() {
    let expected = expected(&fixture("lerobot-0.4.4/EXPECTED.json"));
    check_dataset(
        &fixture("lerobot-0.4.4/image"),
        &expected,
        CodebaseVersion::V3_0,
        false,
    );
}

#[test]
fn lerobot_0_3_3_image_mode_v2_1_reads_exactly() {
    let expected = expected(&fixture("lerobot-0.3.3/EXPECTED.json"));
    check_dataset(
        &fixture("lerobot-0.3.3/image"),
        &expected,
        CodebaseVersion::V2_1,
        false,
    );
}

/// The image-mode fixtures of the project's `shared/lerobot/` beside the checkout, when it is
/// there (0.7.1's too, once it is): the same checks, on whatever LeRobot versions it holds.
#[test]
fn every_shared_image_mode_fixture_reads_exactly() {
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/lerobot");
    let Ok(entries) = std::fs::read_dir(&shared) else {
        eprintln!(
            "no {}: only the copies in tests/fixtures are checked",
            shared.display()
        );
        return;
    };
    let mut checked = Vec::new();
    for entry in entries.flatten() {
        let dir = entry.path().join("image");
        let expected_path = entry.path().join("EXPECTED.json");
        if !dir.join("meta/info.json").is_file() || !expected_path.is_file() {
            continue;
        }
        let version = Dataset::open(&dir).unwrap().version();
        check_dataset(&dir, &expected(&expected_path), version, false);
        checked.push(entry.file_name().to_string_lossy().into_owned());
    }
    eprintln!("checked the shared image-mode fixtures of {checked:?}");
}

#[test]
fn v2_1_frames_are_the_bytes_of_the_png_files_lerobot_left() {
    let dir = fixture("lerobot-0.3.3/image");
    let dataset = Dataset::open(&dir).unwrap();
    for episode in dataset.episodes() {
        let frames = dataset
            .read_episode(episode.index, Some("observation.images.front"))
            .unwrap();
        for (f, frame) in frames.iter().enumerate() {
            let file = dir.join(format!(
                "images/observation.images.front/episode_{:06}/frame_{f:06}.png",
                episode.index
            ));
            let bytes = std::fs::read(&file).unwrap();
            assert!(
                frame.image.as_ref().unwrap().bytes == bytes,
                "{}",
                file.display()
            );
        }
    }
}

#[test]
fn tasks_come_from_the_pandas_index_column() {
    // 0.4.4 keeps the text in `__index_level_0__`; a reader that takes the columns at face
    // value finds only the task's number.
    let dataset = Dataset::open(fixture("lerobot-0.4.4/image")).unwrap();
    let tasks: Vec<(usize, &str)> = dataset.tasks().collect();
    assert_eq!(
        tasks,
        vec![(0, "open the top drawer"), (1, "close the top drawer")]
    );
}

/// Whether the `ffmpeg` binary video mode needs is here (`LLARVA_FFMPEG`, else on `PATH`).
fn ffmpeg_found() -> bool {
    let binary = std::env::var("LLARVA_FFMPEG").unwrap_or_else(|_| "ffmpeg".into());
    std::process::Command::new(binary)
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn lerobot_0_4_4_video_mode_reads_within_3_of_255_or_names_ffmpeg() {
    let dir = fixture("lerobot-0.4.4/video");
    let dataset = Dataset::open(&dir).unwrap();
    assert_eq!(dataset.camera(None).unwrap(), "observation.images.front");
    // States and actions read without the decoder.
    let frames = dataset.read_episode(1, None).unwrap();
    assert_eq!(frames.len(), 20);
    assert_eq!(frames[19].state[7], 1197.0);
    assert_eq!(frames[19].index, 39);
    assert!(frames.iter().all(|f| f.image.is_none()));
    if ffmpeg_found() {
        let expected = expected(&fixture("lerobot-0.4.4/EXPECTED.json"));
        let worst = check_dataset(&dir, &expected, CodebaseVersion::V3_0, true);
        println!("video frames: largest mean error {worst:.2}/255");
    } else {
        // Without ffmpeg: one error, saying what to install.
        let refused = dataset
            .read_episode(1, Some("observation.images.front"))
            .unwrap_err();
        assert!(
            matches!(refused, LeRobotError::VideoDecoder { .. }),
            "{refused}"
        );
        assert!(refused.to_string().contains("install ffmpeg"), "{refused}");
    }
}

/// Copies a folder tree.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// v2.1's video layout, one mp4 per episode from time 0 (no fixture LeRobot 0.3 wrote is
/// here): LeRobot 0.3.3's image-mode fixture with its camera made a video feature and each
/// episode's PNG frames encoded by ffmpeg (H.264, nearly lossless) where LeRobot 0.3 puts them.
#[test]
fn a_v2_1_video_dataset_reads_each_episodes_file_where_ffmpeg_is() {
    if !ffmpeg_found() {
        eprintln!("no ffmpeg: lerobot_0_4_4_video_mode_reads_within_3_of_255_or_names_ffmpeg checks the error");
        return;
    }
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("v21-video");
    copy_tree(&fixture("lerobot-0.3.3/image"), &dir);
    let info_path = dir.join("meta/info.json");
    let mut info: Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"]["observation.images.front"]["dtype"] = "video".into();
    info["video_path"] =
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4".into();
    std::fs::write(&info_path, info.to_string()).unwrap();
    let frames = dir.join("images/observation.images.front");
    for e in 0..3 {
        let out = dir.join(format!(
            "videos/chunk-000/observation.images.front/episode_{e:06}.mp4"
        ));
        std::fs::create_dir_all(out.parent().unwrap()).unwrap();
        let encoded = std::process::Command::new("ffmpeg")
            .args(["-v", "error", "-framerate", "10", "-i"])
            .arg(frames.join(format!("episode_{e:06}/frame_%06d.png")))
            .args(["-c:v", "libx264", "-crf", "1", "-pix_fmt", "yuv444p"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            encoded.status.success(),
            "{}",
            String::from_utf8_lossy(&encoded.stderr)
        );
    }
    // The PNGs LeRobot left are gone, so the frames can come from the videos only.
    std::fs::remove_dir_all(dir.join("images")).unwrap();
    let expected = expected(&fixture("lerobot-0.3.3/EXPECTED.json"));
    let worst = check_dataset(&dir, &expected, CodebaseVersion::V2_1, true);
    println!("v2.1 video frames: largest mean error {worst:.2}/255");
}
