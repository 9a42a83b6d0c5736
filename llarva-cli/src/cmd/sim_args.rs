//! Arguments shared by the commands that drive the simulator.

use anyhow::Context;
use clap::Args;
use llarva_sim::{ControlMode, RobotKind, Task};

/// Which scenes: task(s), robot, control mode.
#[derive(Debug, Clone, Args)]
pub struct SceneArgs {
    /// Task name, a comma-separated list, or `all`.
    #[arg(long, default_value = "all")]
    pub task: String,
    /// The robot: franka or sawyer.
    #[arg(long, default_value = "franka")]
    pub robot: String,
    /// The control mode the policy writes: "joint velocity", "delta joint position",
    /// "delta end-effector", "joint position", or "keyframe" (end-effector keyframes: each
    /// action is the next gripper pose, reached by the simulator's planner). By default the
    /// one a model was trained for (`eval --policy model`), else "joint velocity".
    #[arg(long)]
    pub control: Option<String>,
}

impl SceneArgs {
    /// The tasks asked for, in suite order for `all`.
    pub fn tasks(&self) -> anyhow::Result<Vec<Task>> {
        Task::parse_list(&self.task).with_context(|| format!("--task {:?}", self.task))
    }

    /// The robot asked for.
    pub fn robot(&self) -> anyhow::Result<RobotKind> {
        self.robot
            .parse()
            .with_context(|| format!("--robot {:?}", self.robot))
    }

    /// The control mode asked for, else `default`.
    pub fn control_or(&self, default: ControlMode) -> anyhow::Result<ControlMode> {
        match &self.control {
            None => Ok(default),
            Some(text) => text.parse().with_context(|| format!("--control {text:?}")),
        }
    }

    /// The control mode asked for, else joint velocity.
    pub fn control(&self) -> anyhow::Result<ControlMode> {
        self.control_or(ControlMode::JointVelocity)
    }
}

/// A progress bar for `total` items of `what`, with rate and ETA; hidden when stderr is not a
/// terminal or `quiet` is set, so logs and `--json` output stay clean.
pub fn progress(total: u64, what: &str, quiet: bool) -> indicatif::ProgressBar {
    if quiet {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(total);
    let template = format!(
        "{{spinner}} {what} {{bar:30}} {{pos}}/{{len}} [{{elapsed_precise}} < {{eta}}, {{per_sec}}] {{msg}}"
    );
    if let Ok(style) = indicatif::ProgressStyle::with_template(&template) {
        bar.set_style(style);
    }
    bar
}
