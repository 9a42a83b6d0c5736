//! The productions shared by the instruction and answer grammars: numbers, lists, points.
//!
//! Each rule is a function named after it that returns nom's `IResult`. Errors keep the position
//! where matching stopped and what was expected there; when alternatives fail, the one that got
//! farthest wins, so the message points at the real problem rather than at the first branch.

use nom::error::{ErrorKind, ParseError};
use nom::IResult;

use crate::error::{Grammar, PromptError};
use crate::Point;

/// The error type of every production: where it stopped and what it expected there.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct GrammarError<'a> {
    pub(crate) input: &'a str,
    pub(crate) expected: &'static str,
    /// Whether `expected` is literal text (quoted in messages) rather than a description.
    pub(crate) literal: bool,
}

impl<'a> ParseError<&'a str> for GrammarError<'a> {
    fn from_error_kind(input: &'a str, kind: ErrorKind) -> Self {
        let expected = match kind {
            ErrorKind::Eof => "end of text",
            ErrorKind::TakeUntil => "the rest of the sentence",
            _ => "valid text",
        };
        GrammarError {
            input,
            expected,
            literal: false,
        }
    }

    fn append(_input: &'a str, _kind: ErrorKind, other: Self) -> Self {
        other
    }

    fn or(self, other: Self) -> Self {
        // The branch that consumed more input names the real problem.
        if other.input.len() < self.input.len() {
            other
        } else {
            self
        }
    }
}

pub(crate) type Res<'a, T> = IResult<&'a str, T, GrammarError<'a>>;

/// Fails at `input`, expecting `expected`.
pub(crate) fn fail<'a, T>(input: &'a str, expected: &'static str) -> Res<'a, T> {
    Err(nom::Err::Error(GrammarError {
        input,
        expected,
        literal: false,
    }))
}

/// Turns a failed parse of `text` into a [`PromptError::Parse`].
pub(crate) fn to_prompt_error(
    grammar: Grammar,
    text: &str,
    err: nom::Err<GrammarError<'_>>,
) -> PromptError {
    let (input, expected) = match err {
        nom::Err::Error(e) | nom::Err::Failure(e) if e.literal => {
            (e.input, format!("`{}`", e.expected))
        }
        nom::Err::Error(e) | nom::Err::Failure(e) => (e.input, e.expected.to_string()),
        nom::Err::Incomplete(_) => ("", "more text".to_string()),
    };
    let offset = text.len().saturating_sub(input.len());
    let excerpt: String = input.chars().take(32).collect();
    PromptError::Parse {
        grammar,
        offset,
        expected,
        excerpt,
    }
}

/// A literal piece of text.
pub(crate) fn lit<'a>(text: &'static str) -> impl Fn(&'a str) -> Res<'a, &'a str> {
    move |input: &'a str| match input.strip_prefix(text) {
        Some(rest) => Ok((rest, &input[..text.len()])),
        None => Err(nom::Err::Error(GrammarError {
            input,
            expected: text,
            literal: true,
        })),
    }
}

/// Optional spaces, tabs and newlines.
pub(crate) fn ws(input: &str) -> Res<'_, ()> {
    let rest = input.trim_start_matches([' ', '\t', '\n', '\r']);
    Ok((rest, ()))
}

/// One of `chars`, then optional white space.
fn punct<'a>(input: &'a str, c: u8, expected: &'static str) -> Res<'a, ()> {
    if input.as_bytes().first() == Some(&c) {
        ws(&input[1..])
    } else {
        fail(input, expected)
    }
}

/// Whether `input` starts with the ASCII word `word`, ignoring case. Compares bytes, so that a
/// multi-byte character right after the word's length cannot split a slice.
fn starts_with_ignore_case(input: &str, word: &str) -> bool {
    input
        .as_bytes()
        .get(..word.len())
        .is_some_and(|head| head.eq_ignore_ascii_case(word.as_bytes()))
}

/// Length of the run of ASCII digits at the start of `bytes`.
fn digits(bytes: &[u8]) -> usize {
    bytes.iter().take_while(|b| b.is_ascii_digit()).count()
}

/// A number in Python's float or int syntax: `-0.0`, `3`, `0.065`, `1e-05`, `nan`, `inf`.
///
/// NaN and infinities parse (Python writes them as `nan`, `inf`) so that the checks can name
/// them; the grammar itself only cares about form.
pub(crate) fn number(input: &str) -> Res<'_, f64> {
    let bytes = input.as_bytes();
    let mut end = 0;
    if matches!(bytes.first(), Some(b'-') | Some(b'+')) {
        end = 1;
    }
    let int_digits = digits(&bytes[end..]);
    if int_digits == 0 {
        // Only the named specials may start without a digit.
        let rest = &input[end..];
        for special in ["nan", "infinity", "inf"] {
            if starts_with_ignore_case(rest, special) {
                let len = end + special.len();
                return match input[..len].parse::<f64>() {
                    Ok(value) => Ok((&input[len..], value)),
                    Err(_) => fail(input, "a number"),
                };
            }
        }
        return fail(input, "a number");
    }
    end += int_digits;
    if bytes.get(end) == Some(&b'.') {
        let frac = digits(&bytes[end + 1..]);
        if frac == 0 {
            return fail(&input[end + 1..], "a digit after the decimal point");
        }
        end += 1 + frac;
    }
    if matches!(bytes.get(end), Some(b'e') | Some(b'E')) {
        let mut exp = end + 1;
        if matches!(bytes.get(exp), Some(b'-') | Some(b'+')) {
            exp += 1;
        }
        let exp_digits = digits(&bytes[exp..]);
        if exp_digits == 0 {
            return fail(&input[exp..], "exponent digits");
        }
        end = exp + exp_digits;
    }
    match input[..end].parse::<f64>() {
        Ok(value) => Ok((&input[end..], value)),
        Err(_) => fail(input, "a number"),
    }
}

/// An integer pixel coordinate: `-?[0-9]+`, within `i32`.
pub(crate) fn integer(input: &str) -> Res<'_, i32> {
    let bytes = input.as_bytes();
    let sign = usize::from(bytes.first() == Some(&b'-'));
    let n = digits(&bytes[sign..]);
    if n == 0 {
        return fail(input, "an integer pixel coordinate");
    }
    match input[..sign + n].parse::<i32>() {
        Ok(value) => Ok((&input[sign + n..], value)),
        Err(_) => fail(input, "a pixel coordinate that fits in 32 bits"),
    }
}

/// A count written in digits or as an English word (`5`, `five`).
pub(crate) fn count(input: &str) -> Res<'_, usize> {
    const WORDS: [&str; 21] = [
        "zero",
        "one",
        "two",
        "three",
        "four",
        "five",
        "six",
        "seven",
        "eight",
        "nine",
        "ten",
        "eleven",
        "twelve",
        "thirteen",
        "fourteen",
        "fifteen",
        "sixteen",
        "seventeen",
        "eighteen",
        "nineteen",
        "twenty",
    ];
    let n = digits(input.as_bytes());
    if n > 0 {
        return match input[..n].parse::<usize>() {
            Ok(value) => Ok((&input[n..], value)),
            Err(_) => fail(input, "a count that fits in 64 bits"),
        };
    }
    // Longest first, so that "seventeen" is not read as "seven".
    let mut best: Option<(usize, usize)> = None;
    for (value, word) in WORDS.iter().enumerate() {
        if starts_with_ignore_case(input, word) && best.is_none_or(|(_, len)| word.len() > len) {
            best = Some((value, word.len()));
        }
    }
    match best {
        Some((value, len)) => Ok((&input[len..], value)),
        None => fail(input, "a count (digits or a number word)"),
    }
}

/// `[` item (`,` item)* `]`, or `[]`: the one list shape of the grammar.
///
/// `opening` and `after_item` name what was expected when the `[` or the separator is missing.
fn bracketed<'a, T>(
    input: &'a str,
    opening: &'static str,
    after_item: &'static str,
    capacity: usize,
    mut item: impl FnMut(&'a str) -> Res<'a, T>,
) -> Res<'a, Vec<T>> {
    let (mut input, ()) = punct(input, b'[', opening)?;
    let mut items = Vec::with_capacity(capacity);
    if let Ok((rest, ())) = punct(input, b']', "") {
        return Ok((rest, items));
    }
    loop {
        let (rest, value) = item(input)?;
        items.push(value);
        let (rest, ()) = ws(rest)?;
        if let Ok((rest, ())) = punct(rest, b',', "") {
            input = rest;
            continue;
        }
        let (rest, ()) = punct(rest, b']', after_item)?;
        return Ok((rest, items));
    }
}

/// `[` number (`,` number)* `]`, or `[]`.
pub(crate) fn number_list(input: &str) -> Res<'_, Vec<f64>> {
    bracketed(
        input,
        "`[` opening a list of numbers",
        "`,` or `]` after a number",
        8,
        number,
    )
}

/// `[` number_list (`,` number_list)* `]`, or `[]`: the history, or a chunk of actions.
pub(crate) fn list_of_lists(input: &str) -> Res<'_, Vec<Vec<f64>>> {
    bracketed(
        input,
        "`[` opening a list of lists",
        "`,` or `]` after a list",
        8,
        number_list,
    )
}

/// The actions of an answer: one flat list (n = 1) or a list of lists (a chunk).
///
/// `[]` is an answer with no actions.
pub(crate) fn action_block(input: &str) -> Res<'_, Vec<Vec<f64>>> {
    let after_bracket = input.strip_prefix('[').map(|s| s.trim_start());
    match after_bracket {
        Some(s) if s.starts_with('[') => list_of_lists(input),
        Some(s) if s.starts_with(']') => list_of_lists(input),
        _ => {
            let (rest, action) = number_list(input)?;
            Ok((rest, vec![action]))
        }
    }
}

/// `[` integer `,` integer `]`.
pub(crate) fn point(input: &str) -> Res<'_, Point> {
    let (input, ()) = punct(input, b'[', "`[` opening a trace point")?;
    let (input, x) = integer(input)?;
    let (input, ()) = ws(input)?;
    let (input, ()) = punct(input, b',', "`,` between a point's coordinates")?;
    let (input, y) = integer(input)?;
    let (input, ()) = ws(input)?;
    let (input, ()) = punct(input, b']', "`]` closing a trace point")?;
    Ok((input, Point { x, y }))
}

/// `[` point (`,` point)* `]`, or `[]`: the visual trace in integer pixels.
pub(crate) fn trace(input: &str) -> Res<'_, Vec<Point>> {
    bracketed(
        input,
        "`[` opening the trace",
        "`,` or `]` after a trace point",
        64,
        point,
    )
}

/// The end of the text, after optional white space.
pub(crate) fn end(input: &str) -> Res<'_, ()> {
    let (input, ()) = ws(input)?;
    if input.is_empty() {
        Ok((input, ()))
    } else {
        fail(input, "the end of the text")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_in_python_syntax() {
        for (text, value) in [
            ("0", 0.0),
            ("-0.0", -0.0),
            ("1.0", 1.0),
            ("0.065", 0.065),
            ("-3.25", -3.25),
            ("1e-05", 1e-5),
            ("2.5E+3", 2500.0),
        ] {
            let (rest, parsed) = number(text).unwrap();
            assert_eq!(rest, "");
            assert_eq!(parsed, value, "{text}");
        }
        assert!(number("-0.0").unwrap().1.is_sign_negative());
        assert!(number("nan").unwrap().1.is_nan());
        assert_eq!(number("-inf").unwrap().1, f64::NEG_INFINITY);
        assert!(number(".5").is_err());
        assert!(number("5.").is_err());
        assert!(number("-").is_err());
        assert!(number("1e").is_err());
    }

    #[test]
    fn lists_accept_python_spacing() {
        let (rest, v) = number_list("[ 1 ,2.5,  -0.0 ]").unwrap();
        assert_eq!(rest, "");
        assert_eq!(v, vec![1.0, 2.5, -0.0]);
        assert_eq!(number_list("[]").unwrap().1, Vec::<f64>::new());
        let (_, rows) = list_of_lists("[[0, 0], [1.5, 2]]").unwrap();
        assert_eq!(rows, vec![vec![0.0, 0.0], vec![1.5, 2.0]]);
        assert!(number_list("[1, 2").is_err());
        assert!(number_list("[1,, 2]").is_err());
    }

    #[test]
    fn counts_in_digits_and_words() {
        assert_eq!(count("5 steps").unwrap(), (" steps", 5));
        assert_eq!(count("five (").unwrap(), (" (", 5));
        assert_eq!(count("seventeen").unwrap(), ("", 17));
        assert_eq!(count("Sixteen").unwrap(), ("", 16));
        assert!(count("many").is_err());
        // Found by the fuzzer: a multi-byte character where a number word would end.
        assert!(count("sevenxč").is_ok());
        assert!(count("sevenč").is_ok());
        assert!(count("sevečn").is_err());
        assert!(number("nač").is_err());
    }

    #[test]
    fn farthest_failure_wins() {
        let err = trace("[[1, 2], [3, x]]").unwrap_err();
        let e = to_prompt_error(Grammar::Response, "[[1, 2], [3, x]]", err);
        assert_eq!(e.offset(), Some(13));
    }
}
