//! The task suite, in the spirit of RLBench: scenes with seeded randomization, language
//! variations, success conditions on object positions and joint values, step limits, and the
//! keyframes the scripted expert follows.
//!
//! Every task builds its scene into a fresh [`World`] from a seed with [`Scene::build`]; the same
//! seed gives the same scene. Success conditions are documented on each [`Task`] variant.
//!
//! This file holds what the tasks share: the [`Task`] table (names, step limits), the
//! [`Scene`] that dispatches to the task's own module, the expert's keyframe planner, the
//! palette and the placement helpers. Each task's module (`reach_target`, `pick_and_lift`, ...)
//! holds its scene, its keyframes, its phrasings and its success test, and nothing else.

use std::f64::consts::{FRAC_PI_2, PI};

use glam::{DQuat, DVec3};
use serde::{Deserialize, Serialize};

use crate::world::{
    BodyKind, ObjectBuilder, ObjectHandle, ObjectJointHandle, Rgb, Shape, SliderSpec,
};
use crate::{Pose, SimError, SimRng, World, TABLE_TOP_Z_M};

mod destack;
mod open_drawer;
mod pick_and_lift;
mod push_buttons;
mod put_in_drawer;
mod reach_target;
mod slide_block;
mod stack_blocks;

use destack::Destack;
use open_drawer::OpenDrawer;
use pick_and_lift::PickAndLift;
use push_buttons::PushButtons;
use put_in_drawer::PutInDrawer;
use reach_target::ReachTarget;
use slide_block::SlideBlock;
use stack_blocks::StackBlocks;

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

    /// Keyframes before an episode in keyframe control
    /// ([`ControlMode::EndEffectorKeyframe`](crate::ControlMode::EndEffectorKeyframe)) counts as
    /// failed: half as many again as the scripted expert uses at most (and at least three
    /// more), so that a policy may correct a keyframe or two.
    pub fn keyframe_limit(self) -> usize {
        match self {
            Task::ReachTarget => 5,
            Task::PickAndLift => 10,
            Task::PushButtons => 16,
            Task::SlideBlock => 10,
            Task::StackBlocks => 24,
            Task::Destack => 12,
            Task::OpenDrawer => 10,
            Task::PutInDrawer => 24,
        }
    }

    /// Actions before an episode in `control` counts as failed: [`Task::keyframe_limit`] in
    /// keyframe control, else [`Task::step_limit`].
    ///
    /// ```
    /// use llarva_sim::{ControlMode, Task};
    ///
    /// assert_eq!(Task::ReachTarget.action_limit(ControlMode::EndEffectorKeyframe), 5);
    /// assert_eq!(Task::ReachTarget.action_limit(ControlMode::JointVelocity), 100);
    /// ```
    pub fn action_limit(self, control: crate::ControlMode) -> usize {
        if control.is_keyframe() {
            self.keyframe_limit()
        } else {
            self.step_limit()
        }
    }

    /// The task's stages before success, in the order the expert passes them: what an
    /// evaluation counts per episode ([`Scene::stages_reached`]) to say where a failed episode
    /// stopped. Reach_target has none.
    ///
    /// ```
    /// use llarva_sim::Task;
    ///
    /// assert_eq!(Task::PutInDrawer.stages(), ["drawer open", "block held"]);
    /// assert!(Task::ReachTarget.stages().is_empty());
    /// ```
    pub fn stages(self) -> &'static [&'static str] {
        match self {
            Task::ReachTarget => &[],
            Task::PickAndLift => &["block held"],
            Task::PushButtons => &["first button first"],
            Task::SlideBlock => &["block pushed 2 cm", "block within 8 cm"],
            Task::StackBlocks => &[
                "first block held",
                "first block on platform",
                "second block held",
            ],
            Task::Destack => &["top block held"],
            Task::OpenDrawer => &["drawer out 3 cm"],
            Task::PutInDrawer => &["drawer open", "block held"],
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

impl Task {
    /// The tasks a command line names: `all` (every task, in suite order), or a
    /// comma-separated list of names.
    ///
    /// ```
    /// use llarva_sim::Task;
    /// assert_eq!(Task::parse_list("all")?, Task::ALL.to_vec());
    /// assert_eq!(Task::parse_list("destack, open_drawer")?, [Task::Destack, Task::OpenDrawer]);
    /// assert!(Task::parse_list("destack,destack").is_err());
    /// # Ok::<(), llarva_sim::SimError>(())
    /// ```
    ///
    /// # Errors
    /// [`SimError::UnknownName`] for a name that is no task; [`SimError::DuplicateTask`] for a
    /// task named twice (it would count its scenes twice).
    pub fn parse_list(list: &str) -> Result<Vec<Task>, SimError> {
        if list.trim() == "all" {
            return Ok(Task::ALL.to_vec());
        }
        let mut tasks: Vec<Task> = Vec::new();
        for name in list.split(',') {
            let task: Task = name.trim().parse()?;
            if tasks.contains(&task) {
                return Err(SimError::DuplicateTask(task.name()));
            }
            tasks.push(task);
        }
        Ok(tasks)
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

/// What a task's module does once its scene is built: follow the episode and judge it.
trait TaskScene {
    /// Records what happened this tick (button presses).
    fn update(&mut self, _world: &World) -> Result<(), SimError> {
        Ok(())
    }

    /// Whether the task is done, by the condition documented on its [`Task`] variant.
    fn success(&self, world: &World) -> Result<bool, SimError>;

    /// Whether stage `stage` of [`Task::stages`] holds now (asked only once the stages before
    /// it were reached).
    fn stage_holds(&self, _stage: usize, _world: &World) -> Result<bool, SimError> {
        Ok(false)
    }

    /// Buttons pressed so far, in order (push_buttons only).
    fn pressed(&self) -> &[usize] {
        &[]
    }
}

/// Per-task handles and targets, each defined in its task's module.
#[derive(Debug, Clone)]
enum SceneKind {
    ReachTarget(ReachTarget),
    PickAndLift(PickAndLift),
    PushButtons(PushButtons),
    SlideBlock(SlideBlock),
    StackBlocks(StackBlocks),
    Destack(Destack),
    OpenDrawer(OpenDrawer),
    PutInDrawer(PutInDrawer),
}

impl SceneKind {
    fn task(&self) -> &dyn TaskScene {
        match self {
            SceneKind::ReachTarget(s) => s,
            SceneKind::PickAndLift(s) => s,
            SceneKind::PushButtons(s) => s,
            SceneKind::SlideBlock(s) => s,
            SceneKind::StackBlocks(s) => s,
            SceneKind::Destack(s) => s,
            SceneKind::OpenDrawer(s) => s,
            SceneKind::PutInDrawer(s) => s,
        }
    }

    fn task_mut(&mut self) -> &mut dyn TaskScene {
        match self {
            SceneKind::ReachTarget(s) => s,
            SceneKind::PickAndLift(s) => s,
            SceneKind::PushButtons(s) => s,
            SceneKind::SlideBlock(s) => s,
            SceneKind::StackBlocks(s) => s,
            SceneKind::Destack(s) => s,
            SceneKind::OpenDrawer(s) => s,
            SceneKind::PutInDrawer(s) => s,
        }
    }
}

/// What a task's builder returns: its state, the variation and the phrasings.
type Built = (SceneKind, usize, Vec<String>);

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
    stages_reached: usize,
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

/// A point's projection on the table plane (z = 0).
fn flat(v: DVec3) -> DVec3 {
    DVec3::new(v.x, v.y, 0.0)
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
            Task::ReachTarget => reach_target::build(world, &mut rng, &mut plan)?,
            Task::PickAndLift => pick_and_lift::build(world, &mut rng, &mut plan)?,
            Task::PushButtons => push_buttons::build(world, &mut rng, &mut plan)?,
            Task::SlideBlock => slide_block::build(world, &mut rng, &mut plan)?,
            Task::StackBlocks => stack_blocks::build(world, &mut rng, &mut plan)?,
            Task::Destack => destack::build(world, &mut rng, &mut plan)?,
            Task::OpenDrawer => open_drawer::build(world, &mut rng, &mut plan)?,
            Task::PutInDrawer => put_in_drawer::build(world, &mut rng, &mut plan)?,
        };
        Ok(Scene {
            task,
            seed,
            variation,
            descriptions,
            step_limit: task.step_limit(),
            kind,
            keyframes: plan.frames,
            stages_reached: 0,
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
        self.kind.task().pressed()
    }

    /// Records what happened this tick (button presses, stages reached); [`crate::Env`] calls
    /// it every step.
    pub fn update(&mut self, world: &World) -> Result<(), SimError> {
        self.kind.task_mut().update(world)?;
        let stages = self.task.stages().len();
        while self.stages_reached < stages
            && self.kind.task().stage_holds(self.stages_reached, world)?
        {
            self.stages_reached += 1;
        }
        Ok(())
    }

    /// How many of [`Task::stages`] the episode has reached so far, in order: stage k counts
    /// once it held at some tick after stages 0 to k - 1 had.
    pub fn stages_reached(&self) -> usize {
        self.stages_reached
    }

    /// Whether the task is done, by the condition documented on its [`Task`] variant.
    pub fn success(&self, world: &World) -> Result<bool, SimError> {
        self.kind.task().success(world)
    }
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
