//! Grounding questions: where in the camera image is a named object?
//!
//! Not part of the LLARVA release's grammar: an auxiliary question a model can be co-trained
//! on (as LLaVA mixes visual question answering into its instruction tuning), so that it learns
//! to find what a task names before it must also plan a path there and act. The question and
//! its answer, one point in integer pixels:
//!
//! ```text
//! Where is the purple sphere in the image?
//! [72, 39]
//! ```
use std::fmt;

use crate::error::{Grammar, PromptError, Result};
use crate::grammar::{end, point, to_prompt_error, ws};
use crate::response::Point;

const QUESTION_START: &str = "Where is the ";
const QUESTION_END: &str = " in the image?";

/// A grounding question about one named object.
///
/// `parse(print(q)) == q` for every object name that is not empty; the text is
/// `Where is the {object} in the image?`.
///
/// ```
/// use llarva_prompt::{Grounding, Point};
/// let question = Grounding::new("purple sphere");
/// assert_eq!(question.to_string(), "Where is the purple sphere in the image?");
/// assert_eq!(Grounding::parse("<image>\nWhere is the purple sphere in the image?")?, question);
/// assert_eq!(Grounding::answer_text(Point { x: 72, y: 39 }), "[72, 39]");
/// assert_eq!(Grounding::parse_answer("[72, 39]")?, Point { x: 72, y: 39 });
/// # Ok::<(), llarva_prompt::PromptError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct Grounding {
    /// The object as the tasks name it, such as `purple sphere`.
    pub object: String,
}

impl Grounding {
    /// The question about `object`.
    pub fn new(object: impl Into<String>) -> Grounding {
        Grounding {
            object: object.into(),
        }
    }

    /// Reads a question, with or without the `<image>` tag of a dataset record before it.
    ///
    /// # Errors
    /// [`PromptError::Parse`] (grammar [`Grammar::Grounding`]) naming the byte offset and what
    /// was expected there; an empty object name is one.
    pub fn parse(text: &str) -> Result<Grounding> {
        let fail = |offset: usize, expected: &str| PromptError::Parse {
            grammar: Grammar::Grounding,
            offset,
            expected: expected.to_string(),
            excerpt: text.get(offset..).unwrap_or("").chars().take(32).collect(),
        };
        let body = text.trim_start();
        let body = body.strip_prefix("<image>").map_or(body, str::trim_start);
        let start = text.len() - body.len();
        let Some(rest) = body.strip_prefix(QUESTION_START) else {
            return Err(fail(start, &format!("`{QUESTION_START}`")));
        };
        let rest_at = start + QUESTION_START.len();
        let Some(object) = rest.trim_end().strip_suffix(QUESTION_END) else {
            return Err(fail(
                rest_at,
                &format!("the object's name, then `{}`", QUESTION_END.trim_start()),
            ));
        };
        if object.is_empty() {
            return Err(fail(rest_at, "the object's name"));
        }
        Ok(Grounding::new(object))
    }

    /// The question's text (what [`fmt::Display`] writes).
    pub fn to_text(&self) -> String {
        self.to_string()
    }

    /// The answer's text: the point, `[x, y]`.
    pub fn answer_text(at: Point) -> String {
        format!("[{}, {}]", at.x, at.y)
    }

    /// Reads an answer: one point, `[x, y]`, in integer pixels.
    ///
    /// # Errors
    /// [`PromptError::Parse`] (grammar [`Grammar::Response`]) naming where the text stops
    /// being a point.
    pub fn parse_answer(text: &str) -> Result<Point> {
        let parsed = ws(text)
            .and_then(|(rest, ())| point(rest))
            .and_then(|(rest, at)| end(rest).map(|(rest, ())| (rest, at)));
        match parsed {
            Ok((_, at)) => Ok(at),
            Err(err) => Err(to_prompt_error(Grammar::Response, text, err)),
        }
    }
}

impl fmt::Display for Grounding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{QUESTION_START}{}{QUESTION_END}", self.object)
    }
}
