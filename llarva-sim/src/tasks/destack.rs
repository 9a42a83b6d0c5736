//! `destack`: take the top block off a stack of three and put it on the table. Its scene, the
//! expert's keyframes, the phrasings and the success test.

use super::*;

/// The stack, bottom first.
#[derive(Debug, Clone)]
pub(super) struct Destack {
    stack: [ObjectHandle; 3],
}

/// A stack of three blocks and a free spot on the table. The expert moves the top block there.
pub(super) fn build(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Built, SimError> {
    let colours = rng.distinct(PALETTE.len(), 3);
    let spots = scatter(rng, 2, 0.16, [0.38, 0.6], [-0.22, 0.22]);
    let base = spots[0];
    let yaw = rng.uniform(-0.5, 0.5);
    let mut stack = Vec::new();
    for (level, &c) in colours.iter().enumerate() {
        let at = DVec3::new(
            base.x,
            base.y,
            T + CUBE_HALF + 2.0 * CUBE_HALF * level as f64,
        );
        stack.push(world.insert_object(cube(
            &format!("{} block", colour_name(c)),
            colour(c),
            at,
            yaw,
        ))?);
    }
    let top = DVec3::new(base.x, base.y, T + 5.0 * CUBE_HALF);
    let place = DVec3::new(spots[1].x, spots[1].y, T + CUBE_HALF + 0.004);
    plan.pick(Pose::new(top, down(yaw)), T + 0.25)
        .place(Pose::new(place, down(yaw)), T + 0.25)
        .hold(8, true);
    Ok((
        SceneKind::Destack(Destack {
            stack: [stack[0], stack[1], stack[2]],
        }),
        colours[2],
        vec![
            format!(
                "take the {} block off the stack and put it on the table",
                colour_name(colours[2])
            ),
            String::from("take the top block off the stack and put it on the table"),
            String::from("remove the top cube from the tower and leave it on the table"),
        ],
    ))
}

impl TaskScene for Destack {
    fn success(&self, world: &World) -> Result<bool, SimError> {
        let top = world.object_pose(self.stack[2])?.translation;
        let mid = world.object_pose(self.stack[1])?.translation;
        let bottom = world.object_pose(self.stack[0])?.translation;
        Ok(world.grasped().is_none()
            && (top.z - (T + CUBE_HALF)).abs() < 0.01
            && (flat(top) - flat(bottom)).length() >= 0.1
            && (flat(mid) - flat(bottom)).length() < 0.02
            && (mid.z - (T + 3.0 * CUBE_HALF)).abs() < 0.01)
    }

    fn stage_holds(&self, _stage: usize, world: &World) -> Result<bool, SimError> {
        Ok(world.grasped() == Some(self.stack[2]))
    }
}
