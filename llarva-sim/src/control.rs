//! Control modes and actions: what a policy sends each control tick.

use serde::{Deserialize, Serialize};

use crate::SimError;

/// The control modes of the instruction's control field.
///
/// ```
/// use llarva_sim::ControlMode;
///
/// assert_eq!(ControlMode::JointVelocity.name(), "joint velocity");
/// assert_eq!("delta end-effector".parse::<ControlMode>()?, ControlMode::DeltaEndEffector);
/// assert_eq!(ControlMode::DeltaEndEffector.action_len(7), 7);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ControlMode {
    /// One velocity per joint (rad/s), integrated into position targets at the control rate.
    JointVelocity,
    /// One position change per joint (rad) per tick, added to the previous target; a chunk of n
    /// actions is n ticks.
    DeltaJointPosition,
    /// A change of the end-effector target pose per tick: xyz (m, world frame) then a rotation
    /// vector (axis times angle, rad, world frame), solved to joints by IK.
    DeltaEndEffector,
    /// Absolute joint positions (rad).
    JointPosition,
    /// The next keyframe: an absolute TCP pose and the gripper, reached by the segment planner
    /// over as many control ticks as the motion needs (see [`crate::keyframe_pose`] for the
    /// numbers). Episode limits count keyframes ([`crate::Task::keyframe_limit`]).
    EndEffectorKeyframe,
}

impl ControlMode {
    /// Every mode, in a fixed order.
    pub const ALL: [ControlMode; 5] = [
        ControlMode::JointVelocity,
        ControlMode::DeltaJointPosition,
        ControlMode::DeltaEndEffector,
        ControlMode::JointPosition,
        ControlMode::EndEffectorKeyframe,
    ];

    /// The words the instruction uses: "You are a Franka robot using the joint velocity control".
    pub fn name(self) -> &'static str {
        match self {
            ControlMode::JointVelocity => "joint velocity",
            ControlMode::DeltaJointPosition => "delta joint position",
            ControlMode::DeltaEndEffector => "delta end-effector",
            ControlMode::JointPosition => "joint position",
            ControlMode::EndEffectorKeyframe => "end-effector keyframe",
        }
    }

    /// Whether one action is a whole keyframe segment (many control ticks) rather than one
    /// control tick.
    pub fn is_keyframe(self) -> bool {
        self == ControlMode::EndEffectorKeyframe
    }

    /// Values per action, the gripper included, for a robot with `dof` joints.
    pub fn action_len(self, dof: usize) -> usize {
        match self {
            ControlMode::DeltaEndEffector => 7,
            ControlMode::EndEffectorKeyframe => crate::KEYFRAME_ACTION_LEN,
            _ => dof + 1,
        }
    }
}

impl std::fmt::Display for ControlMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ControlMode {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, SimError> {
        let key: String = s
            .to_ascii_lowercase()
            .chars()
            .map(|c| if c == '-' || c == '_' { ' ' } else { c })
            .collect();
        match key.trim() {
            "joint velocity" | "joint" => Ok(ControlMode::JointVelocity),
            "delta joint position" => Ok(ControlMode::DeltaJointPosition),
            "delta end effector" | "end effector" | "delta ee" => Ok(ControlMode::DeltaEndEffector),
            "joint position" | "absolute joint position" => Ok(ControlMode::JointPosition),
            "end effector keyframe" | "keyframe" | "ee keyframe" => {
                Ok(ControlMode::EndEffectorKeyframe)
            }
            _ => Err(SimError::UnknownName {
                what: "control mode",
                name: s.to_owned(),
                expected: "joint velocity, delta joint position, delta end-effector, joint \
                           position, end-effector keyframe",
            }),
        }
    }
}

/// One control tick's command: the arm values of a [`ControlMode`] and the gripper
/// (`gripper_open` 1.0 = open, 0.0 = closed, as RLBench writes it; above 0.5 opens).
///
/// ```
/// use llarva_sim::{Action, ControlMode};
///
/// let a = Action::from_values(ControlMode::JointVelocity, &[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], 7)?;
/// assert_eq!(a.values.len(), 7);
/// assert!(a.opens_gripper());
/// assert_eq!(a.to_values().len(), 8);
/// assert!(Action::from_values(ControlMode::JointVelocity, &[f64::NAN; 8], 7).is_err());
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Action {
    /// How `values` are read.
    pub mode: ControlMode,
    /// The arm command: one value per joint, or 6 for [`ControlMode::DeltaEndEffector`] and
    /// [`ControlMode::EndEffectorKeyframe`].
    pub values: Vec<f64>,
    /// Gripper command, 1.0 open, 0.0 closed.
    pub gripper_open: f64,
}

impl Action {
    /// An action from its parts.
    pub fn new(mode: ControlMode, values: Vec<f64>, gripper_open: f64) -> Self {
        Self {
            mode,
            values,
            gripper_open,
        }
    }

    /// An action from a flat vector (arm values, then the gripper), as a model writes it.
    pub fn from_values(mode: ControlMode, values: &[f64], dof: usize) -> Result<Self, SimError> {
        let len = mode.action_len(dof);
        if values.len() != len {
            return Err(SimError::WrongLength {
                what: "action",
                expected: len,
                found: values.len(),
            });
        }
        crate::error::check_finite("action", values)?;
        Ok(Self::new(mode, values[..len - 1].to_vec(), values[len - 1]))
    }

    /// The flat vector: arm values, then the gripper.
    pub fn to_values(&self) -> Vec<f64> {
        let mut v = self.values.clone();
        v.push(self.gripper_open);
        v
    }

    /// Whether the gripper command means "open".
    pub fn opens_gripper(&self) -> bool {
        self.gripper_open > 0.5
    }

    /// Checks the length for a robot with `dof` joints and that every value is finite.
    pub fn validate(&self, dof: usize) -> Result<(), SimError> {
        let len = self.mode.action_len(dof) - 1;
        if self.values.len() != len {
            return Err(SimError::WrongLength {
                what: "action",
                expected: len,
                found: self.values.len(),
            });
        }
        crate::error::check_finite("action", &self.values)?;
        crate::error::check_finite("gripper command", &[self.gripper_open])
    }
}
