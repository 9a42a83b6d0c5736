//! Tokenizers: the default model's, built from the grammar's alphabet, and any Hugging Face
//! `tokenizer.json` loaded as is.
//!
//! The grammar tokenizer is a `WordLevel` model behind a `Split` pre-tokenizer (behaviour
//! `Isolated`, so spaces and punctuation stay tokens) and a `Fuse` decoder (concatenation), so
//! `decode(encode(text)) == text` for every ASCII text. Its pieces, tried in order: the
//! template's words with or without a leading space; a sign, one digit and the point (`-0.`,
//! `1.`); runs of up to three digits; the list separators `: [[`, `: [`, `[[`, `]]`, `], [`, `, `, `. `, `: `; any
//! single ASCII character. So a pixel coordinate is one token, an action value with three
//! decimals two (`-0.` `785`), with four decimals three, instead of the seven digit tokens of
//! the Llama tokenizer. A non-ASCII character becomes `<unk>`.
use std::collections::HashMap;
use std::path::Path;

use serde_json::json;

use crate::error::{ModelError, Result};

/// `<pad>`'s id in the grammar tokenizer.
pub const PAD_ID: u32 = 0;
/// `<s>`'s id in the grammar tokenizer.
pub const BOS_ID: u32 = 1;
/// `</s>`'s id in the grammar tokenizer.
pub const EOS_ID: u32 = 2;
/// `<unk>`'s id in the grammar tokenizer.
pub const UNK_ID: u32 = 3;
/// `<image>`'s id in the grammar tokenizer.
pub const IMAGE_ID: u32 = 4;

/// The text that stands for the image in a prompt.
pub const IMAGE_TOKEN: &str = "<image>";

const SPECIALS: [&str; 5] = ["<pad>", "<s>", "</s>", "<unk>", IMAGE_TOKEN];

/// Words of the instruction template, the answer labels, control modes and common task words.
const WORDS: &[&str] = &[
    "You",
    "are",
    "a",
    "an",
    "robot",
    "using",
    "control",
    "The",
    "task",
    "is",
    "and",
    "the",
    "previous",
    "steps",
    "step",
    "Can",
    "you",
    "predict",
    "trajectory",
    "trajectories",
    "of",
    "end",
    "effector",
    "action",
    "next",
    "joint",
    "velocity",
    "position",
    "delta",
    "absolute",
    "Franka",
    "Sawyer",
    "UR5",
    "xArm",
    "Panda",
    "end-effector",
    "including",
    "current",
    "five",
    "open",
    "close",
    "drawer",
    "top",
    "middle",
    "bottom",
    "pick",
    "up",
    "place",
    "put",
    "push",
    "button",
    "on",
    "in",
    "to",
    "into",
    "from",
    "cup",
    "block",
    "red",
    "green",
    "blue",
    "jar",
    "lid",
    "stack",
    "slide",
    "sweep",
    "turn",
    "tap",
    "reach",
    "target",
    "meat",
    "grill",
    "off",
    "item",
    "object",
    "box",
    "shelf",
    "cube",
    "lift",
    // Colours and the other words of manipulation tasks (the simulator's among them): a word
    // the model sees as one token is one embedding to ground in the image, where spelt out
    // letter by letter it must first be composed. Appended, so earlier ids keep their meaning.
    "yellow",
    "orange",
    "purple",
    "violet",
    "magenta",
    "cyan",
    "teal",
    "azure",
    "navy",
    "lime",
    "olive",
    "maroon",
    "rose",
    "silver",
    "gray",
    "black",
    "white",
    "sphere",
    "ball",
    "square",
    "platform",
    "tower",
    "table",
    "handle",
    "gripper",
    "touch",
    "grasp",
    "grip",
    "press",
    "pull",
    "take",
    "remove",
    "leave",
    "build",
    "then",
    "order",
    "until",
    "onto",
    "inside",
    "away",
    "other",
    "with",
    "it",
];

const SEPARATORS: &[&str] = &[": [[", "], [", ": [", "[[", "]]", ", ", ". ", ": "];

/// The grammar tokenizer's vocabulary, in id order.
fn grammar_vocab() -> Vec<String> {
    let mut vocab: Vec<String> = SPECIALS.iter().map(|s| s.to_string()).collect();
    let push = |token: String, vocab: &mut Vec<String>| {
        if !vocab.contains(&token) {
            vocab.push(token);
        }
    };
    for c in ['\n', '\t']
        .into_iter()
        .chain((0x20u8..0x7f).map(char::from))
    {
        push(c.to_string(), &mut vocab);
    }
    for sep in SEPARATORS {
        push(sep.to_string(), &mut vocab);
    }
    for digit in 0..10 {
        push(format!("{digit}."), &mut vocab);
        push(format!("-{digit}."), &mut vocab);
    }
    for len in 1..=3u32 {
        for n in 0..10u32.pow(len) {
            push(format!("{n:0width$}", width = len as usize), &mut vocab);
        }
    }
    for word in WORDS {
        push(word.to_string(), &mut vocab);
        push(format!(" {word}"), &mut vocab);
    }
    vocab
}

/// The number of tokens in the grammar tokenizer.
///
/// ```
/// assert_eq!(llarva_model::grammar_vocab_size(), llarva_model::Tokenizer::grammar()?.vocab_size());
/// # Ok::<(), llarva_model::ModelError>(())
/// ```
pub fn grammar_vocab_size() -> usize {
    grammar_vocab().len()
}

fn regex_escape(text: &str) -> String {
    let mut out = String::new();
    for c in text.chars() {
        if "\\.+*?()|[]{}^$-".contains(c) {
            out.push('\\');
        }
        out.push(c);
    }
    out
}

fn grammar_pattern() -> String {
    let mut words: Vec<&str> = WORDS.to_vec();
    // Longest first, so "trajectory" wins over a shorter word it starts with.
    words.sort_by_key(|w| std::cmp::Reverse(w.len()));
    let words: Vec<String> = words.iter().map(|w| regex_escape(w)).collect();
    let mut seps: Vec<&str> = SEPARATORS.to_vec();
    seps.sort_by_key(|s| std::cmp::Reverse(s.len()));
    let seps: Vec<String> = seps.iter().map(|s| regex_escape(s)).collect();
    format!(
        " ?(?:{})|-?[0-9]\\.|[0-9]{{1,3}}|{}|[\\s\\S]",
        words.join("|"),
        seps.join("|")
    )
}

/// A tokenizer with what constrained decoding needs: each token's text.
///
/// ```
/// use llarva_model::Tokenizer;
/// let tok = Tokenizer::grammar()?;
/// let text = "The trajectory: [[64, 90], [66, 88]]. The next action step: [-0.785, 1.0]";
/// let ids = tok.encode(text)?;
/// assert_eq!(tok.decode(&ids)?, text);
/// assert!(ids.len() <= 24, "{} tokens", ids.len());
/// assert_eq!(tok.encode("64")?.len(), 1);
/// assert_eq!(tok.encode("-0.785")?.len(), 2);
/// # Ok::<(), llarva_model::ModelError>(())
/// ```
#[derive(Clone)]
pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    surfaces: Vec<String>,
}

impl std::fmt::Debug for Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokenizer")
            .field("vocab_size", &self.vocab_size())
            .finish()
    }
}

impl Tokenizer {
    /// The default model's tokenizer, built from the grammar's alphabet.
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`] if the built JSON does not load (a bug).
    pub fn grammar() -> Result<Tokenizer> {
        Tokenizer::from_json(&Tokenizer::grammar_json())
    }

    /// The grammar tokenizer as `tokenizer.json` text.
    pub fn grammar_json() -> String {
        let vocab = grammar_vocab();
        let map: serde_json::Map<String, serde_json::Value> = vocab
            .iter()
            .enumerate()
            .map(|(i, t)| (t.clone(), json!(i)))
            .collect();
        let added: Vec<serde_json::Value> = SPECIALS
            .iter()
            .enumerate()
            .map(|(i, t)| {
                json!({"id": i, "content": t, "single_word": false, "lstrip": false,
                       "rstrip": false, "normalized": false, "special": true})
            })
            .collect();
        json!({
            "version": "1.0",
            "truncation": null,
            "padding": null,
            "added_tokens": added,
            "normalizer": null,
            "pre_tokenizer": {
                "type": "Split",
                "pattern": {"Regex": grammar_pattern()},
                "behavior": "Isolated",
                "invert": false
            },
            "post_processor": null,
            "decoder": {"type": "Fuse"},
            "model": {"type": "WordLevel", "vocab": map, "unk_token": "<unk>"}
        })
        .to_string()
    }

    /// A tokenizer from `tokenizer.json` text.
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`] when the text is not a valid tokenizer.
    pub fn from_json(json: &str) -> Result<Tokenizer> {
        let inner: tokenizers::Tokenizer = json
            .parse()
            .map_err(|e| ModelError::Tokenizer(format!("invalid tokenizer.json: {e}")))?;
        Ok(Tokenizer::wrap(inner))
    }

    /// Loads `tokenizer.json` as is (a LLaVA/Vicuna file, or one this crate wrote).
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`] naming the file; [`ModelError::Nn`] naming it when it cannot
    /// be read, is not a regular file or holds more than [`llarva_nn::MAX_TOKENIZER_BYTES`].
    pub fn from_file(path: impl AsRef<Path>) -> Result<Tokenizer> {
        let path = path.as_ref();
        let text = llarva_nn::read_text_capped(path, llarva_nn::MAX_TOKENIZER_BYTES)?;
        Tokenizer::from_json(&text)
            .map_err(|e| ModelError::Tokenizer(format!("{}: {e}", path.display())))
    }

    /// This tokenizer with `token` as a special token, and its id: the one it has, or the
    /// next free one (original LLaVA folders have no `<image>` token; their code splices the
    /// image in at the text `<image>`).
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`] where the tokenizer refuses the token.
    pub(crate) fn with_special_token(&self, token: &str) -> Result<(Tokenizer, u32)> {
        if let Some(id) = self.token_to_id(token) {
            return Ok((self.clone(), id));
        }
        let mut inner = self.inner.clone();
        inner
            .add_special_tokens([tokenizers::AddedToken::from(token.to_string(), true)])
            .map_err(|e| ModelError::Tokenizer(format!("adding {token}: {e}")))?;
        let tokenizer = Tokenizer::wrap(inner);
        let id = tokenizer
            .token_to_id(token)
            .unwrap_or(tokenizer.vocab_size() as u32 - 1);
        Ok((tokenizer, id))
    }

    fn wrap(inner: tokenizers::Tokenizer) -> Tokenizer {
        let size = inner.get_vocab_size(true);
        let surfaces = (0..size as u32)
            .map(|id| token_surface(&inner, id))
            .collect();
        Tokenizer { inner, surfaces }
    }

    /// The tokens of `forced`, a text the answer's grammar forces after the token `last`
    /// (`None` at the start of the answer), as this tokenizer segments the answer there.
    /// `None` when the segmentation would change `last` (it ended inside a piece of the
    /// forced text). The last forced token is left out when a piece could run past it: when
    /// one of `continuations` (what may follow the forced text, up to the next choice)
    /// would not start a new token after it. `first_tokens` memoises the probes.
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`] when encoding fails.
    pub(crate) fn forced_tokens(
        &self,
        last: Option<u32>,
        forced: &str,
        continuations: &[String],
        first_tokens: &mut HashMap<String, Option<u32>>,
    ) -> Result<Option<Vec<u32>>> {
        let mut run = match last {
            None => self.encode(forced)?,
            Some(last) => {
                let ids = self.encode(&format!("{}{forced}", self.surface(last)))?;
                match ids.split_first() {
                    Some((&first, rest)) if first == last => rest.to_vec(),
                    _ => return Ok(None),
                }
            }
        };
        if let Some(&end) = run.last() {
            for next in continuations {
                let probe = format!("{}{next}", self.surface(end));
                let first = match first_tokens.get(&probe) {
                    Some(first) => *first,
                    None => {
                        let first = self.encode(&probe)?.first().copied();
                        first_tokens.insert(probe, first);
                        first
                    }
                };
                if first != Some(end) {
                    run.pop();
                    break;
                }
            }
        }
        Ok(Some(run))
    }

    fn surface(&self, id: u32) -> &str {
        self.surfaces.get(id as usize).map_or("", String::as_str)
    }

    /// The `tokenizer.json` text.
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`] if serialisation fails.
    pub fn to_json(&self) -> Result<String> {
        self.inner
            .to_string(false)
            .map_err(|e| ModelError::Tokenizer(e.to_string()))
    }

    /// Token ids of `text`, special tokens (`<image>`) recognised, nothing added.
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`] when encoding fails.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let encoding = self
            .inner
            .encode(text, false)
            .map_err(|e| ModelError::Tokenizer(format!("encoding {text:?}: {e}")))?;
        Ok(encoding.get_ids().to_vec())
    }

    /// The text of `ids`, special tokens included.
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`] when decoding fails.
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.inner
            .decode(ids, false)
            .map_err(|e| ModelError::Tokenizer(format!("decoding {ids:?}: {e}")))
    }

    /// The number of tokens, added tokens included.
    pub fn vocab_size(&self) -> usize {
        self.surfaces.len()
    }

    /// The id of a token's text, if it is one token.
    pub fn token_to_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// The text each token contributes to a decoded answer, by id (special tokens give their
    /// content, which no answer contains).
    pub fn surfaces(&self) -> &[String] {
        &self.surfaces
    }
}

/// The text a token adds when it follows other tokens: SentencePiece's `▁` is a space and
/// `<0xHH>` a byte; other tokens decode alone.
fn token_surface(inner: &tokenizers::Tokenizer, id: u32) -> String {
    let raw = inner.id_to_token(id).unwrap_or_default();
    if let Some(hex) = raw.strip_prefix("<0x").and_then(|r| r.strip_suffix('>')) {
        if let Ok(byte) = u8::from_str_radix(hex, 16) {
            return if byte.is_ascii() {
                char::from(byte).to_string()
            } else {
                String::new()
            };
        }
    }
    if raw.contains('\u{2581}') {
        return raw.replace('\u{2581}', " ");
    }
    inner.decode(&[id], false).unwrap_or(raw)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Forced text is segmented as in the whole answer: a seam that would change the token
    /// before is refused, and a last token that a continuation would extend is left out.
    #[test]
    fn forced_text_is_segmented_as_in_the_whole_answer() -> Result<()> {
        let t = Tokenizer::grammar()?;
        let id = |s: &str| {
            t.token_to_id(s)
                .ok_or_else(|| ModelError::Tokenizer(s.into()))
        };
        let memo = &mut HashMap::new();
        let digits: Vec<String> = ["-", "0.", "1."].iter().map(|s| s.to_string()).collect();
        let opening = "The next action step: [[";
        let run = t.forced_tokens(None, opening, &digits, memo)?;
        assert_eq!(run, Some(t.encode(opening)?));
        let run = t.forced_tokens(Some(id("785")?), ", ", &digits, memo)?;
        assert_eq!(run, Some(vec![id(", ")?]));
        let whole = t.encode("-0.785]]")?;
        let run = t.forced_tokens(Some(id("785")?), "]]", &[], memo)?;
        assert_eq!(run, Some(whole[2..].to_vec()));
        // "7" then "85": the seam would re-segment "785".
        assert_eq!(t.forced_tokens(Some(id("7")?), "85", &[], memo)?, None);
        // "]" with "]" or ", [" to follow: "]]" and "], [" are single pieces.
        let ends = ["]".to_string(), ", [".to_string()];
        let run = t.forced_tokens(Some(id("15")?), "]", &ends, memo)?;
        assert_eq!(run, Some(vec![]));
        assert!(memo.contains_key("]]"));
        Ok(())
    }
}
