//! The environment: a world, a task scene, a camera and a control mode, stepped one action at a
//! time. This is the loop `llarva eval --sim` and the recorder run.

use std::time::Instant;

use glam::{DQuat, DVec3};
use llarva_trace::Camera;
use serde::{Deserialize, Serialize};

use crate::{
    keyframe_pose, render, smoothstep, Action, ControlMode, Frame, IkOptions, KeyframeSettings,
    PhysicsSettings, Pose, RenderSettings, Robot, RobotKind, Scene, SegmentEnd, SimError, Task,
    VisibleObject, World,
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
    /// How keyframe actions are executed ([`ControlMode::EndEffectorKeyframe`] only).
    #[serde(default)]
    pub keyframe: KeyframeSettings,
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
            keyframe: KeyframeSettings::default(),
        }
    }
}

/// What a policy sees after a reset or a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Actions taken in this episode: control steps, or keyframes in keyframe control.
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
    /// Control ticks the action ran: 1, or the segment's ticks in keyframe control (0 when
    /// not even its first pose was in reach).
    pub ticks: usize,
    /// How the action's motion ended ([`SegmentEnd::Arrived`] in the one-tick modes).
    pub segment: SegmentEnd,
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
    /// Control ticks run in this episode.
    ticks: usize,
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
        config.keyframe.validate()?;
        let camera = config.camera.camera()?;
        Ok(Self {
            config,
            camera,
            world: None,
            scene: None,
            steps: 0,
            ticks: 0,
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

    /// Actions taken in this episode: control steps, or keyframes in keyframe control.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Control ticks run in this episode (equal to [`Env::steps`] except in keyframe control).
    pub fn ticks(&self) -> usize {
        self.ticks
    }

    /// Actions before the episode counts as failed: the task's step limit, or its keyframe
    /// limit in keyframe control. `None` before [`Env::reset`].
    pub fn action_limit(&self) -> Option<usize> {
        let scene = self.scene.as_ref()?;
        Some(if self.config.control.is_keyframe() {
            scene.task.keyframe_limit()
        } else {
            scene.step_limit
        })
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
        self.ticks = 0;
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
    /// In keyframe control, the first control tick's targets of the segment to the keyframe.
    pub fn joint_targets_for(&self, action: &Action) -> Result<Vec<f64>, SimError> {
        let world = self.checked(action)?;
        let robot = world.robot();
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
            ControlMode::EndEffectorKeyframe => {
                let start = world.tcp_pose();
                let goal = keyframe_pose(&action.values);
                let ticks = self.segment_ticks(world, &start, &goal, action.opens_gripper());
                let first = start.interpolate(&goal, smoothstep(1.0 / ticks as f64));
                robot
                    .inverse_kinematics(
                        &(world.base().inverse() * first),
                        &measured,
                        &IkOptions::default(),
                    )?
                    .joints
            }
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
        clamp_targets(robot, &previous, &measured, &mut wanted, dt);
        Ok(wanted)
    }

    /// The world, once `action` is checked: the environment's mode, the right length, finite.
    fn checked(&self, action: &Action) -> Result<&World, SimError> {
        let (world, _) = self.parts()?;
        if action.mode != self.config.control {
            return Err(SimError::ControlMismatch {
                expected: self.config.control.name(),
                found: action.mode.name(),
            });
        }
        action.validate(world.robot().dof())?;
        Ok(world)
    }

    /// Control ticks of the planned path from `start` to `goal`.
    fn segment_ticks(&self, world: &World, start: &Pose, goal: &Pose, open: bool) -> usize {
        self.config.keyframe.segment_ticks(
            (goal.translation - start.translation).length(),
            goal.rotation.angle_between(start.rotation),
            open != world.gripper_commanded_open(),
            world.settings().control_dt_s,
        )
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

    /// Applies one action for one control period (20 Hz by default), then observes. In keyframe
    /// control the action is a whole segment: the arm moves to the keyframe over as many
    /// control ticks as the motion needs ([`KeyframeSettings`]), and the observation is taken
    /// on arrival; the outcome says how many ticks ran and how the segment ended.
    ///
    /// Errors, leaving the world untouched, when the action has the wrong mode or length or holds
    /// NaN or an infinity, before [`Env::reset`], and after the episode is done.
    pub fn step(&mut self, action: &Action) -> Result<StepOutcome, SimError> {
        if self.done {
            return Err(SimError::EpisodeState(
                "the episode is over (success or step limit); call reset",
            ));
        }
        if self.config.control.is_keyframe() {
            return self.step_keyframe(action);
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
        self.ticks += 1;
        self.done = success || self.steps >= scene.step_limit;
        let observation = self.observe()?;
        Ok(StepOutcome {
            observation,
            success,
            done: self.done,
            ticks: 1,
            segment: SegmentEnd::Arrived,
        })
    }

    /// One keyframe: the planned path from the measured TCP to the keyframe, one IK solve and
    /// one control tick per pose along it, then up to `settle_ticks` for the arm to arrive.
    fn step_keyframe(&mut self, action: &Action) -> Result<StepOutcome, SimError> {
        let world = self.checked(action)?;
        let settings = self.config.keyframe;
        let goal = keyframe_pose(&action.values);
        let start = world.tcp_pose();
        let open = action.opens_gripper();
        let planned = self.segment_ticks(world, &start, &goal, open);
        let robot = world.robot().clone();
        let to_base = world.base().inverse();
        let dt = world.settings().control_dt_s;
        let ik = IkOptions::default();
        let (Some(world), Some(scene)) = (self.world.as_mut(), self.scene.as_mut()) else {
            return Err(SimError::EpisodeState("call reset before step"));
        };
        world.set_gripper(open);
        let mut ticks = 0;
        let mut lagging = 0;
        let mut end = None;
        for t in 1..=planned {
            let pose = start.interpolate(&goal, smoothstep(t as f64 / planned as f64));
            let measured = world.joint_positions();
            let solution = robot.inverse_kinematics(&(to_base * pose), &measured, &ik)?;
            if solution.position_error_m > settings.reach_tolerance_m {
                end = Some(SegmentEnd::Unreachable);
                break;
            }
            let mut targets = solution.joints;
            let previous = world.joint_targets().to_vec();
            clamp_targets(&robot, &previous, &measured, &mut targets, dt);
            world.set_joint_targets(&targets)?;
            world.step();
            ticks += 1;
            scene.update(world)?;
            if scene.success(world)? {
                end = Some(SegmentEnd::Succeeded);
                break;
            }
            let lag = (world.tcp_pose().translation - pose.translation).length();
            lagging = if lag > settings.blocked_lag_m {
                lagging + 1
            } else {
                0
            };
            if lagging >= settings.blocked_ticks {
                end = Some(SegmentEnd::Blocked);
                break;
            }
        }
        let mut settled = 0;
        while end.is_none() {
            let off = (world.tcp_pose().translation - goal.translation).length();
            if off <= settings.arrival_tolerance_m {
                end = Some(SegmentEnd::Arrived);
            } else if settled >= settings.settle_ticks || ticks >= settings.max_ticks {
                end = Some(SegmentEnd::Blocked);
            } else {
                world.step();
                ticks += 1;
                settled += 1;
                scene.update(world)?;
                if scene.success(world)? {
                    end = Some(SegmentEnd::Succeeded);
                }
            }
        }
        let success = scene.success(world)?;
        self.ee_target = goal;
        self.steps += 1;
        self.ticks += ticks;
        self.done = success || self.steps >= scene.task.keyframe_limit();
        let observation = self.observe()?;
        Ok(StepOutcome {
            observation,
            success,
            done: self.done,
            ticks,
            segment: end.unwrap_or(SegmentEnd::Arrived),
        })
    }

    /// Whether the episode is over.
    pub fn is_done(&self) -> bool {
        self.done
    }
}

/// Clamps `wanted` joint targets to what the speed limits allow from the `previous` targets in
/// one control period, to `MAX_TARGET_LEAD_RAD` of the `measured` joints, and to the limits.
fn clamp_targets(robot: &Robot, previous: &[f64], measured: &[f64], wanted: &mut [f64], dt: f64) {
    for ((w, p), (m, joint)) in wanted
        .iter_mut()
        .zip(previous)
        .zip(measured.iter().zip(&robot.joints))
    {
        let step = joint.max_speed_rad_s * dt;
        *w = w.clamp(p - step, p + step);
        *w = w.clamp(m - MAX_TARGET_LEAD_RAD, m + MAX_TARGET_LEAD_RAD);
        *w = w.clamp(joint.lower_rad, joint.upper_rad);
    }
}
