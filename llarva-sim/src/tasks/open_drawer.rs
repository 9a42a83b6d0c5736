//! `open_drawer`: open the named drawer of a chest. The chest with its three drawers (which
//! `put_in_drawer` builds too), the expert's pull, the phrasings and the success test.

use super::*;

pub(super) const DRAWER_DEPTH: f64 = 0.22;
pub(super) const DRAWER_WIDTH: f64 = 0.26;
pub(super) const DRAWER_HEIGHT: f64 = 0.075;
pub(super) const DRAWER_NAMES: [&str; 3] = ["bottom", "middle", "top"];
/// How far a knob's centre stands out of its drawer's front, metres.
pub(super) const KNOB_OUT: f64 = 0.06;
/// Sideways step between the knobs of neighbouring drawers, metres.
pub(super) const KNOB_STEP: f64 = 0.1;

/// The chest as built, and where the expert's pull left the hand.
#[derive(Debug, Clone)]
pub(super) struct Chest {
    /// The drawers' trays, bottom first.
    pub(super) drawers: Vec<ObjectHandle>,
    /// Each drawer's slider in the chest.
    pub(super) sliders: Vec<ObjectJointHandle>,
    /// Each drawer's knob, world frame.
    pub(super) handles: Vec<Pose>,
    /// The drawer to open (0 bottom, 2 top).
    pub(super) target: usize,
    /// The chest's turn about z, radians.
    pub(super) yaw: f64,
    /// The chest's frame: x points out of the drawers' fronts.
    pub(super) chest_pose: Pose,
    /// The direction the drawers open, world frame.
    pub(super) out: DVec3,
    /// How far the expert pulls the drawer, metres.
    pub(super) pull: f64,
    /// The TCP pose at the end of the pull.
    pub(super) pulled: Pose,
    /// The chest's height, metres.
    pub(super) height: f64,
}

/// The slider of the drawer to open.
#[derive(Debug, Clone)]
pub(super) struct OpenDrawer {
    slider: ObjectJointHandle,
}

/// Builds the chest, turned towards the camera, with three drawers on sliders, and plans the
/// expert's pull of the target drawer by its knob.
pub(super) fn build_chest(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Chest, SimError> {
    let target = rng.below(3);
    // To one side of the table's centre line, turned 86 to 106 degrees so that the fronts face
    // the centre line and a little towards the front camera, on the table's far side: it sees
    // them and their knobs, and the arm reaches them from its front. (Turned 34-54 degrees,
    // before release 4, the fronts faced the robot and the camera saw the chest's back.)
    let side = if rng.below(2) == 0 { -1.0 } else { 1.0 };
    let yaw = side * rng.uniform(1.5, 1.85);
    let centre = DVec3::new(rng.uniform(0.52, 0.6), side * rng.uniform(0.15, 0.25), T);
    // The chest's frame: x points out of the drawers' fronts, towards the robot.
    let facing = DQuat::from_rotation_z(PI + yaw);
    let chest_pose = Pose::new(centre, facing);
    let (d, w, h) = (DRAWER_DEPTH, DRAWER_WIDTH, DRAWER_HEIGHT);
    let wall = 0.01;
    let slot = h + 0.01;
    let height = 3.0 * slot + wall;
    let chest_colour = [120, 128, 148];
    let mut chest = ObjectBuilder::new(BodyKind::Fixed)
        .name("chest")
        .pose(chest_pose);
    let cuboid = |x: f64, y: f64, z: f64| Shape::Cuboid {
        half_extents_m: DVec3::new(x, y, z),
    };
    let at = |x: f64, y: f64, z: f64| Pose::from_translation(DVec3::new(x, y, z));
    chest = chest
        .coloured_part(
            cuboid(d / 2.0 + wall, w / 2.0 + 2.0 * wall, wall / 2.0),
            at(-wall, 0.0, height + wall / 2.0),
            chest_colour,
        )
        .coloured_part(
            cuboid(wall / 2.0, w / 2.0 + 2.0 * wall, height / 2.0 + wall / 2.0),
            at(-d / 2.0 - 1.5 * wall, 0.0, height / 2.0 + wall / 2.0),
            chest_colour,
        );
    for side in [-1.0, 1.0] {
        chest = chest.coloured_part(
            cuboid(d / 2.0 + wall, wall / 2.0, height / 2.0 + wall / 2.0),
            at(
                -wall,
                side * (w / 2.0 + 1.5 * wall),
                height / 2.0 + wall / 2.0,
            ),
            chest_colour,
        );
    }
    for k in 0..4 {
        chest = chest.coloured_part(
            cuboid(d / 2.0 + wall, w / 2.0 + wall, wall / 2.0),
            at(-wall, 0.0, k as f64 * slot + wall / 2.0),
            chest_colour,
        );
    }
    let chest = world.insert_object(chest)?;
    let mut drawers = Vec::new();
    let mut sliders = Vec::new();
    let mut handles = Vec::new();
    let front_colour = [200, 204, 214];
    let handle_colour = [60, 60, 66];
    for (k, drawer_name) in DRAWER_NAMES.iter().enumerate() {
        let knob_y = (k as f64 - 1.0) * KNOB_STEP;
        let local = DVec3::new(0.0, 0.0, wall + k as f64 * slot + h / 2.0 + 0.004);
        let pose = chest_pose * Pose::from_translation(local);
        let tray = ObjectBuilder::new(BodyKind::Dynamic)
            .name(format!("{drawer_name} drawer"))
            .density(300.0)
            .coloured_part(
                cuboid(d / 2.0, w / 2.0, 0.004),
                at(0.0, 0.0, -h / 2.0 + 0.004),
                front_colour,
            )
            .coloured_part(
                cuboid(0.006, w / 2.0, h / 2.0),
                at(d / 2.0 - 0.006, 0.0, 0.0),
                front_colour,
            )
            .coloured_part(
                cuboid(0.004, w / 2.0, h / 2.0 - 0.01),
                at(-d / 2.0 + 0.004, 0.0, -0.01),
                front_colour,
            )
            .coloured_part(
                cuboid(d / 2.0, 0.004, h / 2.0 - 0.01),
                at(0.0, w / 2.0 - 0.004, -0.01),
                front_colour,
            )
            .coloured_part(
                cuboid(d / 2.0, 0.004, h / 2.0 - 0.01),
                at(0.0, -w / 2.0 + 0.004, -0.01),
                front_colour,
            )
            // A knob on a stem; knobs step sideways from drawer to drawer so that the hand can
            // come down onto one without meeting the one above.
            .coloured_part(
                cuboid(0.009, 0.009, 0.012),
                at(d / 2.0 + KNOB_OUT, knob_y, 0.0),
                handle_colour,
            )
            .coloured_part(
                cuboid(KNOB_OUT / 2.0, 0.004, 0.004),
                at(d / 2.0 + KNOB_OUT / 2.0, knob_y, 0.0),
                handle_colour,
            )
            .pose(pose);
        let drawer = world.insert_object(tray)?;
        let slider = world.insert_slider(
            chest,
            drawer,
            SliderSpec {
                axis: DVec3::X,
                limits_m: [0.0, 0.2],
                spring_n_m: 0.0,
                damping_n_s_m: 4.0,
            },
        )?;
        drawers.push(drawer);
        sliders.push(slider);
        handles.push(pose * Pose::from_translation(DVec3::new(d / 2.0 + KNOB_OUT, knob_y, 0.0)));
    }
    // From above, closing across the knob along the chest's width.
    let out = chest_pose.transform_vector(DVec3::X);
    let rot = down(yaw);
    let handle = handles[target].translation;
    let grasp = Pose::new(handle, rot);
    let pull = 0.18;
    let pulled = Pose::new(handle + out * pull, rot);
    plan.move_to(above(grasp, 0.1), true)
        .move_at(grasp, true, 0.5)
        .hold(6, false)
        .move_at(pulled, false, 0.35)
        .hold(3, true)
        .move_at(above(pulled, 0.1), true, 0.6);
    Ok(Chest {
        drawers,
        sliders,
        handles,
        target,
        yaw,
        chest_pose,
        out,
        pull,
        pulled,
        height,
    })
}

/// The chest; the expert pulls the drawer open and holds.
pub(super) fn build(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Built, SimError> {
    let chest = build_chest(world, rng, plan)?;
    plan.hold(8, true);
    let name = DRAWER_NAMES[chest.target];
    Ok((
        SceneKind::OpenDrawer(OpenDrawer {
            slider: chest.sliders[chest.target],
        }),
        chest.target,
        vec![
            format!("open the {name} drawer"),
            format!("grip the {name} handle and pull the {name} drawer open"),
            format!("slide the {name} drawer open"),
        ],
    ))
}

impl TaskScene for OpenDrawer {
    fn success(&self, world: &World) -> Result<bool, SimError> {
        Ok(world.slider_position(self.slider)? >= 0.12)
    }

    fn stage_holds(&self, _stage: usize, world: &World) -> Result<bool, SimError> {
        Ok(world.slider_position(self.slider)? >= 0.03)
    }
}
