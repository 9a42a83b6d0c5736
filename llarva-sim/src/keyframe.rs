//! Keyframe control ([`ControlMode::EndEffectorKeyframe`](crate::ControlMode)): an action
//! names the next pose of the tool centre point and the gripper, and [`Env::step`](crate::Env::step) moves the arm there
//! with the expert's own segment planner (smoothstep in position, slerp in orientation, IK each
//! control tick warm-started from the measured joints), running as many control ticks as the
//! motion needs. This is the next-best-pose interface of PerAct and C2FARM, and RLBench's
//! planning action mode: an episode is a handful of decisions, not hundreds.
//!
//! **The action's numbers.** `[x, y, z, roll, pitch, yaw, gripper_open]`: the TCP position in
//! metres, world frame, then its orientation as the turn from the gripper pointing straight
//! down with its closing axis along world y ([`down`]`(0)`): `R = Rz(yaw) Ry(pitch) Rx(roll)
//! down(0)`, radians. Every keyframe of the scripted expert points down, so its roll and pitch
//! are 0 and its yaw is the grasp's turn about the vertical; the numbers stay continuous around
//! the poses the tasks use (a rotation vector or Euler angles of the raw rotation would jump
//! at the half turn that pointing down is).
//!
//! **How a segment ends** ([`SegmentEnd`]): on arrival; early, when the task succeeds on the
//! way; where IK cannot follow the path (the pose is out of reach); or where the arm stops
//! short (it pushes against something). The last two are counted in the evaluation report;
//! neither aborts the episode.

use glam::{DQuat, DVec3, EulerRot};
use serde::{Deserialize, Serialize};

use crate::{down, Pose, SimError};

/// Values per keyframe action: position (3), orientation (3) and the gripper.
pub const KEYFRAME_ACTION_LEN: usize = 7;

/// How [`Env::step`](crate::Env::step) executes a keyframe.
///
/// ```
/// use llarva_sim::KeyframeSettings;
///
/// let s = KeyframeSettings::default();
/// // A 30 cm move takes 2 s at the default speed: 40 control ticks at 20 Hz.
/// assert_eq!(s.segment_ticks(0.3, 0.0, false, 0.05), 40);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct KeyframeSettings {
    /// Mean TCP speed of a segment, metres per second (smoothstep peaks at 1.5 times this).
    /// One speed for free and contact moves: slow enough to push and pull.
    pub speed_m_s: f64,
    /// Mean turning speed, radians per second.
    pub turn_rad_s: f64,
    /// Fewest control ticks of a segment.
    pub min_ticks: usize,
    /// Fewest control ticks of a segment that opens or closes the gripper (the fingers move
    /// and a grasp welds within them).
    pub gripper_ticks: usize,
    /// Control ticks at most that the arm may take after the planned path to come within
    /// `arrival_tolerance_m` of the keyframe.
    pub settle_ticks: usize,
    /// Control ticks at most of one segment, settling included.
    pub max_ticks: usize,
    /// A segment has arrived when the measured TCP is this close to the keyframe, metres.
    pub arrival_tolerance_m: f64,
    /// The path is out of reach where IK misses it by more than this, metres.
    pub reach_tolerance_m: f64,
    /// The arm counts as stopped short when the measured TCP lags the planned path by more
    /// than this, metres...
    pub blocked_lag_m: f64,
    /// ...for this many control ticks in a row.
    pub blocked_ticks: usize,
}

impl Default for KeyframeSettings {
    fn default() -> Self {
        Self {
            speed_m_s: 0.15,
            turn_rad_s: 1.2,
            min_ticks: 4,
            gripper_ticks: 6,
            settle_ticks: 10,
            max_ticks: 200,
            arrival_tolerance_m: 0.005,
            reach_tolerance_m: 0.01,
            blocked_lag_m: 0.03,
            blocked_ticks: 3,
        }
    }
}

impl KeyframeSettings {
    /// Control ticks of the planned path for a move of `distance_m` and `angle_rad`, at
    /// `control_dt_s` per tick; `gripper_changes` when the segment opens or closes the gripper.
    /// Never more than [`KeyframeSettings::max_ticks`].
    pub fn segment_ticks(
        &self,
        distance_m: f64,
        angle_rad: f64,
        gripper_changes: bool,
        control_dt_s: f64,
    ) -> usize {
        let seconds =
            (distance_m / self.speed_m_s.max(1e-6)).max(angle_rad / self.turn_rad_s.max(1e-6));
        let ticks = (seconds / control_dt_s.max(1e-6)).ceil();
        let ticks = if ticks.is_finite() {
            ticks as usize
        } else {
            self.max_ticks
        };
        let floor = if gripper_changes {
            self.min_ticks.max(self.gripper_ticks)
        } else {
            self.min_ticks
        };
        ticks.max(floor).min(self.max_ticks.max(1))
    }

    /// Checks that every figure is positive and finite.
    pub fn validate(&self) -> Result<(), SimError> {
        let figures = [
            ("keyframe speed_m_s", self.speed_m_s),
            ("keyframe turn_rad_s", self.turn_rad_s),
            ("keyframe arrival_tolerance_m", self.arrival_tolerance_m),
            ("keyframe reach_tolerance_m", self.reach_tolerance_m),
            ("keyframe blocked_lag_m", self.blocked_lag_m),
        ];
        for (what, v) in figures {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::OutOfRange {
                    what,
                    range: "(0, inf)",
                    value: v,
                });
            }
        }
        for (what, v) in [
            ("keyframe max_ticks", self.max_ticks),
            ("keyframe blocked_ticks", self.blocked_ticks),
        ] {
            if v == 0 {
                return Err(SimError::OutOfRange {
                    what,
                    range: "1 or more",
                    value: 0.0,
                });
            }
        }
        Ok(())
    }
}

/// How one step ended. Modes that run one control tick per action always report
/// [`SegmentEnd::Arrived`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentEnd {
    /// The TCP came within the arrival tolerance of the keyframe (or the tick was applied).
    Arrived,
    /// The task's success condition held on the way; the segment stopped there.
    Succeeded,
    /// IK could not follow the path: the arm stopped at the last pose it could reach.
    Unreachable,
    /// The arm stopped short of the keyframe (it lagged the path, or did not settle on it):
    /// something is in the way, or a joint is at its limit.
    Blocked,
}

impl SegmentEnd {
    /// Whether the keyframe was not reached (unreachable or blocked).
    pub fn is_short(self) -> bool {
        matches!(self, SegmentEnd::Unreachable | SegmentEnd::Blocked)
    }
}

/// The pose a keyframe action's six arm values name (see the [module](self) docs for the
/// convention). Panics on no input; the caller checks the length.
///
/// ```
/// use llarva_sim::{down, keyframe_pose, keyframe_values};
///
/// let pose = keyframe_pose(&[0.4, 0.1, 0.9, 0.0, 0.0, 0.5]);
/// assert!(pose.rotation.angle_between(down(0.5)) < 1e-9);
/// let back = keyframe_values(&pose);
/// assert!((back[5] - 0.5).abs() < 1e-9 && back[3].abs() < 1e-9);
/// ```
pub fn keyframe_pose(values: &[f64]) -> Pose {
    let turn = DQuat::from_euler(EulerRot::ZYX, values[5], values[4], values[3]);
    Pose::new(
        DVec3::new(values[0], values[1], values[2]),
        (turn * down(0.0)).normalize(),
    )
}

/// The six arm values of a keyframe action that names `pose`: position, then roll, pitch and
/// yaw from pointing straight down. The inverse of [`keyframe_pose`].
pub fn keyframe_values(pose: &Pose) -> [f64; 6] {
    let turn = (pose.rotation * down(0.0).inverse()).normalize();
    let (yaw, pitch, roll) = turn.to_euler(EulerRot::ZYX);
    let p = pose.translation;
    // Rounding noise of the conversion (1e-17 rad of pitch) is zero, and zero has no sign, so
    // that a text written from these values reads `0.0`, not `-0.0`.
    [p.x, p.y, p.z, roll, pitch, yaw].map(|v| if v.abs() < 1e-12 { 0.0 } else { v })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_round_trip_near_the_poses_tasks_use() {
        for &(roll, pitch, yaw) in &[(0.0, 0.0, 0.0), (0.1, -0.2, 1.4), (-0.3, 0.25, -2.9)] {
            let v = [0.3, -0.2, 0.8, roll, pitch, yaw];
            let back = keyframe_values(&keyframe_pose(&v));
            for (a, b) in v.iter().zip(&back) {
                assert!((a - b).abs() < 1e-9, "{v:?} came back as {back:?}");
            }
        }
    }

    #[test]
    fn ticks_follow_the_distance_with_floors_and_a_cap() {
        let s = KeyframeSettings::default();
        assert_eq!(s.segment_ticks(0.0, 0.0, false, 0.05), s.min_ticks);
        assert_eq!(s.segment_ticks(0.0, 0.0, true, 0.05), s.gripper_ticks);
        assert_eq!(s.segment_ticks(100.0, 0.0, false, 0.05), s.max_ticks);
        assert_eq!(
            s.segment_ticks(f64::INFINITY, 0.0, false, 0.05),
            s.max_ticks
        );
        // Turning sets the time when it is slower than moving.
        assert_eq!(s.segment_ticks(0.0, 1.2, false, 0.05), 20);
    }

    #[test]
    fn bad_settings_are_refused() {
        let bad = KeyframeSettings {
            speed_m_s: f64::NAN,
            ..KeyframeSettings::default()
        };
        assert!(bad.validate().is_err());
        assert!(KeyframeSettings::default().validate().is_ok());
    }
}
