//! The environment: a world, a task scene, a camera and a control mode, stepped one action at a
//! time. This is the loop `llarva eval --sim` and the recorder run.

use std::time::Instant;

use glam::{DQuat, DVec3};
use llarva_trace::Camera;
use serde::{Deserialize, Serialize};

use crate::{
    render, Action, ControlMode, Frame, IkOptions, PhysicsSettings, Pose, RenderSettings,
    RobotKind, Scene, SimError, Task, VisibleObject, World,
};

/// Where a camera is and what it sees: a look-at (metres, world frame), a vertical field of view
/// and an image size. The front camera looks at the table from in front of the robot.
///
/// ```
/// use llarva_sim::CameraSpec;
///
/// let cam = CameraSpec::front().camera()?;
/// assert_eq!(cam.intrinsics().width, 128);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Camera centre, world frame, metres.
    pub eye: [f64; 3],
    /// A point on the optical axis, world frame, metres.
    pub target: [f64; 3],
    /// The image's up direction, world frame.
    pub up: [f64; 3],
    /// Vertical field of view, degrees.
    pub fovy_degrees: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl CameraSpec {
    /// The front camera, 128 x 128.
    pub fn front() -> Self {
        Self {
            eye: [1.35, 0.0, 1.5],
            target: [0.35, 0.0, 0.88],
            up: [0.0, 0.0, 1.0],
            fovy_degrees: 45.0,
            width: 128,
            height: 128,
        }
    }

    /// An overhead camera looking down at the workspace, 128 x 128.
    pub fn overhead() -> Self {
        Self {
            eye: [0.45, 0.0, 2.2],
            target: [0.45, 0.0, 0.75],
            up: [-1.0, 0.0, 0.0],
            fovy_degrees: 40.0,
            width: 128,
            height: 128,
        }
    }

    /// The same view at another image size.
    pub fn with_size(mut self, width: u32, height: u32) -> Self {
        self.width = width;
        self.height = height;
        self
    }

    /// The calibrated camera.
    pub fn camera(&self) -> Result<Camera, SimError> {
        Ok(Camera::look_at(
            self.eye,
            self.target,
            self.up,
            self.fovy_degrees,
            self.width,
            self.height,
        )?)
    }
}

/// What an environment runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    /// The robot.
    pub robot: RobotKind,
    /// How actions are read.
    pub control: ControlMode,
    /// The camera observations come from.
    pub camera: CameraSpec,
    /// Shading.
    pub render: RenderSettings,
    /// Physics.
    pub physics: PhysicsSettings,
    /// Whether observations carry an image at all (off for fast physics-only rollouts).
    pub render_images: bool,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            robot: RobotKind::Franka,
            control: ControlMode::JointVelocity,
            camera: CameraSpec::front(),
            render: RenderSettings::default(),
            physics: PhysicsSettings::default(),
            render_images: true,
        }
    }
}

/// What a policy sees after a reset or a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Control steps taken in this episode.
    pub step: usize,
    /// The camera frame (colour, depth, segmentation); `None` when rendering is off.
    pub frame: Option<Frame>,
    /// Measured joint positions, radians.
    pub joint_positions: Vec<f64>,
    /// Measured joint velocities, radians per second.
    pub joint_velocities: Vec<f64>,
    /// Gripper state as RLBench writes it: 1.0 open, 0.0 closed (the last command).
    pub gripper_open: f64,
    /// Opening of each finger, metres.
    pub finger_positions_m: [f64; 2],
    /// Tool-centre-point pose, world frame.
    pub tcp: Pose,
    /// The task's training phrasing.
    pub description: String,
    /// Which task.
    pub task: Task,
    /// Which robot.
    pub robot: RobotKind,
    /// How actions are read.
    pub control: ControlMode,
    /// The named objects the frame shows and where ([`Frame::visible_objects`]); empty when
    /// rendering is off.
    pub objects: Vec<VisibleObject>,
}

/// What [`Env::step`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// The observation after the step.
    pub observation: Observation,
    /// Whether the task's success condition holds.
    pub success: bool,
    /// Whether the episode is over (success or the step limit).
    pub done: bool,
}

/// A world, a task scene and a camera, driven by [`Action`]s.
///
/// ```
/// use llarva_sim::{Action, ControlMode, Env, EnvConfig, Task};
///
/// let mut env = Env::new(EnvConfig { render_images: false, ..EnvConfig::default() })?;
/// let obs = env.reset(Task::ReachTarget, 0)?;
/// assert_eq!(obs.joint_positions.len(), 7);
/// let still = Action::new(ControlMode::JointVelocity, vec![0.0; 7], 1.0);
/// let out = env.step(&still)?;
/// assert_eq!(out.observation.step, 1);
/// // A NaN command is refused and the world is left as it was.
/// let bad = Action::new(ControlMode::JointVelocity, vec![f64::NAN; 7], 1.0);
/// assert!(env.step(&bad).is_err());
/// assert_eq!(env.steps(), 1);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
pub struct Env {
    config: EnvConfig,
    camera: Camera,
    world: Option<World>,
    scene: Option<Scene>,
    steps: usize,
    done: bool,
    /// The end-effector target integrated by delta end-effector control.
    ee_target: Pose,
    /// Time spent rendering in this episode, seconds.
    render_s: f64,
}

impl std::fmt::Debug for Env {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Env")
            .field("config", &self.config)
            .field("task", &self.scene.as_ref().map(|s| s.task))
            .field("steps", &self.steps)
            .finish()
    }
}

/// How far a joint target may run ahead of the measured joint, radians: keeps integrated
/// velocity and delta commands from winding up when the arm is blocked.
const MAX_TARGET_LEAD_RAD: f64 = 0.2;

impl Env {
    /// An environment; call [`Env::reset`] before stepping.
    pub fn new(config: EnvConfig) -> Result<Self, SimError> {
        let camera = config.camera.camera()?;
        Ok(Self {
            config,
            camera,
            world: None,
            scene: None,
            steps: 0,
            done: false,
            ee_target: Pose::IDENTITY,
            render_s: 0.0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// The observation camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The world, once reset.
    pub fn world(&self) -> Option<&World> {
        self.world.as_ref()
    }

    /// The scene, once reset.
    pub fn scene(&self) -> Option<&Scene> {
        self.scene.as_ref()
    }

    /// Control steps taken in this episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Seconds spent rendering in this episode.
    pub fn render_seconds(&self) -> f64 {
        self.render_s
    }

    /// Builds a fresh world with `task`'s scene from `seed`, lets it settle, and observes it.
    pub fn reset(&mut self, task: Task, seed: u64) -> Result<Observation, SimError> {
        let mut world = World::builder()
            .robot(self.config.robot.robot())
            .settings(self.config.physics)
            .build()?;
        let scene = Scene::build(task, &mut world, seed)?;
        // Objects are placed exactly on the table; a few physics steps let contacts settle.
        world.settle(10);
        self.ee_target = world.tcp_pose();
        self.world = Some(world);
        self.scene = Some(scene);
        self.steps = 0;
        self.done = false;
        self.render_s = 0.0;
        self.observe()
    }

    fn parts(&self) -> Result<(&World, &Scene), SimError> {
        match (&self.world, &self.scene) {
            (Some(w), Some(s)) => Ok((w, s)),
            _ => Err(SimError::EpisodeState("call reset before step or observe")),
        }
    }

    /// The current observation.
    pub fn observe(&mut self) -> Result<Observation, SimError> {
        let started = Instant::now();
        let (world, scene) = self.parts()?;
        let frame = self
            .config
            .render_images
            .then(|| render(world, &self.camera, &self.config.render));
        let objects = frame
            .as_ref()
            .map_or_else(Vec::new, |f| f.visible_objects(world));
        let observation = Observation {
            step: self.steps,
            frame,
            joint_positions: world.joint_positions(),
            joint_velocities: world.joint_velocities(),
            gripper_open: if world.gripper_commanded_open() {
                1.0
            } else {
                0.0
            },
            finger_positions_m: world.finger_positions_m(),
            tcp: world.tcp_pose(),
            description: scene.description().to_owned(),
            task: scene.task,
            robot: self.config.robot,
            control: self.config.control,
            objects,
        };
        if self.config.render_images {
            self.render_s += started.elapsed().as_secs_f64();
        }
        Ok(observation)
    }

    /// Renders the scene through any camera (another view, a larger image).
    pub fn render_with(&self, camera: &Camera) -> Result<Frame, SimError> {
        let (world, _) = self.parts()?;
        Ok(render(world, camera, &self.config.render))
    }

    /// The joint targets `action` asks for, clamped to the joint limits and to what the speed
    /// limits allow in one control period; an error (and no change) for a malformed action.
    pub fn joint_targets_for(&self, action: &Action) -> Result<Vec<f64>, SimError> {
        let (world, _) = self.parts()?;
        let robot = world.robot();
        if action.mode != self.config.control {
            return Err(SimError::ControlMismatch {
                expected: self.config.control.name(),
                found: action.mode.name(),
            });
        }
        action.validate(robot.dof())?;
        let dt = world.settings().control_dt_s;
        let measured = world.joint_positions();
        let previous = world.joint_targets().to_vec();
        // Velocity and delta commands start from the measured joints: a command that could not be
        // followed (a blocked arm) leaves no lasting offset between commands and the arm.
        let mut wanted: Vec<f64> = match action.mode {
            ControlMode::JointVelocity => measured
                .iter()
                .zip(&action.values)
                .map(|(t, v)| t + v * dt)
                .collect(),
            ControlMode::DeltaJointPosition => measured
                .iter()
                .zip(&action.values)
                .map(|(t, d)| t + d)
                .collect(),
            ControlMode::JointPosition => action.values.clone(),
            ControlMode::DeltaEndEffector => {
                let goal = self.delta_ee_goal(action);
                robot
                    .inverse_kinematics(
                        &(world.base().inverse() * goal),
                        &measured,
                        &IkOptions::default(),
                    )?
                    .joints
            }
        };
        for ((w, p), (m, joint)) in wanted
            .iter_mut()
            .zip(&previous)
            .zip(measured.iter().zip(&robot.joints))
        {
            let step = joint.max_speed_rad_s * dt;
            *w = w.clamp(p - step, p + step);
            *w = w.clamp(m - MAX_TARGET_LEAD_RAD, m + MAX_TARGET_LEAD_RAD);
            *w = w.clamp(joint.lower_rad, joint.upper_rad);
        }
        Ok(wanted)
    }

    fn delta_ee_goal(&self, action: &Action) -> Pose {
        let v = &action.values;
        let dp = DVec3::new(v[0], v[1], v[2]);
        let dr = DQuat::from_scaled_axis(DVec3::new(v[3], v[4], v[5]));
        Pose::new(
            self.ee_target.translation + dp,
            (dr * self.ee_target.rotation).normalize(),
        )
    }

    /// Applies one action for one control period (20 Hz by default), then observes.
    ///
    /// Errors, leaving the world untouched, when the action has the wrong mode or length or holds
    /// NaN or an infinity, before [`Env::reset`], and after the episode is done.
    pub fn step(&mut self, action: &Action) -> Result<StepOutcome, SimError> {
        if self.done {
            return Err(SimError::EpisodeState(
                "the episode is over (success or step limit); call reset",
            ));
        }
        let targets = self.joint_targets_for(action)?;
        if action.mode == ControlMode::DeltaEndEffector {
            self.ee_target = self.delta_ee_goal(action);
        }
        let (Some(world), Some(scene)) = (self.world.as_mut(), self.scene.as_mut()) else {
            return Err(SimError::EpisodeState("call reset before step"));
        };
        world.set_joint_targets(&targets)?;
        world.set_gripper(action.opens_gripper());
        world.step();
        scene.update(world)?;
        let success = scene.success(world)?;
        self.steps += 1;
        self.done = success || self.steps >= scene.step_limit;
        let observation = self.observe()?;
        Ok(StepOutcome {
            observation,
            success,
            done: self.done,
        })
    }

    /// Whether the episode is over.
    pub fn is_done(&self) -> bool {
        self.done
    }
}
