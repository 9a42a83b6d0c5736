//! The answer: the visual trace `P_{t:N}` and the next actions `A_{t:t+n-1}`.
//!
//! The canonical text, which [`Response`]'s `Display` writes:
//!
//! ```text
//! The trajectory: [[64, 90], [66, 88], ...]. The next action step: [0.01, -0.02, ..., 1.0]
//! ```
//!
//! A chunk of n > 1 actions is a list of lists. [`Format::order`] puts the actions first instead.

use std::fmt::{self, Write};

use crate::error::{Grammar, PromptError, Result};
use crate::format::{AnswerOrder, Format};
use crate::grammar::{action_block, end, fail, lit, to_prompt_error, trace, ws, Res};
use crate::instruction::{check_rows, Instruction};

/// A trace point in integer pixels of the input image: `x` to the right, `y` down, from the
/// top-left corner.
///
/// ```
/// use llarva_prompt::Point;
/// let p = Point { x: 64, y: 90 };
/// assert_eq!(p.to_string(), "[64, 90]");
/// ```
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
pub struct Point {
    /// Column in pixels.
    pub x: i32,
    /// Row in pixels.
    pub y: i32,
}

impl fmt::Display for Point {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{}, {}]", self.x, self.y)
    }
}

/// An image size in pixels, for checking trace points.
///
/// ```
/// use llarva_prompt::ImageSize;
/// let size = ImageSize { width: 128, height: 128 };
/// assert!(size.contains(llarva_prompt::Point { x: 127, y: 0 }));
/// assert!(!size.contains(llarva_prompt::Point { x: 128, y: 0 }));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct ImageSize {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl ImageSize {
    /// Whether `point` is a pixel of the image (`0 <= x < width`, `0 <= y < height`).
    pub fn contains(&self, point: Point) -> bool {
        point.x >= 0
            && point.y >= 0
            && (point.x as u32) < self.width
            && (point.y as u32) < self.height
    }
}

/// A LLARVA answer: the visual trace (when asked for) and the next actions.
///
/// ```
/// use llarva_prompt::{Point, Response};
/// let response = Response {
///     trace: Some(vec![Point { x: 64, y: 90 }, Point { x: 70, y: 80 }]),
///     actions: vec![vec![0.01, -0.02, 1.0]],
/// };
/// let text = response.to_string();
/// assert_eq!(text, "The trajectory: [[64, 90], [70, 80]]. The next action step: [0.01, -0.02, 1.0]");
/// assert_eq!(Response::parse(&text).unwrap(), response);
/// ```
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Response {
    /// The end-effector's path from now to the end of the episode, in pixels; `None` when the
    /// answer has no trace.
    pub trace: Option<Vec<Point>>,
    /// The next actions, one vector each (7 joint values plus the gripper for a Franka).
    pub actions: Vec<Vec<f64>>,
}

impl Response {
    /// Parses an answer.
    ///
    /// Accepted: trace first (`The trajectory: [...]. The next action step: [...]`), actions
    /// first (`The next action step: [...]. The trajectory: [...]`, or the release's
    /// `The next step: [...]. The trajectories of the end effector: [...]`), and actions alone.
    /// The actions are one flat list (one action) or a list of lists (a chunk). A trailing `.`
    /// and white space are ignored.
    ///
    /// ```
    /// use llarva_prompt::Response;
    /// let oxe = "The next step: [[0.1, 0.2], [0.3, 0.4]]. The trajectories of the end effector: [[1, 2]]";
    /// let parsed = Response::parse(oxe).unwrap();
    /// assert_eq!(parsed.actions.len(), 2);
    /// assert_eq!(parsed.trace.unwrap().len(), 1);
    /// ```
    ///
    /// # Errors
    /// [`PromptError::Parse`] with the byte offset where the text stops matching.
    pub fn parse(text: &str) -> Result<Response> {
        match response(text) {
            Ok((_, parsed)) => Ok(parsed),
            Err(err) => Err(to_prompt_error(Grammar::Response, text, err)),
        }
    }

    /// The answer's text with numbers and order as in `format`.
    ///
    /// ```
    /// use llarva_prompt::{AnswerOrder, Format, Point, Response};
    /// let response = Response { trace: Some(vec![Point { x: 1, y: 2 }]), actions: vec![vec![0.5]] };
    /// let format = Format { order: AnswerOrder::ActionsFirst, ..Format::default() };
    /// assert_eq!(response.to_text(&format), "The next action step: [0.5]. The trajectory: [[1, 2]]");
    /// ```
    pub fn to_text(&self, format: &Format) -> String {
        let points = self.trace.as_ref().map_or(0, Vec::len);
        let values: usize = self.actions.iter().map(Vec::len).sum();
        let mut out = String::with_capacity(48 + points * 11 + values * 9);
        // Writing to a String cannot fail.
        let _ = self.write(&mut out, format);
        out
    }

    /// Where each trace point's coordinates are in [`Response::to_text`]'s text: for each
    /// point, the byte ranges of its x and of its y digits.
    ///
    /// ```
    /// use llarva_prompt::{Format, Point, Response};
    /// let response = Response {
    ///     trace: Some(vec![Point { x: 63, y: 14 }, Point { x: 7, y: 120 }]),
    ///     actions: vec![vec![0.5]],
    /// };
    /// let format = Format::default();
    /// let text = response.to_text(&format);
    /// let spans = response.trace_spans(&format);
    /// assert_eq!(&text[spans[0][0].clone()], "63");
    /// assert_eq!(&text[spans[1][1].clone()], "120");
    /// ```
    pub fn trace_spans(&self, format: &Format) -> Vec<[std::ops::Range<usize>; 2]> {
        let Some(points) = &self.trace else {
            return Vec::new();
        };
        let mut at = match format.order {
            AnswerOrder::TraceFirst => 0,
            AnswerOrder::ActionsFirst => {
                let mut before = String::from(ACTION_LABEL);
                // Writing to a String cannot fail.
                let _ = self.write_actions(&mut before, format);
                before.len() + 2
            }
        } + TRACE_LABEL.len()
            + 1;
        let mut spans = Vec::with_capacity(points.len());
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                at += 2;
            }
            let (x, y) = (p.x.to_string(), p.y.to_string());
            let x_at = at + 1;
            let y_at = x_at + x.len() + 2;
            spans.push([x_at..x_at + x.len(), y_at..y_at + y.len()]);
            at = y_at + y.len() + 1;
        }
        spans
    }

    /// Where each action's values are in [`Response::to_text`]'s text: for each action, the
    /// byte range from its first value to its last (inside its brackets).
    ///
    /// ```
    /// use llarva_prompt::{Format, Point, Response};
    /// let response = Response {
    ///     trace: Some(vec![Point { x: 63, y: 14 }]),
    ///     actions: vec![vec![0.5, -1.0], vec![0.25, 2.0]],
    /// };
    /// let format = Format::default();
    /// let text = response.to_text(&format);
    /// let spans = response.action_spans(&format);
    /// assert_eq!(&text[spans[0].clone()], "0.5, -1.0");
    /// assert_eq!(&text[spans[1].clone()], "0.25, 2.0");
    /// ```
    pub fn action_spans(&self, format: &Format) -> Vec<std::ops::Range<usize>> {
        let text = self.to_text(format);
        let start = match format.order {
            AnswerOrder::TraceFirst => text.rfind(ACTION_LABEL),
            AnswerOrder::ActionsFirst => text.find(ACTION_LABEL),
        }
        .map_or(0, |at| at + ACTION_LABEL.len());
        let inner = usize::from(self.actions.len() > 1) + 1;
        let mut spans = Vec::with_capacity(self.actions.len());
        let (mut depth, mut open) = (0usize, 0usize);
        for (i, c) in text.bytes().enumerate().skip(start) {
            match c {
                b'[' => {
                    depth += 1;
                    if depth == inner {
                        open = i + 1;
                    }
                }
                b']' => {
                    if depth == inner {
                        spans.push(open..i);
                    }
                    depth = depth.saturating_sub(1);
                    if depth == 0 {
                        break;
                    }
                }
                _ => {}
            }
        }
        spans
    }

    /// Writes the canonical text in `format`'s order.
    pub fn write<W: Write>(&self, out: &mut W, format: &Format) -> fmt::Result {
        match (format.order, &self.trace) {
            (AnswerOrder::TraceFirst, Some(points)) => {
                out.write_str(TRACE_LABEL)?;
                write_trace(out, points)?;
                out.write_str(". ")?;
                out.write_str(ACTION_LABEL)?;
                self.write_actions(out, format)
            }
            (AnswerOrder::ActionsFirst, Some(points)) => {
                out.write_str(ACTION_LABEL)?;
                self.write_actions(out, format)?;
                out.write_str(". ")?;
                out.write_str(TRACE_LABEL)?;
                write_trace(out, points)
            }
            (_, None) => {
                out.write_str(ACTION_LABEL)?;
                self.write_actions(out, format)
            }
        }
    }

    fn write_actions<W: Write>(&self, out: &mut W, format: &Format) -> fmt::Result {
        match self.actions.as_slice() {
            [single] => format.write_list(out, single),
            chunk => format.write_list_of_lists(out, chunk),
        }
    }

    /// Checks the answer against the instruction it answers, and the trace against the image:
    /// - the number of actions is the instruction's `n` (when it names one);
    /// - every action has the same dimension;
    /// - every number is finite;
    /// - a trace is present when the instruction asks for one;
    /// - every trace point is a pixel of `image` (when given).
    ///
    /// ```
    /// use llarva_prompt::{ImageSize, Instruction, PromptError, Response};
    /// let instruction = Instruction::example(); // n = 1, asks for the trace
    /// let response = Response::parse("The trajectory: [[10, 200]]. The next action step: [0.0]").unwrap();
    /// assert!(response.check(&instruction, None).is_ok());
    /// let image = ImageSize { width: 128, height: 128 };
    /// assert!(matches!(response.check(&instruction, Some(image)), Err(PromptError::TraceOutOfImage { .. })));
    /// ```
    ///
    /// # Errors
    /// The first failure among [`PromptError::ActionCount`], [`PromptError::ActionDimension`],
    /// [`PromptError::NonFinite`], [`PromptError::MissingTrace`] and
    /// [`PromptError::TraceOutOfImage`], checked in that order.
    pub fn check(&self, instruction: &Instruction, image: Option<ImageSize>) -> Result<()> {
        if let Some(expected) = instruction.horizon {
            if self.actions.len() != expected {
                return Err(PromptError::ActionCount {
                    expected,
                    found: self.actions.len(),
                });
            }
        }
        check_rows(&self.actions, "actions")?;
        match (&self.trace, instruction.ask_trace) {
            (None, true) => Err(PromptError::MissingTrace),
            (Some(points), _) => match image {
                Some(size) => check_trace(points, size),
                None => Ok(()),
            },
            (None, false) => Ok(()),
        }
    }

    /// A small valid answer to [`Instruction::example`], for examples and tests.
    ///
    /// ```
    /// use llarva_prompt::{Instruction, Response};
    /// assert!(Response::example().check(&Instruction::example(), None).is_ok());
    /// ```
    pub fn example() -> Response {
        Response {
            trace: Some(vec![
                Point { x: 64, y: 40 },
                Point { x: 60, y: 52 },
                Point { x: 57, y: 66 },
            ]),
            actions: vec![vec![0.0125, -0.03, 0.0, 0.0418, -0.0, 0.0021, 0.05, 1.0]],
        }
    }
}

/// Checks that every point of `points` lies in `size`.
pub(crate) fn check_trace(points: &[Point], size: ImageSize) -> Result<()> {
    match points.iter().position(|p| !size.contains(*p)) {
        Some(index) => Err(PromptError::TraceOutOfImage {
            index,
            x: i64::from(points[index].x),
            y: i64::from(points[index].y),
            width: size.width,
            height: size.height,
        }),
        None => Ok(()),
    }
}

impl fmt::Display for Response {
    /// The canonical answer with the default [`Format`] (trace first, 4 decimals).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.write(f, &Format::default())
    }
}

impl std::str::FromStr for Response {
    type Err = PromptError;

    fn from_str(s: &str) -> Result<Self> {
        Response::parse(s)
    }
}

/// The label before the trace in canonical text.
pub(crate) const TRACE_LABEL: &str = "The trajectory: ";
/// The label before the actions in canonical text.
pub(crate) const ACTION_LABEL: &str = "The next action step: ";

fn write_trace<W: Write>(out: &mut W, points: &[Point]) -> fmt::Result {
    out.write_char('[')?;
    for (i, p) in points.iter().enumerate() {
        if i > 0 {
            out.write_str(", ")?;
        }
        write!(out, "[{}, {}]", p.x, p.y)?;
    }
    out.write_char(']')
}

/// response := ws (trace_part `.` action_part | action_part (`.` trace_part)?) `.`? end
fn response(input: &str) -> Res<'_, Response> {
    let (input, ()) = ws(input)?;
    if input.starts_with("The next") {
        let (input, actions) = action_part(input)?;
        let (input, trace) = match input.strip_prefix('.').map(|s| s.trim_start()) {
            Some(rest) if rest.starts_with("The traj") => {
                let (rest, points) = trace_part(rest)?;
                (rest, Some(points))
            }
            _ => (input, None),
        };
        let (input, ()) = closing(input)?;
        return Ok((input, Response { trace, actions }));
    }
    let (input, points) = match trace_part(input) {
        Ok(parsed) => parsed,
        Err(nom::Err::Error(e)) if e.input.len() == input.len() => {
            return fail(input, "`The trajectory:` or `The next action step:`");
        }
        Err(e) => return Err(e),
    };
    let (input, _) = lit(".")(input)?;
    let (input, ()) = ws(input)?;
    let (input, actions) = action_part(input)?;
    let (input, ()) = closing(input)?;
    Ok((
        input,
        Response {
            trace: Some(points),
            actions,
        },
    ))
}

/// closing := `.`? end
fn closing(input: &str) -> Res<'_, ()> {
    let input = input.strip_prefix('.').unwrap_or(input);
    end(input)
}

/// trace_part := `The ` (`trajectory` | `trajectories`) (` of the end` (`-`|` `) `effector`)? `:` trace
fn trace_part(input: &str) -> Res<'_, Vec<crate::Point>> {
    let (input, _) = lit("The ")(input)?;
    let input = match input.strip_prefix("trajectories") {
        Some(rest) => rest,
        None => lit("trajectory")(input)?.0,
    };
    let input = match input.strip_prefix(" of the end") {
        Some(rest) => match rest.strip_prefix(['-', ' ']) {
            Some(rest) => lit("effector")(rest)?.0,
            None => return fail(rest, "`end-effector`"),
        },
        None => input,
    };
    let (input, _) = lit(":")(input)?;
    let (input, ()) = ws(input)?;
    trace(input)
}

/// action_part := `The next ` (`action `)? (`steps` | `step`) `:` action_block
fn action_part(input: &str) -> Res<'_, Vec<Vec<f64>>> {
    let (input, _) = lit("The next ")(input)?;
    let input = input.strip_prefix("action ").unwrap_or(input);
    let input = match input.strip_prefix("steps") {
        Some(rest) => rest,
        None => lit("step")(input)?.0,
    };
    let (input, _) = lit(":")(input)?;
    let (input, ()) = ws(input)?;
    action_block(input)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn release_rlbench_answer_without_trace() {
        let parsed =
            Response::parse("The next action step: [-0.0038, -0.0062, -0.0, 0.0599, 0.0]").unwrap();
        assert_eq!(parsed.trace, None);
        assert_eq!(
            parsed.actions,
            vec![vec![-0.0038, -0.0062, -0.0, 0.0599, 0.0]]
        );
        assert!(parsed.actions[0][2].is_sign_negative());
    }

    #[test]
    fn paper_answer_trace_first() {
        let text = "The trajectory: [[118, 12], [22, 112]]. The next action step: [-0.0809, 1.0]";
        let parsed = Response::parse(text).unwrap();
        assert_eq!(
            parsed.trace,
            Some(vec![Point { x: 118, y: 12 }, Point { x: 22, y: 112 }])
        );
        assert_eq!(parsed.to_string(), text);
    }

    #[test]
    fn release_answer_actions_first() {
        let text = "The next action step: [0.5, 1.0]. The trajectory: [[3, 4]]";
        let parsed = Response::parse(text).unwrap();
        assert_eq!(parsed.trace, Some(vec![Point { x: 3, y: 4 }]));
        let format = Format {
            order: AnswerOrder::ActionsFirst,
            ..Format::default()
        };
        assert_eq!(parsed.to_text(&format), text);
    }

    #[test]
    fn chunks_print_as_list_of_lists() {
        let response = Response {
            trace: None,
            actions: vec![vec![1.0, 2.0], vec![3.0, 4.0]],
        };
        let text = response.to_string();
        assert_eq!(text, "The next action step: [[1.0, 2.0], [3.0, 4.0]]");
        assert_eq!(Response::parse(&text).unwrap(), response);
    }

    #[test]
    fn trailing_period_and_spaces_are_fine() {
        assert!(Response::parse("  The next action step: [1.0].  \n").is_ok());
    }

    #[test]
    fn garbage_answers_fail_with_offsets() {
        // What the public checkpoint sometimes writes.
        let err = Response::parse("1,1,1,1,1,1,1,1,1").unwrap_err();
        assert_eq!(err.offset(), Some(0));
        let err = Response::parse("The trajectory: [[1, 2], [3]]. The next action step: [1.0]")
            .unwrap_err();
        assert_eq!(err.offset(), Some(27));
        let err = Response::parse("The next action step: [0.1, 0.2").unwrap_err();
        assert_eq!(err.offset(), Some(31));
        assert!(Response::parse("").is_err());
        assert!(
            Response::parse("The trajectory: [[1.5, 2]]. The next action step: [1.0]").is_err()
        );
    }

    #[test]
    fn checks_are_distinct() {
        let instruction = Instruction {
            horizon: Some(2),
            ..Instruction::example()
        };
        let one = Response::example();
        assert!(matches!(
            one.check(&instruction, None),
            Err(PromptError::ActionCount {
                expected: 2,
                found: 1
            })
        ));
        let ragged = Response {
            actions: vec![vec![0.0, 1.0], vec![0.0]],
            ..Response::example()
        };
        assert!(matches!(
            ragged.check(&instruction, None),
            Err(PromptError::ActionDimension { index: 1, .. })
        ));
        let nan = Response {
            actions: vec![vec![0.0, f64::NAN], vec![0.0, 1.0]],
            ..Response::example()
        };
        assert!(matches!(
            nan.check(&instruction, None),
            Err(PromptError::NonFinite { .. })
        ));
        let no_trace = Response {
            trace: None,
            actions: vec![vec![0.0], vec![0.0]],
        };
        assert_eq!(
            no_trace.check(&instruction, None),
            Err(PromptError::MissingTrace)
        );
        let outside = Response {
            trace: Some(vec![Point { x: 5, y: 5 }, Point { x: -1, y: 3 }]),
            actions: vec![vec![0.0], vec![0.0]],
        };
        let image = ImageSize {
            width: 128,
            height: 128,
        };
        assert!(matches!(
            outside.check(&instruction, Some(image)),
            Err(PromptError::TraceOutOfImage { index: 1, .. })
        ));
        // Unspecified horizon: any count stands.
        let open = Instruction {
            horizon: None,
            ..Instruction::example()
        };
        assert!(outside.check(&open, None).is_ok());
    }
}
