//! `reach_target`: reach a coloured sphere among two distractors. Its scene, the expert's
//! keyframes, the phrasings and the success test; the task's name and step limit are in the
//! [`Task`] table.

use super::*;

/// The sphere to reach.
#[derive(Debug, Clone)]
pub(super) struct ReachTarget {
    target: ObjectHandle,
}

/// Three spheres at reachable heights; the first is the target. The expert moves the TCP
/// onto it and holds.
pub(super) fn build(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Built, SimError> {
    let colours = rng.distinct(PALETTE.len(), 3);
    let spots = scatter(rng, 3, 0.15, [0.3, 0.6], [-0.3, 0.3]);
    let mut target = None;
    for (k, (&c, spot)) in colours.iter().zip(&spots).enumerate() {
        let z = T + rng.uniform(0.1, 0.45);
        let h = world.insert_object(
            ObjectBuilder::marker_ball(0.025)
                .name(format!("{} sphere", colour_name(c)))
                .colour(colour(c))
                .pose(Pose::from_translation(DVec3::new(spot.x, spot.y, z))),
        )?;
        if k == 0 {
            target = Some((h, DVec3::new(spot.x, spot.y, z)));
        }
    }
    let (target, p) = target.ok_or(SimError::EpisodeState("no reach target"))?;
    plan.move_to(Pose::new(p, down(0.0)), true).hold(10, true);
    let name = colour_name(colours[0]);
    Ok((
        SceneKind::ReachTarget(ReachTarget { target }),
        colours[0],
        vec![
            format!("reach the {name} target"),
            format!("touch the {name} ball with the gripper"),
            format!("reach the {name} sphere"),
        ],
    ))
}

impl TaskScene for ReachTarget {
    fn success(&self, world: &World) -> Result<bool, SimError> {
        let p = world.object_pose(self.target)?.translation;
        Ok((world.tcp_pose().translation - p).length() < 0.04)
    }
}
