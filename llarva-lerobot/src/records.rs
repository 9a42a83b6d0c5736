//! An episode's frames as LLARVA records: the mapping from LeRobot's columns to the
//! instruction and the answer.
//!
//! For frame `t` of an episode with `n` actions from it on:
//! - the image is the camera's frame `t`;
//! - the instruction's robot and control mode are the caller's ([`RecordOptions`]), its task
//!   the row's task (its `task_index` in the tasks table: the episode's task, in every dataset
//!   LeRobot records), its history the last `h` rows of `observation.state`, the current one
//!   last, padded with zero vectors before the episode's first frame as the LLARVA release
//!   does;
//! - the answer is the `n` actions of rows `t..t + n` of `action` (LeRobot's `action` at a row
//!   is the command given at that frame), and no visual trace: a LeRobot dataset has no
//!   camera calibration to project the end-effector with, and the grammar accepts an answer
//!   without one (the instruction then does not ask for it).
//!
//! Frames with fewer than `n` actions from them on make no record, as in `llarva demos`.

use llarva_prompt::{ControlPhrase, Format, Instruction, Record, RecordId, Response};

use crate::dataset::Dataset;
use crate::error::{LeRobotError, Result};
use crate::frame::Frame;
use crate::meta::Episode;

/// How frames become records.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordOptions {
    /// The robot's name in the instruction (`llarva data import --robot`).
    pub robot: String,
    /// The control mode in the instruction (`--control`).
    pub control: ControlPhrase,
    /// States in the history (h).
    pub history: usize,
    /// Actions in the answer (n).
    pub steps: usize,
    /// Numbers and order of the texts.
    pub format: Format,
}

impl RecordOptions {
    /// The options for `dataset`: the robot given, else the dataset's `robot_type`; the
    /// control mode given, else absolute joint positions (what LeRobot's arms record as
    /// `action`: the leader arm's joint targets); h = 5 and n = 1, the paper's RLBench
    /// setting.
    ///
    /// ```
    /// use llarva_lerobot::{records::RecordOptions, Dataset};
    /// use llarva_prompt::ControlPhrase;
    /// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot-0.4.4/image");
    /// let options = RecordOptions::for_dataset(&Dataset::open(dir)?, None, None)?;
    /// assert_eq!(options.robot, "synthetic");
    /// assert_eq!(options.control, ControlPhrase::AbsoluteJointPosition);
    /// # Ok::<(), llarva_lerobot::LeRobotError>(())
    /// ```
    ///
    /// # Errors
    /// [`LeRobotError::Invalid`] when no robot is given and the dataset names none.
    pub fn for_dataset(
        dataset: &Dataset,
        robot: Option<&str>,
        control: Option<&str>,
    ) -> Result<RecordOptions> {
        let robot = match robot.or(dataset.info().robot_type.as_deref()) {
            Some(robot) => robot.trim().to_string(),
            None => {
                return Err(LeRobotError::invalid(
                    &dataset.root().join("meta/info.json"),
                    None,
                    "the dataset names no robot_type: say which robot it is (--robot)",
                ))
            }
        };
        Ok(RecordOptions {
            robot,
            control: control.map_or(
                ControlPhrase::AbsoluteJointPosition,
                ControlPhrase::from_text,
            ),
            history: 5,
            steps: 1,
            format: Format::default(),
        })
    }
}

/// The records of one episode's `frames` (as [`Dataset::read_episode`] gives them, in
/// order), the image of frame `t` named `image(t)`, ids `episode_{e}_{t}`; and how many
/// frames made none (fewer than n actions after them).
///
/// Every record is parsed back as a reader will ([`Record::to_sample`]), so a task text that
/// the instruction grammar cannot hold (one holding `", and the previous `) is an error here,
/// not a bad record in the written dataset.
///
/// # Errors
/// [`LeRobotError::Invalid`] naming the episode and frame whose record does not read back,
/// or whose task index is not in the tasks table; [`LeRobotError::Shape`] when h or n is 0.
pub fn episode_records(
    dataset: &Dataset,
    episode: &Episode,
    frames: &[Frame],
    image: impl Fn(usize) -> String,
    options: &RecordOptions,
) -> Result<(Vec<Record>, usize)> {
    let at = || dataset.root().to_path_buf();
    if options.history == 0 || options.steps == 0 {
        return Err(LeRobotError::shape(
            &at(),
            Some(episode.index),
            format!(
                "the history h ({}) and the steps n ({}) must be at least 1",
                options.history, options.steps
            ),
        ));
    }
    let width = frames.first().map_or(0, |f| f.state.len());
    let mut records = Vec::with_capacity(frames.len());
    let mut skipped = 0;
    for (t, frame) in frames.iter().enumerate() {
        if t + options.steps > frames.len() {
            skipped += 1;
            continue;
        }
        let task = dataset.task(frame.task_index).ok_or_else(|| {
            LeRobotError::invalid(
                &at(),
                Some(episode.index),
                format!(
                    "frame {t}: task_index {} is not in the tasks table",
                    frame.task_index
                ),
            )
        })?;
        let history = (0..options.history)
            .map(|i| {
                // Position i of the window is frame t + 1 - h + i.
                (t + 1 + i)
                    .checked_sub(options.history)
                    .map_or_else(|| vec![0.0; width], |k| frames[k].state.clone())
            })
            .collect();
        let instruction = Instruction {
            robot: options.robot.clone(),
            control: options.control.clone(),
            task: task.to_string(),
            history,
            horizon: Some(options.steps),
            ask_trace: false,
        };
        let response = Response {
            trace: None,
            actions: frames[t..t + options.steps]
                .iter()
                .map(|f| f.action.clone())
                .collect(),
        };
        let record = Record::new(
            RecordId::Text(format!("episode_{}_{t}", episode.index)),
            Some(image(t)),
            &instruction,
            &response,
            &options.format,
        );
        let read_back = record.to_sample().map_err(|e| {
            LeRobotError::invalid(
                &at(),
                Some(episode.index),
                format!("frame {t}: its record does not read back: {e}"),
            )
        })?;
        if read_back.instruction.task != instruction.task
            || read_back.instruction.robot != instruction.robot
        {
            return Err(LeRobotError::invalid(
                &at(),
                Some(episode.index),
                format!(
                    "frame {t}: the robot {:?} or the task {:?} does not survive the instruction's text",
                    instruction.robot, instruction.task
                ),
            ));
        }
        records.push(record);
    }
    Ok((records, skipped))
}
