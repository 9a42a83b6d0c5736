//! Policies: the [`Policy`] trait, the scripted [`ExpertPolicy`] and a seeded [`RandomPolicy`].
//! The loop that plays them ([`crate::play_episode`]) and the evaluation grid are in `eval`.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::math::rotation_error;
use crate::{
    smoothstep, Action, ControlMode, Env, IkOptions, Keyframe, Observation, Pose, Robot, SimError,
    SimRng,
};

/// Something that acts: it sees an observation and returns a chunk of one or more actions,
/// which the loop applies one per control step before asking again.
pub trait Policy {
    /// A name for reports.
    fn name(&self) -> &str {
        "policy"
    }

    /// Called after each [`Env::reset`], before the first [`Policy::act`]. Scripted policies plan
    /// here from the scene; learned policies usually clear their history.
    fn reset(&mut self, _env: &Env) -> Result<(), SimError> {
        Ok(())
    }

    /// The next actions, in the environment's control mode.
    ///
    /// A failure of the policy's own (a model that cannot predict) is
    /// [`SimError::Policy`], with the policy's error as its source.
    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError>;

    /// Shown every observation after an action, those inside a chunk included (which
    /// [`Policy::act`] is not asked about), so that a chunked policy's history holds every
    /// step. [`crate::play_episode`] calls it; the default ignores it.
    fn observe(&mut self, _observation: &Observation) {}

    /// What the policy counted since its last [`Policy::reset`], for evaluation reports; zero
    /// for policies that make no predictions.
    fn counts(&self) -> PolicyCounts {
        PolicyCounts::default()
    }
}

/// What a learned policy counts in one episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PolicyCounts {
    /// Calls to the model.
    pub predictions: usize,
    /// Answers that did not parse or had the wrong shape (each replaced by some fallback).
    pub parse_failures: usize,
    /// Answers decoded from text, which can fail to parse: all of them for a model that
    /// writes its answer, none for one whose readout is printed (the keyframe network).
    #[serde(default)]
    pub decoded: usize,
}

/// A boxed policy is a policy, so that a caller can pick one at run time.
impl<P: Policy + ?Sized> Policy for Box<P> {
    fn name(&self) -> &str {
        (**self).name()
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        (**self).reset(env)
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        (**self).act(observation)
    }

    fn observe(&mut self, observation: &Observation) {
        (**self).observe(observation);
    }

    fn counts(&self) -> PolicyCounts {
        (**self).counts()
    }
}

/// The scripted expert: follows the scene's keyframes, interpolated with smoothstep in position
/// and slerp in orientation, solving IK each tick warm-started from the current joints, and
/// writes the result in the environment's control mode.
/// In keyframe control it answers the plan's keyframe numbered by the observation's step (the
/// keyframes taken so far), wherever the gripper is.
///
/// ```
/// use llarva_sim::{evaluate, EnvConfig, ExpertPolicy, Task};
///
/// let config = EnvConfig { render_images: false, ..EnvConfig::default() };
/// let outcomes = evaluate(&mut ExpertPolicy::new(), &config, Task::ReachTarget, &[0, 1])?;
/// assert!(outcomes.iter().all(|o| o.success));
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone)]
pub struct ExpertPolicy {
    chunk: usize,
    robot: Option<Robot>,
    base: Pose,
    dt: f64,
    keyframes: Vec<Keyframe>,
    start: Pose,
    tick: usize,
    previous_joints: Vec<f64>,
    previous_pose: Pose,
    ik: IkOptions,
    feedback: bool,
    segment: usize,
    segment_ticks: usize,
    segment_start: Pose,
}

impl Default for ExpertPolicy {
    fn default() -> Self {
        Self::new()
    }
}

impl ExpertPolicy {
    /// An expert that returns one action per call.
    pub fn new() -> Self {
        Self {
            chunk: 1,
            robot: None,
            base: Pose::IDENTITY,
            dt: 0.05,
            keyframes: Vec::new(),
            start: Pose::IDENTITY,
            tick: 0,
            previous_joints: Vec::new(),
            previous_pose: Pose::IDENTITY,
            ik: IkOptions::default(),
            feedback: false,
            segment: 0,
            segment_ticks: 0,
            segment_start: Pose::IDENTITY,
        }
    }

    /// An expert that servoes to its keyframes from the measured gripper pose instead of
    /// following its plan's clock: each command closes a quarter of what is left to the current
    /// keyframe (at most 1.5 times the segment's planned mean speed, the plan's peak), and the
    /// next keyframe starts once the gripper is within 1 cm and 0.05 rad of this one (holds
    /// last their planned ticks; a segment gives up after three times its ticks).
    ///
    /// Its command is then a function of the state and the scene (and which keyframe is
    /// current, which the scene shows), not of the time since the start: what a policy that
    /// sees only the image and the joints can learn, also from states off the path.
    ///
    /// ```
    /// use llarva_sim::{evaluate, EnvConfig, ExpertPolicy, Task};
    /// let config = EnvConfig { render_images: false, ..EnvConfig::default() };
    /// let outcomes = evaluate(&mut ExpertPolicy::new().with_feedback(), &config, Task::ReachTarget, &[0, 1])?;
    /// assert!(outcomes.iter().all(|o| o.success));
    /// # Ok::<(), llarva_sim::SimError>(())
    /// ```
    pub fn with_feedback(mut self) -> Self {
        self.feedback = true;
        self
    }

    /// The pose to command next and the gripper, servoing from `at` (feedback mode).
    fn servo(&mut self, at: &Pose) -> (Pose, bool) {
        let Some(kf) = self.keyframes.get(self.segment).copied() else {
            let open = self.keyframes.last().is_none_or(|k| k.gripper_open);
            let goal = self.keyframes.last().map_or(*at, |k| k.pose);
            return (at.interpolate(&goal, SERVO_GAIN), open);
        };
        let ticks = kf.ticks.max(1) as f64;
        let seg_d = (kf.pose.translation - self.segment_start.translation).length();
        let seg_a = kf.pose.rotation.angle_between(self.segment_start.rotation);
        let d = (kf.pose.translation - at.translation).length();
        let a = kf.pose.rotation.angle_between(at.rotation);
        let mut f = SERVO_GAIN;
        if seg_d > 1e-6 && d > 1e-6 {
            f = f.min(1.5 * seg_d / ticks / d);
        }
        if seg_a > 1e-6 && a > 1e-6 {
            f = f.min(1.5 * seg_a / ticks / a);
        }
        let next = at.interpolate(&kf.pose, f.clamp(0.0, 1.0));
        self.segment_ticks += 1;
        let hold = seg_d < 1e-6 && seg_a < 1e-6;
        let reached = d < SERVO_REACHED_M && a < SERVO_REACHED_RAD;
        let done = if hold {
            self.segment_ticks >= kf.ticks
        } else {
            reached || self.segment_ticks >= 3 * kf.ticks
        };
        if done {
            self.segment += 1;
            self.segment_ticks = 0;
            self.segment_start = kf.pose;
        }
        (next, kf.gripper_open)
    }

    /// An expert that returns `n` actions per call (at least 1), as chunked policies do.
    pub fn with_chunk(mut self, n: usize) -> Self {
        self.chunk = n.max(1);
        self
    }

    /// The planned TCP pose at the end of control step `tick` (0-based), world frame, and the
    /// gripper command during it.
    pub fn planned(&self, tick: usize) -> (Pose, bool) {
        let mut from = self.start;
        let mut t = tick + 1;
        for kf in &self.keyframes {
            if t <= kf.ticks {
                let s = smoothstep(t as f64 / kf.ticks.max(1) as f64);
                return (from.interpolate(&kf.pose, s), kf.gripper_open);
            }
            t -= kf.ticks;
            from = kf.pose;
        }
        let open = self.keyframes.last().is_none_or(|k| k.gripper_open);
        (from, open)
    }

    /// In keyframe control: the next `chunk` keyframes of the plan as actions (after the last,
    /// the last again: hold there).
    /// The plan's keyframes from the one numbered `step` (the keyframes taken so far), as a
    /// model policy numbers them, so that a replay asks the same question wherever it stands.
    fn next_keyframes(&mut self, step: usize) -> Vec<Action> {
        self.segment = step.min(self.keyframes.len());
        let mut chunk = Vec::with_capacity(self.chunk);
        for _ in 0..self.chunk {
            let Some(kf) = self
                .keyframes
                .get(self.segment)
                .or(self.keyframes.last())
                .copied()
            else {
                break;
            };
            self.segment = (self.segment + 1).min(self.keyframes.len());
            chunk.push(keyframe_action(&kf));
        }
        chunk
    }

    /// Control steps the plan takes.
    pub fn plan_length(&self) -> usize {
        self.keyframes.iter().map(|k| k.ticks).sum()
    }

    fn next_action(
        &mut self,
        mode: ControlMode,
        seed: &[f64],
        at: &Pose,
    ) -> Result<(Action, Vec<f64>), SimError> {
        let (pose, open) = if self.feedback {
            self.servo(at)
        } else {
            self.planned(self.tick)
        };
        let robot = self.robot.as_ref().ok_or(SimError::EpisodeState(
            "the expert was not reset with an environment",
        ))?;
        let local = self.base.inverse() * pose;
        let solution = robot.inverse_kinematics(&local, seed, &self.ik)?;
        let q = solution.joints;
        let values = match mode {
            ControlMode::JointPosition => q.clone(),
            ControlMode::DeltaJointPosition => q
                .iter()
                .zip(&self.previous_joints)
                .map(|(a, b)| a - b)
                .collect(),
            ControlMode::JointVelocity => q
                .iter()
                .zip(&self.previous_joints)
                .map(|(a, b)| (a - b) / self.dt)
                .collect(),
            ControlMode::DeltaEndEffector => {
                let dp: DVec3 = pose.translation - self.previous_pose.translation;
                let dr = rotation_error(pose.rotation, self.previous_pose.rotation);
                vec![dp.x, dp.y, dp.z, dr.x, dr.y, dr.z]
            }
            ControlMode::EndEffectorKeyframe => crate::keyframe_values(&pose).to_vec(),
        };
        self.previous_joints = q.clone();
        self.previous_pose = pose;
        self.tick += 1;
        Ok((Action::new(mode, values, if open { 1.0 } else { 0.0 }), q))
    }
}

impl Policy for ExpertPolicy {
    fn name(&self) -> &str {
        "expert"
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        let (Some(world), Some(scene)) = (env.world(), env.scene()) else {
            return Err(SimError::EpisodeState(
                "reset the environment before the expert",
            ));
        };
        self.robot = Some(world.robot().clone());
        self.base = world.base();
        self.dt = world.settings().control_dt_s;
        self.keyframes = scene.keyframes().to_vec();
        self.start = world.tcp_pose();
        self.tick = 0;
        self.previous_joints = world.joint_targets().to_vec();
        self.previous_pose = self.start;
        self.segment = 0;
        self.segment_ticks = 0;
        self.segment_start = self.start;
        Ok(())
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        if observation.control.is_keyframe() {
            return Ok(self.next_keyframes(observation.step));
        }
        let mut seed = observation.joint_positions.clone();
        // Velocity and delta commands are taken from the measured joints, so that a command the
        // environment clamped (a blocked arm, a speed limit) does not leave a lasting offset;
        // within a chunk, from the joints the previous action asked for.
        self.previous_joints = seed.clone();
        if self.feedback {
            // End-effector deltas, too, start from where the gripper is.
            self.previous_pose = observation.tcp;
        }
        let mut at = observation.tcp;
        let mut chunk = Vec::with_capacity(self.chunk);
        for _ in 0..self.chunk {
            let (action, q) = self.next_action(observation.control, &seed, &at)?;
            chunk.push(action);
            seed = q;
            // Inside a chunk the expert cannot measure: it goes on from where it aimed.
            at = self.previous_pose;
        }
        Ok(chunk)
    }
}

/// A keyframe of a plan as a keyframe-control action.
pub fn keyframe_action(keyframe: &Keyframe) -> Action {
    Action::new(
        ControlMode::EndEffectorKeyframe,
        crate::keyframe_values(&keyframe.pose).to_vec(),
        if keyframe.gripper_open { 1.0 } else { 0.0 },
    )
}

/// The share of what is left to the keyframe that a feedback expert's command closes.
const SERVO_GAIN: f64 = 0.25;
/// A feedback expert's keyframe counts as reached within this distance...
const SERVO_REACHED_M: f64 = 0.01;
/// ...and this angle.
const SERVO_REACHED_RAD: f64 = 0.05;

/// Uniformly random commands within a fraction of the speed limits, for baselines and fuzzing.
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    rng: SimRng,
    scale: f64,
    gripper_open: bool,
}

impl RandomPolicy {
    /// A random policy from a seed; commands reach `scale` (0 to 1) of the speed limits.
    pub fn new(seed: u64, scale: f64) -> Self {
        Self {
            rng: SimRng::new(seed),
            scale: scale.clamp(0.0, 1.0),
            gripper_open: true,
        }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> &str {
        "random"
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        let robot = observation.robot.robot();
        let dt = 0.05;
        let s = self.scale;
        let values: Vec<f64> = match observation.control {
            ControlMode::JointVelocity => robot
                .joints
                .iter()
                .map(|j| s * j.max_speed_rad_s * self.rng.uniform(-1.0, 1.0))
                .collect(),
            ControlMode::DeltaJointPosition => robot
                .joints
                .iter()
                .map(|j| s * j.max_speed_rad_s * dt * self.rng.uniform(-1.0, 1.0))
                .collect(),
            ControlMode::JointPosition => observation
                .joint_positions
                .iter()
                .zip(&robot.joints)
                .map(|(q, j)| q + s * j.max_speed_rad_s * dt * self.rng.uniform(-1.0, 1.0))
                .collect(),
            ControlMode::DeltaEndEffector => (0..6)
                .map(|i| s * if i < 3 { 0.02 } else { 0.1 } * self.rng.uniform(-1.0, 1.0))
                .collect(),
            // A keyframe within `scale` of 20 cm of the gripper, turned by up to `scale` of a
            // quarter turn about the vertical.
            ControlMode::EndEffectorKeyframe => {
                let mut v = crate::keyframe_values(&observation.tcp).to_vec();
                for x in &mut v[..3] {
                    *x += s * 0.2 * self.rng.uniform(-1.0, 1.0);
                }
                v[5] += s * std::f64::consts::FRAC_PI_2 * self.rng.uniform(-1.0, 1.0);
                v
            }
        };
        if self.rng.unit() < 0.05 {
            self.gripper_open = !self.gripper_open;
        }
        let open = if self.gripper_open { 1.0 } else { 0.0 };
        Ok(vec![Action::new(observation.control, values, open)])
    }
}
