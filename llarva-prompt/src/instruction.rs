//! The instruction: robot, control mode, task, previous states, and what to predict.
//!
//! The canonical text is the paper's template, which [`Instruction`]'s `Display` writes:
//!
//! ```text
//! You are a Franka robot using joint velocity control. The task is "open the top drawer", and
//! the previous 5 steps are [[...], ...]. Can you predict the trajectory of the end-effector and
//! the action of the next 1 steps?
//! ```
//!
//! The parser reads that and the phrasings of the public LLARVA release, which drifted between
//! its scripts (see [`Instruction::parse`]).

use std::fmt::{self, Write};

use crate::error::{Grammar, PromptError, Result};
use crate::format::Format;
use crate::grammar::{count, end, fail, list_of_lists, lit, to_prompt_error, ws, Res};

/// How the robot is commanded, as an instruction writes it: the `[M]` of the template.
///
/// This is text with a meaning, not a mode anything runs: the simulator's own type is
/// `llarva_sim::ControlMode`, and `llarva_bridge::control` converts between the two. The five
/// modes LLARVA's data uses and the keyframe mode of llarva-rs's simulator have variants; any
/// other text is kept verbatim in
/// [`ControlPhrase::Other`], so that a dataset with a new mode still loads and prints unchanged.
///
/// ```
/// use llarva_prompt::ControlPhrase;
/// assert_eq!(ControlPhrase::from_text("joint velocity"), ControlPhrase::JointVelocity);
/// assert_eq!(ControlPhrase::from_text("delta end effector"), ControlPhrase::DeltaEndEffector);
/// assert_eq!(ControlPhrase::from_text("joint").as_str(), "joint");
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(into = "String", from = "String")]
pub enum ControlPhrase {
    /// Joint velocities (rad/s), as RLBench's joint-velocity action mode.
    JointVelocity,
    /// Changes of joint position (rad) per step.
    DeltaJointPosition,
    /// Absolute joint positions (rad).
    AbsoluteJointPosition,
    /// Changes of the end-effector pose per step.
    DeltaEndEffector,
    /// Absolute end-effector poses.
    AbsoluteEndEffector,
    /// End-effector keyframes: each action is the next pose the gripper is to reach (the
    /// next-best-pose interface of PerAct), reached by a motion planner over many control
    /// ticks; "the next n steps" are the next n keyframes.
    EndEffectorKeyframe,
    /// Any other mode, kept as written (the release's RLBench files say `joint`). The parser
    /// drops a leading `the`, so text starting with `the ` does not round-trip.
    Other(String),
}

impl ControlPhrase {
    /// The canonical text of the mode, as the template writes it before `control`.
    ///
    /// ```
    /// use llarva_prompt::ControlPhrase;
    /// assert_eq!(ControlPhrase::DeltaEndEffector.as_str(), "delta end-effector");
    /// ```
    pub fn as_str(&self) -> &str {
        match self {
            ControlPhrase::JointVelocity => "joint velocity",
            ControlPhrase::DeltaJointPosition => "delta joint position",
            ControlPhrase::AbsoluteJointPosition => "absolute joint position",
            ControlPhrase::DeltaEndEffector => "delta end-effector",
            ControlPhrase::AbsoluteEndEffector => "absolute end-effector",
            ControlPhrase::EndEffectorKeyframe => "end-effector keyframe",
            ControlPhrase::Other(text) => text,
        }
    }

    /// Reads a mode's text. Case, hyphens versus spaces, `eef` for end-effector and the words
    /// `position`/`pose` are not significant for the six known modes (`keyframe eef` and
    /// `eef keyframe` are the same); other text becomes
    /// [`ControlPhrase::Other`] verbatim.
    ///
    /// ```
    /// use llarva_prompt::ControlPhrase;
    /// assert_eq!(ControlPhrase::from_text("Absolute EEF pose"), ControlPhrase::AbsoluteEndEffector);
    /// assert_eq!(ControlPhrase::from_text("torque"), ControlPhrase::Other("torque".into()));
    /// ```
    pub fn from_text(text: &str) -> ControlPhrase {
        let normal = text.trim().to_ascii_lowercase().replace(['-', '_'], " ");
        let words: Vec<&str> = normal.split_whitespace().collect();
        let key = words.join(" ");
        let key = key
            .replace("end effector", "eef")
            .replace(" pose", "")
            .replace(" position", "");
        match key.as_str() {
            "joint velocity" => ControlPhrase::JointVelocity,
            "delta joint" => ControlPhrase::DeltaJointPosition,
            "absolute joint" => ControlPhrase::AbsoluteJointPosition,
            "delta eef" => ControlPhrase::DeltaEndEffector,
            "absolute eef" => ControlPhrase::AbsoluteEndEffector,
            "eef keyframe" | "keyframe eef" => ControlPhrase::EndEffectorKeyframe,
            _ => ControlPhrase::Other(text.to_string()),
        }
    }
}

impl From<String> for ControlPhrase {
    fn from(text: String) -> Self {
        ControlPhrase::from_text(&text)
    }
}

impl From<ControlPhrase> for String {
    fn from(mode: ControlPhrase) -> Self {
        mode.as_str().to_string()
    }
}

impl fmt::Display for ControlPhrase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A LLARVA instruction `l_t`: who acts, how, on what, from which states, and what to predict.
///
/// ```
/// use llarva_prompt::{ControlPhrase, Instruction};
///
/// let instruction = Instruction {
///     robot: "Franka".into(),
///     control: ControlPhrase::JointVelocity,
///     task: "open the top drawer".into(),
///     history: vec![vec![0.0, -0.7854], vec![0.01, -0.78]],
///     horizon: Some(1),
///     ask_trace: true,
/// };
/// let text = instruction.to_string();
/// assert_eq!(
///     text,
///     "You are a Franka robot using joint velocity control. The task is \"open the top drawer\", \
///      and the previous 2 steps are [[0.0, -0.7854], [0.01, -0.78]]. Can you predict the \
///      trajectory of the end-effector and the action of the next 1 steps?"
/// );
/// assert_eq!(Instruction::parse(&text).unwrap(), instruction);
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Instruction {
    /// The robot's name, as written (`Franka`, `Sawyer`, `UR5`, `xArm`, `WidowX`, ...).
    pub robot: String,
    /// The control mode.
    pub control: ControlPhrase,
    /// The task in words, without the surrounding quotes.
    pub task: String,
    /// The last `h` proprioceptive states, oldest first (the current one last).
    pub history: Vec<Vec<f64>>,
    /// How many actions to predict (`n`). `None` where the text names no number, as the
    /// release's "the action of the next step" for chunks of 10 to 16 steps; then the answer's
    /// own count stands.
    pub horizon: Option<usize>,
    /// Whether the visual trace of the end-effector is asked for.
    pub ask_trace: bool,
}

impl Instruction {
    /// Parses an instruction in the paper's template or in one of the release's phrasings.
    ///
    /// Accepted, in any combination that keeps the template's order:
    /// - an optional leading `<image>` and white space;
    /// - `You are a`/`an` robot `using` (`the`)? mode `control.`;
    /// - the task in double quotes, or bare up to `, and the previous`;
    /// - `the previous` h (`(including current)`)? `steps are`/`is` followed by a list of lists;
    ///   h in digits or words (`five`), checked against the list's length;
    /// - `. Can you predict` or `, can you predict`, then the targets joined by `and` in either
    ///   order: `the trajectory of the end-effector` (or `trajectories`, `end effector`) and
    ///   (`the`)? `action of the next` (n)? `step`/`steps`, then `?`.
    ///
    /// ```
    /// use llarva_prompt::{ControlPhrase, Instruction};
    /// let release = "You are a Franka robot using the joint control. The task is \"stack 2 red \
    ///     blocks\", and the previous five (including current) steps is [[1.0, 2.0], [0, 0], \
    ///     [0, 0], [0, 0], [0, 0]], can you predict action of the next 1 step?";
    /// let parsed = Instruction::parse(release).unwrap();
    /// assert_eq!(parsed.control, ControlPhrase::Other("joint".into()));
    /// assert_eq!(parsed.history.len(), 5);
    /// assert_eq!(parsed.horizon, Some(1));
    /// assert!(!parsed.ask_trace);
    /// ```
    ///
    /// # Errors
    /// [`PromptError::Parse`] with the byte offset where the text stops matching, and
    /// [`PromptError::HistoryLength`] when h disagrees with the list.
    pub fn parse(text: &str) -> Result<Instruction> {
        match instruction(text) {
            Ok((_, (parsed, stated))) => {
                if let Some(stated) = stated {
                    if stated != parsed.history.len() {
                        return Err(PromptError::HistoryLength {
                            stated,
                            listed: parsed.history.len(),
                        });
                    }
                }
                Ok(parsed)
            }
            Err(err) => Err(to_prompt_error(Grammar::Instruction, text, err)),
        }
    }

    /// The instruction's text with numbers written in `format`.
    ///
    /// ```
    /// use llarva_prompt::{Format, Instruction};
    /// let mut instruction = Instruction::example();
    /// instruction.history = vec![vec![0.123456]];
    /// let format = Format { decimals: 2, ..Format::default() };
    /// assert!(instruction.to_text(&format).contains("[[0.12]]"));
    /// ```
    pub fn to_text(&self, format: &Format) -> String {
        let mut out = String::with_capacity(256 + 10 * self.history.len() * 8);
        // Writing to a String cannot fail.
        let _ = self.write(&mut out, format);
        out
    }

    /// Writes the canonical text, in the grammar's order: intro, control, task, history,
    /// question.
    pub fn write<W: Write>(&self, out: &mut W, format: &Format) -> fmt::Result {
        write!(
            out,
            "You are a {} robot using {} control. The task is \"{}\", and the previous {} steps are ",
            self.robot,
            self.control,
            self.task,
            self.history.len()
        )?;
        format.write_list_of_lists(out, &self.history)?;
        out.write_str(". Can you predict ")?;
        if self.ask_trace {
            out.write_str("the trajectory of the end-effector and ")?;
        }
        match self.horizon {
            Some(n) => write!(out, "the action of the next {n} steps?"),
            None => out.write_str("the action of the next step?"),
        }
    }

    /// Checks that the history is well formed: every state has the same length and every value
    /// is finite.
    ///
    /// ```
    /// use llarva_prompt::{Instruction, PromptError};
    /// let mut instruction = Instruction::example();
    /// instruction.history = vec![vec![0.0, 1.0], vec![0.0]];
    /// assert!(matches!(instruction.check(), Err(PromptError::RaggedHistory { index: 1, .. })));
    /// ```
    ///
    /// # Errors
    /// [`PromptError::RaggedHistory`] or [`PromptError::NonFinite`].
    pub fn check(&self) -> Result<()> {
        check_rows(&self.history, "history")
    }

    /// A small valid instruction, for examples and tests.
    ///
    /// ```
    /// use llarva_prompt::Instruction;
    /// let instruction = Instruction::example();
    /// assert_eq!(Instruction::parse(&instruction.to_string()).unwrap(), instruction);
    /// ```
    pub fn example() -> Instruction {
        Instruction {
            robot: "Franka".into(),
            control: ControlPhrase::JointVelocity,
            task: "open the top drawer".into(),
            history: vec![vec![0.0; 7]; 5],
            horizon: Some(1),
            ask_trace: true,
        }
    }
}

/// Checks that `rows` all have row 0's length and hold only finite values.
pub(crate) fn check_rows(rows: &[Vec<f64>], field: &'static str) -> Result<()> {
    let expected = rows.first().map_or(0, Vec::len);
    for (index, row) in rows.iter().enumerate() {
        if row.len() != expected {
            return Err(match field {
                "history" => PromptError::RaggedHistory {
                    index,
                    expected,
                    found: row.len(),
                },
                _ => PromptError::ActionDimension {
                    index,
                    expected,
                    found: row.len(),
                },
            });
        }
        if let Some(column) = row.iter().position(|v| !v.is_finite()) {
            return Err(PromptError::NonFinite {
                field,
                location: format!("[{index}, {column}]"),
                value: row[column],
            });
        }
    }
    Ok(())
}

impl fmt::Display for Instruction {
    /// The canonical template with the default [`Format`] (4 decimals).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.write(f, &Format::default())
    }
}

impl std::str::FromStr for Instruction {
    type Err = PromptError;

    fn from_str(s: &str) -> Result<Self> {
        Instruction::parse(s)
    }
}

/// instruction := image_tag? intro control task history question end
///
/// Returns the instruction and the stated h (checked by the caller).
fn instruction(input: &str) -> Res<'_, (Instruction, Option<usize>)> {
    let (input, ()) = image_tag(input)?;
    let (input, robot) = intro(input)?;
    let (input, control) = control(input)?;
    let (input, task) = task(input)?;
    let (input, (stated, history)) = history(input)?;
    let (input, (ask_trace, horizon)) = question(input)?;
    let (input, ()) = end(input)?;
    Ok((
        input,
        (
            Instruction {
                robot: robot.to_string(),
                control,
                task: task.to_string(),
                history,
                horizon,
                ask_trace,
            },
            stated,
        ),
    ))
}

/// image_tag := ws (`<image>` ws)?
fn image_tag(input: &str) -> Res<'_, ()> {
    let (input, ()) = ws(input)?;
    match input.strip_prefix("<image>") {
        Some(rest) => ws(rest),
        None => Ok((input, ())),
    }
}

/// intro := `You are a` | `You are an`, robot, ` robot using `
fn intro(input: &str) -> Res<'_, &str> {
    let (input, _) = lit("You are ")(input)?;
    let input = match input.strip_prefix("an ") {
        Some(rest) => rest,
        None => lit("a ")(input)?.0,
    };
    match input.find(" robot using ") {
        Some(at) if at > 0 => Ok((&input[at + " robot using ".len()..], &input[..at])),
        _ => fail(input, "a robot name followed by ` robot using `"),
    }
}

/// control := (`the `)? mode ` control.`
fn control(input: &str) -> Res<'_, ControlPhrase> {
    // Every leading `the`, so that what the printer writes back parses to the same mode.
    let mut input = input;
    while let Some(rest) = input.strip_prefix("the ") {
        input = rest;
    }
    match input.find(" control.") {
        Some(at) if at > 0 => Ok((
            &input[at + " control.".len()..],
            ControlPhrase::from_text(&input[..at]),
        )),
        _ => fail(input, "a control mode followed by ` control.`"),
    }
}

/// task := ` The task is ` (`"` text `"` | text) `, and the previous `
fn task(input: &str) -> Res<'_, &str> {
    let (input, _) = lit(" The task is ")(input)?;
    const QUOTED_END: &str = "\", and the previous ";
    const BARE_END: &str = ", and the previous ";
    if let Some(quoted) = input.strip_prefix('"') {
        if let Some(at) = quoted.find(QUOTED_END) {
            return Ok((&quoted[at + QUOTED_END.len()..], &quoted[..at]));
        }
    }
    match input.find(BARE_END) {
        Some(at) => Ok((&input[at + BARE_END.len()..], &input[..at])),
        None => fail(input, "the task followed by `, and the previous`"),
    }
}

/// history := h (` (including current)`)? ` steps` (` are ` | ` is `) list_of_lists
fn history(input: &str) -> Res<'_, (Option<usize>, Vec<Vec<f64>>)> {
    let (input, stated) = count(input)?;
    let input = input.strip_prefix(" (including current)").unwrap_or(input);
    let (input, _) = lit(" steps")(input)?;
    let input = match input.strip_prefix(" are ") {
        Some(rest) => rest,
        None => lit(" is ")(input)?.0,
    };
    let (input, rows) = list_of_lists(input)?;
    Ok((input, (Some(stated), rows)))
}

/// question := (`.` | `,`) ` ` (`Can` | `can`) ` you predict ` target (` and ` target)? `?`
///
/// Returns (trace asked, horizon).
fn question(input: &str) -> Res<'_, (bool, Option<usize>)> {
    let input = match input.strip_prefix(['.', ',']) {
        Some(rest) => rest,
        None => return fail(input, "`.` or `,` after the previous steps"),
    };
    let (input, ()) = ws(input)?;
    let input = match input.strip_prefix("Can") {
        Some(rest) => rest,
        None => lit("can")(input)?.0,
    };
    let (mut input, _) = lit(" you predict ")(input)?;
    let mut ask_trace = false;
    let mut horizon: Option<Option<usize>> = None;
    loop {
        let (rest, target) = target(input)?;
        match target {
            Target::Trace if !ask_trace => ask_trace = true,
            Target::Actions(n) if horizon.is_none() => horizon = Some(n),
            _ => return fail(input, "each target asked for once"),
        }
        if let Some(rest) = rest.strip_prefix(" and ") {
            input = rest;
            continue;
        }
        let (rest, _) = lit("?")(rest)?;
        return match horizon {
            Some(n) => Ok((rest, (ask_trace, n))),
            None => fail(input, "a question that asks for the next action"),
        };
    }
}

enum Target {
    Trace,
    Actions(Option<usize>),
}

/// target := trace_target | action_target
fn target(input: &str) -> Res<'_, Target> {
    match trace_target(input) {
        Ok((rest, ())) => Ok((rest, Target::Trace)),
        Err(nom::Err::Error(trace_err)) => match action_target(input) {
            Ok((rest, n)) => Ok((rest, Target::Actions(n))),
            Err(nom::Err::Error(action_err)) => {
                use nom::error::ParseError;
                Err(nom::Err::Error(trace_err.or(action_err)))
            }
            Err(other) => Err(other),
        },
        Err(other) => Err(other),
    }
}

/// trace_target := `the ` (`trajectory` | `trajectories`) ` of the end` (`-` | ` `) `effector`
fn trace_target(input: &str) -> Res<'_, ()> {
    let (input, _) = lit("the ")(input)?;
    let input = match input.strip_prefix("trajectories") {
        Some(rest) => rest,
        None => lit("trajectory")(input)?.0,
    };
    let (input, _) = lit(" of the end")(input)?;
    let input = match input.strip_prefix(['-', ' ']) {
        Some(rest) => rest,
        None => return fail(input, "`end-effector`"),
    };
    let (input, _) = lit("effector")(input)?;
    Ok((input, ()))
}

/// action_target := (`the `)? `action of the next ` (n ` `)? (`steps` | `step`)
fn action_target(input: &str) -> Res<'_, Option<usize>> {
    let input = input.strip_prefix("the ").unwrap_or(input);
    let (input, _) = lit("action")(input)?;
    let input = input.strip_prefix('s').unwrap_or(input);
    let (input, _) = lit(" of the next ")(input)?;
    let (input, n) = match count(input) {
        Ok((rest, n)) => (lit(" ")(rest)?.0, Some(n)),
        Err(_) => (input, None),
    };
    let input = match input.strip_prefix("steps") {
        Some(rest) => rest,
        None => lit("step")(input)?.0,
    };
    Ok((input, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    const ZEROS: &str = "[[0, 0, 0, 0, 0, 0, 0], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7], \
        [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7], \
        [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]]";

    fn release(tail: &str) -> String {
        format!(
            "You are a Franka robot using the joint control. The task is \"open the top drawer\", \
             and the previous five (including current) steps {tail}"
        )
    }

    #[test]
    fn paper_template() {
        let text = format!(
            "<image>\nYou are a Franka robot using joint velocity control. The task is \"push the \
             maroon button, then push the green button\", and the previous 5 steps are {ZEROS}. \
             Can you predict the trajectory of the end-effector and the action of the next 1 steps?"
        );
        let parsed = Instruction::parse(&text).unwrap();
        assert_eq!(parsed.robot, "Franka");
        assert_eq!(parsed.control, ControlPhrase::JointVelocity);
        assert_eq!(
            parsed.task,
            "push the maroon button, then push the green button"
        );
        assert_eq!(parsed.history.len(), 5);
        assert_eq!(parsed.horizon, Some(1));
        assert!(parsed.ask_trace);
    }

    #[test]
    fn release_rlbench_finetune_phrasing() {
        // "steps are [...]. Can you predict action of the next 1 step?"
        let text = format!(
            "<image>\n{}",
            release(&format!(
                "are {ZEROS}. Can you predict action of the next 1 step?"
            ))
        );
        let parsed = Instruction::parse(&text).unwrap();
        assert_eq!(parsed.control, ControlPhrase::Other("joint".into()));
        assert_eq!(parsed.horizon, Some(1));
        assert!(!parsed.ask_trace);
        assert_eq!(parsed.history[0], vec![0.0; 7]);
    }

    #[test]
    fn release_rlbench_eval_phrasing() {
        // "steps is [...], can you predict action of the next 1 step?" without <image>.
        let text = release(&format!(
            "is {ZEROS}, can you predict action of the next 1 step?"
        ));
        let parsed = Instruction::parse(&text).unwrap();
        assert_eq!(parsed.horizon, Some(1));
        assert!(!parsed.ask_trace);
    }

    #[test]
    fn release_oxe_phrasing_has_no_horizon() {
        let text = format!(
            "<image>\nYou are a WidowX robot using the delta end effector control. The task is \
             \"open the top drawer\", and the previous five (including current) steps is {ZEROS}, \
             can you predict the action of the next step and the trajectories of the end effector?"
        );
        let parsed = Instruction::parse(&text).unwrap();
        assert_eq!(parsed.robot, "WidowX");
        assert_eq!(parsed.control, ControlPhrase::DeltaEndEffector);
        assert_eq!(parsed.horizon, None);
        assert!(parsed.ask_trace);
    }

    #[test]
    fn release_phrasing_without_number_word() {
        let text = release(&format!(
            "are {ZEROS}. Can you predict the action of the next 16 steps and the trajectory of \
             the end effector?"
        ));
        let parsed = Instruction::parse(&text).unwrap();
        assert_eq!(parsed.horizon, Some(16));
        assert!(parsed.ask_trace);
    }

    #[test]
    fn unquoted_task_and_article_an() {
        let text = "You are an xArm robot using absolute end-effector control. The task is pick \
                    the cube, and the previous 1 steps are [[1.5]]. Can you predict the action \
                    of the next 2 steps?";
        let parsed = Instruction::parse(text).unwrap();
        assert_eq!(parsed.robot, "xArm");
        assert_eq!(parsed.task, "pick the cube");
        assert_eq!(parsed.control, ControlPhrase::AbsoluteEndEffector);
        assert_eq!(parsed.horizon, Some(2));
    }

    #[test]
    fn stated_history_length_is_checked() {
        let text = "You are a Franka robot using joint velocity control. The task is \"x\", and \
                    the previous 3 steps are [[1.0], [2.0]]. Can you predict the action of the \
                    next 1 steps?";
        assert_eq!(
            Instruction::parse(text).unwrap_err(),
            PromptError::HistoryLength {
                stated: 3,
                listed: 2
            }
        );
    }

    #[test]
    fn errors_point_at_the_fault() {
        let good = Instruction::example().to_string();
        let bad = good.replace("the previous 5 steps are", "the previous 5 stops are");
        let err = Instruction::parse(&bad).unwrap_err();
        let at = bad.find(" stops").unwrap();
        assert_eq!(err.offset(), Some(at));
        let message = err.to_string();
        assert!(message.contains("` steps`"), "{message}");
        assert!(message.contains("stops are"), "{message}");

        let truncated = &good[..good.len() - 10];
        assert!(Instruction::parse(truncated).is_err());
        let trailing = format!("{good} extra");
        let err = Instruction::parse(&trailing).unwrap_err();
        assert_eq!(err.offset(), Some(good.len() + 1));
    }

    #[test]
    fn every_control_mode_prints_and_parses() {
        for control in [
            ControlPhrase::JointVelocity,
            ControlPhrase::DeltaJointPosition,
            ControlPhrase::AbsoluteJointPosition,
            ControlPhrase::DeltaEndEffector,
            ControlPhrase::AbsoluteEndEffector,
            ControlPhrase::EndEffectorKeyframe,
            ControlPhrase::Other("joint torque".into()),
        ] {
            let instruction = Instruction {
                control: control.clone(),
                ..Instruction::example()
            };
            let parsed = Instruction::parse(&instruction.to_string()).unwrap();
            assert_eq!(parsed.control, control);
        }
    }

    #[test]
    fn repeated_articles_print_back_the_same() {
        // Found by the fuzzer: "using the the x control" must reach a fixed point at once.
        let text = Instruction::example()
            .to_string()
            .replace("using joint velocity", "using the the x y");
        let parsed = Instruction::parse(&text).unwrap();
        assert_eq!(parsed.control, ControlPhrase::Other("x y".into()));
        let printed = parsed.to_string();
        assert_eq!(Instruction::parse(&printed).unwrap().to_string(), printed);
    }

    #[test]
    fn no_horizon_prints_the_release_question() {
        let instruction = Instruction {
            horizon: None,
            ..Instruction::example()
        };
        let text = instruction.to_string();
        assert!(text.ends_with("and the action of the next step?"), "{text}");
        assert_eq!(Instruction::parse(&text).unwrap(), instruction);
    }
}
