//! `slide_block`: push the block onto the square of the named colour. Its scene, the expert's
//! two pushes, the phrasings and the success test.

use super::*;

/// The block and the target square's centre (z = 0).
#[derive(Debug, Clone)]
pub(super) struct SlideBlock {
    block: ObjectHandle,
    target_xy: DVec3,
    /// Where the block starts (z = 0).
    start_xy: DVec3,
}

/// A block with four coloured squares around it, one per quadrant; the target is drawn among
/// the reachable ones.
pub(super) fn build(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Built, SimError> {
    let colours = rng.distinct(PALETTE.len(), 5);
    let block_at = DVec3::new(rng.uniform(0.4, 0.5), rng.uniform(-0.1, 0.1), T + 0.03);
    // Four squares around the block, one per quadrant, 0.15 to 0.2 m away.
    let start_angle = rng.uniform(0.0, FRAC_PI_2);
    let mut squares = Vec::new();
    for k in 0..4 {
        let angle = start_angle + k as f64 * FRAC_PI_2 + rng.uniform(-0.3, 0.3);
        let r = rng.uniform(0.15, 0.2);
        squares.push(DVec3::new(
            block_at.x + r * angle.cos(),
            block_at.y + r * angle.sin(),
            0.0,
        ));
    }
    // The target is the square the robot can push towards most comfortably: drawn among those
    // not beyond the reachable band.
    let reachable: Vec<usize> = (0..4)
        .filter(|&k| squares[k].x > 0.3 && squares[k].x < 0.65)
        .collect();
    let target = reachable
        .get(rng.below(reachable.len()))
        .copied()
        .unwrap_or(0);
    for (k, sq) in squares.iter().enumerate() {
        let c = colours[1 + k];
        world.insert_object(
            ObjectBuilder::new(BodyKind::Marker)
                .part(
                    Shape::Cuboid {
                        half_extents_m: DVec3::new(0.05, 0.05, 0.0015),
                    },
                    Pose::IDENTITY,
                )
                .colour(colour(c))
                .name(format!("{} square", colour_name(c)))
                .pose(Pose::from_translation(DVec3::new(sq.x, sq.y, T + 0.0015))),
        )?;
    }
    let block_yaw = rng.uniform(-0.4, 0.4);
    let block = world.insert_object(
        ObjectBuilder::cuboid(DVec3::splat(0.03))
            .name("block")
            .colour(colour(colours[0]))
            .density(300.0)
            .friction(0.5)
            .pose(Pose::new(block_at, DQuat::from_rotation_z(block_yaw))),
    )?;
    let goal = squares[target];
    // Two straight pushes along the block's own axes, each through its centre with the closed
    // fingers side by side: a push across a face does not turn the block the way a push on an
    // edge does.
    let axes = [
        DVec3::new(block_yaw.cos(), block_yaw.sin(), 0.0),
        DVec3::new(-block_yaw.sin(), block_yaw.cos(), 0.0),
    ];
    let mut at = DVec3::new(block_at.x, block_at.y, 0.0);
    let z = T + 0.016;
    let reach = 0.03 + world.robot().gripper.finger_half_extents_m[0];
    for axis in axes {
        let along = (goal - at).dot(axis);
        if along.abs() < 0.01 {
            continue;
        }
        let u = axis * along.signum();
        let rot = down(u.y.atan2(u.x) + FRAC_PI_2);
        let rot = closest_yaw(rot);
        let behind = at - u * (reach + 0.025);
        let end = at + u * along.abs() - u * reach;
        plan.move_to(
            Pose::new(DVec3::new(behind.x, behind.y, z + 0.08), rot),
            false,
        )
        .move_at(
            Pose::new(DVec3::new(behind.x, behind.y, z), rot),
            false,
            0.6,
        )
        .move_at(Pose::new(DVec3::new(end.x, end.y, z), rot), false, 0.25)
        .move_at(
            Pose::new(
                DVec3::new(end.x - u.x * 0.02, end.y - u.y * 0.02, z + 0.08),
                rot,
            ),
            false,
            0.6,
        );
        at += u * along.abs();
    }
    plan.hold(5, false);
    let name = colour_name(colours[1 + target]);
    Ok((
        SceneKind::SlideBlock(SlideBlock {
            block,
            target_xy: goal,
            start_xy: flat(block_at),
        }),
        colours[1 + target],
        vec![
            format!("slide the block to the {name} target"),
            format!("push the block until it is sitting on top of the {name} target"),
            format!("slide the block onto the {name} square"),
        ],
    ))
}

impl TaskScene for SlideBlock {
    fn success(&self, world: &World) -> Result<bool, SimError> {
        let p = world.object_pose(self.block)?.translation;
        Ok((flat(p) - self.target_xy).length() < 0.04)
    }

    fn stage_holds(&self, stage: usize, world: &World) -> Result<bool, SimError> {
        let p = flat(world.object_pose(self.block)?.translation);
        Ok(match stage {
            0 => (p - self.start_xy).length() >= 0.02,
            _ => (p - self.target_xy).length() < 0.08,
        })
    }
}
