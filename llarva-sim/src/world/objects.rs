//! Objects and their builder: shapes, body kinds, parts, [`ObjectBuilder`], the handles that
//! name objects and object joints, and the [`World`] methods that insert, move and query them.
//!
//! Stepping and the grasp weld live beside this file; this one does not move anything over time.

use super::*;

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

    pub(super) fn collider(&self) -> ColliderBuilder {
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

    pub(super) fn local_fix(&self) -> DQuat {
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
    pub(super) body: RigidBodyHandle,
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
pub(super) struct SliderEntry {
    pub(super) parent: ObjectHandle,
    pub(super) child: ObjectHandle,
    pub(super) axis_parent: DVec3,
    pub(super) start_in_parent: DVec3,
}

impl World {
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
}
