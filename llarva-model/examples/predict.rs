//! Load the shipped LLARVA model with its per-step `rlbench` adapter and predict on the
//! simulator frame in `samples/`. (The folder's default adapter is the keyframe model, which
//! `llarva predict --depth` runs.)
//!
//! ```sh
//! cargo run --release -p llarva-model --example predict [-- MODEL_DIR]
//! ```
//!
//! [`ModelFolder::open`] applies the adapter with its normalisation and reads
//! the prompt settings the model was trained with (h, n, trace); the instruction is built from
//! them, the sample's joint history and a task phrase, and the answer comes back parsed: the
//! visual trace in pixels of the frame and the next actions in the robot's units.

use std::path::PathBuf;

use llarva_model::{read_rgb, AdapterChoice, ModelFolder};
use llarva_prompt::{ControlPhrase, Format};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let root = root.canonicalize().unwrap_or(root);
    let dir = std::env::args()
        .nth(1)
        .map_or_else(|| root.join("models/llarva-tiny"), PathBuf::from);
    let folder = ModelFolder::open(&dir, AdapterChoice::Given("rlbench".into()))?;
    println!(
        "model {} with adapter {}: h = {}, n = {}, trace {}",
        folder.dir.display(),
        folder
            .adapter
            .as_deref()
            .map_or_else(|| "none".into(), |a| a.display().to_string()),
        folder.spec.history,
        folder.spec.steps,
        if folder.spec.trace { "on" } else { "off" },
    );

    let image = read_rgb(&root.join("samples/open_drawer.png"))?;
    let history_path = root.join("samples/open_drawer_history.json");
    let text = std::fs::read_to_string(&history_path)
        .map_err(|e| format!("cannot read {}: {e}", history_path.display()))?;
    let history: Vec<Vec<f64>> = serde_json::from_str(&text).map_err(|e| {
        format!(
            "{} is not a list of joint states: {e}",
            history_path.display()
        )
    })?;
    // The model asks for its own h: keep the last h states of the sample.
    let keep = history.len().saturating_sub(folder.spec.history);
    let instruction = folder.spec.instruction(
        "Franka",
        ControlPhrase::JointVelocity,
        "open the bottom drawer",
        history[keep..].to_vec(),
    );
    println!("\n{}\n", instruction.to_text(&Format::default()));

    let answer = folder.model.predict(&image, &instruction)?;
    println!("{}", answer.to_text(&folder.model.config().answer_format));
    if let Some(trace) = &answer.trace {
        println!(
            "trace: {} points, ending at {:?}",
            trace.len(),
            trace.last()
        );
    }
    for (i, action) in answer.actions.iter().enumerate() {
        println!("action {i}: {action:?}");
    }
    Ok(())
}
