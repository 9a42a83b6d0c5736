//! The rapier world: a multibody arm built from [`Robot`] data, a table, objects, object joints
//! (drawers, buttons) and the grasp weld, stepped at the control rate with physics substeps.
//!
//! The world knows nothing about tasks or control modes: it takes joint position targets and a
//! gripper command ([`World::set_joint_targets`], [`World::set_gripper`]) and advances one control
//! period ([`World::step`]). [`crate::Env`] turns actions into those targets.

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

/// A geometric primitive, in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// A box with these half extents.
    Cuboid {
        /// Half extents along x, y, z.
        half_extents_m: DVec3,
    },
    /// A sphere.
    Ball {
        /// Radius.
        radius_m: f64,
    },
    /// A cylinder along the local z axis.
    Cylinder {
        /// Half of the height.
        half_height_m: f64,
        /// Radius.
        radius_m: f64,
    },
    /// A capsule between two points.
    Capsule {
        /// First end.
        a: DVec3,
        /// Second end.
        b: DVec3,
        /// Radius.
        radius_m: f64,
    },
}

impl Shape {
    /// Checks that every size is positive and finite (and capsule ends finite).
    pub fn validate(&self) -> Result<(), SimError> {
        let (sizes, ends): (Vec<f64>, Vec<f64>) = match *self {
            Shape::Cuboid { half_extents_m: h } => (vec![h.x, h.y, h.z], vec![]),
            Shape::Ball { radius_m } => (vec![radius_m], vec![]),
            Shape::Cylinder {
                half_height_m,
                radius_m,
            } => (vec![half_height_m, radius_m], vec![]),
            Shape::Capsule { a, b, radius_m } => {
                (vec![radius_m], vec![a.x, a.y, a.z, b.x, b.y, b.z])
            }
        };
        crate::error::check_finite("shape end points", &ends)?;
        for v in sizes {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::OutOfRange {
                    what: "shape size (m)",
                    range: "(0, inf)",
                    value: v,
                });
            }
        }
        Ok(())
    }

    fn collider(&self) -> ColliderBuilder {
        match *self {
            Shape::Cuboid { half_extents_m: h } => {
                ColliderBuilder::cuboid(h.x as f32, h.y as f32, h.z as f32)
            }
            Shape::Ball { radius_m } => ColliderBuilder::ball(radius_m as f32),
            // parry's cylinders stand along y; a local rotation turns them onto z.
            Shape::Cylinder {
                half_height_m,
                radius_m,
            } => ColliderBuilder::cylinder(half_height_m as f32, radius_m as f32),
            Shape::Capsule { a, b, radius_m } => {
                if (a - b).length() < 1e-9 {
                    ColliderBuilder::ball(radius_m as f32)
                } else {
                    ColliderBuilder::capsule_from_endpoints(
                        to_vector(a),
                        to_vector(b),
                        radius_m as f32,
                    )
                }
            }
        }
    }

    fn local_fix(&self) -> DQuat {
        match self {
            Shape::Cylinder { .. } => DQuat::from_rotation_x(std::f64::consts::FRAC_PI_2),
            _ => DQuat::IDENTITY,
        }
    }
}

/// How an object's body moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum BodyKind {
    /// Moved by physics.
    Dynamic,
    /// Never moves; collides.
    Fixed,
    /// Never moves and collides with nothing: a target region that is only seen.
    Marker,
}

/// One shape of an object, placed in the object's frame, with its colour.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Part {
    /// The geometry.
    pub shape: Shape,
    /// Where it sits in the object frame.
    pub local: Pose,
    /// Its colour.
    pub colour: Rgb,
}

/// Builds an object, in the style of rapier's builders.
///
/// ```
/// use llarva_sim::{glam::DVec3, ObjectBuilder, Pose, World};
///
/// let mut world = World::builder().build()?;
/// let cube = world.insert_object(
///     ObjectBuilder::cuboid(DVec3::splat(0.025))
///         .name("red cube")
///         .colour([220, 30, 30])
///         .pose(Pose::from_translation(DVec3::new(0.5, 0.0, 0.8))),
/// )?;
/// assert_eq!(world.object(cube)?.name, "red cube");
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectBuilder {
    name: String,
    kind: BodyKind,
    pose: Pose,
    parts: Vec<Part>,
    density_kg_m3: f64,
    friction: f64,
    graspable: bool,
}

impl ObjectBuilder {
    /// An empty object; add parts with [`ObjectBuilder::part`].
    pub fn new(kind: BodyKind) -> Self {
        Self {
            name: String::from("object"),
            kind,
            pose: Pose::IDENTITY,
            parts: Vec::new(),
            density_kg_m3: 500.0,
            friction: 0.8,
            graspable: kind == BodyKind::Dynamic,
        }
    }

    /// A dynamic, graspable box.
    pub fn cuboid(half_extents_m: DVec3) -> Self {
        Self::new(BodyKind::Dynamic).part(Shape::Cuboid { half_extents_m }, Pose::IDENTITY)
    }

    /// A marker sphere (seen, never touched).
    pub fn marker_ball(radius_m: f64) -> Self {
        Self::new(BodyKind::Marker).part(Shape::Ball { radius_m }, Pose::IDENTITY)
    }

    /// Adds a part in the builder's current colour (the last [`ObjectBuilder::colour`], grey at first).
    pub fn part(mut self, shape: Shape, local: Pose) -> Self {
        let colour = self.parts.last().map_or([128, 128, 128], |p| p.colour);
        self.parts.push(Part {
            shape,
            local,
            colour,
        });
        self
    }

    /// Adds a part with its own colour.
    pub fn coloured_part(mut self, shape: Shape, local: Pose, colour: Rgb) -> Self {
        self.parts.push(Part {
            shape,
            local,
            colour,
        });
        self
    }

    /// Sets the colour of every part added so far.
    pub fn colour(mut self, colour: Rgb) -> Self {
        for p in &mut self.parts {
            p.colour = colour;
        }
        self
    }

    /// The object's name.
    pub fn name(mut self, name: impl Into<String>) -> Self {
        self.name = name.into();
        self
    }

    /// Where the object starts, world frame.
    pub fn pose(mut self, pose: Pose) -> Self {
        self.pose = pose;
        self
    }

    /// Density of every part, kg/m³ (dynamic bodies).
    pub fn density(mut self, density_kg_m3: f64) -> Self {
        self.density_kg_m3 = density_kg_m3;
        self
    }

    /// Friction coefficient of every part.
    pub fn friction(mut self, friction: f64) -> Self {
        self.friction = friction;
        self
    }

    /// Whether closing the gripper on this object welds it to the hand.
    pub fn graspable(mut self, graspable: bool) -> Self {
        self.graspable = graspable;
        self
    }
}

/// Names an object of a [`World`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct ObjectHandle(pub usize);

/// Names a joint between two objects of a [`World`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ObjectJointHandle(pub usize);

/// What the world knows about one object.
#[derive(Debug, Clone)]
pub struct Object {
    /// Its name.
    pub name: String,
    /// How it moves.
    pub kind: BodyKind,
    /// Its parts, in its own frame.
    pub parts: Vec<Part>,
    /// Whether the gripper can weld it.
    pub graspable: bool,
    /// Segmentation id in rendered frames.
    pub segment: u16,
    body: RigidBodyHandle,
}

/// A prismatic joint between two objects, with an optional spring back to zero.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SliderSpec {
    /// The sliding axis in the parent's frame (normalized on insertion).
    pub axis: DVec3,
    /// Travel limits along the axis from the start position, metres.
    pub limits_m: [f64; 2],
    /// Spring stiffness (N/m) pulling the child back to its start, or 0 for none.
    pub spring_n_m: f64,
    /// Damping, N per m/s.
    pub damping_n_s_m: f64,
}

#[derive(Debug, Clone)]
struct SliderEntry {
    parent: ObjectHandle,
    child: ObjectHandle,
    axis_parent: DVec3,
    start_in_parent: DVec3,
}

/// The arm in rapier: body handles of the base, the links and the fingers, and the multibody
/// link ids in joint order.
#[derive(Debug, Clone)]
struct Arm {
    bodies: Vec<RigidBodyHandle>,
    /// Multibody link ids of the moving links, then the two fingers.
    link_ids: Vec<usize>,
    finger_ids: [usize; 2],
    multibody: MultibodyIndex,
}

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
    /// Stiffness of the finger motors, N/m (force based).
    pub finger_stiffness_n_m: f64,
    /// Damping of the finger motors, N per m/s.
    pub finger_damping_n_s_m: f64,
    /// Solver iterations per physics step.
    pub solver_iterations: usize,
    /// Largest force each finger squeezes with, newtons (at most the gripper's own limit).
    /// rapier's contacts are springs: the Franka's 70 N would sink the pads a centimetre into a
    /// 50 g cube, and the weld does the holding anyway.
    pub squeeze_force_n: f64,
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
            finger_stiffness_n_m: 2000.0,
            finger_damping_n_s_m: 40.0,
            solver_iterations: 4,
            squeeze_force_n: 10.0,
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
            ("finger stiffness (N/m)", s.finger_stiffness_n_m),
            ("finger damping (N s/m)", s.finger_damping_n_s_m),
            ("squeeze force (N)", s.squeeze_force_n),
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

    /// Adds an object and returns its handle.
    pub fn insert_object(&mut self, builder: ObjectBuilder) -> Result<ObjectHandle, SimError> {
        if !builder.pose.is_finite() {
            return Err(SimError::NonFinite {
                what: "object pose",
                values: builder.pose.translation.to_array().to_vec(),
            });
        }
        if builder.parts.is_empty() {
            return Err(SimError::OutOfRange {
                what: "number of object parts",
                range: "1 or more",
                value: 0.0,
            });
        }
        for part in &builder.parts {
            part.shape.validate()?;
            if !part.local.is_finite() {
                return Err(SimError::NonFinite {
                    what: "object part pose",
                    values: part.local.translation.to_array().to_vec(),
                });
            }
        }
        for (what, value) in [
            ("object density (kg/m³)", builder.density_kg_m3),
            ("object friction", builder.friction),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(SimError::OutOfRange {
                    what,
                    range: "(0, inf)",
                    value,
                });
            }
        }
        let handle = ObjectHandle(self.objects.len());
        let segment = SEGMENT_FIRST_OBJECT.saturating_add(handle.0 as u16);
        let body = match builder.kind {
            BodyKind::Dynamic => RigidBodyBuilder::dynamic()
                .ccd_enabled(false)
                .linear_damping(0.1)
                .angular_damping(0.2),
            BodyKind::Fixed | BodyKind::Marker => RigidBodyBuilder::fixed(),
        }
        .pose(builder.pose.to_rapier());
        let body = self.physics.insert_body(body);
        for part in &builder.parts {
            let local = part.local * Pose::new(DVec3::ZERO, part.shape.local_fix());
            let mut c = part
                .shape
                .collider()
                .position(local.to_rapier())
                .density(builder.density_kg_m3 as f32)
                .friction(builder.friction as f32)
                .user_data(self.colours.len() as u128);
            c = match builder.kind {
                BodyKind::Marker => c.sensor(true).collision_groups(InteractionGroups::none()),
                BodyKind::Fixed => c.collision_groups(groups(GROUP_STATIC)),
                BodyKind::Dynamic => c.collision_groups(groups(GROUP_OBJECT)),
            };
            self.colours.push((part.colour, segment));
            self.physics.insert_collider(c, Some(body));
        }
        self.objects.push(Object {
            name: builder.name,
            kind: builder.kind,
            parts: builder.parts,
            graspable: builder.graspable,
            segment,
            body,
        });
        self.refresh_queries();
        Ok(handle)
    }

    /// Joins `child` to `parent` with a slider (prismatic joint) from their current poses.
    pub fn insert_slider(
        &mut self,
        parent: ObjectHandle,
        child: ObjectHandle,
        spec: SliderSpec,
    ) -> Result<ObjectJointHandle, SimError> {
        let parent_pose = self.object_pose(parent)?;
        let child_pose = self.object_pose(child)?;
        crate::error::check_finite(
            "slider spec",
            &[
                spec.axis.x,
                spec.axis.y,
                spec.axis.z,
                spec.limits_m[0],
                spec.limits_m[1],
                spec.spring_n_m,
                spec.damping_n_s_m,
            ],
        )?;
        if spec.limits_m[0] > spec.limits_m[1] || spec.spring_n_m < 0.0 || spec.damping_n_s_m < 0.0
        {
            return Err(SimError::OutOfRange {
                what: "slider limits (lower <= upper) and spring and damping (>= 0)",
                range: "ordered limits, non-negative gains",
                value: spec.limits_m[0] - spec.limits_m[1],
            });
        }
        let axis = spec.axis.try_normalize().ok_or(SimError::OutOfRange {
            what: "slider axis length",
            range: "(0, inf)",
            value: spec.axis.length(),
        })?;
        let rel = parent_pose.inverse() * child_pose;
        let axis_child = rel.rotation.inverse() * axis;
        let mut joint = PrismaticJointBuilder::new(to_vector(axis))
            .local_anchor1(to_vector(rel.translation))
            .local_anchor2(Vector::ZERO)
            .limits([spec.limits_m[0] as f32, spec.limits_m[1] as f32])
            .build();
        joint.data.set_local_axis2(to_vector(axis_child));
        joint.set_contacts_enabled(false);
        if spec.spring_n_m > 0.0 || spec.damping_n_s_m > 0.0 {
            joint
                .data
                .set_motor_model(JointAxis::LinX, MotorModel::ForceBased);
            joint.data.set_motor_position(
                JointAxis::LinX,
                0.0,
                spec.spring_n_m as f32,
                spec.damping_n_s_m as f32,
            );
        }
        let b1 = self.objects[parent.0].body;
        let b2 = self.objects[child.0].body;
        self.physics.insert_impulse_joint(b1, b2, joint);
        self.sliders.push(SliderEntry {
            parent,
            child,
            axis_parent: axis,
            start_in_parent: rel.translation,
        });
        Ok(ObjectJointHandle(self.sliders.len() - 1))
    }

    /// How far a slider has moved from its start along its axis, metres.
    pub fn slider_position(&self, joint: ObjectJointHandle) -> Result<f64, SimError> {
        let entry = self.sliders.get(joint.0).ok_or(SimError::InvalidHandle {
            what: "slider",
            index: joint.0,
        })?;
        let rel = self.object_pose(entry.parent)?.inverse() * self.object_pose(entry.child)?;
        Ok((rel.translation - entry.start_in_parent).dot(entry.axis_parent))
    }

    /// An object's record.
    pub fn object(&self, handle: ObjectHandle) -> Result<&Object, SimError> {
        self.objects.get(handle.0).ok_or(SimError::InvalidHandle {
            what: "object",
            index: handle.0,
        })
    }

    /// Every object, in insertion order (the handle is the index).
    pub fn objects(&self) -> &[Object] {
        &self.objects
    }

    /// An object's pose, world frame.
    pub fn object_pose(&self, handle: ObjectHandle) -> Result<Pose, SimError> {
        let body = self.object(handle)?.body;
        Ok(self
            .physics
            .bodies
            .get(body)
            .map_or(Pose::IDENTITY, |b| Pose::from_rapier(b.position())))
    }

    /// Moves an object (and stops it); for scene set-up.
    pub fn set_object_pose(&mut self, handle: ObjectHandle, pose: Pose) -> Result<(), SimError> {
        if !pose.is_finite() {
            return Err(SimError::NonFinite {
                what: "object pose",
                values: pose.translation.to_array().to_vec(),
            });
        }
        let body = self.object(handle)?.body;
        if let Some(b) = self.physics.bodies.get_mut(body) {
            b.set_position(pose.to_rapier(), true);
            b.set_linvel(Vector::ZERO, true);
            b.set_angvel(Vector::ZERO, true);
        }
        self.refresh_queries();
        Ok(())
    }

    fn multibody(&self) -> Option<&Multibody> {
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
        let Some(mb) = self.multibody() else {
            return [0.0; 2];
        };
        self.arm.finger_ids.map(|id| {
            mb.link(id)
                .map_or(0.0, |l| f64::from(l.joint().coords()[0]))
        })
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

    /// Sets joint position targets (radians), clamped into the joint limits. Non-finite values
    /// are an error and change nothing.
    pub fn set_joint_targets(&mut self, targets: &[f64]) -> Result<(), SimError> {
        self.robot.check_joints("joint targets", targets)?;
        let mut t = targets.to_vec();
        self.robot.clamp_to_limits(&mut t);
        self.joint_targets = t;
        Ok(())
    }

    /// Opens or closes the gripper. Closing on a graspable object between the pads welds it to the
    /// hand (checked during [`World::step`]); opening releases it.
    pub fn set_gripper(&mut self, open: bool) {
        self.gripper_open = open;
        if open {
            self.release();
        }
    }

    fn release(&mut self) {
        if let Some((joint, object)) = self.weld.take() {
            self.physics.remove_impulse_joint(joint);
            self.set_hand_contacts(object, true);
        }
        self.held_fingers = None;
    }

    /// Turns contacts between an object and the hand on or off. A welded object does not touch
    /// the fingers: squeezing it through contacts while the weld also holds it makes the two
    /// fight and drags the arm.
    fn set_hand_contacts(&mut self, object: ObjectHandle, on: bool) {
        let Some(body) = self.objects.get(object.0).map(|o| o.body) else {
            return;
        };
        let colliders: Vec<ColliderHandle> = self
            .physics
            .bodies
            .get(body)
            .map(|b| b.colliders().to_vec())
            .unwrap_or_default();
        for handle in colliders {
            if let Some(c) = self.physics.colliders.get_mut(handle) {
                let mut g = c.collision_groups();
                g.filter = if on {
                    g.filter | GROUP_HAND
                } else {
                    g.filter & !GROUP_HAND
                };
                c.set_collision_groups(g);
            }
        }
    }

    /// Places the arm at `joints` (radians, clamped into the limits) at rest, with matching
    /// targets; for resets. Welds are released.
    pub fn teleport_joints(&mut self, joints: &[f64], fingers_open: bool) -> Result<(), SimError> {
        self.robot.check_joints("joint positions", joints)?;
        let mut q = joints.to_vec();
        self.robot.clamp_to_limits(&mut q);
        self.release();
        let finger = if fingers_open {
            self.robot.gripper.finger_travel_m
        } else {
            0.0
        };
        let link_ids = self.arm.link_ids.clone();
        let finger_ids = self.arm.finger_ids;
        let Some(mb) = self
            .physics
            .multibody_joints
            .get_multibody_mut(self.arm.multibody)
        else {
            return Err(SimError::EpisodeState("the arm's multibody is missing"));
        };
        for (&id, &target) in link_ids.iter().zip(&q) {
            if let Some(link) = mb.link_mut(id) {
                let current = link.joint.coords()[3];
                link.joint.apply_displacement(&[target as f32 - current]);
            }
        }
        for id in finger_ids {
            if let Some(link) = mb.link_mut(id) {
                let current = link.joint.coords()[0];
                link.joint.apply_displacement(&[finger as f32 - current]);
            }
        }
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&self.physics.bodies, true);
        mb.update_rigid_bodies(&mut self.physics.bodies, true);
        self.joint_targets = q;
        self.gripper_open = fingers_open;
        self.apply_motor_targets(&self.joint_targets.clone(), &vec![0.0; self.robot.dof()]);
        self.refresh_queries();
        Ok(())
    }

    /// Notes that collider poses or the query structure lag behind a change until the next
    /// physics step. (rapier's collision-only update would also clear the change flags the
    /// physics pipeline needs to register new bodies, so it is not used.)
    fn refresh_queries(&mut self) {
        self.stale = true;
    }

    /// Whether objects were added or moved since the last physics step: rendering and scene
    /// queries see them only after the next [`World::step`] or [`World::settle`].
    pub fn is_stale(&self) -> bool {
        self.stale
    }

    /// Steps physics `physics_steps` times with the current targets, so that new objects come to
    /// rest and the query structure catches up.
    pub fn settle(&mut self, physics_steps: usize) {
        let targets = self.joint_targets.clone();
        self.apply_motor_targets(&targets, &vec![0.0; targets.len()]);
        for _ in 0..physics_steps {
            self.physics_step();
        }
    }

    fn apply_motor_targets(&mut self, targets: &[f64], velocities: &[f64]) {
        let s = self.settings;
        let finger_targets = match self.held_fingers {
            Some(held) => held,
            None if self.gripper_open => [self.robot.gripper.finger_travel_m; 2],
            None => [-0.01; 2],
        };
        let link_ids = self.arm.link_ids.clone();
        let finger_ids = self.arm.finger_ids;
        let max_force = self.robot.gripper.max_force_n.min(s.squeeze_force_n) as f32;
        let Some(mb) = self
            .physics
            .multibody_joints
            .get_multibody_mut(self.arm.multibody)
        else {
            return;
        };
        for ((&id, &t), &v) in link_ids.iter().zip(targets).zip(velocities) {
            if let Some(link) = mb.link_mut(id) {
                link.joint.data.set_motor(
                    JointAxis::AngX,
                    t as f32,
                    v as f32,
                    s.joint_stiffness as f32,
                    s.joint_damping as f32,
                );
            }
        }
        for (id, finger_target) in finger_ids.into_iter().zip(finger_targets) {
            if let Some(link) = mb.link_mut(id) {
                link.joint
                    .data
                    .set_motor_model(JointAxis::LinX, MotorModel::ForceBased)
                    .set_motor_position(
                        JointAxis::LinX,
                        finger_target as f32,
                        s.finger_stiffness_n_m as f32,
                        s.finger_damping_n_s_m as f32,
                    )
                    .set_motor_max_force(JointAxis::LinX, max_force);
            }
        }
    }

    /// Advances one control period: the motor targets move linearly from the previous targets to
    /// the current ones over the substeps (with the matching feed-forward velocity), then the
    /// grasp weld is updated.
    pub fn step(&mut self) {
        let substeps = self.settings.substeps;
        let start = self.motor_targets();
        let end = self.joint_targets.clone();
        let velocities: Vec<f64> = start
            .iter()
            .zip(&end)
            .map(|(a, b)| (b - a) / self.settings.control_dt_s)
            .collect();
        for k in 1..=substeps {
            let s = k as f64 / substeps as f64;
            let t: Vec<f64> = start
                .iter()
                .zip(&end)
                .map(|(a, b)| a + (b - a) * s)
                .collect();
            self.apply_motor_targets(&t, &velocities);
            self.physics_step();
        }
        self.apply_motor_targets(&end, &vec![0.0; end.len()]);
        if self.gripper_open {
            self.closed_ticks = 0;
        } else {
            self.closed_ticks += 1;
            // The fingers get a few ticks to close onto the object before it is welded.
            if self.weld.is_none() && self.closed_ticks >= 3 {
                self.try_weld();
            }
        }
    }

    /// Steps physics once without touching the motors; for benchmarks.
    pub fn physics_step(&mut self) {
        self.physics.step();
        self.physics_steps += 1;
        self.stale = false;
    }

    fn motor_targets(&self) -> Vec<f64> {
        let Some(mb) = self.multibody() else {
            return self.joint_targets.clone();
        };
        self.arm
            .link_ids
            .iter()
            .zip(&self.joint_targets)
            .map(|(&id, &fallback)| {
                mb.link(id)
                    .and_then(|l| l.joint.data.motor(JointAxis::AngX))
                    .map_or(fallback, |m| f64::from(m.target_pos))
            })
            .collect()
    }

    /// The graspable object whose centre lies in the closing region between the pads, if any.
    pub fn object_between_pads(&self) -> Option<ObjectHandle> {
        let tcp = self.tcp_pose();
        let g = &self.robot.gripper;
        let reach_y = g.finger_travel_m + 0.01;
        let mut best: Option<(f64, ObjectHandle)> = None;
        for (i, object) in self.objects.iter().enumerate() {
            if !object.graspable || object.kind != BodyKind::Dynamic {
                continue;
            }
            let handle = ObjectHandle(i);
            let Ok(pose) = self.object_pose(handle) else {
                continue;
            };
            // Any part whose centre is between the pads counts (a drawer's handle, say).
            for part in &object.parts {
                let centre = (pose * part.local).translation;
                let local = tcp.inverse().transform_point(centre);
                let inside = local.x.abs() < 0.025
                    && local.y.abs() < reach_y
                    && local.z.abs() < g.finger_half_extents_m[2] + 0.01;
                if inside {
                    let d = local.length();
                    if best.is_none_or(|(b, _)| d < b) {
                        best = Some((d, handle));
                    }
                }
            }
        }
        best.map(|(_, h)| h)
    }

    fn try_weld(&mut self) {
        let Some(object) = self.object_between_pads() else {
            return;
        };
        // The fingers must have closed onto something, not onto each other.
        let [a, b] = self.finger_positions_m();
        if a + b < 0.004 {
            return;
        }
        let hand_body = self.arm.bodies[self.robot.dof()];
        let object_body = self.objects[object.0].body;
        let (Some(hand), Some(obj)) = (
            self.physics.bodies.get(hand_body),
            self.physics.bodies.get(object_body),
        ) else {
            return;
        };
        let rel = hand.position().inverse() * *obj.position();
        let joint = FixedJointBuilder::new()
            .local_frame1(rel)
            .local_frame2(rapier3d::math::Pose::IDENTITY)
            .contacts_enabled(false)
            .build();
        let handle = self
            .physics
            .insert_impulse_joint(hand_body, object_body, joint);
        self.weld = Some((handle, object));
        self.set_hand_contacts(object, false);
        self.held_fingers = Some([a, b]);
    }
}

fn build_arm(
    physics: &mut PhysicsWorld,
    robot: &Robot,
    base: &Pose,
    joints: &[f64],
    s: &PhysicsSettings,
    colours: &mut Vec<(Rgb, u16)>,
) -> Result<Arm, SimError> {
    let frames = robot.link_poses(joints)?;
    let dof = robot.dof();
    let mut bodies = Vec::with_capacity(dof + 1);
    // Joint frames in rapier turn their x axis onto our z axis: revolute joints turn about z.
    let x_to_z = Pose::new(
        DVec3::ZERO,
        DQuat::from_rotation_y(-std::f64::consts::FRAC_PI_2),
    );
    for (i, frame) in frames.iter().enumerate() {
        let world = *base * *frame;
        let builder = if i == 0 {
            RigidBodyBuilder::fixed()
        } else {
            RigidBodyBuilder::dynamic()
                .gravity_scale(0.0)
                .can_sleep(false)
        };
        let body = physics.insert_body(builder.pose(world.to_rapier()));
        // A capsule from this link's origin to the next joint's origin (or the flange).
        let next = if i < dof {
            robot.joints[i].origin.translation
        } else {
            robot.flange.translation
        };
        let radius = robot.link_radii_m.get(i).copied().unwrap_or(0.05);
        let shape = Shape::Capsule {
            a: DVec3::ZERO,
            b: next,
            radius_m: radius,
        };
        let colour = if i % 2 == 0 { ARM_COLOUR } else { JOINT_COLOUR };
        let c = shape
            .collider()
            .density(400.0)
            .collision_groups(groups(GROUP_ARM))
            .user_data(colours.len() as u128);
        colours.push((colour, SEGMENT_ROBOT));
        physics.insert_collider(c, Some(body));
        bodies.push(body);
    }
    // The palm, on the last link.
    let g = &robot.gripper;
    let mount = robot.flange * robot.gripper_mount;
    let last = *bodies
        .last()
        .ok_or(SimError::EpisodeState("robot has no links"))?;
    let palm = mount * Pose::from_translation(DVec3::new(0.0, 0.0, g.palm_center_z_m));
    let h = g.palm_half_extents_m;
    let c = ColliderBuilder::cuboid(h[0] as f32, h[1] as f32, h[2] as f32)
        .position(palm.to_rapier())
        .density(400.0)
        .collision_groups(groups(GROUP_HAND))
        .user_data(colours.len() as u128);
    colours.push((ARM_COLOUR, SEGMENT_ROBOT));
    physics.insert_collider(c, Some(last));

    let mut joint_handles = Vec::with_capacity(dof);
    for (i, joint) in robot.joints.iter().enumerate() {
        let data = GenericJointBuilder::new(JointAxesMask::LOCKED_REVOLUTE_AXES)
            .local_frame1((joint.origin * x_to_z).to_rapier())
            .local_frame2(x_to_z.to_rapier())
            .limits(
                JointAxis::AngX,
                [joint.lower_rad as f32, joint.upper_rad as f32],
            )
            .motor_position(
                JointAxis::AngX,
                joints[i] as f32,
                s.joint_stiffness as f32,
                s.joint_damping as f32,
            )
            .build();
        let handle = physics
            .insert_multibody_joint(bodies[i], bodies[i + 1], data)
            .ok_or(SimError::EpisodeState("rapier refused an arm joint"))?;
        joint_handles.push(handle);
    }

    // Two fingers sliding along the gripper's +y and -y.
    let finger_frame = mount * Pose::from_translation(DVec3::new(0.0, 0.0, g.finger_base_z_m));
    let last_world = *base * *frames.last().unwrap_or(&Pose::IDENTITY);
    let mut fingers = Vec::with_capacity(2);
    for side in [1.0, -1.0] {
        let x_to_side = Pose::new(
            DVec3::ZERO,
            DQuat::from_rotation_arc(DVec3::X, DVec3::new(0.0, side, 0.0)),
        );
        let open = g.finger_travel_m;
        let start =
            last_world * finger_frame * Pose::from_translation(DVec3::new(0.0, side * open, 0.0));
        let body = physics.insert_body(
            RigidBodyBuilder::dynamic()
                .gravity_scale(0.0)
                .can_sleep(false)
                .pose(start.to_rapier()),
        );
        let fh = g.finger_half_extents_m;
        let c = ColliderBuilder::cuboid(fh[0] as f32, fh[1] as f32, fh[2] as f32)
            .translation(Vector::new(0.0, (side * fh[1]) as f32, fh[2] as f32))
            .mass(g.finger_mass_kg as f32)
            .friction(1.0)
            .collision_groups(groups(GROUP_HAND))
            .user_data(colours.len() as u128);
        colours.push((FINGER_COLOUR, SEGMENT_ROBOT));
        physics.insert_collider(c, Some(body));
        let data = GenericJointBuilder::new(JointAxesMask::LOCKED_PRISMATIC_AXES)
            .local_frame1((finger_frame * x_to_side).to_rapier())
            .local_frame2(x_to_side.to_rapier())
            .limits(JointAxis::LinX, [0.0, open as f32])
            .motor_model(JointAxis::LinX, MotorModel::ForceBased)
            .motor_position(
                JointAxis::LinX,
                open as f32,
                s.finger_stiffness_n_m as f32,
                s.finger_damping_n_s_m as f32,
            )
            .motor_max_force(JointAxis::LinX, g.max_force_n.min(s.squeeze_force_n) as f32)
            .build();
        physics
            .insert_multibody_joint(last, body, data)
            .ok_or(SimError::EpisodeState("rapier refused a finger joint"))?;
        fingers.push(body);
    }
    let link_of = |physics: &PhysicsWorld, body: RigidBodyHandle| {
        physics
            .multibody_joints
            .rigid_body_link(body)
            .copied()
            .ok_or(SimError::EpisodeState(
                "an arm link is not in the multibody",
            ))
    };
    let first = link_of(physics, bodies[1])?;
    let mut link_ids = Vec::with_capacity(dof);
    for body in &bodies[1..] {
        link_ids.push(link_of(physics, *body)?.id);
    }
    let finger_ids = [
        link_of(physics, fingers[0])?.id,
        link_of(physics, fingers[1])?.id,
    ];
    Ok(Arm {
        bodies,
        link_ids,
        finger_ids,
        multibody: first.multibody,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_objects_are_refused_with_the_value_at_fault() {
        let mut world = World::builder().build().unwrap();
        let empty = world.insert_object(ObjectBuilder::new(BodyKind::Dynamic));
        assert!(matches!(empty, Err(SimError::OutOfRange { .. })));
        let flat = world.insert_object(ObjectBuilder::cuboid(DVec3::new(0.02, 0.0, 0.02)));
        assert_eq!(
            flat.unwrap_err().to_string(),
            "shape size (m) must be in (0, inf), got 0"
        );
        let nan = world.insert_object(
            ObjectBuilder::cuboid(DVec3::splat(0.02)).pose(Pose::from_translation(DVec3::NAN)),
        );
        assert!(matches!(nan, Err(SimError::NonFinite { .. })));
        assert!(world.objects().is_empty());
        assert!(world.object(ObjectHandle(3)).is_err());
    }

    #[test]
    fn closing_on_a_cube_welds_it_and_opening_releases_it() {
        // The hand straddles a cube on the table.
        let robot = Robot::franka();
        let base = World::builder().build().unwrap().base();
        let at = DVec3::new(0.45, 0.0, TABLE_TOP_Z_M + 0.02);
        let goal = base.inverse() * Pose::new(at, crate::down(0.0));
        let ik = robot
            .inverse_kinematics(&goal, &robot.ready_pose, &crate::IkOptions::default())
            .unwrap();
        assert!(ik.converged);
        let mut world = World::builder().joints(ik.joints).build().unwrap();
        let cube = world
            .insert_object(
                ObjectBuilder::cuboid(DVec3::splat(0.02)).pose(Pose::from_translation(at)),
            )
            .unwrap();
        world.settle(5);
        assert_eq!(world.object_between_pads(), Some(cube));
        world.set_gripper(false);
        for _ in 0..4 {
            world.step();
        }
        assert_eq!(world.grasped(), Some(cube));
        let [a, b] = world.finger_positions_m();
        assert!(
            (a + b - 0.04).abs() < 0.006,
            "fingers {a} + {b} around a 0.04 m cube"
        );
        // Held, it rises with the hand.
        let mut q = world.joint_positions();
        q[3] += 0.3;
        world.set_joint_targets(&q).unwrap();
        for _ in 0..10 {
            world.step();
        }
        let held = world.object_pose(cube).unwrap().translation;
        assert!(held.z > at.z + 0.03, "{held:?}");
        assert!((held - world.tcp_pose().translation).length() < 0.01);
        world.set_gripper(true);
        world.step();
        assert_eq!(world.grasped(), None);
    }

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
