//! Without the `ffmpeg` binary, a video camera's frames are one error saying what to install
//! (its own test binary: it sets `LLARVA_FFMPEG`, which other tests' threads would read).
#![allow(clippy::unwrap_used)]

use llarva_lerobot::{Dataset, LeRobotError};

#[test]
fn a_missing_decoder_is_named_with_what_to_install() {
    let dir = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/lerobot-0.4.4/video"
    );
    let dataset = Dataset::open(dir).unwrap();
    std::env::set_var("LLARVA_FFMPEG", "/nonexistent/ffmpeg");
    let refused = dataset
        .read_episode(0, Some("observation.images.front"))
        .unwrap_err();
    assert!(
        matches!(refused, LeRobotError::VideoDecoder { episode: 0, .. }),
        "{refused}"
    );
    assert!(refused.to_string().contains("install ffmpeg"), "{refused}");
    assert!(refused.to_string().contains("file-000.mp4"), "{refused}");
    // The states and actions still read.
    assert_eq!(dataset.read_episode(0, None).unwrap().len(), 20);
}
