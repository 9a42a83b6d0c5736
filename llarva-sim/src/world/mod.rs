//! The rapier world: a multibody arm built from [`Robot`] data, a table, objects, object joints
//! (drawers, buttons) and the grasp weld, stepped at the control rate with physics substeps.
//!
//! The world knows nothing about tasks or control modes: it takes joint position targets and a
//! gripper command ([`World::set_joint_targets`], [`World::set_gripper`]) and advances one control
//! period ([`World::step`]). [`crate::Env`] turns actions into those targets.
//!
//! By concern: this file builds the world (the [`WorldBuilder`], the floor and table) and
//! answers questions about the arm; `objects` holds the shapes, the [`ObjectBuilder`] and the
//! handles; `arm` builds the multibody from the [`Robot`] table; `stepping` holds the commands,
//! the physics substeps and the grasp weld.

use glam::{DQuat, DVec3};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::math::to_vector;
use crate::{Pose, Robot, SimError};

/// Height of the table top above the floor, metres. The robot base stands on it.
pub const TABLE_TOP_Z_M: f64 = 0.75;

/// An RGB colour, 0-255 per channel.
pub type Rgb = [u8; 3];

/// Colours of the scene furniture.
const TABLE_COLOUR: Rgb = [168, 132, 96];
const FLOOR_COLOUR: Rgb = [92, 96, 104];
const ARM_COLOUR: Rgb = [232, 232, 236];
const JOINT_COLOUR: Rgb = [60, 62, 70];
const FINGER_COLOUR: Rgb = [40, 40, 46];

/// Segmentation id of the background (nothing hit).
pub const SEGMENT_BACKGROUND: u16 = 0;
/// Segmentation id of the floor and table.
pub const SEGMENT_TABLE: u16 = 1;
/// Segmentation id of every robot link, the gripper included.
pub const SEGMENT_ROBOT: u16 = 2;
/// Segmentation id of the first object; object `i` has `SEGMENT_FIRST_OBJECT + i`.
pub const SEGMENT_FIRST_OBJECT: u16 = 3;

// Collision groups: the hand (palm and fingers) touches the table, furniture and objects; the
// arm's links are seen but touch nothing (the base stands in the table, and the forearm would
// otherwise brush furniture the scripted paths pass close to); markers touch nothing.
const GROUP_STATIC: Group = Group::GROUP_1;
const GROUP_ARM: Group = Group::GROUP_2;
const GROUP_HAND: Group = Group::GROUP_3;
const GROUP_OBJECT: Group = Group::GROUP_4;

fn groups(member: Group) -> InteractionGroups {
    let filter = if member == GROUP_STATIC {
        GROUP_HAND | GROUP_OBJECT
    } else if member == GROUP_ARM {
        Group::NONE
    } else if member == GROUP_HAND {
        GROUP_STATIC | GROUP_OBJECT
    } else {
        GROUP_STATIC | GROUP_HAND | GROUP_OBJECT
    };
    InteractionGroups::new(member, filter, InteractionTestMode::And)
}

mod arm;
mod objects;
mod stepping;

use arm::{build_arm, Arm};
use objects::SliderEntry;
pub use objects::{
    BodyKind, Object, ObjectBuilder, ObjectHandle, ObjectJointHandle, Part, Shape, SliderSpec,
};

/// Physical settings of a [`World`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhysicsSettings {
    /// Control period, seconds (0.05: 20 Hz).
    pub control_dt_s: f64,
    /// Physics steps per control period.
    pub substeps: usize,
    /// Stiffness of the joint position motors, 1/s² (acceleration based).
    pub joint_stiffness: f64,
    /// Damping of the joint position motors, 1/s.
    pub joint_damping: f64,
    /// How fast each finger slides open or closed, m/s (0.8: the gripper opens or closes
    /// fully within one 50 ms control period, as its force-driven fingers did before they
    /// became colliders of the hand).
    pub finger_speed_m_s: f64,
    /// Solver iterations per physics step (rapier's `num_solver_iterations`: in its solver
    /// each is a substep that rebuilds the arm's multibody mass matrix, most of a step's
    /// cost). 2, where rapier's default is 4: the scripted expert scores the same on every task
    /// (docs/sim.md) at 1.8 times the speed.
    pub solver_iterations: usize,
    /// Natural frequency of contacts between moving bodies, hertz (rapier's default is 30; 60,
    /// its default against fixed bodies, keeps pads and stacked blocks from sinking in).
    pub contact_frequency_hz: f64,
}

impl Default for PhysicsSettings {
    fn default() -> Self {
        Self {
            control_dt_s: 0.05,
            substeps: 10,
            joint_stiffness: 10000.0,
            joint_damping: 200.0,
            finger_speed_m_s: 0.8,
            solver_iterations: 2,
            contact_frequency_hz: 60.0,
        }
    }
}

/// Builds a [`World`]: the robot, where its base stands, and the physics settings.
#[derive(Debug, Clone)]
pub struct WorldBuilder {
    robot: Robot,
    base: Pose,
    settings: PhysicsSettings,
    joints: Option<Vec<f64>>,
}

impl WorldBuilder {
    /// Which robot (the Franka by default).
    pub fn robot(mut self, robot: Robot) -> Self {
        self.robot = robot;
        self
    }

    /// The robot base pose in the world (on the table top at the origin by default).
    pub fn base(mut self, base: Pose) -> Self {
        self.base = base;
        self
    }

    /// Physics settings.
    pub fn settings(mut self, settings: PhysicsSettings) -> Self {
        self.settings = settings;
        self
    }

    /// Start joint positions (the robot's ready pose by default), radians.
    pub fn joints(mut self, joints: Vec<f64>) -> Self {
        self.joints = Some(joints);
        self
    }

    /// Builds the world with the floor, the table and the robot.
    pub fn build(self) -> Result<World, SimError> {
        World::new(self)
    }
}

/// A rapier world holding one robot arm and its scene.
///
/// Same construction and same commands give the same trajectory, bit for bit: rapier runs
/// single-threaded here and nothing reads a clock.
pub struct World {
    pub(crate) physics: PhysicsWorld,
    robot: Robot,
    base: Pose,
    settings: PhysicsSettings,
    arm: Arm,
    objects: Vec<Object>,
    sliders: Vec<SliderEntry>,
    /// Colours by collider: the collider's user data is an index into this table.
    pub(crate) colours: Vec<(Rgb, u16)>,
    joint_targets: Vec<f64>,
    gripper_open: bool,
    weld: Option<(ImpulseJointHandle, ObjectHandle)>,
    physics_steps: u64,
    stale: bool,
    closed_ticks: usize,
    /// Finger positions frozen while an object is welded.
    held_fingers: Option<[f64; 2]>,
    /// Each finger's opening, metres (the fingers are colliders the world slides).
    finger_openings: [f64; 2],
}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("World")
            .field("robot", &self.robot.kind)
            .field("objects", &self.objects.len())
            .field("physics_steps", &self.physics_steps)
            .finish()
    }
}

impl World {
    /// A builder with the Franka at the origin of the table top.
    pub fn builder() -> WorldBuilder {
        WorldBuilder {
            robot: Robot::franka(),
            base: Pose::from_translation(DVec3::new(0.0, 0.0, TABLE_TOP_Z_M)),
            settings: PhysicsSettings::default(),
            joints: None,
        }
    }

    fn new(b: WorldBuilder) -> Result<Self, SimError> {
        let s = b.settings;
        if !(s.control_dt_s.is_finite() && s.control_dt_s > 0.0 && s.control_dt_s <= 1.0) {
            return Err(SimError::OutOfRange {
                what: "control period (s)",
                range: "(0, 1]",
                value: s.control_dt_s,
            });
        }
        if s.substeps == 0 || s.substeps > 1000 {
            return Err(SimError::OutOfRange {
                what: "physics substeps",
                range: "1 to 1000",
                value: s.substeps as f64,
            });
        }
        for (what, value) in [
            ("joint stiffness", s.joint_stiffness),
            ("joint damping", s.joint_damping),
            ("finger speed (m/s)", s.finger_speed_m_s),
            ("contact frequency (Hz)", s.contact_frequency_hz),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(SimError::OutOfRange {
                    what,
                    range: "[0, inf)",
                    value,
                });
            }
        }
        let robot = b.robot;
        let joints = b.joints.unwrap_or_else(|| robot.ready_pose.clone());
        robot.check_joints("start joint positions", &joints)?;
        if !b.base.is_finite() {
            return Err(SimError::NonFinite {
                what: "robot base pose",
                values: b.base.translation.to_array().to_vec(),
            });
        }
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::new(0.0, 0.0, -9.81);
        physics.integration_parameters.dt = (s.control_dt_s / s.substeps as f64) as f32;
        physics.integration_parameters.num_solver_iterations = s.solver_iterations.max(1);
        // rapier 0.36 keeps a contact pair's points while the pair has moved less than 5 cm
        // since its last full update ("contact recycling"): a finger that came down beside a
        // block kept the point found above it, and its stale normal pressed the block a
        // centimetre into the table. Every pair is updated every step instead.
        physics.integration_parameters.contact_recycling = false;
        if s.contact_frequency_hz > 0.0 {
            physics
                .integration_parameters
                .contact_softness
                .natural_frequency = s.contact_frequency_hz as f32;
        }
        let mut colours = Vec::new();

        // Floor and table.
        let ground = physics.insert_body(RigidBodyBuilder::fixed());
        let table_half = Vector::new(0.6, 0.7, (TABLE_TOP_Z_M / 2.0) as f32);
        for (half, centre, colour) in [
            (
                Vector::new(3.0, 3.0, 0.05),
                Vector::new(0.0, 0.0, -0.05),
                FLOOR_COLOUR,
            ),
            (
                table_half,
                Vector::new(0.35, 0.0, (TABLE_TOP_Z_M / 2.0) as f32),
                TABLE_COLOUR,
            ),
        ] {
            let c = ColliderBuilder::cuboid(half.x, half.y, half.z)
                .translation(centre)
                .friction(0.8)
                .collision_groups(groups(GROUP_STATIC))
                .user_data(colours.len() as u128);
            colours.push((colour, SEGMENT_TABLE));
            physics.insert_collider(c, Some(ground));
        }

        let robot_travel = robot.gripper.finger_travel_m;
        let arm = build_arm(&mut physics, &robot, &b.base, &joints, &s, &mut colours)?;
        let mut world = Self {
            physics,
            robot,
            base: b.base,
            settings: s,
            arm,
            objects: Vec::new(),
            sliders: Vec::new(),
            colours,
            joint_targets: joints.clone(),
            gripper_open: true,
            weld: None,
            physics_steps: 0,
            stale: true,
            closed_ticks: 0,
            held_fingers: None,
            finger_openings: [robot_travel; 2],
        };
        world.teleport_joints(&joints, true)?;
        world.settle(1);
        Ok(world)
    }

    /// The robot's data.
    pub fn robot(&self) -> &Robot {
        &self.robot
    }

    /// The robot base pose in the world.
    pub fn base(&self) -> Pose {
        self.base
    }

    /// The physics settings.
    pub fn settings(&self) -> &PhysicsSettings {
        &self.settings
    }

    /// Physics steps taken so far.
    pub fn physics_steps(&self) -> u64 {
        self.physics_steps
    }

    pub(super) fn multibody(&self) -> Option<&Multibody> {
        self.physics
            .multibody_joints
            .get_multibody(self.arm.multibody)
    }

    /// Measured joint positions, radians.
    pub fn joint_positions(&self) -> Vec<f64> {
        let Some(mb) = self.multibody() else {
            return self.joint_targets.clone();
        };
        self.arm
            .link_ids
            .iter()
            .map(|&id| {
                mb.link(id)
                    .map_or(0.0, |l| f64::from(l.joint().coords()[3]))
            })
            .collect()
    }

    /// Measured joint velocities, radians per second.
    pub fn joint_velocities(&self) -> Vec<f64> {
        let Some(mb) = self.multibody() else {
            return vec![0.0; self.robot.dof()];
        };
        self.arm
            .link_ids
            .iter()
            .map(|&id| {
                mb.link(id).map_or(0.0, |l| {
                    mb.joint_velocity(l)
                        .iter()
                        .next()
                        .map_or(0.0, |v| f64::from(*v))
                })
            })
            .collect()
    }

    /// The joint position targets the motors track, radians.
    pub fn joint_targets(&self) -> &[f64] {
        &self.joint_targets
    }

    /// The opening of each finger, metres (0 closed, `finger_travel_m` open).
    pub fn finger_positions_m(&self) -> [f64; 2] {
        self.finger_openings
    }

    /// The last link's pose in the world (the fingers are colliders of it).
    pub(super) fn last_link_pose(&self) -> Pose {
        self.arm
            .bodies
            .last()
            .and_then(|&h| self.physics.bodies.get(h))
            .map_or(Pose::IDENTITY, |b| Pose::from_rapier(b.position()))
    }

    /// Whether the last gripper command was "open".
    pub fn gripper_commanded_open(&self) -> bool {
        self.gripper_open
    }

    /// The object welded to the hand, if any.
    pub fn grasped(&self) -> Option<ObjectHandle> {
        self.weld.map(|(_, o)| o)
    }

    /// The tool-centre-point pose in the world, from the measured joints.
    pub fn tcp_pose(&self) -> Pose {
        let q = self.joint_positions();
        let local = self.robot.tcp_pose(&q).unwrap_or_default();
        self.base * local
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_settings_are_refused() {
        let settings = PhysicsSettings {
            substeps: 0,
            ..PhysicsSettings::default()
        };
        assert!(World::builder().settings(settings).build().is_err());
        let settings = PhysicsSettings {
            joint_stiffness: f64::NAN,
            ..PhysicsSettings::default()
        };
        assert!(World::builder().settings(settings).build().is_err());
        assert!(World::builder().joints(vec![0.0; 3]).build().is_err());
    }
}
