//! How much keyframe error the tasks tolerate: the scripted expert in keyframe control, each
//! keyframe that moves the arm perturbed by Gaussian noise on its position (per axis) and its
//! yaw; gripper-only keyframes (the pose of the one before) are left as they are.
//!
//! `cargo run --release -p llarva-research --example keyframe_noise -- POS_CM YAW_DEG [EPISODES] [TASK...]`
//! e.g. `... -- 0 20 25 pick_and_lift destack`. Scenes are the evaluation scenes of seed 0
//! (`1 000 000 + e`).
#![allow(clippy::unwrap_used)]

use llarva_sim::{
    evaluate, success_rate, Action, ControlMode, Env, EnvConfig, ExpertPolicy, Observation, Policy,
    SimError, SimRng, Task,
};

struct Noisy {
    expert: ExpertPolicy,
    rng: SimRng,
    position_m: f64,
    yaw_rad: f64,
    last: Option<Vec<f64>>,
}

impl Noisy {
    fn normal(&mut self) -> f64 {
        let u1 = self.rng.unit().max(1e-12);
        let u2 = self.rng.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

impl Policy for Noisy {
    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.last = None;
        self.expert.reset(env)
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        let mut actions = self.expert.act(observation)?;
        for action in &mut actions {
            let planned = action.values.clone();
            let hold = self
                .last
                .as_ref()
                .is_some_and(|l| l.iter().zip(&planned).all(|(a, b)| (a - b).abs() < 1e-9));
            self.last = Some(planned);
            if hold {
                continue;
            }
            for axis in 0..3 {
                action.values[axis] += self.position_m * self.normal();
            }
            action.values[5] += self.yaw_rad * self.normal();
        }
        Ok(actions)
    }
}

fn main() -> Result<(), SimError> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let position_cm: f64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(0.0);
    let yaw_deg: f64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(0.0);
    let episodes: u64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(25);
    let tasks: Vec<Task> = if args.len() > 3 {
        args[3..]
            .iter()
            .map(|a| a.parse())
            .collect::<Result<_, _>>()?
    } else {
        Task::ALL.to_vec()
    };
    let config = EnvConfig {
        control: ControlMode::EndEffectorKeyframe,
        render_images: false,
        ..EnvConfig::default()
    };
    let seeds: Vec<u64> = (0..episodes).map(|e| 1_000_000 + e).collect();
    println!(
        "position noise {position_cm} cm per axis, yaw noise {yaw_deg} deg, {episodes} scenes"
    );
    let mut mean = 0.0;
    for &task in &tasks {
        let mut policy = Noisy {
            expert: ExpertPolicy::new(),
            rng: SimRng::new(7),
            position_m: position_cm / 100.0,
            yaw_rad: yaw_deg.to_radians(),
            last: None,
        };
        let outcomes = evaluate(&mut policy, &config, task, &seeds)?;
        let rate = 100.0 * success_rate(&outcomes);
        mean += rate / tasks.len() as f64;
        println!("{:<14} {:>5.1} %", task.name(), rate);
    }
    println!("mean           {mean:>5.1} %");
    Ok(())
}
