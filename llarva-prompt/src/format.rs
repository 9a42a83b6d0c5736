//! How numbers and answers are written: decimals and the order of the answer's parts.

use std::fmt::{self, Write};

/// Which part of the answer comes first.
///
/// Trace first lets the model plan the path before it commits to an action; actions first lets
/// inference stop as soon as the actions are written, which cuts latency while the trace still
/// trains as an auxiliary target.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum AnswerOrder {
    /// `The trajectory: [...]. The next action step: [...]` (the paper's order).
    #[default]
    TraceFirst,
    /// `The next action step: [...]. The trajectory: [...]`.
    ActionsFirst,
}

/// How the printer writes numbers and answers.
///
/// Numbers are rounded to `decimals` places and written in the shortest decimal form that reads
/// back as the rounded value, always with a decimal point: `1.0`, `-0.0`, `0.065`. This is what
/// Python's `repr(round(x, 4))` writes, which is what the LLARVA release's annotations hold.
///
/// ```
/// use llarva_prompt::{AnswerOrder, Format};
/// let format = Format { decimals: 2, ..Format::default() };
/// assert_eq!(format.number(0.12345), "0.12");
/// assert_eq!(Format::default().number(-0.00001), "-0.0");
/// assert_eq!(Format::default().order, AnswerOrder::TraceFirst);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct Format {
    /// Decimal places that numbers are rounded to (4 in the release). At most 15.
    pub decimals: u8,
    /// The order of the answer's parts.
    pub order: AnswerOrder,
}

impl Default for Format {
    fn default() -> Self {
        Format {
            decimals: 4,
            order: AnswerOrder::TraceFirst,
        }
    }
}

impl Format {
    /// The largest number of decimals the printer honours (an f64 holds about 15 digits).
    pub const MAX_DECIMALS: u8 = 15;

    /// `value` rounded to the format's grid, as the printer sees it.
    ///
    /// ```
    /// use llarva_prompt::Format;
    /// assert_eq!(Format::default().round(0.123456), 0.1235);
    /// ```
    pub fn round(&self, value: f64) -> f64 {
        let scale = 10f64.powi(i32::from(self.decimals.min(Self::MAX_DECIMALS)));
        let rounded = (value * scale).round() / scale;
        // Huge values overflow the scaled product; they have no fraction to round anyway.
        if rounded.is_finite() {
            rounded
        } else {
            value
        }
    }

    /// `value` as the printer writes it.
    ///
    /// ```
    /// use llarva_prompt::Format;
    /// assert_eq!(Format::default().number(1.0), "1.0");
    /// assert_eq!(Format::default().number(f64::NAN), "nan");
    /// ```
    pub fn number(&self, value: f64) -> String {
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = self.write_number(&mut out, value);
        out
    }

    /// Writes `value` as [`Format::number`] does, without allocating.
    ///
    /// ```
    /// use llarva_prompt::Format;
    /// let mut out = String::new();
    /// Format::default().write_number(&mut out, -2.5).unwrap();
    /// assert_eq!(out, "-2.5");
    /// ```
    pub fn write_number<W: Write>(&self, out: &mut W, value: f64) -> fmt::Result {
        if value.is_nan() {
            return out.write_str("nan");
        }
        if value.is_infinite() {
            return out.write_str(if value > 0.0 { "inf" } else { "-inf" });
        }
        let rounded = self.round(value);
        // Rust's shortest round-trip form, plus the `.0` that Python always writes.
        let mut buf = NumberBuf::default();
        write!(buf, "{rounded}")?;
        let text = buf.as_str();
        out.write_str(text)?;
        if !text.contains(['.', 'e', 'E']) {
            out.write_str(".0")?;
        }
        Ok(())
    }

    /// Writes `[a, b, c]`.
    pub(crate) fn write_list<W: Write>(&self, out: &mut W, values: &[f64]) -> fmt::Result {
        out.write_char('[')?;
        for (i, value) in values.iter().enumerate() {
            if i > 0 {
                out.write_str(", ")?;
            }
            self.write_number(out, *value)?;
        }
        out.write_char(']')
    }

    /// Writes `[[a, b], [c, d]]`.
    pub(crate) fn write_list_of_lists<W: Write>(
        &self,
        out: &mut W,
        rows: &[Vec<f64>],
    ) -> fmt::Result {
        out.write_char('[')?;
        for (i, row) in rows.iter().enumerate() {
            if i > 0 {
                out.write_str(", ")?;
            }
            self.write_list(out, row)?;
        }
        out.write_char(']')
    }
}

/// A stack buffer for one formatted f64 (the longest Display form of a finite f64 is 326 bytes
/// for subnormals; anything longer spills to the slow path).
struct NumberBuf {
    bytes: [u8; 48],
    len: usize,
    spill: String,
}

impl Default for NumberBuf {
    fn default() -> Self {
        NumberBuf {
            bytes: [0; 48],
            len: 0,
            spill: String::new(),
        }
    }
}

impl NumberBuf {
    fn as_str(&self) -> &str {
        if self.spill.is_empty() {
            std::str::from_utf8(&self.bytes[..self.len]).unwrap_or("")
        } else {
            &self.spill
        }
    }
}

impl Write for NumberBuf {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        if self.spill.is_empty() && self.len + s.len() <= self.bytes.len() {
            self.bytes[self.len..self.len + s.len()].copy_from_slice(s.as_bytes());
            self.len += s.len();
        } else {
            if self.spill.is_empty() {
                let head = std::str::from_utf8(&self.bytes[..self.len]).unwrap_or("");
                self.spill.push_str(head);
            }
            self.spill.push_str(s);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_like_python_repr_of_round() {
        let f = Format::default();
        assert_eq!(f.number(0.0), "0.0");
        assert_eq!(f.number(-0.0), "-0.0");
        assert_eq!(f.number(0.06499999), "0.065");
        assert_eq!(f.number(1.00004), "1.0");
        assert_eq!(f.number(-0.08094), "-0.0809");
        assert_eq!(f.number(12345.0), "12345.0");
        assert_eq!(f.number(1e20), "100000000000000000000.0");
        assert_eq!(f.number(f64::INFINITY), "inf");
        assert_eq!(f.number(f64::NEG_INFINITY), "-inf");
        let zero = Format {
            decimals: 0,
            ..Format::default()
        };
        assert_eq!(zero.number(2.6), "3.0");
    }

    #[test]
    fn tiny_values_spill_without_loss() {
        let f = Format {
            decimals: 15,
            ..Format::default()
        };
        assert_eq!(f.number(1e-15), "0.000000000000001");
        let subnormal = Format::default().number(f64::MIN_POSITIVE);
        assert_eq!(subnormal, "0.0");
    }
}
