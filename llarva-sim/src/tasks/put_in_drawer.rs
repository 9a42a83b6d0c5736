//! `put_in_drawer`: open the named drawer and put the block in it. The chest comes from
//! `open_drawer`; this file adds the block, the expert's pick and place into the open tray,
//! the phrasings and the success test.

use super::open_drawer::Chest;
use super::open_drawer::{build_chest, DRAWER_DEPTH, DRAWER_HEIGHT, DRAWER_NAMES, DRAWER_WIDTH};
use super::open_drawer::{KNOB_OUT, KNOB_STEP};
use super::*;

/// The target drawer's tray and the block to put in it.
#[derive(Debug, Clone)]
pub(super) struct PutInDrawer {
    drawer: ObjectHandle,
    slider: ObjectJointHandle,
    item: ObjectHandle,
}

/// The chest and a block across the centre line from it; the expert pulls the drawer open,
/// then picks the block and puts it in the tray.
pub(super) fn build(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Built, SimError> {
    let chest = build_chest(world, rng, plan)?;
    let Chest {
        target,
        yaw,
        chest_pose,
        out,
        pull,
        pulled,
        height,
        ..
    } = chest;
    let (d, h) = (DRAWER_DEPTH, DRAWER_HEIGHT);
    // The block sits on the table across the centre line from the chest, nearer the robot than
    // the chest and its pulled drawer reach (x = 0.34 at the nearest), where the camera sees it.
    let side = if out.y > 0.0 { 1.0 } else { -1.0 };
    let spot = DVec3::new(
        rng.uniform(0.26, 0.3),
        side * rng.uniform(0.08, 0.2),
        T + CUBE_HALF,
    );
    let c = rng.below(PALETTE.len());
    let block_yaw = rng.uniform(-0.5, 0.5);
    let item = world.insert_object(cube(
        &format!("{} block", colour_name(c)),
        colour(c),
        spot,
        block_yaw,
    ))?;
    // Into the tray's part that is out of the chest, just above its floor.
    let drawer_pose = Pose::new(
        chest.handles[target].translation
            - out * (d / 2.0 + KNOB_OUT)
            - chest_pose.transform_vector(DVec3::Y) * ((target as f64 - 1.0) * KNOB_STEP)
            + out * pull,
        chest_pose.rotation,
    );
    let drop = drawer_pose.transform_point(DVec3::new(
        d / 2.0 - 0.07,
        0.0,
        -h / 2.0 + 0.008 + CUBE_HALF + 0.01,
    ));
    // Transit above the chest (and above an open top drawer).
    let safe_z = T + height + 0.1;
    plan.move_to(at_z(pulled, safe_z), true)
        .move_to(
            Pose::new(DVec3::new(spot.x, spot.y, safe_z), down(block_yaw)),
            true,
        )
        .pick(Pose::new(spot, down(block_yaw)), safe_z)
        .move_to(
            Pose::new(DVec3::new(drop.x, drop.y, safe_z), down(yaw)),
            false,
        )
        .place(Pose::new(drop, down(yaw)), safe_z)
        .hold(8, true);
    let name = DRAWER_NAMES[target];
    Ok((
        SceneKind::PutInDrawer(PutInDrawer {
            drawer: chest.drawers[target],
            slider: chest.sliders[target],
            item,
        }),
        target,
        vec![
            format!("put the item in the {name} drawer"),
            format!("open the {name} drawer and place the block inside it"),
            format!("put the block away in the {name} drawer"),
        ],
    ))
}

impl TaskScene for PutInDrawer {
    fn success(&self, world: &World) -> Result<bool, SimError> {
        let drawer = world.object_pose(self.drawer)?;
        let p = drawer
            .inverse()
            .transform_point(world.object_pose(self.item)?.translation);
        Ok(world.grasped().is_none()
            && p.x.abs() < DRAWER_DEPTH / 2.0
            && p.y.abs() < DRAWER_WIDTH / 2.0
            && p.z > -DRAWER_HEIGHT / 2.0
            && p.z < DRAWER_HEIGHT / 2.0 + 0.01)
    }

    fn stage_holds(&self, stage: usize, world: &World) -> Result<bool, SimError> {
        Ok(match stage {
            // As open_drawer's success.
            0 => world.slider_position(self.slider)? >= 0.12,
            _ => world.grasped() == Some(self.item),
        })
    }
}
