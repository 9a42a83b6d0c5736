//! Runs the scripted expert on every task (or the ones named) and prints success rates.
//!
//! `cargo run --release -p llarva-sim --example expert_success -- [EPISODES] [ROBOT] [MODE] [TASK...]`
//! e.g. `... -- 100 franka "joint velocity"`. With `LLARVA_SIM_FRAMES=DIR` it also saves the first
//! frame of seed 0 of each task as `DIR/sim_<task>.png` (256 x 256) and the failing seeds' last frames.
#![allow(clippy::unwrap_used)]

use std::time::Instant;

use llarva_sim::{
    evaluate, success_rate, CameraSpec, ControlMode, Env, EnvConfig, ExpertPolicy, RobotKind, Task,
};

fn main() -> Result<(), llarva_sim::SimError> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let episodes: u64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(20);
    let robot: RobotKind = args.get(1).map_or(Ok(RobotKind::Franka), |a| a.parse())?;
    let control: ControlMode = args
        .get(2)
        .map_or(Ok(ControlMode::JointVelocity), |a| a.parse())?;
    let tasks: Vec<Task> = if args.len() > 3 {
        args[3..]
            .iter()
            .map(|a| a.parse())
            .collect::<Result<_, _>>()?
    } else {
        Task::ALL.to_vec()
    };
    let frames = std::env::var("LLARVA_SIM_FRAMES").ok();
    let config = EnvConfig {
        robot,
        control,
        render_images: false,
        ..EnvConfig::default()
    };
    let seeds: Vec<u64> = (0..episodes).collect();
    println!("robot {robot}, control {control}, {episodes} episodes per task");
    for task in tasks {
        let started = Instant::now();
        let outcomes = evaluate(&mut ExpertPolicy::new(), &config, task, &seeds)?;
        let failed: Vec<u64> = outcomes
            .iter()
            .filter(|o| !o.success)
            .map(|o| o.seed)
            .collect();
        let mean_steps =
            outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / outcomes.len().max(1) as f64;
        println!(
            "{:<14} success {:>5.1}%  mean steps {:>6.1}  {:>6.2} s  failed seeds {:?}",
            task.name(),
            100.0 * success_rate(&outcomes),
            mean_steps,
            started.elapsed().as_secs_f64(),
            failed
        );
        if let Some(dir) = &frames {
            let mut env = Env::new(EnvConfig {
                camera: CameraSpec::front().with_size(256, 256),
                ..config.clone()
            })?;
            env.reset(task, 0)?;
            let frame = env.render_with(env.camera())?;
            frame
                .rgb
                .save(format!("{dir}/sim_{}.png", task.name()))
                .unwrap();
        }
    }
    Ok(())
}
