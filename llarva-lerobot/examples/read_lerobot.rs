//! Prints a LeRobot dataset's episodes and the first frame of each:
//! `cargo run -p llarva-lerobot --example read_lerobot [-- DIR [CAMERA]]` (default: the
//! LeRobot 0.4.4 fixture).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = args.next().unwrap_or_else(|| {
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/lerobot-0.4.4/image"
        )
        .to_string()
    });
    let dataset = llarva_lerobot::Dataset::open(&dir)?;
    let camera = dataset.camera(args.next().as_deref())?.to_string();
    println!(
        "{dir}: LeRobot {}, {} episodes at {} fps, cameras {:?} (reading {camera})",
        dataset.version(),
        dataset.episodes().len(),
        dataset.info().fps,
        dataset.cameras()
    );
    for episode in dataset.episodes() {
        let frames = dataset.read_episode(episode.index, Some(&camera))?;
        let first = &frames[0];
        let image = first.image.as_ref().map(|i| (i.width, i.height));
        println!(
            "episode {}: {:?}, {} frames; frame 0 at {} s: state {:?}, action {:?}, image {image:?}",
            episode.index,
            episode.task(),
            frames.len(),
            first.timestamp_s,
            first.state,
            first.action
        );
    }
    Ok(())
}
