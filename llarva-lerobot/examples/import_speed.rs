//! Import speed: imports a LeRobot dataset as records `REPEATS` times into a temporary folder
//! and prints frames per second (the figure docs/datasets.md gives).
//! `cargo run --release -p llarva-lerobot --example import_speed [-- DIR [REPEATS]]` (default:
//! the LeRobot 0.4.4 image-mode fixture, 50 times).

use std::time::Instant;

use llarva_lerobot::import::{import, ImportOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = args.next().unwrap_or_else(|| {
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/lerobot-0.4.4/image"
        )
        .to_string()
    });
    let repeats: usize = args.next().map_or(Ok(50), |n| n.parse())?;
    let temp = std::env::temp_dir().join(format!("llarva-import-speed-{}", std::process::id()));
    let (mut frames, started) = (0, Instant::now());
    for i in 0..repeats {
        let out = temp.join(i.to_string());
        frames += import(dir.as_ref(), &out, &ImportOptions::default(), |_| {})?.frames;
    }
    let seconds = started.elapsed().as_secs_f64();
    std::fs::remove_dir_all(&temp)?;
    println!(
        "{dir}: {frames} frames in {seconds:.3} s, {:.0} frames/s",
        frames as f64 / seconds
    );
    Ok(())
}
