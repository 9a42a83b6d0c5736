//! The simulator's throughput on this machine: physics steps per task scene, renders with and
//! without shadows, and control steps with and without rendering ([`run_bench`]; `llarva bench
//! --sim` prints it). Medians of repeated timings, so that one slow moment does not decide the
//! figure; quote them beside a peer measured in the same run (MuJoCo, see `llarva bench
//! --help`), as these machines drift: [`MujocoFigure::measure`] runs the peer's script and
//! [`SimBenchReport`] holds both.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::{
    render, CameraSpec, Env, EnvConfig, ExpertPolicy, Policy, RenderSettings, Scene, SimError,
    Task, World,
};

/// How long [`run_bench`] measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BenchSettings {
    /// Timed rounds per figure; the figure is their median.
    pub rounds: usize,
    /// Physics steps per round of a task scene.
    pub physics_steps: usize,
    /// Renders per round.
    pub renders: usize,
    /// Control steps per round.
    pub control_steps: usize,
}

impl BenchSettings {
    /// A few seconds: a check that everything runs, rough figures.
    pub fn quick() -> Self {
        BenchSettings {
            rounds: 3,
            physics_steps: 50,
            renders: 5,
            control_steps: 10,
        }
    }
}

impl Default for BenchSettings {
    /// About half a minute on a 2-core machine.
    fn default() -> Self {
        BenchSettings {
            rounds: 7,
            physics_steps: 400,
            renders: 40,
            control_steps: 60,
        }
    }
}

/// One task scene's physics rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhysicsRate {
    /// The task whose scene (seed 0, settled, the arm at rest) was stepped.
    pub task: Task,
    /// Physics steps per second (one step: 5 ms of simulated time by default).
    pub steps_per_s: f64,
}

/// What [`run_bench`] measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhysicsFigures {
    /// Seconds of simulated time per physics step.
    pub physics_dt_s: f64,
    /// Physics steps per second, per task scene.
    pub physics: Vec<PhysicsRate>,
    /// The median over the task scenes of `physics`.
    pub physics_steps_per_s_median: f64,
    /// Side of the rendered frames, pixels.
    pub render_size: u32,
    /// Frames per second with shadows (the stack_blocks scene, the front camera).
    pub render_shadows_per_s: f64,
    /// Frames per second without shadows (the default).
    pub render_no_shadows_per_s: f64,
    /// Control steps per second with a rendered frame each (the expert playing pick_and_lift
    /// per step: its action, the physics substeps, the frame).
    pub control_with_render_per_s: f64,
    /// Control steps per second without rendering.
    pub control_physics_only_per_s: f64,
}

impl PhysicsFigures {
    /// The report as aligned plain text.
    pub fn table(&self) -> String {
        let mut t = format!(
            "simulator throughput (medians; physics dt {} ms)\n",
            1e3 * self.physics_dt_s
        );
        for p in &self.physics {
            t.push_str(&format!(
                "physics step, {:<15} {:>10.0} steps/s\n",
                p.task.name(),
                p.steps_per_s
            ));
        }
        t.push_str(&format!(
            "physics step, median          {:>10.0} steps/s\n",
            self.physics_steps_per_s_median
        ));
        let s = self.render_size;
        t.push_str(&format!(
            "render {s} x {s}, shadows       {:>10.0} frames/s\n",
            self.render_shadows_per_s
        ));
        t.push_str(&format!(
            "render {s} x {s}, no shadows    {:>10.0} frames/s\n",
            self.render_no_shadows_per_s
        ));
        t.push_str(&format!(
            "control step with render      {:>10.0} steps/s\n",
            self.control_with_render_per_s
        ));
        t.push_str(&format!(
            "control step, physics only    {:>10.0} steps/s\n",
            self.control_physics_only_per_s
        ));
        t
    }
}

/// The median rate of `rounds` timings of `work`, each doing `per_round` units.
fn median_rate(
    rounds: usize,
    per_round: usize,
    mut work: impl FnMut() -> Result<(), SimError>,
) -> Result<f64, SimError> {
    let mut rates = Vec::with_capacity(rounds.max(1));
    for _ in 0..rounds.max(1) {
        let started = Instant::now();
        for _ in 0..per_round.max(1) {
            work()?;
        }
        rates.push(per_round.max(1) as f64 / started.elapsed().as_secs_f64().max(1e-9));
    }
    rates.sort_by(f64::total_cmp);
    Ok(rates[rates.len() / 2])
}

/// Measures the simulator. `progress` is told what is being measured next.
///
/// ```
/// use llarva_sim::bench::{run_bench, BenchSettings};
/// let report = run_bench(&BenchSettings { rounds: 1, physics_steps: 2, renders: 1, control_steps: 2 }, |_| {})?;
/// assert_eq!(report.physics.len(), 8);
/// assert!(report.render_shadows_per_s > 0.0 && report.control_physics_only_per_s > 0.0);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
///
/// # Errors
/// What building a scene or stepping the environment returns.
pub fn run_bench(
    settings: &BenchSettings,
    mut progress: impl FnMut(&str),
) -> Result<PhysicsFigures, SimError> {
    let scene = |task: Task| -> Result<World, SimError> {
        let mut world = World::builder().build()?;
        Scene::build(task, &mut world, 0)?;
        world.settle(10);
        Ok(world)
    };
    let mut physics = Vec::new();
    let mut physics_dt_s = 0.0;
    for task in Task::ALL {
        progress(&format!("physics steps, {} scene", task.name()));
        let mut world = scene(task)?;
        physics_dt_s = world.settings().control_dt_s / world.settings().substeps as f64;
        let steps_per_s = median_rate(settings.rounds, settings.physics_steps, || {
            world.physics_step();
            Ok(())
        })?;
        physics.push(PhysicsRate { task, steps_per_s });
    }
    let mut rates: Vec<f64> = physics.iter().map(|p| p.steps_per_s).collect();
    rates.sort_by(f64::total_cmp);
    let physics_steps_per_s_median = rates[rates.len() / 2];

    let camera = CameraSpec::front().camera()?;
    let world = scene(Task::StackBlocks)?;
    let mut render_rate = |shadows: bool| {
        progress(if shadows {
            "renders with shadows"
        } else {
            "renders without shadows"
        });
        let settings_r = RenderSettings {
            shadows,
            ..RenderSettings::default()
        };
        median_rate(settings.rounds, settings.renders, || {
            std::hint::black_box(render(&world, &camera, &settings_r));
            Ok(())
        })
    };
    let render_shadows_per_s = render_rate(true)?;
    let render_no_shadows_per_s = render_rate(false)?;

    let mut control_rate = |render_images: bool| -> Result<f64, SimError> {
        progress(if render_images {
            "control steps with rendering"
        } else {
            "control steps without rendering"
        });
        let mut env = Env::new(EnvConfig {
            render_images,
            ..EnvConfig::default()
        })?;
        let mut expert = ExpertPolicy::new();
        let mut seed = 0;
        let mut obs = env.reset(Task::PickAndLift, seed)?;
        expert.reset(&env)?;
        median_rate(settings.rounds, settings.control_steps, || {
            let action = expert
                .act(&obs)?
                .into_iter()
                .next()
                .ok_or_else(|| SimError::EmptyChunk("expert".into()))?;
            let out = env.step(&action)?;
            obs = out.observation;
            if out.done {
                seed += 1;
                obs = env.reset(Task::PickAndLift, seed)?;
                expert.reset(&env)?;
            }
            Ok(())
        })
    };
    let control_with_render_per_s = control_rate(true)?;
    let control_physics_only_per_s = control_rate(false)?;
    Ok(PhysicsFigures {
        physics_dt_s,
        physics,
        physics_steps_per_s_median,
        render_size: camera.intrinsics().width,
        render_shadows_per_s,
        render_no_shadows_per_s,
        control_with_render_per_s,
        control_physics_only_per_s,
    })
}

/// MuJoCo's physics rate, measured by a peer script run beside [`run_bench`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MujocoFigure {
    /// The script that measured it.
    pub script: PathBuf,
    /// What the script printed.
    pub line: String,
    /// MuJoCo's physics steps per second.
    pub steps_per_s: f64,
    /// The simulator's median physics rate over its task scenes, as a share of MuJoCo's.
    pub ratio: f64,
}

impl MujocoFigure {
    /// Runs `python script`, reads "N physics steps/s" from what it prints (the project's
    /// peer is `../shared/bench/mujoco_panda_speed.py`), and compares `sim`'s median rate to it.
    ///
    /// # Errors
    /// [`SimError::Peer`], naming the script: it cannot be run, fails, or prints no rate.
    pub fn measure(python: &Path, script: &Path, sim: &PhysicsFigures) -> Result<Self, SimError> {
        let out = std::process::Command::new(python)
            .arg(script)
            .output()
            .map_err(|e| {
                SimError::Peer(format!(
                    "cannot run {} {}: {e}",
                    python.display(),
                    script.display()
                ))
            })?;
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        if !out.status.success() {
            return Err(SimError::Peer(format!(
                "{} {} failed ({}): {}{}; MuJoCo needs `pip install mujoco`",
                python.display(),
                script.display(),
                out.status,
                text.trim(),
                String::from_utf8_lossy(&out.stderr).trim()
            )));
        }
        let line = text
            .lines()
            .find(|l| l.contains("steps/s"))
            .ok_or_else(|| {
                SimError::Peer(format!(
                    "{} printed no \"steps/s\" line: {text}",
                    script.display()
                ))
            })?;
        let words: Vec<&str> = line.split_whitespace().collect();
        let steps_per_s = words
            .windows(3)
            .find(|w| w[1] == "physics" && w[2] == "steps/s")
            .and_then(|w| w[0].parse::<f64>().ok())
            .ok_or_else(|| {
                SimError::Peer(format!(
                    "{}: no \"N physics steps/s\" in {line:?}",
                    script.display()
                ))
            })?;
        Ok(MujocoFigure {
            script: script.to_path_buf(),
            line: line.trim().to_string(),
            steps_per_s,
            ratio: sim.physics_steps_per_s_median / steps_per_s,
        })
    }
}

/// The report of `llarva bench --sim`: the simulator's figures and, where measured, MuJoCo's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimBenchReport {
    /// The simulator's figures.
    #[serde(flatten)]
    pub sim: PhysicsFigures,
    /// MuJoCo's, run in the same session.
    pub mujoco: Option<MujocoFigure>,
}

impl SimBenchReport {
    /// The simulator's table, then a line with MuJoCo's rate and the ratio (or how to get it).
    pub fn table(&self) -> String {
        let mut table = self.sim.table();
        match &self.mujoco {
            Some(m) => table.push_str(&format!(
                "MuJoCo, same session: {:.0} physics steps/s ({}); llarva-sim's median is {:.2}x it\n",
                m.steps_per_s, m.line, m.ratio
            )),
            None => table.push_str(
                "for the ratio to MuJoCo in the same run: pip install mujoco, then add --mujoco ../shared/bench/mujoco_panda_speed.py\n",
            ),
        }
        table
    }
}
