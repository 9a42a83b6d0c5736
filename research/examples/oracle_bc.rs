//! How well can control be learnt from the expert's demos when perception is perfect?
//!
//! Behaviour cloning from privileged state: a small MLP reads the last `h` = 5 joint states,
//! the gripper state and the task, plus what an oracle says about the scene, and writes the
//! next joint-velocity action (the RLBench setting of the default model's adapter). It is
//! trained on expert demos of every task (seeds from 0, as `llarva demos` draws them) and
//! played in closed loop on the evaluation scenes (seeds from 1 000 000), rendering nothing.
//!
//! The oracles:
//! - `none`: joint states and task only (what a policy knows that ignores the image);
//! - `trace`: each of the expert's keyframes projected into the front camera (pixel x, y,
//!   gripper command), which is what a perfect 2-D visual trace tells;
//! - `waypoints`: the keyframes' 3-D positions, which is what a perfect 3-D perception
//!   of the task's objects tells.
//!
//! ```sh
//! cargo run --release -p llarva-research --example oracle_bc -- ORACLE DEMOS_PER_TASK STEPS \
//!     EVAL_EPISODES [NOISE]
//! ```
//!
//! With `ORACLE_CLOCK=1` the input also has the episode's step (the planned expert's clock).
//! With `ORACLE_FEEDBACK=1` the demos come from the expert without a clock
//! ([`ExpertPolicy::with_feedback`]). With `ORACLE_DAGGER=R`, R rounds of DAgger follow: the
//! learner drives the training scenes (the expert instead with probability 0.5^round), the
//! expert labels every state visited, and training goes on `STEPS` more over all of it. Each
//! round prints its success per task. The results are in `docs/results.md`.
//!
//! `NOISE` (rad/s, default 0) records the demos with the expert's commands perturbed by
//! correlated noise while its clean commands are the targets (DART), as `llarva demos --noise`.
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use candle_core::{DType, Device, Tensor, D};
use candle_nn::{linear, Linear, Module, Optimizer, VarBuilder, VarMap};
use llarva_sim::{
    play_episode, Action, ControlMode, Env, EnvConfig, ExpertPolicy, Observation, Policy, SimError,
    SimRng, Task,
};
use std::time::Instant;

const HISTORY: usize = 5;
/// Keyframes an input has room for (the most any task's expert uses).
const KEYFRAMES: usize = 24;

#[derive(Clone, Copy, PartialEq)]
enum Oracle {
    None,
    Trace,
    Waypoints,
}

/// What the oracle knows of a scene, fixed for its episode.
fn scene_features(oracle: Oracle, env: &Env) -> Vec<f32> {
    let mut out = Vec::new();
    if oracle == Oracle::None {
        return out;
    }
    let scene = env.scene().expect("a scene after reset");
    let frames = scene.keyframes();
    assert!(frames.len() <= KEYFRAMES, "{} keyframes", frames.len());
    let camera = env.camera();
    for k in 0..KEYFRAMES {
        match frames.get(k) {
            Some(f) => {
                let p = f.pose.translation;
                let grip = if f.gripper_open { 1.0 } else { -1.0 };
                match oracle {
                    Oracle::Waypoints => out.extend([p.x as f32, p.y as f32, p.z as f32, grip]),
                    _ => {
                        let k = camera.intrinsics();
                        let (w, h) = (f64::from(k.width), f64::from(k.height));
                        let px = camera.project([p.x, p.y, p.z]).expect("keyframe in front");
                        out.extend([
                            (2.0 * px.x / w - 1.0) as f32,
                            (2.0 * px.y / h - 1.0) as f32,
                            0.0,
                            grip,
                        ]);
                    }
                }
                out.push(1.0);
            }
            None => out.extend([0.0; 5]),
        }
    }
    out
}

/// The policy's input at one step.
fn features(task: Task, history: &[Vec<f64>], obs: &Observation, scene: &[f32]) -> Vec<f32> {
    let mut out = Vec::new();
    for t in 0..HISTORY {
        // The last HISTORY states, the first repeated before the episode began.
        let i = (history.len() + t).saturating_sub(HISTORY);
        let state = history.get(i).unwrap_or(&obs.joint_positions);
        out.extend(state.iter().map(|&v| v as f32));
    }
    out.push(obs.gripper_open as f32);
    if std::env::var_os("ORACLE_CLOCK").is_some() {
        out.push(obs.step as f32 / task.step_limit() as f32);
    }
    out.extend(Task::ALL.iter().map(|&t| f32::from(u8::from(t == task))));
    out.extend_from_slice(scene);
    out
}

fn target(action: &Action) -> Vec<f32> {
    let mut out: Vec<f32> = action.values.iter().map(|&v| v as f32).collect();
    out.push(action.gripper_open as f32);
    out
}

struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    fn new(vb: VarBuilder, input: usize, width: usize, output: usize) -> candle_core::Result<Self> {
        let layers = vec![
            linear(input, width, vb.pp("l0"))?,
            linear(width, width, vb.pp("l1"))?,
            linear(width, width, vb.pp("l2"))?,
            linear(width, output, vb.pp("l3"))?,
        ];
        Ok(Self { layers })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// Z-scores of each column.
struct Norm {
    mean: Vec<f32>,
    std: Vec<f32>,
}

impl Norm {
    fn fit(rows: &[Vec<f32>]) -> Self {
        let n = rows.len() as f64;
        let d = rows[0].len();
        let mut mean = vec![0f64; d];
        let mut sq = vec![0f64; d];
        for r in rows {
            for (j, &v) in r.iter().enumerate() {
                mean[j] += f64::from(v) / n;
                sq[j] += f64::from(v) * f64::from(v) / n;
            }
        }
        let std = mean
            .iter()
            .zip(&sq)
            .map(|(m, s)| ((s - m * m).max(0.0).sqrt() as f32).max(1e-3))
            .collect();
        Self {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std,
        }
    }

    fn apply(&self, r: &[f32]) -> Vec<f32> {
        r.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(v, (m, s))| (v - m) / s)
            .collect()
    }

    fn invert(&self, r: &[f32]) -> Vec<f32> {
        r.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(v, (m, s))| v * s + m)
            .collect()
    }
}

/// The expert with its commands perturbed by correlated noise: it plays the noisy command and
/// reports the clean one as the label (DART).
struct Noisy {
    expert: ExpertPolicy,
    scale: f64,
    rng: SimRng,
    state: Vec<f64>,
    clean: Option<Action>,
}

impl Policy for Noisy {
    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.state = vec![0.0; 7];
        self.expert.reset(env)
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<Action>, SimError> {
        let clean = self.expert.act(obs)?.remove(0);
        let mut noisy = clean.clone();
        for (v, s) in noisy.values.iter_mut().zip(self.state.iter_mut()) {
            *s = 0.9 * *s + (1.0f64 - 0.81).sqrt() * self.scale * self.rng.normal();
            *v += *s;
        }
        self.clean = Some(clean);
        Ok(vec![noisy])
    }
}

struct Learnt<'a> {
    mlp: &'a Mlp,
    inputs: &'a Norm,
    targets: &'a Norm,
    oracle: Oracle,
    task: Task,
    history: Vec<Vec<f64>>,
    scene: Vec<f32>,
}

impl<'a> Learnt<'a> {
    /// The learnt policy on `task`, with an empty history.
    fn new(model: (&'a Mlp, &'a Norm, &'a Norm), oracle: Oracle, task: Task) -> Self {
        let (mlp, inputs, targets) = model;
        Self {
            mlp,
            inputs,
            targets,
            oracle,
            task,
            history: Vec::new(),
            scene: Vec::new(),
        }
    }
}

impl Policy for Learnt<'_> {
    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.history.clear();
        self.scene = scene_features(self.oracle, env);
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<Action>, SimError> {
        self.history.push(obs.joint_positions.clone());
        let x = self
            .inputs
            .apply(&features(self.task, &self.history, obs, &self.scene));
        let x = Tensor::from_vec(x, (1, self.inputs.mean.len()), &Device::Cpu).unwrap();
        let y: Vec<f32> = self
            .mlp
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let y = self.targets.invert(&y);
        let values = y[..7].iter().map(|&v| f64::from(v)).collect();
        let grip = if y[7] > 0.5 { 1.0 } else { 0.0 };
        Ok(vec![Action::new(ControlMode::JointVelocity, values, grip)])
    }
}

/// The expert the demos (and DAgger's labels) come from.
fn expert() -> ExpertPolicy {
    match std::env::var_os("ORACLE_FEEDBACK") {
        Some(_) => ExpertPolicy::new().with_feedback(),
        None => ExpertPolicy::new(),
    }
}

/// Plays `demos` scenes of every task, each step's action chosen by the expert (perturbed by
/// `noise`) or, with `learner`, by the learner with probability `1 - beta`; every visited state
/// is labelled with the expert's clean command.
#[allow(clippy::too_many_arguments)]
fn collect(
    env: &mut Env,
    oracle: Oracle,
    demos: u64,
    noise: f64,
    learner: Option<(&Mlp, &Norm, &Norm)>,
    beta: f64,
    round: u64,
    data: &mut (Vec<Vec<f32>>, Vec<Vec<f32>>),
) {
    for task in Task::ALL {
        for seed in 0..demos {
            let mut labeller = Noisy {
                expert: expert(),
                scale: noise,
                rng: SimRng::new(seed + 77 + 1000 * round),
                state: Vec::new(),
                clean: None,
            };
            let mut coin = SimRng::new(seed + 5 + 1000 * round);
            let mut obs = env.reset(task, seed).unwrap();
            labeller.reset(env).unwrap();
            let mut policy = learner.map(|model| Learnt::new(model, oracle, task));
            if let Some(p) = policy.as_mut() {
                p.reset(env).unwrap();
            }
            let scene = scene_features(oracle, env);
            let mut history: Vec<Vec<f64>> = Vec::new();
            while !env.is_done() {
                let demo = labeller.act(&obs).unwrap().remove(0);
                let action = match policy.as_mut() {
                    Some(p) => {
                        let own = p.act(&obs).unwrap().remove(0);
                        if coin.uniform(0.0, 1.0) < beta {
                            demo
                        } else {
                            own
                        }
                    }
                    None => demo,
                };
                history.push(obs.joint_positions.clone());
                data.0.push(features(task, &history, &obs, &scene));
                data.1.push(target(labeller.clean.as_ref().unwrap()));
                obs = env.step(&action).unwrap().observation;
            }
        }
    }
}

/// `steps` AdamW steps of 256 random samples, learning rate decayed from 1e-3 to 1e-4.
fn train(
    mlp: &Mlp,
    opt: &mut candle_nn::AdamW,
    data: &(Vec<Vec<f32>>, Vec<Vec<f32>>),
    norms: (&Norm, &Norm),
    steps: usize,
    seed: u64,
) -> f32 {
    let n = data.0.len();
    let (din, dout) = (data.0[0].len(), data.1[0].len());
    let xs: Vec<f32> = data.0.iter().flat_map(|r| norms.0.apply(r)).collect();
    let ys: Vec<f32> = data.1.iter().flat_map(|r| norms.1.apply(r)).collect();
    let xs = Tensor::from_vec(xs, (n, din), &Device::Cpu).unwrap();
    let ys = Tensor::from_vec(ys, (n, dout), &Device::Cpu).unwrap();
    let mut rng = SimRng::new(seed);
    let batch = 256;
    for step in 0..steps {
        let idx: Vec<u32> = (0..batch)
            .map(|_| ((rng.uniform(0.0, 1.0) * n as f64) as usize).min(n - 1) as u32)
            .collect();
        let idx = Tensor::from_vec(idx, batch, &Device::Cpu).unwrap();
        let (x, y) = (
            xs.index_select(&idx, 0).unwrap(),
            ys.index_select(&idx, 0).unwrap(),
        );
        let loss = (mlp.forward(&x).unwrap() - y)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap();
        opt.set_learning_rate(1e-3 * (1.0 - 0.9 * step as f64 / steps as f64));
        opt.backward_step(&loss).unwrap();
    }
    (mlp.forward(&xs).unwrap() - &ys)
        .unwrap()
        .sqr()
        .unwrap()
        .mean(D::Minus1)
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Success per task on `episodes` evaluation scenes, printed; returns the mean.
fn evaluate_all(env: &mut Env, oracle: Oracle, model: (&Mlp, &Norm, &Norm), episodes: u64) -> f64 {
    let mut total = 0.0;
    let mut line = String::new();
    for task in Task::ALL {
        let mut policy = Learnt::new(model, oracle, task);
        let mut wins = 0;
        for e in 0..episodes {
            let outcome =
                play_episode(&mut policy, env, task, 1_000_000 + e, None, |_, _| Ok(())).unwrap();
            wins += usize::from(outcome.success);
        }
        total += wins as f64 / episodes as f64 / 8.0;
        line.push_str(&format!(" | {} {wins}", task.name()));
    }
    println!(
        "  success of {episodes} per task{line} | mean {:.1} %",
        100.0 * total
    );
    total
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let oracle = match args.get(1).map(String::as_str) {
        Some("none") => Oracle::None,
        Some("trace") => Oracle::Trace,
        Some("waypoints") => Oracle::Waypoints,
        _ => panic!("usage: oracle_bc none|trace|waypoints DEMOS STEPS EVAL_EPISODES [NOISE]"),
    };
    let arg = |i: usize, d: usize| args.get(i).map_or(d, |s| s.parse().unwrap());
    let (demos, steps, episodes) = (arg(2, 100), arg(3, 3000), arg(4, 25));
    let noise: f64 = args.get(5).map_or(0.0, |s| s.parse().unwrap());
    let rounds: u64 = std::env::var("ORACLE_DAGGER").map_or(0, |s| s.parse().unwrap());
    let mut env = Env::new(EnvConfig {
        render_images: false,
        ..EnvConfig::default()
    })
    .unwrap();

    let started = Instant::now();
    let mut data = (Vec::new(), Vec::new());
    collect(
        &mut env,
        oracle,
        demos as u64,
        noise,
        None,
        1.0,
        0,
        &mut data,
    );
    println!(
        "{} samples from {} demos in {:.1} s",
        data.0.len(),
        demos * 8,
        started.elapsed().as_secs_f64()
    );
    let inputs = Norm::fit(&data.0);
    let targets = Norm::fit(&data.1);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let mlp = Mlp::new(vb, data.0[0].len(), 512, data.1[0].len()).unwrap();
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 1e-3,
            weight_decay: 1e-4,
            ..Default::default()
        },
    )
    .unwrap();
    for round in 0..=rounds {
        if round > 0 {
            // DAgger: the learner drives (the expert with probability 0.5^round), the expert labels.
            let before = data.0.len();
            let beta = 0.5f64.powi(round as i32);
            collect(
                &mut env,
                oracle,
                demos as u64,
                0.0,
                Some((&mlp, &inputs, &targets)),
                beta,
                round,
                &mut data,
            );
            println!(
                "round {round}: {} more samples (beta {beta})",
                data.0.len() - before
            );
        }
        let started = Instant::now();
        let mse = train(&mlp, &mut opt, &data, (&inputs, &targets), steps, round + 1);
        println!(
            "round {round}: trained {steps} steps in {:.1} s, training MSE {mse:.4}",
            started.elapsed().as_secs_f64()
        );
        evaluate_all(&mut env, oracle, (&mlp, &inputs, &targets), episodes as u64);
    }
}
