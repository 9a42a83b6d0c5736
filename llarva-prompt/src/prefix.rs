//! A prefix automaton over canonical answers, for constrained decoding.
//!
//! A language model writes its answer one token at a time. Left alone it can write text that
//! does not parse: the public LLARVA checkpoint sometimes writes `1,1,1,1,1,...` and its own
//! parser then crashes. [`ResponsePrefix`] knows the exact set of answers that are valid for an
//! [`AnswerShape`] (n actions of dimension d, a trace of at most K points inside the image,
//! numbers with at most the format's decimals) and tells, after any prefix, which characters may
//! come next and whether the answer is complete. A decoder masks every token that would leave
//! that set, so the model can only write answers that parse and pass [`Response::check`].
//!
//! The language is exactly what [`Response::to_text`] writes for such a shape: canonical labels,
//! `, ` between items, integers without leading zeros, and numbers in the printer's form
//! (`-?(0|[1-9][0-9]*)\.[0-9]+` with no trailing zero except a lone `.0`).
//!
//! [`Response::check`]: crate::Response::check
//! [`Response::to_text`]: crate::Response::to_text

use crate::error::{PromptError, Result};
use crate::format::{AnswerOrder, Format};
use crate::instruction::Instruction;
use crate::response::{ImageSize, ACTION_LABEL, TRACE_LABEL};

/// The shape of a valid answer: what [`ResponsePrefix`] enforces.
///
/// ```
/// use llarva_prompt::{AnswerShape, ImageSize};
/// let shape = AnswerShape::new(1, 8).with_trace(59, ImageSize { width: 128, height: 128 });
/// assert!(shape.trace);
/// assert_eq!(shape.max_trace_points, 59);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AnswerShape {
    /// The number of actions `n` (at least 1). One action is written as a flat list, more as a
    /// list of lists.
    pub steps: usize,
    /// The dimension of every action (at least 1).
    pub action_dim: usize,
    /// Whether the answer holds a trace.
    pub trace: bool,
    /// The most trace points allowed (at least 1 when `trace`).
    pub max_trace_points: usize,
    /// The fewest trace points allowed (0 or 1: any trace; at most `max_trace_points`). A
    /// keyframe answer whose action k lies at trace point k + 1 needs `steps + 1`.
    pub min_trace_points: usize,
    /// The image the trace points must lie in.
    pub image: ImageSize,
    /// Decimals and order of the answer.
    pub format: Format,
    /// The most digits before the decimal point of an action value (at least 1).
    pub max_integer_digits: u8,
}

impl AnswerShape {
    /// `steps` actions of `action_dim` values, no trace, the default [`Format`], at most 3
    /// integer digits per value.
    ///
    /// ```
    /// use llarva_prompt::AnswerShape;
    /// let shape = AnswerShape::new(16, 8);
    /// assert!(!shape.trace);
    /// ```
    pub fn new(steps: usize, action_dim: usize) -> AnswerShape {
        AnswerShape {
            steps,
            action_dim,
            trace: false,
            max_trace_points: 0,
            min_trace_points: 0,
            image: ImageSize {
                width: 0,
                height: 0,
            },
            format: Format::default(),
            max_integer_digits: 3,
        }
    }

    /// The same shape with a trace of at most `max_points` points inside `image`.
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ImageSize};
    /// let shape = AnswerShape::new(1, 8).with_trace(30, ImageSize { width: 64, height: 48 });
    /// assert_eq!(shape.image.height, 48);
    /// ```
    pub fn with_trace(mut self, max_points: usize, image: ImageSize) -> AnswerShape {
        self.trace = true;
        self.max_trace_points = max_points;
        self.image = image;
        self
    }

    /// The same shape with at least `min_points` trace points.
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ImageSize, ResponsePrefix};
    /// let shape = AnswerShape::new(1, 1)
    ///     .with_trace(5, ImageSize { width: 128, height: 128 })
    ///     .with_min_trace_points(2);
    /// let mut prefix = ResponsePrefix::new(shape).unwrap();
    /// prefix.push_str("The trajectory: [[3, 4]").unwrap();
    /// // One point is too few: the trace cannot close yet.
    /// assert_eq!(prefix.forced(), ", [");
    /// ```
    pub fn with_min_trace_points(mut self, min_points: usize) -> AnswerShape {
        self.min_trace_points = min_points;
        self
    }

    /// The same shape with numbers and order as in `format`.
    ///
    /// ```
    /// use llarva_prompt::{AnswerOrder, AnswerShape, Format};
    /// let format = Format { decimals: 2, order: AnswerOrder::ActionsFirst };
    /// assert_eq!(AnswerShape::new(1, 2).with_format(format).format.decimals, 2);
    /// ```
    pub fn with_format(mut self, format: Format) -> AnswerShape {
        self.format = format;
        self
    }

    /// The shape of a valid answer to `instruction`: its n (1 where it names none), a trace
    /// when it asks for one, actions of `action_dim` values, trace points in `image`, at most
    /// 60 of them (the release writes 30 to 59).
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ImageSize, Instruction};
    /// let image = ImageSize { width: 128, height: 128 };
    /// let shape = AnswerShape::for_instruction(&Instruction::example(), 8, image);
    /// assert_eq!((shape.steps, shape.trace), (1, true));
    /// ```
    pub fn for_instruction(
        instruction: &Instruction,
        action_dim: usize,
        image: ImageSize,
    ) -> AnswerShape {
        let shape = AnswerShape::new(instruction.horizon.unwrap_or(1), action_dim);
        if instruction.ask_trace {
            shape.with_trace(60, image)
        } else {
            shape
        }
    }

    /// Checks that some answer has this shape.
    ///
    /// ```
    /// use llarva_prompt::AnswerShape;
    /// assert!(AnswerShape::new(1, 8).validate().is_ok());
    /// assert!(AnswerShape::new(0, 8).validate().is_err());
    /// ```
    ///
    /// # Errors
    /// [`PromptError::InvalidShape`] naming the field at fault.
    pub fn validate(&self) -> Result<()> {
        let fault = if self.steps == 0 {
            Some("steps must be at least 1")
        } else if self.steps > usize::from(u16::MAX) {
            Some("steps must be at most 65535")
        } else if self.action_dim == 0 {
            Some("action_dim must be at least 1")
        } else if self.action_dim > usize::from(u16::MAX) {
            Some("action_dim must be at most 65535")
        } else if self.max_integer_digits == 0 {
            Some("max_integer_digits must be at least 1")
        } else if self.trace && self.max_trace_points == 0 {
            Some("max_trace_points must be at least 1 when the trace is on")
        } else if self.trace && self.max_trace_points > usize::from(u16::MAX) {
            Some("max_trace_points must be at most 65535")
        } else if self.trace && self.min_trace_points > self.max_trace_points {
            Some("min_trace_points must be at most max_trace_points")
        } else if self.trace && (self.image.width == 0 || self.image.height == 0) {
            Some("the image must be at least 1x1 when the trace is on")
        } else {
            None
        };
        match fault {
            Some(message) => Err(PromptError::InvalidShape(message.to_string())),
            None => Ok(()),
        }
    }

    fn parts(&self) -> &'static [Part] {
        const TRACE_FIRST: [Part; 4] = [
            Part::Literal(TRACE_LABEL),
            Part::Trace,
            Part::Literal(THEN_ACTIONS),
            Part::Actions,
        ];
        const ACTIONS_FIRST: [Part; 4] = [
            Part::Literal(ACTION_LABEL),
            Part::Actions,
            Part::Literal(THEN_TRACE),
            Part::Trace,
        ];
        const ACTIONS_ONLY: [Part; 2] = [Part::Literal(ACTION_LABEL), Part::Actions];
        match (self.trace, self.format.order) {
            (true, AnswerOrder::TraceFirst) => &TRACE_FIRST,
            (true, AnswerOrder::ActionsFirst) => &ACTIONS_FIRST,
            (false, _) => &ACTIONS_ONLY,
        }
    }
}

const THEN_ACTIONS: &str = ". The next action step: ";
const THEN_TRACE: &str = ". The trajectory: ";

#[derive(Debug, Clone, Copy)]
enum Part {
    Literal(&'static str),
    Trace,
    Actions,
}

/// A set of ASCII characters: what may come next. Every character of a canonical answer is
/// ASCII.
///
/// ```
/// use llarva_prompt::CharSet;
/// let set: CharSet = "[]".chars().collect();
/// assert!(set.contains('['));
/// assert!(!set.contains('x'));
/// assert_eq!(set.len(), 2);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct CharSet(u128);

impl CharSet {
    /// The empty set.
    pub const EMPTY: CharSet = CharSet(0);

    /// Whether `c` is in the set.
    pub fn contains(&self, c: char) -> bool {
        (c as u32) < 128 && self.0 & (1u128 << (c as u32)) != 0
    }

    /// Adds `c` (ignored unless ASCII).
    pub fn insert(&mut self, c: char) {
        if (c as u32) < 128 {
            self.0 |= 1u128 << (c as u32);
        }
    }

    /// The number of characters in the set.
    pub fn len(&self) -> usize {
        self.0.count_ones() as usize
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.0 == 0
    }

    /// The characters in the set, in ASCII order.
    pub fn iter(&self) -> impl Iterator<Item = char> + '_ {
        (0u8..128)
            .filter(|b| self.0 & (1u128 << b) != 0)
            .map(char::from)
    }
}

impl FromIterator<char> for CharSet {
    fn from_iter<I: IntoIterator<Item = char>>(iter: I) -> Self {
        let mut set = CharSet::EMPTY;
        for c in iter {
            set.insert(c);
        }
        set
    }
}

/// Where the automaton is inside the current part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Inside a literal label, at byte `pos`.
    Literal { pos: u8 },
    /// Before the `[` that opens the trace.
    TraceOpen,
    /// Before the `[` that opens a point.
    PointOpen,
    /// Inside a coordinate: `axis` 0 is x, 1 is y; `digits` written so far.
    Coord { axis: u8, value: u32, digits: u8 },
    /// After the `,` inside a point.
    CoordSpace,
    /// After a point's `]`: `,` or the trace's `]`.
    AfterPoint,
    /// After the `,` between points.
    PointSpace,
    /// Before the `[` that opens the actions.
    ActionsOpen,
    /// Before the `[` that opens one action of a chunk.
    ActionOpen,
    /// Inside a number.
    Number(NumberPhase),
    /// After the `,` between numbers.
    NumberSpace,
    /// After an action's `]` inside a chunk: `,` or the chunk's `]`.
    AfterAction,
    /// After the `,` between actions of a chunk.
    ActionSpace,
    /// The answer is complete.
    Done,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NumberPhase {
    /// Nothing written: `-` or a digit.
    Start,
    /// After `-`: a digit.
    Sign,
    /// In the integer part; `leading_zero` when it is a lone `0`.
    Integer { digits: u8, leading_zero: bool },
    /// In the fraction, `digits` written, the last one a zero or not.
    Fraction { digits: u8, last_zero: bool },
}

/// The prefix automaton: feed it an answer character by character; it says what may come next.
///
/// The state is small and `Copy`, so a decoder can try a candidate token on a copy and keep
/// it only if every character is accepted.
///
/// ```
/// use llarva_prompt::{AnswerShape, ImageSize, ResponsePrefix};
///
/// let shape = AnswerShape::new(1, 2).with_trace(3, ImageSize { width: 128, height: 128 });
/// let mut prefix = ResponsePrefix::new(shape).unwrap();
/// assert!(prefix.push_str("The trajectory: [[12, 1").is_ok());
/// // y < 128: after "1", the digits 0-9 may follow ("10".."19"), or "]".
/// assert!(prefix.allowed().contains(']'));
/// assert!(prefix.push_str("27]], The").is_err()); // "127" fits, but "," then "T" does not
///
/// let mut prefix = ResponsePrefix::new(shape).unwrap();
/// prefix.push_str("The trajectory: [[12, 100]]. The next action step: [0.5, -1.0]").unwrap();
/// assert!(prefix.is_complete());
/// assert!(prefix.allowed().is_empty());
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ResponsePrefix {
    shape: AnswerShape,
    part: u8,
    phase: Phase,
    /// Trace points completed.
    points: u16,
    /// Actions completed.
    actions: u16,
    /// Numbers completed in the current action.
    values: u16,
    /// Characters accepted so far.
    consumed: usize,
}

impl ResponsePrefix {
    /// The automaton at the start of an answer of `shape`.
    ///
    /// # Errors
    /// [`PromptError::InvalidShape`] when no answer has that shape.
    pub fn new(shape: AnswerShape) -> Result<ResponsePrefix> {
        shape.validate()?;
        let mut prefix = ResponsePrefix {
            shape,
            part: 0,
            phase: Phase::Done,
            points: 0,
            actions: 0,
            values: 0,
            consumed: 0,
        };
        prefix.enter_part();
        Ok(prefix)
    }

    /// Whether `text` is a prefix of some valid answer of `shape` (the empty text is).
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ResponsePrefix};
    /// let shape = AnswerShape::new(1, 2);
    /// assert!(ResponsePrefix::accepts(shape, "The next action step: [0.0"));
    /// assert!(!ResponsePrefix::accepts(shape, "1,1,1,1"));
    /// ```
    pub fn accepts(shape: AnswerShape, text: &str) -> bool {
        match ResponsePrefix::new(shape) {
            Ok(mut prefix) => prefix.push_str(text).is_ok(),
            Err(_) => false,
        }
    }

    /// Whether `text` is a complete valid answer of `shape`.
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ResponsePrefix};
    /// let shape = AnswerShape::new(1, 2);
    /// assert!(ResponsePrefix::is_answer(shape, "The next action step: [0.0, 1.0]"));
    /// assert!(!ResponsePrefix::is_answer(shape, "The next action step: [0.0, 1.0"));
    /// ```
    pub fn is_answer(shape: AnswerShape, text: &str) -> bool {
        match ResponsePrefix::new(shape) {
            Ok(mut prefix) => prefix.push_str(text).is_ok() && prefix.is_complete(),
            Err(_) => false,
        }
    }

    /// The shape this automaton enforces.
    pub fn shape(&self) -> &AnswerShape {
        &self.shape
    }

    /// The number of characters accepted so far.
    pub fn consumed(&self) -> usize {
        self.consumed
    }

    /// Whether the next character starts a trace point's x coordinate (the point's `[` is
    /// written): where a model that points at its image tokens writes the point.
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ImageSize, ResponsePrefix};
    /// let shape = AnswerShape::new(1, 1).with_trace(2, ImageSize { width: 128, height: 128 });
    /// let mut prefix = ResponsePrefix::new(shape).unwrap();
    /// prefix.push_str("The trajectory: [").unwrap();
    /// assert!(!prefix.at_point_start());
    /// prefix.push('[');
    /// assert!(prefix.at_point_start());
    /// prefix.push_str("12, 40], [").unwrap();
    /// assert!(prefix.at_point_start());
    /// assert_eq!(prefix.points(), 1);
    /// ```
    pub fn at_point_start(&self) -> bool {
        matches!(
            self.phase,
            Phase::Coord {
                axis: 0,
                digits: 0,
                ..
            }
        )
    }

    /// The action (0 for the first) whose values the automaton is inside: after its `[`, up
    /// to and with its `]` next. `None` elsewhere.
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ResponsePrefix};
    /// let mut prefix = ResponsePrefix::new(AnswerShape::new(2, 2)).unwrap();
    /// prefix.push_str("The next action step: [[").unwrap();
    /// assert_eq!(prefix.in_action(), Some(0));
    /// prefix.push_str("0.5, 0.25], [0.75").unwrap();
    /// assert_eq!(prefix.in_action(), Some(1));
    /// prefix.push_str(", 0.5]").unwrap();
    /// assert_eq!(prefix.in_action(), None);
    /// ```
    pub fn in_action(&self) -> Option<usize> {
        matches!(self.phase, Phase::Number(_) | Phase::NumberSpace)
            .then_some(usize::from(self.actions))
    }

    /// Trace points completed so far.
    pub fn points(&self) -> usize {
        usize::from(self.points)
    }

    /// Whether the text so far is a complete answer. Then nothing more may follow, and a
    /// decoder should stop (emit its end-of-sequence token).
    pub fn is_complete(&self) -> bool {
        self.phase == Phase::Done
    }

    /// Feeds one character. Returns `false`, and leaves the state unchanged, when `c` cannot
    /// follow the text so far.
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ResponsePrefix};
    /// let mut prefix = ResponsePrefix::new(AnswerShape::new(1, 1)).unwrap();
    /// assert!(prefix.push('T'));
    /// assert!(!prefix.push('x'));
    /// assert_eq!(prefix.consumed(), 1);
    /// ```
    pub fn push(&mut self, c: char) -> bool {
        match self.step(c) {
            Some(next) => {
                *self = next;
                self.consumed += 1;
                true
            }
            None => false,
        }
    }

    /// Feeds every character of `text`.
    ///
    /// # Errors
    /// The character index of the first character that cannot follow; the state is then at
    /// the longest accepted prefix.
    pub fn push_str(&mut self, text: &str) -> std::result::Result<(), usize> {
        for (index, c) in text.chars().enumerate() {
            if !self.push(c) {
                return Err(index);
            }
        }
        Ok(())
    }

    /// The characters that may come next (empty once the answer is complete).
    ///
    /// ```
    /// use llarva_prompt::{AnswerShape, ResponsePrefix};
    /// let mut prefix = ResponsePrefix::new(AnswerShape::new(1, 2)).unwrap();
    /// prefix.push_str("The next action step: [").unwrap();
    /// let allowed: String = prefix.allowed().iter().collect();
    /// assert_eq!(allowed, "-0123456789");
    /// ```
    pub fn allowed(&self) -> CharSet {
        if let Phase::Literal { pos } = self.phase {
            let mut set = CharSet::EMPTY;
            if let Part::Literal(text) = self.current_part() {
                if let Some(&b) = text.as_bytes().get(usize::from(pos)) {
                    set.insert(char::from(b));
                }
            }
            return set;
        }
        const CANDIDATES: &str = "0123456789-.,[] ";
        CANDIDATES
            .chars()
            .filter(|&c| self.step(c).is_some())
            .collect()
    }

    /// The text every valid continuation starts with: the characters the grammar forces
    /// before the next choice (a label, a separator, closing brackets), empty where the next
    /// character is free or the answer is complete. A decoder can append it without asking
    /// the model (jump-forward decoding).
    ///
    /// ```
    /// use llarva_prompt::{AnswerOrder, AnswerShape, Format, ResponsePrefix};
    /// let format = Format { decimals: 1, order: AnswerOrder::ActionsFirst };
    /// let mut prefix = ResponsePrefix::new(AnswerShape::new(1, 2).with_format(format)).unwrap();
    /// assert_eq!(prefix.forced(), "The next action step: [");
    /// prefix.push_str("The next action step: [0.5").unwrap();
    /// // One decimal at most: the first value is complete, and a second one follows.
    /// assert_eq!(prefix.forced(), ", ");
    /// prefix.push_str(", -1.").unwrap();
    /// assert_eq!(prefix.forced(), "");
    /// prefix.push('0');
    /// assert_eq!(prefix.forced(), "]");
    /// ```
    pub fn forced(&self) -> String {
        let mut probe = *self;
        let mut text = String::new();
        loop {
            let allowed = probe.allowed();
            let mut chars = allowed.iter();
            match (chars.next(), chars.next()) {
                (Some(c), None) if probe.push(c) => text.push(c),
                _ => return text,
            }
        }
    }

    fn current_part(&self) -> Part {
        let parts = self.shape.parts();
        parts[usize::from(self.part).min(parts.len() - 1)]
    }

    /// Sets the phase for the start of the current part, or `Done` past the last one.
    fn enter_part(&mut self) {
        let parts = self.shape.parts();
        self.phase = match parts.get(usize::from(self.part)) {
            None => Phase::Done,
            Some(Part::Literal(_)) => Phase::Literal { pos: 0 },
            Some(Part::Trace) => Phase::TraceOpen,
            Some(Part::Actions) => Phase::ActionsOpen,
        };
    }

    fn finish_part(mut self) -> ResponsePrefix {
        self.part += 1;
        self.enter_part();
        self
    }

    fn with(mut self, phase: Phase) -> ResponsePrefix {
        self.phase = phase;
        self
    }

    /// The state after `c`, or `None` when `c` cannot follow.
    fn step(&self, c: char) -> Option<ResponsePrefix> {
        let shape = &self.shape;
        let s = *self;
        match self.phase {
            Phase::Done => None,
            Phase::Literal { pos } => {
                let Part::Literal(text) = self.current_part() else {
                    return None;
                };
                let bytes = text.as_bytes();
                if bytes.get(usize::from(pos)).copied() != u8::try_from(c).ok() {
                    return None;
                }
                let pos = pos + 1;
                if usize::from(pos) == bytes.len() {
                    Some(s.finish_part())
                } else {
                    Some(s.with(Phase::Literal { pos }))
                }
            }
            Phase::TraceOpen => (c == '[').then(|| {
                let mut next = s.with(Phase::PointOpen);
                next.points = 0;
                next
            }),
            Phase::PointOpen => (c == '[').then(|| {
                s.with(Phase::Coord {
                    axis: 0,
                    value: 0,
                    digits: 0,
                })
            }),
            Phase::Coord {
                axis,
                value,
                digits,
            } => {
                let limit = if axis == 0 {
                    shape.image.width
                } else {
                    shape.image.height
                };
                if let Some(d) = c.to_digit(10) {
                    // No leading zeros, and the value must stay a pixel of the image.
                    if digits > 0 && value == 0 {
                        return None;
                    }
                    let next_value = value.checked_mul(10)?.checked_add(d)?;
                    return (next_value < limit).then(|| {
                        s.with(Phase::Coord {
                            axis,
                            value: next_value,
                            digits: digits.saturating_add(1),
                        })
                    });
                }
                match (c, axis, digits > 0) {
                    (',', 0, true) => Some(s.with(Phase::CoordSpace)),
                    (']', 1, true) => {
                        let mut next = s.with(Phase::AfterPoint);
                        next.points += 1;
                        Some(next)
                    }
                    _ => None,
                }
            }
            Phase::CoordSpace => (c == ' ').then(|| {
                s.with(Phase::Coord {
                    axis: 1,
                    value: 0,
                    digits: 0,
                })
            }),
            Phase::AfterPoint => match c {
                ',' if usize::from(self.points) < shape.max_trace_points => {
                    Some(s.with(Phase::PointSpace))
                }
                ']' if usize::from(self.points) >= shape.min_trace_points => Some(s.finish_part()),
                _ => None,
            },
            Phase::PointSpace => (c == ' ').then(|| s.with(Phase::PointOpen)),
            Phase::ActionsOpen => (c == '[').then(|| {
                let mut next = if shape.steps == 1 {
                    s.with(Phase::Number(NumberPhase::Start))
                } else {
                    s.with(Phase::ActionOpen)
                };
                next.actions = 0;
                next.values = 0;
                next
            }),
            Phase::ActionOpen => (c == '[').then(|| {
                let mut next = s.with(Phase::Number(NumberPhase::Start));
                next.values = 0;
                next
            }),
            Phase::Number(number) => self.step_number(number, c),
            Phase::NumberSpace => (c == ' ').then(|| s.with(Phase::Number(NumberPhase::Start))),
            Phase::AfterAction => match c {
                ',' if usize::from(self.actions) < shape.steps => Some(s.with(Phase::ActionSpace)),
                ']' if usize::from(self.actions) == shape.steps => Some(s.finish_part()),
                _ => None,
            },
            Phase::ActionSpace => (c == ' ').then(|| s.with(Phase::ActionOpen)),
        }
    }

    fn step_number(&self, number: NumberPhase, c: char) -> Option<ResponsePrefix> {
        let shape = &self.shape;
        let s = *self;
        let digit = c.to_digit(10);
        let number_phase = |phase| Some(s.with(Phase::Number(phase)));
        match number {
            NumberPhase::Start | NumberPhase::Sign => match (c, digit) {
                ('-', _) if number == NumberPhase::Start => number_phase(NumberPhase::Sign),
                (_, Some(d)) => number_phase(NumberPhase::Integer {
                    digits: 1,
                    leading_zero: d == 0,
                }),
                _ => None,
            },
            NumberPhase::Integer {
                digits,
                leading_zero,
            } => match (c, digit) {
                ('.', _) => number_phase(NumberPhase::Fraction {
                    digits: 0,
                    last_zero: false,
                }),
                (_, Some(_)) if !leading_zero && digits < shape.max_integer_digits => {
                    number_phase(NumberPhase::Integer {
                        digits: digits + 1,
                        leading_zero: false,
                    })
                }
                _ => None,
            },
            NumberPhase::Fraction { digits, last_zero } => {
                let decimals = shape.format.decimals.min(Format::MAX_DECIMALS);
                if let Some(d) = digit {
                    let position = digits + 1;
                    // A zero must be the lone `.0`, or leave room for a later non-zero digit;
                    // with no decimals the only fraction is `.0`.
                    let fits = if d == 0 {
                        position == 1 || position < decimals
                    } else {
                        position <= decimals
                    };
                    return fits.then(|| {
                        s.with(Phase::Number(NumberPhase::Fraction {
                            digits: position,
                            last_zero: d == 0,
                        }))
                    });
                }
                let complete = digits >= 1 && (!last_zero || digits == 1);
                if !complete {
                    return None;
                }
                let last_value = usize::from(self.values) + 1 == shape.action_dim;
                match c {
                    ',' if !last_value => {
                        let mut next = s.with(Phase::NumberSpace);
                        next.values += 1;
                        Some(next)
                    }
                    ']' if last_value => {
                        let mut next = s;
                        next.values = 0;
                        next.actions += 1;
                        if shape.steps == 1 {
                            Some(next.finish_part())
                        } else {
                            Some(next.with(Phase::AfterAction))
                        }
                    }
                    _ => None,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Point, Response};

    fn image() -> ImageSize {
        ImageSize {
            width: 128,
            height: 96,
        }
    }

    #[test]
    fn printer_output_is_accepted_for_every_order() {
        let response = Response {
            trace: Some(vec![Point { x: 0, y: 95 }, Point { x: 127, y: 10 }]),
            actions: vec![vec![0.5, -0.0, 12.25], vec![1.0, 0.0001, -3.0]],
        };
        for order in [AnswerOrder::TraceFirst, AnswerOrder::ActionsFirst] {
            let format = Format {
                order,
                ..Format::default()
            };
            let shape = AnswerShape::new(2, 3)
                .with_trace(2, image())
                .with_format(format);
            let text = response.to_text(&format);
            assert!(ResponsePrefix::is_answer(shape, &text), "{text}");
        }
    }

    #[test]
    fn counts_and_bounds_are_enforced() {
        let shape = AnswerShape::new(1, 2).with_trace(2, image());
        let ok = "The trajectory: [[1, 2], [3, 4]]. The next action step: [0.0, 1.0]";
        assert!(ResponsePrefix::is_answer(shape, ok));
        // Three points where two are allowed.
        assert!(!ResponsePrefix::accepts(
            shape,
            "The trajectory: [[1, 2], [3, 4], "
        ));
        // y = 96 is outside a 96-pixel-high image.
        assert!(!ResponsePrefix::accepts(shape, "The trajectory: [[1, 96"));
        assert!(ResponsePrefix::accepts(shape, "The trajectory: [[1, 95"));
        // Leading zeros.
        assert!(!ResponsePrefix::accepts(shape, "The trajectory: [[01"));
        // Too few values, too many values.
        assert!(!ResponsePrefix::accepts(
            shape,
            "The trajectory: [[1, 2]]. The next action step: [0.0]"
        ));
        assert!(!ResponsePrefix::accepts(
            shape,
            "The trajectory: [[1, 2]]. The next action step: [0.0, 1.0,"
        ));
    }

    #[test]
    fn numbers_follow_the_printer() {
        let shape = AnswerShape::new(1, 1);
        let ok = |t: &str| ResponsePrefix::is_answer(shape, &format!("{ACTION_LABEL}[{t}]"));
        for good in ["0.0", "-0.0", "1.0", "0.065", "-12.5", "0.0001", "999.9999"] {
            assert!(ok(good), "{good}");
        }
        for bad in [
            "0", "1.", ".5", "00.1", "0.10", "0.00", "1.00001", "1000.0", "--1.0", "1e-05", "nan",
        ] {
            assert!(!ok(bad), "{bad}");
        }
    }

    #[test]
    fn zero_decimals_allow_only_point_zero() {
        let format = Format {
            decimals: 0,
            ..Format::default()
        };
        let shape = AnswerShape::new(1, 1).with_format(format);
        let ok = |t: &str| ResponsePrefix::is_answer(shape, &format!("{ACTION_LABEL}[{t}]"));
        assert!(ok("3.0"));
        assert!(!ok("3.5"));
        assert!(!ok("3.00"));
    }

    #[test]
    fn every_live_state_can_complete() {
        // Greedy walk: always take the first allowed character; it must reach the end.
        let shape = AnswerShape::new(3, 2).with_trace(4, image());
        let mut prefix = ResponsePrefix::new(shape).unwrap();
        let mut text = String::new();
        for _ in 0..10_000 {
            if prefix.is_complete() {
                break;
            }
            let allowed = prefix.allowed();
            // Prefer closing characters so the walk terminates.
            let c = [']', '.', ',']
                .into_iter()
                .find(|c| allowed.contains(*c))
                .or_else(|| allowed.iter().next())
                .unwrap();
            assert!(prefix.push(c));
            text.push(c);
        }
        assert!(prefix.is_complete(), "{text}");
        let parsed = Response::parse(&text).unwrap();
        assert_eq!(parsed.actions.len(), 3);
    }

    #[test]
    fn bad_shapes_are_errors() {
        assert!(ResponsePrefix::new(AnswerShape::new(1, 0)).is_err());
        let no_image = AnswerShape::new(1, 1).with_trace(
            3,
            ImageSize {
                width: 0,
                height: 5,
            },
        );
        assert!(matches!(
            ResponsePrefix::new(no_image),
            Err(PromptError::InvalidShape(_))
        ));
    }
}
