//! Frames read per second from a LeRobot dataset, its camera's images decoded to RGB: every
//! episode read whole, `ROUNDS` times (default 3), the median round printed.
//!
//! ```sh
//! cargo run --release -p llarva-lerobot --example read_speed -- DIR [ROUNDS]
//! ```
//!
//! A video-mode dataset's rounds include starting the `ffmpeg` binary once per episode.

use std::time::Instant;

use llarva_lerobot::{Dataset, Limits};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = args.next().ok_or("usage: read_speed DIR [ROUNDS]")?;
    let rounds: usize = args.next().map_or(Ok(3), |r| r.parse())?;
    let dataset = Dataset::open(&dir)?;
    let camera = dataset.camera(None)?.to_string();
    let mode = dataset
        .info()
        .feature(&camera)
        .map_or("?", |f| f.dtype.as_str())
        .to_string();
    let mut rates = Vec::new();
    let mut frames = 0;
    for _ in 0..rounds.max(1) {
        let started = Instant::now();
        frames = 0;
        for episode in dataset.episodes() {
            for frame in dataset.read_episode(episode.index, Some(&camera))? {
                let image = frame.image.ok_or("a frame without its image")?;
                image.decode_rgb(Limits::default().image_side)?;
                frames += 1;
            }
        }
        rates.push(frames as f64 / started.elapsed().as_secs_f64());
    }
    rates.sort_by(f64::total_cmp);
    println!(
        "{dir}: {} {mode}, {frames} frames a round, median of {} rounds: {:.0} frames/s",
        dataset.version(),
        rates.len(),
        rates[rates.len() / 2]
    );
    Ok(())
}
