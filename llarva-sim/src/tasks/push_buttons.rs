//! `push_buttons`: press 1 to 3 coloured buttons in the named order. Its scene, the expert's
//! keyframes, the phrasings, the press tracking and the success test.

use super::*;

/// The buttons' sliders, the order asked for and the order of first presses.
#[derive(Debug, Clone)]
pub(super) struct PushButtons {
    sliders: Vec<ObjectJointHandle>,
    order: Vec<usize>,
    /// Buttons in the order they were first pressed.
    pressed: Vec<usize>,
}

/// Three buttons, each a cap on a spring slider over a fixed base. The expert presses the
/// named ones in order with closed fingers.
pub(super) fn build(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<Built, SimError> {
    let colours = rng.distinct(PALETTE.len(), 3);
    let spots = scatter(rng, 3, 0.14, [0.35, 0.6], [-0.25, 0.25]);
    let count = 1 + rng.below(3);
    let order = rng.distinct(3, count);
    let mut sliders = Vec::new();
    let mut caps = Vec::new();
    for (&c, spot) in colours.iter().zip(&spots) {
        let base = world.insert_object(
            ObjectBuilder::new(BodyKind::Fixed)
                .part(
                    Shape::Cylinder {
                        half_height_m: 0.01,
                        radius_m: 0.04,
                    },
                    Pose::IDENTITY,
                )
                .colour([50, 50, 56])
                .name("button base")
                .pose(Pose::from_translation(DVec3::new(spot.x, spot.y, T + 0.01))),
        )?;
        let cap_z = T + 0.02 + 0.008;
        let cap = world.insert_object(
            ObjectBuilder::new(BodyKind::Dynamic)
                .part(
                    Shape::Cylinder {
                        half_height_m: 0.008,
                        radius_m: 0.026,
                    },
                    Pose::IDENTITY,
                )
                .colour(colour(c))
                .graspable(false)
                .name(format!("{} button", colour_name(c)))
                .pose(Pose::from_translation(DVec3::new(spot.x, spot.y, cap_z))),
        )?;
        let slider = world.insert_slider(
            base,
            cap,
            SliderSpec {
                axis: DVec3::Z,
                limits_m: [-0.012, 0.0],
                spring_n_m: 150.0,
                damping_n_s_m: 2.0,
            },
        )?;
        sliders.push(slider);
        caps.push(DVec3::new(spot.x, spot.y, cap_z + 0.008));
    }
    // Closed fingers reach 9 mm past the TCP: put the tips 10 mm into the cap.
    let tip = world.robot().gripper.finger_base_z_m
        + 2.0 * world.robot().gripper.finger_half_extents_m[2]
        - world.robot().gripper.tcp_z_m;
    plan.hold(4, false);
    for &i in &order {
        let top = caps[i];
        let press = Pose::new(top + DVec3::new(0.0, 0.0, tip - 0.011), down(0.0));
        plan.move_to(above(press, 0.08), false)
            .move_at(press, false, 0.4)
            .hold(3, false)
            .move_at(above(press, 0.08), false, 0.6);
    }
    let names: Vec<&str> = order.iter().map(|&i| colour_name(colours[i])).collect();
    let first = format!(
        "push the {} button{}",
        names[0],
        names[1..]
            .iter()
            .map(|n| format!(", then push the {n} button"))
            .collect::<String>()
    );
    let second = format!("press the buttons in this order: {}", names.join(", "));
    let third = format!("push the {} buttons in order", names.join(" then "));
    Ok((
        SceneKind::PushButtons(PushButtons {
            sliders,
            order: order.clone(),
            pressed: Vec::new(),
        }),
        count,
        vec![first, second, third],
    ))
}

impl TaskScene for PushButtons {
    fn update(&mut self, world: &World) -> Result<(), SimError> {
        for (i, s) in self.sliders.iter().enumerate() {
            if world.slider_position(*s)? < -0.006 && !self.pressed.contains(&i) {
                self.pressed.push(i);
            }
        }
        Ok(())
    }

    fn success(&self, _world: &World) -> Result<bool, SimError> {
        let order = &self.order;
        Ok(self.pressed.len() >= order.len() && self.pressed[..order.len()] == order[..])
    }

    fn stage_holds(&self, _stage: usize, _world: &World) -> Result<bool, SimError> {
        Ok(self
            .pressed
            .first()
            .is_some_and(|b| self.order.first() == Some(b)))
    }

    fn pressed(&self) -> &[usize] {
        &self.pressed
    }
}
