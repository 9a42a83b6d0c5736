//! `pick_and_lift`: pick up the named block and lift it to a marker. Its scene, the expert's
//! keyframes, the phrasings and the success test.

use super::*;

/// The block to lift and where to.
#[derive(Debug, Clone)]
pub(super) struct PickAndLift {
    block: ObjectHandle,
    goal: DVec3,
}

/// Three blocks, the first the one to lift, and a white marker above it. The expert picks
/// the block and carries it to the marker.
pub(super) fn build(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Built, SimError> {
    let colours = rng.distinct(PALETTE.len(), 3);
    let spots = scatter(rng, 3, 0.12, [0.35, 0.6], [-0.25, 0.25]);
    let mut block = None;
    for (k, (&c, spot)) in colours.iter().zip(&spots).enumerate() {
        let yaw = rng.uniform(-0.6, 0.6);
        let at = DVec3::new(spot.x, spot.y, T + CUBE_HALF);
        let h = world.insert_object(cube(
            &format!("{} block", colour_name(c)),
            colour(c),
            at,
            yaw,
        ))?;
        if k == 0 {
            block = Some((h, at, yaw));
        }
    }
    let (block, at, yaw) = block.ok_or(SimError::EpisodeState("no block"))?;
    let goal = DVec3::new(
        at.x + rng.uniform(-0.05, 0.05),
        at.y + rng.uniform(-0.05, 0.05),
        T + rng.uniform(0.2, 0.3),
    );
    world.insert_object(
        ObjectBuilder::marker_ball(0.02)
            .name("lift target")
            .colour([250, 250, 250])
            .pose(Pose::from_translation(goal)),
    )?;
    plan.pick(Pose::new(at, down(yaw)), at.z + 0.05)
        .move_at(Pose::new(goal, down(yaw)), false, 0.8)
        .hold(10, false);
    let name = colour_name(colours[0]);
    Ok((
        SceneKind::PickAndLift(PickAndLift { block, goal }),
        colours[0],
        vec![
            format!("pick up the {name} block and lift it up to the target"),
            format!("grasp the {name} block and lift it to the white sphere"),
            format!("lift the {name} cube up to the target"),
        ],
    ))
}

impl TaskScene for PickAndLift {
    fn success(&self, world: &World) -> Result<bool, SimError> {
        let p = world.object_pose(self.block)?.translation;
        Ok(world.grasped() == Some(self.block) && (p - self.goal).length() < 0.05)
    }

    fn stage_holds(&self, _stage: usize, world: &World) -> Result<bool, SimError> {
        Ok(world.grasped() == Some(self.block))
    }
}
