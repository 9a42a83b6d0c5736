//! `stack_blocks`: stack the two blocks of the named colour on the platform. Its scene, the
//! expert's keyframes, the phrasings and the success test.

use super::*;

/// The two blocks to stack and the platform's top centre.
#[derive(Debug, Clone)]
pub(super) struct StackBlocks {
    blocks: [ObjectHandle; 2],
    platform: DVec3,
}

/// A platform and four blocks, two of the named colour. The expert picks each of those, the
/// one nearer the robot first, and places it on the platform, the second on the first.
pub(super) fn build(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Built, SimError> {
    let colours = rng.distinct(PALETTE.len(), 2);
    let spots = scatter(rng, 5, 0.12, [0.35, 0.62], [-0.28, 0.28]);
    let platform = DVec3::new(spots[0].x, spots[0].y, T + 0.004);
    world.insert_object(
        ObjectBuilder::new(BodyKind::Fixed)
            .part(
                Shape::Cuboid {
                    half_extents_m: DVec3::new(0.05, 0.05, 0.004),
                },
                Pose::IDENTITY,
            )
            .colour([30, 140, 60])
            .name("platform")
            .pose(Pose::from_translation(platform)),
    )?;
    let top = platform.z + 0.004;
    let mut blocks = Vec::new();
    for (k, spot) in spots[1..].iter().enumerate() {
        let c = colours[k / 2];
        let yaw = rng.uniform(-0.6, 0.6);
        let at = DVec3::new(spot.x, spot.y, T + CUBE_HALF);
        let h = world.insert_object(cube(
            &format!("{} block", colour_name(c)),
            colour(c),
            at,
            yaw,
        ))?;
        blocks.push((h, at, yaw));
    }
    // The expert takes the named block nearer the robot first (the higher of the two in the
    // front camera's image), so that which block comes first shows in the picture: an order
    // the scene's drawing alone decides would make the first pick a coin toss to imitate.
    if blocks[1].1.x < blocks[0].1.x {
        blocks.swap(0, 1);
    }
    for (level, &(_, at, yaw)) in blocks[..2].iter().enumerate() {
        let place_z = top + CUBE_HALF + 2.0 * CUBE_HALF * level as f64 + 0.004;
        plan.pick(Pose::new(at, down(yaw)), T + 0.2).place(
            Pose::new(DVec3::new(platform.x, platform.y, place_z), down(0.0)),
            T + 0.25,
        );
    }
    plan.hold(10, true);
    let name = colour_name(colours[0]);
    Ok((
        SceneKind::StackBlocks(StackBlocks {
            blocks: [blocks[0].0, blocks[1].0],
            platform: DVec3::new(platform.x, platform.y, top),
        }),
        colours[0],
        vec![
            format!("stack 2 {name} blocks on the green platform"),
            format!("place 2 of the {name} cubes on top of each other on the platform"),
            format!("build a tower of 2 {name} blocks on the platform"),
        ],
    ))
}

impl TaskScene for StackBlocks {
    fn success(&self, world: &World) -> Result<bool, SimError> {
        let platform = self.platform;
        let mut zs = Vec::with_capacity(2);
        for b in &self.blocks {
            let p = world.object_pose(*b)?.translation;
            if (flat(p) - flat(platform)).length() > 0.035 || world.grasped() == Some(*b) {
                return Ok(false);
            }
            zs.push(p.z - platform.z);
        }
        zs.sort_by(f64::total_cmp);
        Ok((zs[0] - CUBE_HALF).abs() < 0.012 && (zs[1] - 3.0 * CUBE_HALF).abs() < 0.015)
    }

    fn stage_holds(&self, stage: usize, world: &World) -> Result<bool, SimError> {
        let held = world.grasped();
        let on_platform = |b: ObjectHandle| -> Result<bool, SimError> {
            let p = world.object_pose(b)?.translation;
            Ok(held != Some(b)
                && (flat(p) - flat(self.platform)).length() <= 0.035
                && (p.z - self.platform.z - CUBE_HALF).abs() < 0.012)
        };
        Ok(match stage {
            0 => held.is_some_and(|h| self.blocks.contains(&h)),
            1 => on_platform(self.blocks[0])? || on_platform(self.blocks[1])?,
            // The one not on the platform.
            _ => {
                let [a, b] = self.blocks;
                (held == Some(b) && on_platform(a)?) || (held == Some(a) && on_platform(b)?)
            }
        })
    }
}
