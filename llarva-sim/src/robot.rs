//! Robots as data: a kinematic table (joint origins, revolute axes about the child's z), joint
//! limits, link radii and a parallel gripper, with forward kinematics, the geometric Jacobian and
//! damped-least-squares inverse kinematics that respects the limits.
//!
//! The same code serves every robot; a robot is a [`Robot`] value. [`Robot::franka`] is built
//! from the Franka Emika modified-DH table, [`Robot::sawyer`] from the joint origins of Rethink
//! Robotics' URDF. Nothing here touches rapier: [`crate::World`] builds a multibody from this
//! data.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

use glam::{DQuat, DVec3};
use serde::{Deserialize, Serialize};

use crate::math::rotation_error;
use crate::{Pose, SimError};

/// Which robot a scene uses.
///
/// ```
/// use llarva_sim::RobotKind;
///
/// assert_eq!(RobotKind::Franka.name(), "Franka");
/// assert_eq!("sawyer".parse::<RobotKind>()?, RobotKind::Sawyer);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RobotKind {
    /// Franka Emika Panda, 7 revolute joints and a parallel gripper.
    Franka,
    /// Rethink Robotics Sawyer, 7 revolute joints, with the same parallel gripper mounted.
    Sawyer,
}

impl RobotKind {
    /// Every robot, in a fixed order.
    pub const ALL: [RobotKind; 2] = [RobotKind::Franka, RobotKind::Sawyer];

    /// The name the instruction template uses ("You are a Franka robot ...").
    pub fn name(self) -> &'static str {
        match self {
            RobotKind::Franka => "Franka",
            RobotKind::Sawyer => "Sawyer",
        }
    }

    /// The robot's data.
    pub fn robot(self) -> Robot {
        match self {
            RobotKind::Franka => Robot::franka(),
            RobotKind::Sawyer => Robot::sawyer(),
        }
    }
}

impl std::fmt::Display for RobotKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for RobotKind {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, SimError> {
        match s.to_ascii_lowercase().as_str() {
            "franka" | "panda" | "franka_panda" => Ok(RobotKind::Franka),
            "sawyer" => Ok(RobotKind::Sawyer),
            _ => Err(SimError::UnknownName {
                what: "robot",
                name: s.to_owned(),
                expected: "franka, sawyer",
            }),
        }
    }
}

/// One revolute joint: its origin in the previous link's frame, then a rotation about the child
/// frame's z axis by the joint angle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Joint {
    /// Name, as in the robot's description.
    pub name: String,
    /// Origin of the joint frame relative to the previous link frame.
    pub origin: Pose,
    /// Lower position limit, radians.
    pub lower_rad: f64,
    /// Upper position limit, radians.
    pub upper_rad: f64,
    /// Speed limit, radians per second.
    pub max_speed_rad_s: f64,
}

impl Joint {
    /// A joint from a URDF origin (`xyz` metres, `rpy` radians) and its limits.
    pub fn urdf(
        name: &str,
        xyz: [f64; 3],
        rpy: [f64; 3],
        limits_rad: [f64; 2],
        max_speed_rad_s: f64,
    ) -> Self {
        Self {
            name: name.to_owned(),
            origin: Pose::from_xyz_rpy(xyz, rpy),
            lower_rad: limits_rad[0],
            upper_rad: limits_rad[1],
            max_speed_rad_s,
        }
    }

    /// A joint from a modified-DH row `(a, d, alpha)`, `T = RotX(alpha) TransX(a) RotZ(theta)
    /// TransZ(d)`: the origin `xyz = (a, -d sin alpha, d cos alpha)`, `rpy = (alpha, 0, 0)`.
    ///
    /// ```
    /// use llarva_sim::Joint;
    ///
    /// let j = Joint::modified_dh("j3", 0.0, 0.316, std::f64::consts::FRAC_PI_2, [-2.9, 2.9], 2.175);
    /// assert!((j.origin.translation.y + 0.316).abs() < 1e-12);
    /// ```
    pub fn modified_dh(
        name: &str,
        a: f64,
        d: f64,
        alpha: f64,
        limits_rad: [f64; 2],
        max_speed_rad_s: f64,
    ) -> Self {
        Self::urdf(
            name,
            [a, -d * alpha.sin(), d * alpha.cos()],
            [alpha, 0.0, 0.0],
            limits_rad,
            max_speed_rad_s,
        )
    }
}

/// The parallel gripper mounted on the last link: a palm box and two prismatic fingers that slide
/// along the gripper frame's y axis; the gripper frame's z axis is the approach direction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gripper {
    /// Travel of each finger from closed (0) to open, metres.
    pub finger_travel_m: f64,
    /// Height along z of the fingers' joint frames above the gripper frame, metres.
    pub finger_base_z_m: f64,
    /// Half extents of one finger box (x, y, z), metres.
    pub finger_half_extents_m: [f64; 3],
    /// Half extents of the palm box (x, y, z), metres; the palm is centred at `palm_center_z_m`.
    pub palm_half_extents_m: [f64; 3],
    /// Height of the palm's centre along z, metres.
    pub palm_center_z_m: f64,
    /// The tool centre point (between the pads) along z, metres.
    pub tcp_z_m: f64,
    /// Largest force of one finger motor, newtons.
    pub max_force_n: f64,
    /// Mass of one finger, kilograms.
    pub finger_mass_kg: f64,
}

impl Gripper {
    /// The Franka hand: 0.04 m travel per finger, the tool centre point 0.1034 m from the mount.
    pub fn franka_hand() -> Self {
        Self {
            finger_travel_m: 0.04,
            finger_base_z_m: 0.0584,
            finger_half_extents_m: [0.011, 0.007, 0.027],
            palm_half_extents_m: [0.022, 0.06, 0.03],
            palm_center_z_m: 0.028,
            tcp_z_m: 0.1034,
            max_force_n: 70.0,
            finger_mass_kg: 0.05,
        }
    }
}

/// A 7-DoF (or any n-DoF) serial arm as data.
///
/// Frames: link 0 is the base, fixed at the robot's base pose; link `i` is the child of joint
/// `i - 1` (0-based joint index), placed at `origin_i * Rz(q_i)` in link `i - 1`. The flange is a
/// fixed offset from the last link, the gripper a fixed offset from the flange, and the tool
/// centre point (TCP) `gripper.tcp_z_m` along the gripper's z.
///
/// ```
/// use llarva_sim::Robot;
///
/// let panda = Robot::franka();
/// let flange = panda.flange_pose(&panda.ready_pose)?;
/// assert!((flange.translation - llarva_sim::glam::DVec3::new(0.307, 0.0, 0.590)).length() < 1e-3);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Robot {
    /// Which robot this is.
    pub kind: RobotKind,
    /// The joints, base to tip.
    pub joints: Vec<Joint>,
    /// The flange relative to the last link.
    pub flange: Pose,
    /// The gripper frame relative to the flange.
    pub gripper_mount: Pose,
    /// The gripper.
    pub gripper: Gripper,
    /// Capsule radius of each link, metres: base first, then one per joint.
    pub link_radii_m: Vec<f64>,
    /// A comfortable start configuration with the gripper pointing down, radians.
    pub ready_pose: Vec<f64>,
}

/// Options of [`Robot::inverse_kinematics`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IkOptions {
    /// Damping `lambda` of `dq = Jᵀ (J Jᵀ + lambda² I)⁻¹ e`.
    pub damping: f64,
    /// Iterations at most.
    pub max_iterations: usize,
    /// Position tolerance, metres.
    pub tolerance_m: f64,
    /// Orientation tolerance, radians.
    pub tolerance_rad: f64,
    /// Largest change of one joint per iteration, radians.
    pub max_step_rad: f64,
    /// Weight of the orientation error against the position error (metres per radian).
    pub orientation_weight_m: f64,
    /// Gain of a secondary motion towards the robot's ready pose in the task's null space, applied
    /// on the first iteration of each solve (0 turns it off). It keeps redundant joints away from singular alignments (the
    /// Franka's joints 1 and 3 line up when joint 2 is near zero) without moving the TCP.
    pub posture_gain: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            damping: 0.05,
            max_iterations: 100,
            tolerance_m: 1e-4,
            tolerance_rad: 1e-3,
            max_step_rad: 0.3,
            orientation_weight_m: 0.2,
            posture_gain: 0.02,
        }
    }
}

/// What [`Robot::inverse_kinematics`] found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IkSolution {
    /// Joint positions within the limits, radians.
    pub joints: Vec<f64>,
    /// Remaining TCP position error, metres.
    pub position_error_m: f64,
    /// Remaining TCP orientation error, radians.
    pub orientation_error_rad: f64,
    /// Iterations used.
    pub iterations: usize,
    /// Whether both errors are within the tolerances.
    pub converged: bool,
}

impl Robot {
    /// The Franka Emika Panda from its modified-DH table (Franka documentation), with the
    /// documented limits and the ready pose `[0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4]`.
    pub fn franka() -> Self {
        // (a, d, alpha), lower, upper, speed: the Franka Control Interface documentation.
        const TABLE: [(f64, f64, f64, f64, f64, f64); 7] = [
            (0.0, 0.333, 0.0, -2.8973, 2.8973, 2.175),
            (0.0, 0.0, -FRAC_PI_2, -1.7628, 1.7628, 2.175),
            (0.0, 0.316, FRAC_PI_2, -2.8973, 2.8973, 2.175),
            (0.0825, 0.0, FRAC_PI_2, -3.0718, -0.0698, 2.175),
            (-0.0825, 0.384, -FRAC_PI_2, -2.8973, 2.8973, 2.61),
            (0.0, 0.0, FRAC_PI_2, -0.0175, 3.7525, 2.61),
            (0.088, 0.0, FRAC_PI_2, -2.8973, 2.8973, 2.61),
        ];
        let joints = TABLE
            .iter()
            .enumerate()
            .map(|(i, &(a, d, alpha, lo, hi, speed))| {
                Joint::modified_dh(
                    &format!("panda_joint{}", i + 1),
                    a,
                    d,
                    alpha,
                    [lo, hi],
                    speed,
                )
            })
            .collect();
        Self {
            kind: RobotKind::Franka,
            joints,
            flange: Pose::from_translation(DVec3::new(0.0, 0.0, 0.107)),
            gripper_mount: Pose::from_rpy(0.0, 0.0, -FRAC_PI_4),
            gripper: Gripper::franka_hand(),
            link_radii_m: vec![0.07, 0.065, 0.065, 0.06, 0.06, 0.055, 0.05, 0.045],
            ready_pose: vec![
                0.0,
                -FRAC_PI_4,
                0.0,
                -3.0 * FRAC_PI_4,
                0.0,
                FRAC_PI_2,
                FRAC_PI_4,
            ],
        }
    }

    /// Rethink Robotics' Sawyer from the joint origins of its URDF (`sawyer_description`), with
    /// the Franka hand's geometry as its gripper; the flange is the URDF's `right_hand` frame.
    #[allow(clippy::approx_constant)]
    pub fn sawyer() -> Self {
        // name, xyz, rpy, limits, speed: sawyer_description's right_j0..right_j6. The URDF writes
        // 3.1416 for j6's yaw, not pi; the table keeps the published number.
        type Row = (&'static str, [f64; 3], [f64; 3], [f64; 2], f64);
        const TABLE: [Row; 7] = [
            (
                "right_j0",
                [0.0, 0.0, 0.08],
                [0.0, 0.0, 0.0],
                [-3.0503, 3.0503],
                1.74,
            ),
            (
                "right_j1",
                [0.081, 0.05, 0.237],
                [-FRAC_PI_2, FRAC_PI_2, 0.0],
                [-3.8095, 2.2736],
                1.328,
            ),
            (
                "right_j2",
                [0.0, -0.14, 0.1425],
                [FRAC_PI_2, 0.0, 0.0],
                [-3.0426, 3.0426],
                1.957,
            ),
            (
                "right_j3",
                [0.0, -0.042, 0.26],
                [-FRAC_PI_2, 0.0, 0.0],
                [-3.0439, 3.0439],
                1.957,
            ),
            (
                "right_j4",
                [0.0, -0.125, -0.1265],
                [FRAC_PI_2, 0.0, 0.0],
                [-2.9761, 2.9761],
                3.485,
            ),
            (
                "right_j5",
                [0.0, 0.031, 0.275],
                [-FRAC_PI_2, 0.0, 0.0],
                [-2.9761, 2.9761],
                3.485,
            ),
            (
                "right_j6",
                [0.0, -0.11, 0.1053],
                [-FRAC_PI_2, -0.17453, 3.1416],
                [-4.7124, 4.7124],
                4.545,
            ),
        ];
        let joints = TABLE
            .iter()
            .map(|&(name, xyz, rpy, limits, speed)| Joint::urdf(name, xyz, rpy, limits, speed))
            .collect();
        Self {
            kind: RobotKind::Sawyer,
            joints,
            flange: Pose::from_xyz_rpy([0.0, 0.0, 0.0245], [0.0, 0.0, FRAC_PI_2]),
            gripper_mount: Pose::IDENTITY,
            gripper: Gripper::franka_hand(),
            link_radii_m: vec![0.08, 0.075, 0.07, 0.06, 0.06, 0.05, 0.045, 0.04],
            ready_pose: SAWYER_READY.to_vec(),
        }
    }

    /// Number of arm joints.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// Lower limits, radians.
    pub fn lower_limits(&self) -> Vec<f64> {
        self.joints.iter().map(|j| j.lower_rad).collect()
    }

    /// Upper limits, radians.
    pub fn upper_limits(&self) -> Vec<f64> {
        self.joints.iter().map(|j| j.upper_rad).collect()
    }

    /// Speed limits, radians per second.
    pub fn speed_limits(&self) -> Vec<f64> {
        self.joints.iter().map(|j| j.max_speed_rad_s).collect()
    }

    /// Clamps joint positions into the limits, in place.
    pub fn clamp_to_limits(&self, joints: &mut [f64]) {
        for (q, j) in joints.iter_mut().zip(&self.joints) {
            *q = q.clamp(j.lower_rad, j.upper_rad);
        }
    }

    /// Checks that `joints` has one finite value per joint.
    pub fn check_joints(&self, what: &'static str, joints: &[f64]) -> Result<(), SimError> {
        if joints.len() != self.dof() {
            return Err(SimError::WrongLength {
                what,
                expected: self.dof(),
                found: joints.len(),
            });
        }
        crate::error::check_finite(what, joints)
    }

    /// The pose of every link frame in the base frame: the base (identity) first, then the child
    /// of each joint.
    ///
    /// ```
    /// use llarva_sim::Robot;
    ///
    /// let panda = Robot::franka();
    /// let frames = panda.link_poses(&[0.0; 7])?;
    /// assert_eq!(frames.len(), 8);
    /// assert!((frames[1].translation.z - 0.333).abs() < 1e-12);
    /// assert!(panda.link_poses(&[0.0; 6]).is_err());
    /// # Ok::<(), llarva_sim::SimError>(())
    /// ```
    pub fn link_poses(&self, joints: &[f64]) -> Result<Vec<Pose>, SimError> {
        self.check_joints("joint positions", joints)?;
        Ok(self.link_poses_unchecked(joints))
    }

    fn link_poses_unchecked(&self, joints: &[f64]) -> Vec<Pose> {
        let mut frames = Vec::with_capacity(self.dof() + 1);
        let mut pose = Pose::IDENTITY;
        frames.push(pose);
        for (joint, &q) in self.joints.iter().zip(joints) {
            pose = pose * joint.origin * Pose::new(DVec3::ZERO, DQuat::from_rotation_z(q));
            frames.push(pose);
        }
        frames
    }

    /// The flange pose in the base frame.
    pub fn flange_pose(&self, joints: &[f64]) -> Result<Pose, SimError> {
        let frames = self.link_poses(joints)?;
        Ok(last(&frames) * self.flange)
    }

    /// The last link to the tool centre point: flange, gripper mount, then `tcp_z_m` along z.
    pub fn tcp_offset(&self) -> Pose {
        self.flange
            * self.gripper_mount
            * Pose::from_translation(DVec3::new(0.0, 0.0, self.gripper.tcp_z_m))
    }

    /// The tool-centre-point pose in the base frame (forward kinematics of the end-effector):
    /// its z is the approach direction, its y the fingers' closing axis.
    ///
    /// ```
    /// use llarva_sim::Robot;
    ///
    /// let panda = Robot::franka();
    /// let tcp = panda.tcp_pose(&panda.ready_pose)?;
    /// // At the ready pose the gripper points straight down, 0.1034 m below the flange.
    /// assert!((tcp.transform_vector(llarva_sim::glam::DVec3::Z).z + 1.0).abs() < 1e-9);
    /// assert!((tcp.translation.z - (0.590 - 0.1034)).abs() < 1e-3);
    /// # Ok::<(), llarva_sim::SimError>(())
    /// ```
    pub fn tcp_pose(&self, joints: &[f64]) -> Result<Pose, SimError> {
        let frames = self.link_poses(joints)?;
        Ok(last(&frames) * self.tcp_offset())
    }

    /// The 6 x n geometric Jacobian of the TCP in the base frame: rows 0-2 linear velocity
    /// (m/s per rad/s), rows 3-5 angular velocity.
    pub fn jacobian(&self, joints: &[f64]) -> Result<Vec<[f64; 6]>, SimError> {
        self.check_joints("joint positions", joints)?;
        let frames = self.link_poses_unchecked(joints);
        let tcp = (last(&frames) * self.tcp_offset()).translation;
        Ok(jacobian_columns(&frames, tcp))
    }

    /// Damped-least-squares inverse kinematics for a TCP pose in the base frame, warm-started
    /// from `seed`; every iterate is clamped into the joint limits, so the answer respects them
    /// even when it does not converge (check [`IkSolution::converged`]).
    ///
    /// ```
    /// use llarva_sim::{IkOptions, Robot};
    ///
    /// let panda = Robot::franka();
    /// let mut goal = panda.tcp_pose(&panda.ready_pose)?;
    /// goal.translation.x += 0.1;
    /// goal.translation.z -= 0.2;
    /// let ik = panda.inverse_kinematics(&goal, &panda.ready_pose, &IkOptions::default())?;
    /// assert!(ik.converged && ik.position_error_m < 1e-4);
    /// let reached = panda.tcp_pose(&ik.joints)?;
    /// assert!((reached.translation - goal.translation).length() < 1e-4);
    /// # Ok::<(), llarva_sim::SimError>(())
    /// ```
    pub fn inverse_kinematics(
        &self,
        target: &Pose,
        seed: &[f64],
        options: &IkOptions,
    ) -> Result<IkSolution, SimError> {
        self.check_joints("IK seed", seed)?;
        if !target.is_finite() {
            return Err(SimError::NonFinite {
                what: "IK target pose",
                values: target_values(target),
            });
        }
        let target = Pose::new(target.translation, target.rotation.normalize());
        let mut q = seed.to_vec();
        self.clamp_to_limits(&mut q);
        let tcp_offset = self.tcp_offset();
        let w = options.orientation_weight_m;
        let lambda2 = options.damping * options.damping;
        let mut iterations = 0;
        loop {
            let frames = self.link_poses_unchecked(&q);
            let tcp = last(&frames) * tcp_offset;
            let dp = target.translation - tcp.translation;
            let dr = rotation_error(target.rotation, tcp.rotation);
            let converged =
                dp.length() <= options.tolerance_m && dr.length() <= options.tolerance_rad;
            if converged || iterations >= options.max_iterations {
                return Ok(IkSolution {
                    joints: q,
                    position_error_m: dp.length(),
                    orientation_error_rad: dr.length(),
                    iterations,
                    converged,
                });
            }
            iterations += 1;
            let mut columns = jacobian_columns(&frames, tcp.translation);
            for c in &mut columns {
                for v in &mut c[3..6] {
                    *v *= w;
                }
            }
            let e = [dp.x, dp.y, dp.z, w * dr.x, w * dr.y, w * dr.z];
            // A = J Jᵀ + lambda² I (6 x 6), solve A y = e, dq = Jᵀ y.
            let mut a = [[0.0; 6]; 6];
            for (r, row) in a.iter_mut().enumerate() {
                for (c, entry) in row.iter_mut().enumerate() {
                    *entry = columns.iter().map(|col| col[r] * col[c]).sum::<f64>();
                    if r == c {
                        *entry += lambda2;
                    }
                }
            }
            let Some(y) = solve6(a, e) else {
                return Ok(IkSolution {
                    joints: q,
                    position_error_m: dp.length(),
                    orientation_error_rad: dr.length(),
                    iterations,
                    converged: false,
                });
            };
            // Null-space posture term: z - Jᵀ A⁻¹ J z, with z towards the ready pose. The damped
            // projector leaks a little into the task, so it acts on the first iteration only and
            // the rest converge undisturbed: called once per control tick, it drifts the arm
            // towards its ready posture over many ticks.
            let gain = if iterations == 1 {
                options.posture_gain
            } else {
                0.0
            };
            let z: Vec<f64> = q
                .iter()
                .zip(&self.ready_pose)
                .map(|(qi, ri)| gain * (ri - qi))
                .collect();
            let jz: [f64; 6] =
                std::array::from_fn(|r| columns.iter().zip(&z).map(|(c, zi)| c[r] * zi).sum());
            let back = solve6(a, jz).unwrap_or([0.0; 6]);
            for ((qi, col), zi) in q.iter_mut().zip(&columns).zip(&z) {
                let task: f64 = (0..6).map(|r| col[r] * y[r]).sum();
                let null: f64 = zi - (0..6).map(|r| col[r] * back[r]).sum::<f64>();
                *qi += (task + null).clamp(-options.max_step_rad, options.max_step_rad);
            }
            self.clamp_to_limits(&mut q);
        }
    }
}

/// The Sawyer ready pose: the gripper pointing down over the table, near the Franka's ready TCP.
/// Found with [`Robot::inverse_kinematics`] for the TCP at (0.45, 0, 0.45) m in the base frame,
/// pointing down (the `sawyer_ready_pose_points_down` test checks it).
const SAWYER_READY: [f64; 7] = [0.0278, -1.5083, -0.4560, 1.5973, 0.0278, 1.4882, -1.8260];

fn last(frames: &[Pose]) -> Pose {
    frames.last().copied().unwrap_or(Pose::IDENTITY)
}

fn target_values(p: &Pose) -> Vec<f64> {
    let t = p.translation;
    let r = p.rotation;
    vec![t.x, t.y, t.z, r.x, r.y, r.z, r.w]
}

/// Columns of the geometric Jacobian for revolute joints about each child frame's z.
fn jacobian_columns(frames: &[Pose], tcp: DVec3) -> Vec<[f64; 6]> {
    frames[1..]
        .iter()
        .map(|f| {
            let axis = f.transform_vector(DVec3::Z);
            let v = axis.cross(tcp - f.translation);
            [v.x, v.y, v.z, axis.x, axis.y, axis.z]
        })
        .collect()
}

/// Solves a symmetric positive definite 6 x 6 system by Gaussian elimination with partial
/// pivoting; `None` when it is singular.
fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> Option<[f64; 6]> {
    for col in 0..6 {
        let pivot = (col..6).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-14 {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        let pivot_row = a[col];
        for row in col + 1..6 {
            let f = a[row][col] / pivot_row[col];
            for (entry, p) in a[row].iter_mut().zip(&pivot_row).skip(col) {
                *entry -= f * p;
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 6];
    for row in (0..6).rev() {
        let s: f64 = (row + 1..6).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4x4 homogeneous matrix, row-major: the textbook form, independent of [`Pose`].
    type M4 = [[f64; 4]; 4];

    fn mul(a: &M4, b: &M4) -> M4 {
        let mut c = [[0.0; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                c[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        c
    }

    /// Craig's modified DH transform `RotX(alpha) TransX(a) RotZ(theta) TransZ(d)`, written out.
    fn dh(a: f64, d: f64, alpha: f64, theta: f64) -> M4 {
        let (ca, sa, ct, st) = (alpha.cos(), alpha.sin(), theta.cos(), theta.sin());
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    fn franka_flange_by_hand(q: &[f64; 7]) -> [f64; 3] {
        let rows = [
            (0.0, 0.333, 0.0),
            (0.0, 0.0, -FRAC_PI_2),
            (0.0, 0.316, FRAC_PI_2),
            (0.0825, 0.0, FRAC_PI_2),
            (-0.0825, 0.384, -FRAC_PI_2),
            (0.0, 0.0, FRAC_PI_2),
            (0.088, 0.0, FRAC_PI_2),
        ];
        let mut t: M4 = dh(0.0, 0.0, 0.0, 0.0);
        for (&(a, d, alpha), &theta) in rows.iter().zip(q) {
            t = mul(&t, &dh(a, d, alpha, theta));
        }
        t = mul(&t, &dh(0.0, 0.107, 0.0, 0.0));
        [t[0][3], t[1][3], t[2][3]]
    }

    #[test]
    fn franka_forward_kinematics_matches_the_dh_table() {
        let panda = Robot::franka();
        let configs = [
            [0.0; 7],
            [
                0.0,
                -FRAC_PI_4,
                0.0,
                -3.0 * FRAC_PI_4,
                0.0,
                FRAC_PI_2,
                FRAC_PI_4,
            ],
            [0.3, -0.5, 0.7, -1.9, -0.4, 1.2, 2.0],
            [-2.5, 1.5, -2.0, -0.3, 2.5, 3.5, -2.8],
        ];
        for q in configs {
            let ours = panda.flange_pose(&q).unwrap().translation;
            let hand = franka_flange_by_hand(&q);
            for i in 0..3 {
                assert!(
                    (ours[i] - hand[i]).abs() < 1e-6,
                    "q {q:?}: {ours:?} vs {hand:?}"
                );
            }
        }
        // Values worked out on paper: stretched up, the flange is 0.088 m forward and
        // 0.333 + 0.316 + 0.384 - 0.107 m up.
        let zero = panda.flange_pose(&[0.0; 7]).unwrap().translation;
        assert!(
            (zero - DVec3::new(0.088, 0.0, 0.926)).length() < 1e-6,
            "{zero:?}"
        );
    }

    #[test]
    fn franka_ready_pose_flange_is_where_the_documentation_says() {
        let panda = Robot::franka();
        let flange = panda.flange_pose(&panda.ready_pose).unwrap().translation;
        assert!(
            (flange - DVec3::new(0.307, 0.0, 0.590)).length() < 5e-4,
            "{flange:?}"
        );
    }

    #[test]
    fn sawyer_zero_pose_hand_is_where_the_urdf_puts_it() {
        let sawyer = Robot::sawyer();
        let hand = sawyer.flange_pose(&[0.0; 7]).unwrap().translation;
        assert!(
            (hand - DVec3::new(1.0155, 0.1603, 0.317)).length() < 1e-4,
            "{hand:?}"
        );
    }

    #[test]
    fn sawyer_ready_pose_points_down() {
        let sawyer = Robot::sawyer();
        let tcp = sawyer.tcp_pose(&sawyer.ready_pose).unwrap();
        assert!(
            (tcp.translation - DVec3::new(0.45, 0.0, 0.45)).length() < 1e-3,
            "{tcp:?}"
        );
        assert!(tcp.transform_vector(DVec3::Z).dot(-DVec3::Z) > 0.9999);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        for robot in [Robot::franka(), Robot::sawyer()] {
            let q = [0.2, -0.4, 0.3, -1.8, 0.1, 1.4, 0.5];
            let j = robot.jacobian(&q).unwrap();
            let p0 = robot.tcp_pose(&q).unwrap().translation;
            for (i, col) in j.iter().enumerate() {
                let mut dq = q;
                dq[i] += 1e-7;
                let p1 = robot.tcp_pose(&dq).unwrap().translation;
                let fd = (p1 - p0) / 1e-7;
                assert!((fd - DVec3::new(col[0], col[1], col[2])).length() < 1e-5);
            }
        }
    }

    #[test]
    fn inverse_kinematics_respects_joint_limits() {
        let panda = Robot::franka();
        // Far out of reach: the answer stays inside the limits and says it did not converge.
        let goal = Pose::from_translation(DVec3::new(2.0, 0.0, 0.3));
        let ik = panda
            .inverse_kinematics(&goal, &panda.ready_pose, &IkOptions::default())
            .unwrap();
        assert!(!ik.converged);
        for (q, j) in ik.joints.iter().zip(&panda.joints) {
            assert!(*q >= j.lower_rad && *q <= j.upper_rad);
        }
        // A bad seed or target is an error, not a panic.
        assert!(panda
            .inverse_kinematics(&goal, &[f64::NAN; 7], &IkOptions::default())
            .is_err());
        let nan_goal = Pose::from_translation(DVec3::new(f64::INFINITY, 0.0, 0.3));
        assert!(matches!(
            panda.inverse_kinematics(&nan_goal, &panda.ready_pose, &IkOptions::default()),
            Err(SimError::NonFinite { .. })
        ));
    }

    #[test]
    fn robot_kind_names_round_trip() {
        for kind in RobotKind::ALL {
            assert_eq!(kind.name().parse::<RobotKind>().unwrap(), kind);
            assert_eq!(kind.robot().dof(), 7);
        }
        assert!("ur5".parse::<RobotKind>().is_err());
    }
}
