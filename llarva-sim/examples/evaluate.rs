//! Evaluate a policy in the simulator through the grid API: the scripted expert (an upper
//! bound) and the random policy (a lower bound) on two tasks, a few episodes over two seeds,
//! physics only (no rendering) so that it runs in seconds. Prints each report's table.
//!
//! ```sh
//! cargo run -p llarva-sim --example evaluate
//! ```
//!
//! A learned policy plugs in the same way: implement [`llarva_sim::Policy`] for it and hand
//! `evaluate_grid` a function from the seed index to a fresh policy.

use llarva_sim::{
    evaluate_grid, EnvConfig, EvalGrid, EvalOptions, ExpertPolicy, RandomPolicy, SimError, Task,
};

fn main() -> Result<(), SimError> {
    let grid = EvalGrid {
        episodes: 3,
        seeds: 2,
        ..EvalGrid::new(vec![Task::ReachTarget, Task::PickAndLift])
    };
    let config = EnvConfig {
        render_images: false, // physics only; the scripted policies need no frames
        ..EnvConfig::default()
    };
    let options = EvalOptions {
        workers: 2,
        ..EvalOptions::default()
    };
    let expert = evaluate_grid(&grid, &config, |_| ExpertPolicy::new(), &options)?;
    print!("{}", expert.table());
    println!();
    // Each seed index draws its own random commands, the same on every run.
    let random = evaluate_grid(
        &grid,
        &config,
        |seed_index| RandomPolicy::new(seed_index as u64, 0.5),
        &options,
    )?;
    print!("{}", random.table());
    Ok(())
}
