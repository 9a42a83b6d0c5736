//! Rigid poses in f64 for kinematics and planning, and the conversions to rapier's f32 types.
//!
//! Physics runs in f32 (rapier's default); everything a caller plans with, forward kinematics,
//! inverse kinematics and keyframes, is f64, so that kinematics can be checked to 1e-6 m.

use glam::{DQuat, DVec3, EulerRot};
use rapier3d::math::{Pose as RapierPose, Vector};
use serde::{Deserialize, Serialize};

/// A rigid transform: a rotation followed by a translation (metres).
///
/// `a * b` composes as matrices do: `(a * b).transform_point(p) == a.transform_point(b.transform_point(p))`.
///
/// ```
/// use llarva_sim::{glam::DVec3, Pose};
///
/// let lift = Pose::from_translation(DVec3::new(0.0, 0.0, 0.5));
/// let turn = Pose::from_rpy(0.0, 0.0, std::f64::consts::FRAC_PI_2);
/// let p = (lift * turn).transform_point(DVec3::X);
/// assert!((p - DVec3::new(0.0, 1.0, 0.5)).length() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Translation, metres.
    pub translation: DVec3,
    /// Rotation, a unit quaternion.
    pub rotation: DQuat,
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Pose = Pose {
        translation: DVec3::ZERO,
        rotation: DQuat::IDENTITY,
    };

    /// A pose from a translation (metres) and a rotation.
    pub fn new(translation: DVec3, rotation: DQuat) -> Self {
        Self {
            translation,
            rotation,
        }
    }

    /// A pure translation, metres.
    pub fn from_translation(translation: DVec3) -> Self {
        Self::new(translation, DQuat::IDENTITY)
    }

    /// A pure rotation from roll, pitch, yaw in radians in the URDF convention:
    /// `R = Rz(yaw) Ry(pitch) Rx(roll)`.
    pub fn from_rpy(roll: f64, pitch: f64, yaw: f64) -> Self {
        Self::new(DVec3::ZERO, rpy_quat([roll, pitch, yaw]))
    }

    /// A URDF joint origin: translation `xyz` (metres) and rotation `rpy` (radians).
    ///
    /// ```
    /// use llarva_sim::{glam::DVec3, Pose};
    ///
    /// let o = Pose::from_xyz_rpy([0.0, 0.0, 0.333], [0.0, 0.0, 0.0]);
    /// assert_eq!(o.translation, DVec3::new(0.0, 0.0, 0.333));
    /// ```
    pub fn from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Self {
        Self::new(DVec3::from_array(xyz), rpy_quat(rpy))
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Self {
        let rotation = self.rotation.inverse();
        Self::new(-(rotation * self.translation), rotation)
    }

    /// Applies the transform to a point (metres).
    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    /// Applies only the rotation to a vector.
    pub fn transform_vector(&self, v: DVec3) -> DVec3 {
        self.rotation * v
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.translation.is_finite() && self.rotation.is_finite()
    }

    /// Interpolates towards `other`: linear in translation, slerp in rotation, `s` in `[0, 1]`.
    ///
    /// ```
    /// use llarva_sim::{glam::DVec3, Pose};
    ///
    /// let a = Pose::IDENTITY;
    /// let b = Pose::new(DVec3::new(1.0, 0.0, 0.0), Pose::from_rpy(0.0, 0.0, 1.0).rotation);
    /// let mid = a.interpolate(&b, 0.5);
    /// assert!((mid.translation.x - 0.5).abs() < 1e-12);
    /// assert!((mid.rotation.angle_between(a.rotation) - 0.5).abs() < 1e-9);
    /// ```
    pub fn interpolate(&self, other: &Pose, s: f64) -> Pose {
        Pose::new(
            self.translation.lerp(other.translation, s),
            self.rotation.slerp(other.rotation, s).normalize(),
        )
    }

    /// The f32 pose rapier uses.
    pub(crate) fn to_rapier(self) -> RapierPose {
        RapierPose::from_parts(
            self.translation.as_vec3(),
            self.rotation.as_quat().normalize(),
        )
    }

    /// A pose from rapier's f32 pose.
    pub(crate) fn from_rapier(pose: &RapierPose) -> Self {
        Self::new(
            pose.translation.as_dvec3(),
            pose.rotation.as_dquat().normalize(),
        )
    }
}

impl std::ops::Mul for Pose {
    type Output = Pose;

    fn mul(self, rhs: Pose) -> Pose {
        Pose::new(
            self.rotation * rhs.translation + self.translation,
            (self.rotation * rhs.rotation).normalize(),
        )
    }
}

/// `Rz(yaw) Ry(pitch) Rx(roll)`, the URDF convention.
pub(crate) fn rpy_quat([roll, pitch, yaw]: [f64; 3]) -> DQuat {
    DQuat::from_euler(EulerRot::ZYX, yaw, pitch, roll)
}

/// The rotation error `log(target * current⁻¹)` as a scaled axis (radians), in world axes.
pub(crate) fn rotation_error(target: DQuat, current: DQuat) -> DVec3 {
    let mut delta = target * current.inverse();
    // The short way round.
    if delta.w < 0.0 {
        delta = -delta;
    }
    delta.to_scaled_axis()
}

/// f64 vector to rapier's f32 vector.
pub(crate) fn to_vector(v: DVec3) -> Vector {
    v.as_vec3()
}

/// `3 s² - 2 s³`, clamped to `[0, 1]`: zero velocity at both ends of a segment.
///
/// ```
/// use llarva_sim::smoothstep;
///
/// assert_eq!(smoothstep(0.0), 0.0);
/// assert_eq!(smoothstep(0.5), 0.5);
/// assert_eq!(smoothstep(2.0), 1.0);
/// ```
pub fn smoothstep(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}
