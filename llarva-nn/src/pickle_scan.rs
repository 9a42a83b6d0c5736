//! A dry run of a PyTorch archive's pickle before candle's reader builds it (issue 42).
//!
//! candle's reader (`candle_core::pickle`) builds the pickle's objects as nested values and
//! drops them recursively, and it trusts the lengths the file gives. So a 400 KB pickle of
//! 200 000 nested tuples overflowed the stack (an abort, not an error), a string length of
//! 4 GiB in five bytes allocated 4 GiB, and a memo entry fetched again and again (each fetch is
//! a copy) grows a value exponentially with the file's length. [`check_pickle`] walks the same
//! opcodes over a stack of sizes only, with no recursion and no allocation beyond the stack's,
//! and refuses an archive whose objects nest deeper than [`MAX_PICKLE_DEPTH`], hold more than
//! [`MAX_PICKLE_NODES`] values, or whose lengths run past its end. It decides nothing else: an
//! opcode it does not know is left for candle's reader to refuse, by name.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use crate::{NnError, Result};

/// The deepest nesting of values a weights pickle may have (a state dict is a handful deep).
pub const MAX_PICKLE_DEPTH: usize = 1_000;

/// The most values (each number, string, tuple, list, dict, ...) one object of a weights
/// pickle may hold, counted with every copy a memo fetch makes (a 7B model's state dict
/// holds a few thousand).
pub const MAX_PICKLE_NODES: u64 = 10_000_000;

/// The largest `data.pkl` inside an archive that is read (the tensors are stored beside it).
pub const MAX_PICKLE_BYTES: u64 = 256 << 20;

/// One entry of the dry run's stack: a mark, or a value's depth and node count.
#[derive(Debug, Clone, Copy)]
enum Slot {
    Mark,
    Value { depth: usize, nodes: u64 },
}

/// Checks every `data.pkl` in the PyTorch zip archive `path` (see the module's text).
///
/// # Errors
/// [`NnError::Io`] for a file that cannot be read, [`NnError::Config`] naming the file and
/// what is refused.
pub fn check_pickle(path: &Path) -> Result<()> {
    let refuse = |what: String| NnError::Config(format!("{}: {what}", path.display()));
    let file = std::fs::File::open(path).map_err(|e| NnError::io(path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| refuse(format!("not a zip archive ({e})")))?;
    for i in 0..zip.len() {
        let mut entry = zip
            .by_index(i)
            .map_err(|e| refuse(format!("entry {i} cannot be read ({e})")))?;
        let name = entry
            .name()
            .map_err(|e| refuse(format!("entry {i} has no readable name ({e})")))?
            .into_owned();
        if !name.ends_with("data.pkl") {
            continue;
        }
        if entry.size() > MAX_PICKLE_BYTES {
            return Err(refuse(format!(
                "{name} is {} bytes, more than the {MAX_PICKLE_BYTES} read",
                entry.size()
            )));
        }
        let mut bytes = Vec::new();
        (&mut entry)
            .take(MAX_PICKLE_BYTES)
            .read_to_end(&mut bytes)
            .map_err(|e| refuse(format!("{name} cannot be read ({e})")))?;
        scan(&bytes).map_err(|what| refuse(format!("{name}: {what}")))?;
    }
    Ok(())
}

/// The dry run over one pickle's bytes; the error says what is refused.
pub(crate) fn scan(bytes: &[u8]) -> std::result::Result<(), String> {
    let mut stack: Vec<Slot> = Vec::new();
    let mut memo: HashMap<u32, Slot> = HashMap::new();
    let mut copied = 0u64;
    let mut at = 0usize;
    let take = |at: &mut usize, n: usize| -> std::result::Result<&[u8], String> {
        let end = at
            .checked_add(n)
            .filter(|end| *end <= bytes.len())
            .ok_or_else(|| format!("an argument at byte {at} runs past the end"))?;
        let arg = &bytes[*at..end];
        *at = end;
        Ok(arg)
    };
    let u32_at = |arg: &[u8]| u32::from_le_bytes([arg[0], arg[1], arg[2], arg[3]]);
    let leaf = Slot::Value { depth: 1, nodes: 1 };
    while at < bytes.len() {
        let op = bytes[at];
        at += 1;
        match op {
            b'.' => return Ok(()),
            0x80 => {
                take(&mut at, 1)?;
                continue;
            }
            // Numbers, strings and class names: one value each.
            b'K' | b'M' | b'J' | b'G' | 0x8a | b'X' | b'c' => {
                match op {
                    b'K' | b'M' | b'J' | b'G' => {
                        let width = match op {
                            b'K' => 1,
                            b'M' => 2,
                            b'J' => 4,
                            _ => 8,
                        };
                        take(&mut at, width)?;
                    }
                    0x8a => {
                        let len = usize::from(take(&mut at, 1)?[0]);
                        take(&mut at, len)?;
                    }
                    b'X' => {
                        let len = u32_at(take(&mut at, 4)?) as usize;
                        take(&mut at, len)?;
                    }
                    _ => {
                        for _ in 0..2 {
                            let line = bytes[at..]
                                .iter()
                                .position(|b| *b == b'\n')
                                .ok_or("a GLOBAL name runs past the end")?;
                            at += line + 1;
                        }
                    }
                }
                stack.push(leaf);
                continue;
            }
            b'N' | 0x88 | 0x89 | b')' | b']' | b'}' => {
                stack.push(leaf);
                continue;
            }
            b'(' => {
                stack.push(Slot::Mark);
                continue;
            }
            _ => {}
        }
        match op {
            b'q' | b'r' => {
                let key = if op == b'q' {
                    u32::from(take(&mut at, 1)?[0])
                } else {
                    u32_at(take(&mut at, 4)?)
                };
                let top = *stack.last().ok_or("a memo put on an empty stack")?;
                memo.insert(key, top);
            }
            b'h' | b'j' => {
                let key = if op == b'h' {
                    u32::from(take(&mut at, 1)?[0])
                } else {
                    u32_at(take(&mut at, 4)?)
                };
                let got = *memo.get(&key).ok_or("a memo get of a key never put")?;
                // Each fetch is a copy in candle's reader: their sum is capped too, so that
                // many copies of one large value do not add up past the cap.
                if let Slot::Value { nodes, .. } = got {
                    copied = copied.saturating_add(nodes);
                    if copied > MAX_PICKLE_NODES {
                        return Err(format!(
                            "its memo fetches copy more than {MAX_PICKLE_NODES} values"
                        ));
                    }
                }
                stack.push(got);
            }
            // One value in, one (wrapping it) out.
            b'Q' | 0x85 => {
                let v = pop(&mut stack)?;
                stack.push(wrap(&[v])?);
            }
            0x86 | b'R' | 0x81 => {
                let (b, a) = (pop(&mut stack)?, pop(&mut stack)?);
                stack.push(wrap(&[a, b])?);
            }
            0x87 => {
                let (c, b, a) = (pop(&mut stack)?, pop(&mut stack)?, pop(&mut stack)?);
                stack.push(wrap(&[a, b, c])?);
            }
            b't' | b'd' => {
                let items = pop_to_mark(&mut stack)?;
                stack.push(wrap(&items)?);
            }
            // Values added into the container below them.
            b'a' | b'b' => {
                let v = pop(&mut stack)?;
                let into = pop(&mut stack)?;
                stack.push(add(into, &[v])?);
            }
            b's' => {
                let (v, k) = (pop(&mut stack)?, pop(&mut stack)?);
                let into = pop(&mut stack)?;
                stack.push(add(into, &[k, v])?);
            }
            b'e' | b'u' => {
                let items = pop_to_mark(&mut stack)?;
                let into = pop(&mut stack)?;
                stack.push(add(into, &items)?);
            }
            // Left for candle's reader to name.
            _ => return Ok(()),
        }
    }
    Err("the pickle has no STOP".into())
}

fn pop(stack: &mut Vec<Slot>) -> std::result::Result<(usize, u64), String> {
    match stack.pop() {
        Some(Slot::Value { depth, nodes }) => Ok((depth, nodes)),
        Some(Slot::Mark) => Err("a mark where a value was expected".into()),
        None => Err("an opcode pops an empty stack".into()),
    }
}

fn pop_to_mark(stack: &mut Vec<Slot>) -> std::result::Result<Vec<(usize, u64)>, String> {
    let mut items = Vec::new();
    loop {
        match stack.pop() {
            Some(Slot::Mark) => return Ok(items),
            Some(Slot::Value { depth, nodes }) => items.push((depth, nodes)),
            None => return Err("no mark to pop to".into()),
        }
    }
}

/// A new value holding `items`.
fn wrap(items: &[(usize, u64)]) -> std::result::Result<Slot, String> {
    add((0, 1), items)
}

/// `into` with `items` inside it, within the caps.
fn add(into: (usize, u64), items: &[(usize, u64)]) -> std::result::Result<Slot, String> {
    let depth = items
        .iter()
        .map(|(d, _)| d + 1)
        .fold(into.0.max(1), usize::max);
    let nodes = items
        .iter()
        .fold(into.1, |sum, (_, n)| sum.saturating_add(*n));
    if depth > MAX_PICKLE_DEPTH {
        return Err(format!(
            "its values nest {depth} deep, deeper than the {MAX_PICKLE_DEPTH} accepted"
        ));
    }
    if nodes > MAX_PICKLE_NODES {
        return Err(format!(
            "an object holds more than {MAX_PICKLE_NODES} values (memo copies counted)"
        ));
    }
    Ok(Slot::Value { depth, nodes })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flat_dict_of_tuples_passes() {
        // {"a": (1, 2)}: PROTO 2, EMPTY_DICT, BINPUT 0, BINUNICODE "a", K 1, K 2, TUPLE2,
        // SETITEM, STOP.
        let pickle = b"\x80\x02}q\x00X\x01\x00\x00\x00aK\x01K\x02\x86s.";
        assert_eq!(scan(pickle), Ok(()));
    }

    #[test]
    fn deep_nesting_is_refused_without_recursion() {
        // 200 000 nested one-tuples in 200 KB: the input that overflowed the stack.
        let mut pickle = b"\x80\x02N".to_vec();
        pickle.extend(std::iter::repeat_n(0x85, 200_000));
        pickle.push(b'.');
        let err = scan(&pickle).unwrap_err();
        assert!(err.contains("nest 1001 deep"), "{err}");
    }

    #[test]
    fn memo_copies_that_double_are_refused() {
        // x = (x, x) forty times through the memo: 2^40 values from 200 bytes.
        let mut pickle = b"\x80\x02Nq\x00".to_vec();
        for _ in 0..40 {
            pickle.extend_from_slice(b"h\x00h\x00\x86q\x00");
        }
        pickle.push(b'.');
        let err = scan(&pickle).unwrap_err();
        assert!(err.contains("more than 10000000 values"), "{err}");
    }

    #[test]
    fn many_copies_of_a_value_under_the_cap_are_refused_together() {
        // x = (x, x) 21 times (2^22 values, 4 M copied), then x fetched three times more:
        // no one value passes the cap, their copies do.
        let mut pickle = b"\x80\x02Nq\x00".to_vec();
        for _ in 0..21 {
            pickle.extend_from_slice(b"h\x00h\x00\x86q\x00");
        }
        assert_eq!(scan(&[&pickle[..], b"."].concat()), Ok(()));
        pickle.extend_from_slice(b"h\x00h\x00h\x00.");
        let err = scan(&pickle).unwrap_err();
        assert!(err.contains("memo fetches copy more than"), "{err}");
    }

    #[test]
    fn a_length_past_the_end_is_refused_before_it_allocates() {
        let err = scan(b"\x80\x02X\xff\xff\xff\xffab.").unwrap_err();
        assert!(err.contains("runs past the end"), "{err}");
        assert!(scan(b"\x80\x02N").unwrap_err().contains("no STOP"));
    }
}

#[cfg(test)]
mod archive_tests {
    use std::io::Write;

    /// Issue 42: the nested pickle inside an archive is refused by `read_weights`, by name,
    /// where candle's reader overflowed the stack.
    #[test]
    fn read_weights_refuses_a_deep_archive_before_candle_reads_it() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("deep.bin");
        let file = std::fs::File::create(&path).unwrap_or_else(|e| panic!("{e}"));
        let mut zip = zip::ZipWriter::new(file);
        let stored = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        zip.start_file("archive/data.pkl", stored)
            .unwrap_or_else(|e| panic!("{e}"));
        let mut pickle = b"\x80\x02N".to_vec();
        pickle.extend(std::iter::repeat_n(0x85, 200_000));
        pickle.push(b'.');
        zip.write_all(&pickle).unwrap_or_else(|e| panic!("{e}"));
        zip.finish().unwrap_or_else(|e| panic!("{e}"));
        let err = crate::read_weights(&path, &candle_core::Device::Cpu)
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("deep.bin") && err.contains("archive/data.pkl") && err.contains("deep"),
            "{err}"
        );
    }
}
