//! The task suite, in the spirit of RLBench: scenes with seeded randomization, language
//! variations, success conditions on object positions and joint values, step limits, and the
//! keyframes the scripted expert follows.
//!
//! Every task builds its scene into a fresh [`World`] from a seed with [`Scene::build`]; the same
//! seed gives the same scene. Success conditions are documented on each [`Task`] variant.

use std::f64::consts::{FRAC_PI_2, PI};

use glam::{DQuat, DVec3};
use serde::{Deserialize, Serialize};

use crate::world::{
    BodyKind, ObjectBuilder, ObjectHandle, ObjectJointHandle, Rgb, Shape, SliderSpec,
};
use crate::{Pose, SimError, SimRng, World, TABLE_TOP_Z_M};

/// The 20 colours tasks draw from, with the names the instructions use.
pub const PALETTE: [(&str, Rgb); 20] = [
    ("red", [230, 25, 25]),
    ("maroon", [128, 0, 0]),
    ("lime", [60, 230, 40]),
    ("green", [0, 128, 0]),
    ("blue", [20, 40, 235]),
    ("navy", [0, 0, 128]),
    ("yellow", [240, 230, 20]),
    ("cyan", [20, 230, 230]),
    ("magenta", [230, 20, 230]),
    ("silver", [192, 192, 192]),
    ("gray", [128, 128, 128]),
    ("orange", [250, 128, 0]),
    ("olive", [128, 128, 0]),
    ("purple", [128, 0, 128]),
    ("teal", [0, 128, 128]),
    ("azure", [0, 128, 255]),
    ("violet", [128, 0, 255]),
    ("rose", [255, 0, 128]),
    ("black", [16, 16, 16]),
    ("white", [250, 250, 250]),
];

/// The tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// Reach a coloured sphere among two distractors. Success: the TCP is within 0.04 m of the
    /// target's centre. 100 steps.
    ReachTarget,
    /// Pick up the block of the named colour (two distractors) and lift it to the marker above.
    /// Success: the block is held and its centre is within 0.05 m of the marker. 200 steps.
    PickAndLift,
    /// Press 1 to 3 of 3 coloured buttons in the named order. A button is pressed when its cap
    /// sinks 6 mm. Success: the order of first presses begins with the named buttons and no other
    /// button was pressed before them. 250 steps.
    PushButtons,
    /// Push the block onto the square of the named colour (three distractor squares). Success: the
    /// block's centre lies within 0.04 m (in the table plane) of the target square's centre.
    /// 200 steps.
    SlideBlock,
    /// Stack two blocks of the named colour on the platform (two distractor blocks). Success: both
    /// blocks lie within 0.035 m of the platform centre in the table plane, one on the platform
    /// and one on top of it, neither held. 400 steps.
    StackBlocks,
    /// Take the top block off a stack of three and put it on the table. Success: that block rests
    /// on the table 0.1 m or more from the stack, not held, and the other two are still stacked.
    /// 250 steps.
    Destack,
    /// Open the named drawer (bottom, middle, top) of a chest. Success: that drawer is out by
    /// 0.12 m or more. 200 steps.
    OpenDrawer,
    /// Open the named drawer and put the block in it. Success: the block's centre is inside that
    /// drawer's tray and the block is not held. 450 steps.
    PutInDrawer,
}

impl Task {
    /// Every task, in the order of the suite.
    pub const ALL: [Task; 8] = [
        Task::ReachTarget,
        Task::PickAndLift,
        Task::PushButtons,
        Task::SlideBlock,
        Task::StackBlocks,
        Task::Destack,
        Task::OpenDrawer,
        Task::PutInDrawer,
    ];

    /// The task's name, as RLBench spells it.
    ///
    /// ```
    /// use llarva_sim::Task;
    ///
    /// assert_eq!(Task::PickAndLift.name(), "pick_and_lift");
    /// assert_eq!("open_drawer".parse::<Task>()?, Task::OpenDrawer);
    /// # Ok::<(), llarva_sim::SimError>(())
    /// ```
    pub fn name(self) -> &'static str {
        match self {
            Task::ReachTarget => "reach_target",
            Task::PickAndLift => "pick_and_lift",
            Task::PushButtons => "push_buttons",
            Task::SlideBlock => "slide_block",
            Task::StackBlocks => "stack_blocks",
            Task::Destack => "destack",
            Task::OpenDrawer => "open_drawer",
            Task::PutInDrawer => "put_in_drawer",
        }
    }

    /// Control steps before an episode counts as failed.
    pub fn step_limit(self) -> usize {
        match self {
            Task::ReachTarget => 100,
            Task::PickAndLift | Task::SlideBlock | Task::OpenDrawer => 200,
            Task::PushButtons | Task::Destack => 250,
            Task::StackBlocks => 400,
            Task::PutInDrawer => 450,
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Task {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, SimError> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| SimError::UnknownName {
                what: "task",
                name: s.to_owned(),
                expected: "reach_target, pick_and_lift, push_buttons, slide_block, stack_blocks, \
                           destack, open_drawer, put_in_drawer",
            })
    }
}

/// A waypoint of the scripted expert: reach `pose` (TCP, world frame) over `ticks` control
/// steps, with the gripper commanded open or closed throughout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Keyframe {
    /// TCP pose at the end of the segment, world frame.
    pub pose: Pose,
    /// Gripper command during the segment.
    pub gripper_open: bool,
    /// Length of the segment, control steps.
    pub ticks: usize,
}

/// Builds a keyframe list from the TCP's start pose, timing each segment from its length.
struct Plan {
    cursor: Pose,
    frames: Vec<Keyframe>,
}

/// Expert speeds: metres and radians per second.
const EXPERT_SPEED_M_S: f64 = 0.3;
const EXPERT_TURN_RAD_S: f64 = 1.2;
const CONTROL_DT_S: f64 = 0.05;

impl Plan {
    fn new(start: Pose) -> Self {
        Self {
            cursor: start,
            frames: Vec::new(),
        }
    }

    fn move_to(&mut self, pose: Pose, open: bool) -> &mut Self {
        self.move_at(pose, open, 1.0)
    }

    /// A move at `speed` times the usual speed (slower for pushing and pulling).
    fn move_at(&mut self, pose: Pose, open: bool, speed: f64) -> &mut Self {
        let d = (pose.translation - self.cursor.translation).length();
        let a = pose.rotation.angle_between(self.cursor.rotation);
        let seconds = (d / (EXPERT_SPEED_M_S * speed)).max(a / EXPERT_TURN_RAD_S);
        let ticks = ((seconds / CONTROL_DT_S).ceil() as usize).max(4);
        self.frames.push(Keyframe {
            pose,
            gripper_open: open,
            ticks,
        });
        self.cursor = pose;
        self
    }

    fn hold(&mut self, ticks: usize, open: bool) -> &mut Self {
        self.frames.push(Keyframe {
            pose: self.cursor,
            gripper_open: open,
            ticks,
        });
        self
    }

    /// Pre-grasp above, down, close, lift.
    fn pick(&mut self, grasp: Pose, lift_z: f64) -> &mut Self {
        self.move_to(above(grasp, 0.1), true)
            .move_at(grasp, true, 0.6)
            .hold(6, false)
            .move_at(at_z(grasp, lift_z), false, 0.8)
    }

    /// Over the place pose, down, open, up.
    fn place(&mut self, place: Pose, retreat_z: f64) -> &mut Self {
        self.move_to(above(place, 0.08), false)
            .move_at(place, false, 0.5)
            .hold(5, true)
            .move_at(at_z(place, retreat_z), true, 0.8)
    }
}

/// The TCP pointing straight down, its closing axis turned by `yaw` (rad) about world z.
pub fn down(yaw: f64) -> DQuat {
    DQuat::from_rotation_z(yaw) * DQuat::from_rotation_x(PI)
}

/// The same downward grasp turned by a half turn when that is closer to the ready orientation:
/// a parallel gripper is symmetric, and the wrist has less to turn.
fn closest_yaw(rot: DQuat) -> DQuat {
    let flipped = DQuat::from_rotation_z(PI) * rot;
    if flipped.angle_between(down(0.0)) < rot.angle_between(down(0.0)) {
        flipped
    } else {
        rot
    }
}

fn above(p: Pose, dz: f64) -> Pose {
    Pose::new(p.translation + DVec3::new(0.0, 0.0, dz), p.rotation)
}

fn at_z(p: Pose, z: f64) -> Pose {
    Pose::new(DVec3::new(p.translation.x, p.translation.y, z), p.rotation)
}

/// Per-task handles and targets.
#[derive(Debug, Clone)]
enum SceneKind {
    Reach {
        target: ObjectHandle,
    },
    PickAndLift {
        block: ObjectHandle,
        goal: DVec3,
    },
    Buttons {
        sliders: Vec<ObjectJointHandle>,
        order: Vec<usize>,
    },
    Slide {
        block: ObjectHandle,
        target_xy: DVec3,
    },
    Stack {
        blocks: [ObjectHandle; 2],
        platform: DVec3,
    },
    Destack {
        stack: [ObjectHandle; 3],
    },
    Drawer {
        drawers: Vec<ObjectHandle>,
        sliders: Vec<ObjectJointHandle>,
        target: usize,
        item: Option<ObjectHandle>,
    },
}

/// A task's scene in a world: what to say, what counts as success, and the expert's keyframes.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Which task.
    pub task: Task,
    /// The seed it was built from.
    pub seed: u64,
    /// The variation (a colour index, a button count, a drawer), task-specific.
    pub variation: usize,
    /// Phrasings of the instruction; the first is the one used for training.
    pub descriptions: Vec<String>,
    /// Control steps before the episode fails.
    pub step_limit: usize,
    kind: SceneKind,
    keyframes: Vec<Keyframe>,
    /// Buttons in the order they were first pressed.
    pressed: Vec<usize>,
}

const T: f64 = TABLE_TOP_Z_M;
const CUBE_HALF: f64 = 0.025;

fn colour_name(i: usize) -> &'static str {
    PALETTE[i % PALETTE.len()].0
}

fn colour(i: usize) -> Rgb {
    PALETTE[i % PALETTE.len()].1
}

/// `n` table positions (x, y) in the reachable region with at least `gap` metres between them.
fn scatter(rng: &mut SimRng, n: usize, gap: f64, x: [f64; 2], y: [f64; 2]) -> Vec<DVec3> {
    let mut out: Vec<DVec3> = Vec::with_capacity(n);
    let mut tries = 0;
    while out.len() < n {
        let p = DVec3::new(rng.uniform(x[0], x[1]), rng.uniform(y[0], y[1]), 0.0);
        tries += 1;
        // After many tries the gap is relaxed rather than looping for ever.
        let need = if tries > 2000 { gap * 0.5 } else { gap };
        if out.iter().all(|q| (p - *q).length() >= need) {
            out.push(p);
        }
    }
    out
}

fn cube(name: &str, c: Rgb, at: DVec3, yaw: f64) -> ObjectBuilder {
    ObjectBuilder::cuboid(DVec3::splat(CUBE_HALF))
        .name(name)
        .colour(c)
        .density(400.0)
        .pose(Pose::new(at, DQuat::from_rotation_z(yaw)))
}

impl Scene {
    /// Builds `task`'s scene from `seed` into `world` (which should hold only the table and
    /// robot) and plans the expert's keyframes.
    ///
    /// ```
    /// use llarva_sim::{Scene, Task, World};
    ///
    /// let mut world = World::builder().build()?;
    /// let scene = Scene::build(Task::ReachTarget, &mut world, 3)?;
    /// assert!(scene.descriptions[0].starts_with("reach the "));
    /// assert!(!scene.success(&world)?);
    /// # Ok::<(), llarva_sim::SimError>(())
    /// ```
    pub fn build(task: Task, world: &mut World, seed: u64) -> Result<Scene, SimError> {
        let mut rng = SimRng::new(seed ^ (task as u64).wrapping_mul(0x9E37_79B9));
        let start = world.tcp_pose();
        let mut plan = Plan::new(start);
        let (kind, variation, descriptions) = match task {
            Task::ReachTarget => build_reach(world, &mut rng, &mut plan)?,
            Task::PickAndLift => build_pick_and_lift(world, &mut rng, &mut plan)?,
            Task::PushButtons => build_buttons(world, &mut rng, &mut plan)?,
            Task::SlideBlock => build_slide(world, &mut rng, &mut plan)?,
            Task::StackBlocks => build_stack(world, &mut rng, &mut plan)?,
            Task::Destack => build_destack(world, &mut rng, &mut plan)?,
            Task::OpenDrawer => build_drawers(world, &mut rng, &mut plan, false)?,
            Task::PutInDrawer => build_drawers(world, &mut rng, &mut plan, true)?,
        };
        Ok(Scene {
            task,
            seed,
            variation,
            descriptions,
            step_limit: task.step_limit(),
            kind,
            keyframes: plan.frames,
            pressed: Vec::new(),
        })
    }

    /// The training phrasing of the instruction.
    pub fn description(&self) -> &str {
        self.descriptions.first().map_or("", String::as_str)
    }

    /// The expert's keyframes, planned from the scene as built.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// Buttons pressed so far, in order (push_buttons only).
    pub fn pressed(&self) -> &[usize] {
        &self.pressed
    }

    /// Records what happened this tick (button presses); [`crate::Env`] calls it every step.
    pub fn update(&mut self, world: &World) -> Result<(), SimError> {
        if let SceneKind::Buttons { sliders, .. } = &self.kind {
            for (i, s) in sliders.iter().enumerate() {
                if world.slider_position(*s)? < -0.006 && !self.pressed.contains(&i) {
                    self.pressed.push(i);
                }
            }
        }
        Ok(())
    }

    /// Whether the task is done, by the condition documented on its [`Task`] variant.
    pub fn success(&self, world: &World) -> Result<bool, SimError> {
        let flat = |v: DVec3| DVec3::new(v.x, v.y, 0.0);
        Ok(match &self.kind {
            SceneKind::Reach { target } => {
                let p = world.object_pose(*target)?.translation;
                (world.tcp_pose().translation - p).length() < 0.04
            }
            SceneKind::PickAndLift { block, goal } => {
                let p = world.object_pose(*block)?.translation;
                world.grasped() == Some(*block) && (p - *goal).length() < 0.05
            }
            SceneKind::Buttons { order, .. } => {
                self.pressed.len() >= order.len() && self.pressed[..order.len()] == order[..]
            }
            SceneKind::Slide { block, target_xy } => {
                let p = world.object_pose(*block)?.translation;
                (flat(p) - *target_xy).length() < 0.04
            }
            SceneKind::Stack { blocks, platform } => {
                let mut zs = Vec::with_capacity(2);
                for b in blocks {
                    let p = world.object_pose(*b)?.translation;
                    if (flat(p) - flat(*platform)).length() > 0.035 || world.grasped() == Some(*b) {
                        return Ok(false);
                    }
                    zs.push(p.z - platform.z);
                }
                zs.sort_by(f64::total_cmp);
                (zs[0] - CUBE_HALF).abs() < 0.012 && (zs[1] - 3.0 * CUBE_HALF).abs() < 0.015
            }
            SceneKind::Destack { stack } => {
                let top = world.object_pose(stack[2])?.translation;
                let mid = world.object_pose(stack[1])?.translation;
                let bottom = world.object_pose(stack[0])?.translation;
                world.grasped().is_none()
                    && (top.z - (T + CUBE_HALF)).abs() < 0.01
                    && (flat(top) - flat(bottom)).length() >= 0.1
                    && (flat(mid) - flat(bottom)).length() < 0.02
                    && (mid.z - (T + 3.0 * CUBE_HALF)).abs() < 0.01
            }
            SceneKind::Drawer {
                drawers,
                sliders,
                target,
                item,
            } => match item {
                None => world.slider_position(sliders[*target])? >= 0.12,
                Some(item) => {
                    let drawer = world.object_pose(drawers[*target])?;
                    let p = drawer
                        .inverse()
                        .transform_point(world.object_pose(*item)?.translation);
                    world.grasped().is_none()
                        && p.x.abs() < DRAWER_DEPTH / 2.0
                        && p.y.abs() < DRAWER_WIDTH / 2.0
                        && p.z > -DRAWER_HEIGHT / 2.0
                        && p.z < DRAWER_HEIGHT / 2.0 + 0.01
                }
            },
        })
    }
}

fn build_reach(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<(SceneKind, usize, Vec<String>), SimError> {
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
        SceneKind::Reach { target },
        colours[0],
        vec![
            format!("reach the {name} target"),
            format!("touch the {name} ball with the gripper"),
            format!("reach the {name} sphere"),
        ],
    ))
}

fn build_pick_and_lift(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<(SceneKind, usize, Vec<String>), SimError> {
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
        SceneKind::PickAndLift { block, goal },
        colours[0],
        vec![
            format!("pick up the {name} block and lift it up to the target"),
            format!("grasp the {name} block and lift it to the white sphere"),
            format!("lift the {name} cube up to the target"),
        ],
    ))
}

fn build_buttons(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<(SceneKind, usize, Vec<String>), SimError> {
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
        SceneKind::Buttons {
            sliders,
            order: order.clone(),
        },
        count,
        vec![first, second, third],
    ))
}

fn build_slide(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<(SceneKind, usize, Vec<String>), SimError> {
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
        SceneKind::Slide {
            block,
            target_xy: goal,
        },
        colours[1 + target],
        vec![
            format!("slide the block to the {name} target"),
            format!("push the block until it is sitting on top of the {name} target"),
            format!("slide the block onto the {name} square"),
        ],
    ))
}

fn build_stack(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<(SceneKind, usize, Vec<String>), SimError> {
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
        SceneKind::Stack {
            blocks: [blocks[0].0, blocks[1].0],
            platform: DVec3::new(platform.x, platform.y, top),
        },
        colours[0],
        vec![
            format!("stack 2 {name} blocks on the green platform"),
            format!("place 2 of the {name} cubes on top of each other on the platform"),
            format!("build a tower of 2 {name} blocks on the platform"),
        ],
    ))
}

fn build_destack(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
) -> Result<(SceneKind, usize, Vec<String>), SimError> {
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
        SceneKind::Destack {
            stack: [stack[0], stack[1], stack[2]],
        },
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

const DRAWER_DEPTH: f64 = 0.22;
const DRAWER_WIDTH: f64 = 0.26;
const DRAWER_HEIGHT: f64 = 0.075;
const DRAWER_NAMES: [&str; 3] = ["bottom", "middle", "top"];
/// How far a knob's centre stands out of its drawer's front, metres.
const KNOB_OUT: f64 = 0.06;
/// Sideways step between the knobs of neighbouring drawers, metres.
const KNOB_STEP: f64 = 0.1;

fn build_drawers(
    world: &mut World,
    rng: &mut SimRng,
    plan: &mut Plan,
    with_item: bool,
) -> Result<(SceneKind, usize, Vec<String>), SimError> {
    let target = rng.below(3);
    // Turned 35 to 55 degrees to one side, so that the front camera sees the drawer fronts.
    let side = if rng.below(2) == 0 { -1.0 } else { 1.0 };
    let yaw = side * rng.uniform(0.6, 0.95);
    let centre = DVec3::new(rng.uniform(0.62, 0.68), rng.uniform(-0.12, 0.12), T);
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
    let mut item = None;
    if with_item {
        // The block sits on the table beside the chest, on the side the drawers do not open to.
        let side = if out.y > 0.0 { -1.0 } else { 1.0 };
        let spot = DVec3::new(
            rng.uniform(0.36, 0.46),
            centre.y + side * rng.uniform(0.25, 0.31),
            T + CUBE_HALF,
        );
        let c = rng.below(PALETTE.len());
        let block_yaw = rng.uniform(-0.5, 0.5);
        item = Some(world.insert_object(cube(
            &format!("{} block", colour_name(c)),
            colour(c),
            spot,
            block_yaw,
        ))?);
        // Into the tray's part that is out of the chest, just above its floor.
        let drawer_pose = Pose::new(
            handles[target].translation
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
    } else {
        plan.hold(8, true);
    }
    let name = DRAWER_NAMES[target];
    let descriptions = if with_item {
        vec![
            format!("put the item in the {name} drawer"),
            format!("open the {name} drawer and place the block inside it"),
            format!("put the block away in the {name} drawer"),
        ]
    } else {
        vec![
            format!("open the {name} drawer"),
            format!("grip the {name} handle and pull the {name} drawer open"),
            format!("slide the {name} drawer open"),
        ]
    };
    Ok((
        SceneKind::Drawer {
            drawers,
            sliders,
            target,
            item,
        },
        target,
        descriptions,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_has_phrasings_a_plan_that_fits_and_a_reproducible_scene() {
        for task in Task::ALL {
            for seed in [0, 1, 2] {
                let mut a = World::builder().build().unwrap();
                let scene = Scene::build(task, &mut a, seed).unwrap();
                assert!(scene.descriptions.len() >= 2, "{task}");
                let plan: usize = scene.keyframes().iter().map(|k| k.ticks).sum();
                assert!(
                    plan < scene.step_limit,
                    "{task}: plan {plan} vs limit {}",
                    scene.step_limit
                );
                assert!(
                    !scene.success(&a).unwrap(),
                    "{task} seed {seed} starts solved"
                );
                let mut b = World::builder().build().unwrap();
                let again = Scene::build(task, &mut b, seed).unwrap();
                assert_eq!(scene.descriptions, again.descriptions);
                assert_eq!(a.objects().len(), b.objects().len());
                for i in 0..a.objects().len() {
                    let h = ObjectHandle(i);
                    assert_eq!(a.object_pose(h).unwrap(), b.object_pose(h).unwrap());
                }
            }
        }
    }

    #[test]
    fn seeds_vary_the_scene_and_the_wording() {
        let words: std::collections::BTreeSet<String> = (0..12)
            .map(|seed| {
                let mut w = World::builder().build().unwrap();
                Scene::build(Task::PickAndLift, &mut w, seed)
                    .unwrap()
                    .descriptions[0]
                    .clone()
            })
            .collect();
        assert!(words.len() >= 4, "{words:?}");
        assert!(words
            .iter()
            .all(|d| PALETTE.iter().any(|(name, _)| d.contains(name))));
    }

    #[test]
    fn task_names_round_trip() {
        for task in Task::ALL {
            assert_eq!(task.name().parse::<Task>().unwrap(), task);
        }
        let err = "open_door".parse::<Task>().unwrap_err();
        assert!(err.to_string().contains("open_door"));
    }
}
