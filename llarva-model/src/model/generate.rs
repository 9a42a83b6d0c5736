//! Constrained decoding: every token masked to those that keep the answer a valid prefix of
//! its grammar ([`llarva_prompt::ResponsePrefix`]), the tokens the grammar forces appended
//! without a forward of their own (jump-forward decoding), greedy or nucleus sampling
//! ([`Sampling`]), and the scoring of a given answer along the same path. Building the prompt is
//! the `prompt` module's; parsing the answer is llarva-prompt's.
use candle_core::Tensor;
use llarva_prompt::{AnswerShape, ResponsePrefix};

use super::loss::read_point;
use super::Llarva;
use crate::error::{ModelError, Result};
use crate::llama::KvCache;
use crate::tokenizer::Tokenizer;
use llarva_nn::SplitMix64;

/// How to choose each token.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    /// The most likely allowed token.
    Greedy,
    /// Sampling from the smallest set of allowed tokens whose probability reaches `top_p`,
    /// after dividing logits by `temperature`.
    TopP {
        /// Softmax temperature (positive).
        temperature: f64,
        /// Nucleus mass in `(0, 1]`.
        top_p: f64,
    },
}

/// Generation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GenerationConfig {
    /// How tokens are chosen.
    pub sampling: Sampling,
    /// Seed of the sampler.
    pub seed: u64,
    /// The most tokens to generate before giving up.
    pub max_new_tokens: usize,
    /// With an actions-first answer, stop once the actions are written (the answer then has
    /// no trace): the trace trains as an auxiliary target but costs no inference time.
    pub stop_after_actions: bool,
}

impl Default for GenerationConfig {
    fn default() -> Self {
        GenerationConfig {
            sampling: Sampling::Greedy,
            seed: 0,
            max_new_tokens: 2048,
            stop_after_actions: false,
        }
    }
}

/// What generation produced. Two generations are equal when they wrote the same tokens in
/// the same passes, whatever they took in time.
#[derive(Debug, Clone)]
pub struct Generation {
    /// The answer text.
    pub text: String,
    /// The answer's token ids.
    pub tokens: Vec<u32>,
    /// Tokens in the prompt (image embeddings included).
    pub prompt_positions: usize,
    /// Passes through the decoder, the prompt's prefill included: one per answer token
    /// without jump-forward decoding ([`Llarva::set_jump_forward`]), one per choice with it.
    pub forwards: usize,
    /// Seconds from the start until the first token's scores: the vision encoder and the
    /// prompt's prefill (the time to the first token).
    pub prefill_s: f64,
    /// Seconds of the whole generation.
    pub total_s: f64,
}

impl PartialEq for Generation {
    fn eq(&self, other: &Generation) -> bool {
        (
            &self.text,
            &self.tokens,
            self.prompt_positions,
            self.forwards,
        ) == (
            &other.text,
            &other.tokens,
            other.prompt_positions,
            other.forwards,
        )
    }
}

impl Generation {
    /// Decoder passes per second after the prefill (`None` with a single pass).
    pub fn decode_per_s(&self) -> Option<f64> {
        let after = self.total_s - self.prefill_s;
        (self.forwards > 1 && after > 0.0).then(|| (self.forwards - 1) as f64 / after)
    }
}

/// Tokens grouped by their first character, for fast masking, and the three-digit number
/// tokens (for label smoothing).
#[derive(Debug, Clone)]
pub(super) struct ConstrainedVocab {
    by_first: Vec<Vec<(u32, String)>>,
    /// The ids of `000` to `999`, when the tokenizer has every one.
    three_digits: Option<Vec<u32>>,
    /// Each token's value when it is one of them.
    digit_value: Vec<Option<u16>>,
}

impl ConstrainedVocab {
    pub(super) fn new(tokenizer: &Tokenizer) -> ConstrainedVocab {
        let mut by_first = vec![Vec::new(); 128];
        for (id, surface) in tokenizer.surfaces().iter().enumerate() {
            // Special tokens never belong to an answer.
            if surface.is_empty()
                || (surface.starts_with('<') && surface.len() > 1 && surface.ends_with('>'))
            {
                continue;
            }
            if let Some(first) = surface.chars().next().filter(char::is_ascii) {
                by_first[first as usize].push((id as u32, surface.clone()));
            }
        }
        let surfaces = tokenizer.surfaces();
        let mut digit_value = vec![None; surfaces.len()];
        let mut three = vec![None; 1000];
        for (id, surface) in surfaces.iter().enumerate() {
            if surface.len() == 3 && surface.bytes().all(|b| b.is_ascii_digit()) {
                if let Ok(v) = surface.parse::<u16>() {
                    three[v as usize] = Some(id as u32);
                    digit_value[id] = Some(v);
                }
            }
        }
        let three_digits: Option<Vec<u32>> = three.into_iter().collect();
        if three_digits.is_none() {
            digit_value.iter_mut().for_each(|v| *v = None);
        }
        ConstrainedVocab {
            by_first,
            three_digits,
            digit_value,
        }
    }

    /// The ids of the tokens `000` to `999`, in order, when the tokenizer has all of them.
    pub(super) fn three_digit_tokens(&self) -> Option<&[u32]> {
        self.three_digits.as_deref()
    }

    /// The value of a three-digit token (`None` for any other).
    pub(super) fn three_digit_value(&self, id: u32) -> Option<u16> {
        self.digit_value.get(id as usize).copied().flatten()
    }

    /// Every token that keeps `prefix` a valid prefix, with the state after it. At the start
    /// of the answer a token may also bring one leading space (SentencePiece's `▁The` after
    /// `ASSISTANT:`), which is not part of the answer.
    fn allowed(&self, prefix: &ResponsePrefix) -> Vec<(u32, ResponsePrefix)> {
        let mut out = Vec::new();
        for c in prefix.allowed().iter() {
            for (id, surface) in &self.by_first[c as usize] {
                let mut next = *prefix;
                if next.push_str(surface).is_ok() {
                    out.push((*id, next));
                }
            }
        }
        if prefix.consumed() == 0 {
            for (id, surface) in &self.by_first[usize::from(b' ')] {
                let rest = &surface[1..];
                let mut next = *prefix;
                if !rest.is_empty() && next.push_str(rest).is_ok() {
                    out.push((*id, next));
                }
            }
        }
        out
    }
}

impl Llarva {
    /// The tokens constrained decoding allows after `prefix`, with the state after each (the
    /// tests' and the bench's view of the mask).
    #[cfg(any(test, feature = "bench"))]
    pub(crate) fn allowed_tokens(&self, prefix: &ResponsePrefix) -> Vec<(u32, ResponsePrefix)> {
        self.vocab.allowed(prefix)
    }

    /// Writes an answer of `shape` after `prompt` with a KV cache, every token masked to those
    /// that keep the text a valid prefix; stops when the answer is complete. A token that the
    /// grammar forces (a label, a separator) costs no forward of its own: it goes through the
    /// decoder with the next chosen token.
    ///
    /// # Errors
    /// [`ModelError::Generation`] when no token fits (a tokenizer without single-character
    /// tokens) or the answer is not complete after `max_new_tokens`.
    pub fn generate(
        &self,
        image: &Tensor,
        prompt: &[u32],
        shape: AnswerShape,
        generation: &GenerationConfig,
    ) -> Result<Generation> {
        let mut rng = SplitMix64::new(generation.seed);
        let sampling = generation.sampling;
        let sigma = self.config.number_smoothing;
        let vocab = &self.vocab;
        self.decode_loop(
            image,
            prompt,
            shape,
            generation.max_new_tokens,
            generation.stop_after_actions,
            |scores, candidates, _| {
                Ok(scores.map_or(0, |s| {
                    match (sampling, sigma > 0.0) {
                        (Sampling::Greedy, true) => choose_number(s, candidates, vocab, sigma),
                        _ => None,
                    }
                    .unwrap_or_else(|| choose(s, candidates, sampling, &mut rng))
                }))
            },
        )
    }

    /// The log-probability of `answer` after `prompt` under constrained decoding (the model's
    /// distribution renormalised over the allowed tokens at each step), computed along the same
    /// path as [`Llarva::generate`]: the prefill, then cached steps that skip forced tokens.
    /// Ranks candidate answers, and measures decoding cost for an answer of known length.
    ///
    /// # Errors
    /// [`ModelError::Generation`] when `answer` is not a complete answer of `shape` in this
    /// tokenizer's greedy segmentation, or when the model's pointing head writes its points
    /// ([`crate::LlarvaConfig::pointing_writes`]).
    pub fn score_answer(
        &self,
        image: &Tensor,
        prompt: &[u32],
        shape: AnswerShape,
        answer: &str,
    ) -> Result<f64> {
        Ok(self.score(image, prompt, shape, answer)?.0)
    }

    /// [`Llarva::score_answer`] with the decoding it went through.
    pub(crate) fn score(
        &self,
        image: &Tensor,
        prompt: &[u32],
        shape: AnswerShape,
        answer: &str,
    ) -> Result<(f64, Generation)> {
        if self.config.pointing_writes {
            return Err(ModelError::Generation(
                "this model's pointing head writes its points, which have no token \
                 probabilities to score"
                    .into(),
            ));
        }
        let ids = self.tokenizer.encode(answer)?;
        let mut log_prob = 0f64;
        let generation = self.decode_loop(
            image,
            prompt,
            shape,
            ids.len(),
            false,
            |scores, candidates, step| {
                let want = ids.get(step).copied();
                let pick = candidates
                    .iter()
                    .position(|(id, _)| Some(*id) == want)
                    .ok_or_else(|| {
                        ModelError::Generation(format!(
                            "token {want:?} at step {step} of {answer:?} is not allowed there"
                        ))
                    })?;
                // A forced token has probability 1 under the renormalised distribution.
                let Some(scores) = scores else {
                    return Ok(pick);
                };
                let logit = |id: u32| {
                    scores
                        .get(id as usize)
                        .copied()
                        .unwrap_or(f32::NEG_INFINITY)
                };
                let max = candidates
                    .iter()
                    .map(|(id, _)| logit(*id))
                    .fold(f32::NEG_INFINITY, f32::max);
                let total: f64 = candidates
                    .iter()
                    .map(|(id, _)| f64::from(logit(*id) - max).exp())
                    .sum();
                let chosen = f64::from(logit(candidates[pick].0) - max);
                log_prob += chosen - total.ln();
                Ok(pick)
            },
        )?;
        if generation.tokens != ids {
            return Err(ModelError::Generation(format!(
                "{answer:?} is complete after {} of its {} tokens",
                generation.tokens.len(),
                ids.len()
            )));
        }
        Ok((log_prob, generation))
    }

    /// The decoding loop behind [`Llarva::generate`] and [`Llarva::score_answer`]. `pick`
    /// chooses among the allowed tokens from the logits of the position before; it gets no
    /// logits where the grammar leaves no choice. Text the grammar forces (a label, a
    /// separator, closing brackets: [`ResponsePrefix::forced`]) goes in as the tokenizer
    /// segments it, without logits, and the tokens since the last choice go through the
    /// decoder together when the next choice needs logits; the prompt's prefill takes the
    /// answer's forced opening with it (jump-forward decoding, as in SGLang).
    fn decode_loop(
        &self,
        image: &Tensor,
        prompt: &[u32],
        shape: AnswerShape,
        max_new_tokens: usize,
        stop_after_actions: bool,
        mut pick: impl FnMut(Option<&[f32]>, &[(u32, ResponsePrefix)], usize) -> Result<usize>,
    ) -> Result<Generation> {
        let start = std::time::Instant::now();
        let mut prefill_s = None;
        let mut prefix = ResponsePrefix::new(shape)?;
        let features = self.image_features_inference(&image.unsqueeze(0)?)?;
        let prompt_embeds = self.embed_sequence(prompt, &features.get(0)?)?;
        let prompt_positions = prompt_embeds.dim(0)?;
        let mut cache = KvCache::new();
        // What the decoder has not seen yet: the prompt until the first choice, then the
        // tokens chosen or forced since the last choice.
        let mut unseen_prompt = Some(prompt_embeds);
        let mut unseen: Vec<u32> = Vec::new();
        let mut tokens: Vec<u32> = Vec::new();
        let mut text = String::new();
        let mut first_tokens = std::collections::HashMap::new();
        let mut forwards = 0;
        // A model whose pointing head writes the points: the image tokens' final states
        // (from the prefill; the answer cannot change them), and the pointed tokens whose
        // image embeddings join the first token of their point (index into `unseen`).
        let pointer = self
            .pointing_head
            .as_ref()
            .filter(|_| self.config.pointing_writes);
        let image_at = prompt
            .iter()
            .position(|t| *t == self.config.image_token_index)
            .unwrap_or(0);
        let patches = features.dim(1)?;
        let mut image_states: Option<Tensor> = None;
        let mut fed: Vec<(u32, u32)> = Vec::new();
        // The token pointed at for each trace point so far; where actions sit at points
        // (`actions_at`), action k's tokens take point k + 1's embedding.
        let mut pointed: Vec<u32> = Vec::new();
        let actions_at = pointer.is_some() && self.config.actions_at_points && shape.trace;
        'answer: while !prefix.is_complete() {
            let forced = prefix.forced();
            let run = match forced.is_empty() || !self.jump_forward {
                true => None,
                false => self
                    .tokenizer
                    .forced_tokens(
                        tokens.last().copied(),
                        &forced,
                        &continuations(prefix, &forced),
                        &mut first_tokens,
                    )?
                    .filter(|run| !run.is_empty()),
            };
            let steps: Vec<Option<u32>> = match run {
                Some(run) => run.into_iter().map(Some).collect(),
                None => vec![None],
            };
            for step in steps {
                if tokens.len() >= max_new_tokens {
                    return Err(ModelError::Generation(format!(
                        "the answer was not complete after {max_new_tokens} tokens: {text:?}"
                    )));
                }
                if prompt_positions + tokens.len()
                    >= self.config.text_config.max_position_embeddings
                {
                    return Err(ModelError::Generation(format!(
                        "the context of {} positions is full before the answer is complete: \
                         {text:?}",
                        self.config.text_config.max_position_embeddings
                    )));
                }
                let candidates = match step {
                    Some(token) => {
                        let surface = &self.tokenizer.surfaces()[token as usize];
                        let mut next = prefix;
                        let body = match prefix.consumed() {
                            0 => surface.strip_prefix(' ').unwrap_or(surface),
                            _ => surface,
                        };
                        if next.push_str(body).is_err() {
                            return Err(ModelError::Generation(format!(
                                "the forced text {forced:?} does not follow {text:?} as \
                                 tokenised ({surface:?})"
                            )));
                        }
                        vec![(token, next)]
                    }
                    None => self.vocab.allowed(&prefix),
                };
                if candidates.is_empty() {
                    return Err(ModelError::Generation(format!(
                        "no token of the vocabulary can follow {text:?}"
                    )));
                }
                let pointing = pointer.is_some() && step.is_none() && prefix.at_point_start();
                let needs_state = pointing || !(candidates.len() == 1 && self.jump_forward);
                let state = match needs_state {
                    false => None,
                    true => {
                        let mut parts = Vec::with_capacity(2);
                        parts.extend(unseen_prompt.take());
                        if !unseen.is_empty() {
                            let mut embeds = self.embed_ids(&unseen)?;
                            if !fed.is_empty() {
                                let (at, image): (Vec<u32>, Vec<u32>) = fed.drain(..).unzip();
                                let rows = features
                                    .get(0)?
                                    .index_select(&Tensor::new(image, &self.device)?, 0)?;
                                embeds =
                                    embeds.index_add(&Tensor::new(at, &self.device)?, &rows, 0)?;
                            }
                            parts.push(embeds);
                            unseen.clear();
                        }
                        let x = Tensor::cat(&parts, 0)?.unsqueeze(0)?;
                        forwards += 1;
                        Some(match (pointer, &image_states) {
                            (Some(_), None) => {
                                // The prefill: every position's state, the image tokens' kept.
                                let all = self
                                    .language_model
                                    .forward_embeds_fused(&x, Some(&mut cache))?;
                                image_states = Some(all.get(0)?.narrow(0, image_at, patches)?);
                                let n = all.dim(1)?;
                                all.narrow(1, n - 1, 1)?
                            }
                            _ => self.language_model.forward_embeds_last(&x, &mut cache)?,
                        })
                    }
                };
                if let (true, Some(head), Some(state), Some(image)) =
                    (pointing, pointer, &state, &image_states)
                {
                    // The pointing head writes the point's digits.
                    prefill_s.get_or_insert_with(|| start.elapsed().as_secs_f64());
                    let scores = head.scores(&state.reshape((1, ()))?, &image.unsqueeze(0)?)?;
                    let side = self.config.image_tokens_per_side();
                    let [fx, fy] = read_point(&scores.flatten_all()?.to_vec1::<f32>()?, side);
                    let (width, height) = shape_size(&shape);
                    let pixel = |f: f64, extent: u32| {
                        ((f * f64::from(extent)).floor() as i32).clamp(0, extent as i32 - 1)
                    };
                    let point = llarva_prompt::Point {
                        x: pixel(fx, width),
                        y: pixel(fy, height),
                    };
                    let token = super::Pointing::at_pixel(0, point, (width, height)).token(side);
                    let written = format!("{}, {}", point.x, point.y);
                    fed.push((unseen.len() as u32, token as u32));
                    pointed.push(token as u32);
                    for id in self.tokenizer.encode(&written)? {
                        let surface = &self.tokenizer.surfaces()[id as usize];
                        if prefix.push_str(surface).is_err() {
                            return Err(ModelError::Generation(format!(
                                "the pointed point {written:?} does not follow {text:?}"
                            )));
                        }
                        tokens.push(id);
                        unseen.push(id);
                        text.push_str(surface);
                    }
                    continue 'answer;
                }
                let index = match state {
                    None => pick(None, &candidates, tokens.len())?,
                    Some(state) => {
                        let scores = self.language_model.step_logits(&state)?;
                        prefill_s.get_or_insert_with(|| start.elapsed().as_secs_f64());
                        pick(Some(&scores), &candidates, tokens.len())?
                    }
                };
                let (token, next) = candidates[index.min(candidates.len() - 1)];
                let surface = &self.tokenizer.surfaces()[token as usize];
                if let (true, Some(k)) = (actions_at, prefix.in_action()) {
                    // A token of action k's values (its closing `]` is not one).
                    if let (false, Some(&image)) = (surface.starts_with(']'), pointed.get(k + 1)) {
                        fed.push((unseen.len() as u32, image));
                    }
                }
                prefix = next;
                tokens.push(token);
                unseen.push(token);
                text.push_str(if text.is_empty() {
                    surface.strip_prefix(' ').unwrap_or(surface)
                } else {
                    surface
                });
                if prefix.is_complete() || (stop_after_actions && actions_done(&prefix, &text)) {
                    break 'answer;
                }
            }
        }
        let total_s = start.elapsed().as_secs_f64();
        Ok(Generation {
            text,
            tokens,
            prompt_positions,
            forwards,
            prefill_s: prefill_s.unwrap_or(total_s),
            total_s,
        })
    }
}

/// The image size the trace points of `shape` lie in.
fn shape_size(shape: &AnswerShape) -> (u32, u32) {
    (shape.image.width, shape.image.height)
}

/// What may follow `forced` after `prefix`, up to the next choice: each allowed character
/// with the text the grammar then forces (none once the answer is complete).
fn continuations(prefix: ResponsePrefix, forced: &str) -> Vec<String> {
    let mut end = prefix;
    if end.push_str(forced).is_err() {
        return Vec::new();
    }
    end.allowed()
        .iter()
        .map(|c| {
            let mut next = end;
            next.push(c);
            format!("{c}{}", next.forced())
        })
        .collect()
}

/// Whether an actions-first answer has just closed its actions (only the trace label may
/// follow).
fn actions_done(prefix: &ResponsePrefix, text: &str) -> bool {
    let shape = prefix.shape();
    shape.trace
        && shape.format.order == llarva_prompt::AnswerOrder::ActionsFirst
        && text.ends_with(']')
        && text.starts_with("The next action step")
        && !text.contains("The trajectory")
        && {
            let mut probe = *prefix;
            probe.push_str(". The trajectory: [").is_ok()
        }
}

/// Greedy decoding matched to number smoothing ([`crate::LlarvaConfig::number_smoothing`]),
/// where at least two three-digit tokens are allowed: a model trained on Gaussian targets
/// spreads a value's probability over neighbouring tokens, so the single most likely token
/// can be another kind of token (the two-digit `05` of a constant dimension) although most
/// of the mass says "a three-digit value near v". The three-digit tokens are taken as one
/// choice against each other token by their total probability, and within them the value
/// whose neighbourhood (the same Gaussian) holds the most. `None` where fewer than two
/// three-digit tokens are allowed.
fn choose_number(
    scores: &[f32],
    candidates: &[(u32, ResponsePrefix)],
    vocab: &ConstrainedVocab,
    sigma: f64,
) -> Option<usize> {
    let logit = |i: usize| {
        f64::from(
            scores
                .get(candidates[i].0 as usize)
                .copied()
                .unwrap_or(f32::NEG_INFINITY),
        )
    };
    let digits: Vec<(usize, f64)> = (0..candidates.len())
        .filter_map(|i| {
            vocab
                .three_digit_value(candidates[i].0)
                .map(|v| (i, f64::from(v)))
        })
        .collect();
    if digits.len() < 2 {
        return None;
    }
    let max = (0..candidates.len())
        .map(logit)
        .fold(f64::NEG_INFINITY, f64::max);
    let p = |i: usize| (logit(i) - max).exp();
    let number_mass: f64 = digits.iter().map(|&(i, _)| p(i)).sum();
    let other = (0..candidates.len())
        .filter(|i| vocab.three_digit_value(candidates[*i].0).is_none())
        .max_by(|a, b| p(*a).total_cmp(&p(*b)));
    if let Some(other) = other {
        if p(other) > number_mass {
            return Some(other);
        }
    }
    // The allowed values' probabilities on the 0..1000 line, blurred within 4 sigma.
    let mut line = [0f64; 1000];
    for &(i, v) in &digits {
        line[v as usize] += p(i);
    }
    let reach = (4.0 * sigma).ceil() as i64;
    let kernel: Vec<f64> = (-reach..=reach)
        .map(|d| (-((d * d) as f64) / (2.0 * sigma * sigma)).exp())
        .collect();
    let blurred = |v: f64| -> f64 {
        let v = v as i64;
        (-reach..=reach)
            .filter_map(|d| {
                let u = usize::try_from(v + d).ok().filter(|u| *u < 1000)?;
                Some(line[u] * kernel[(d + reach) as usize])
            })
            .sum()
    };
    digits
        .iter()
        .map(|&(i, v)| (i, blurred(v)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

/// Picks an index into `candidates` from `scores` (logits by token id).
fn choose(
    scores: &[f32],
    candidates: &[(u32, ResponsePrefix)],
    sampling: Sampling,
    rng: &mut SplitMix64,
) -> usize {
    let logit = |i: usize| {
        scores
            .get(candidates[i].0 as usize)
            .copied()
            .unwrap_or(f32::NEG_INFINITY)
    };
    let greedy = || {
        (0..candidates.len())
            .max_by(|&a, &b| logit(a).total_cmp(&logit(b)))
            .unwrap_or(0)
    };
    match sampling {
        Sampling::Greedy => greedy(),
        Sampling::TopP { temperature, top_p } => {
            if temperature <= 0.0 || !temperature.is_finite() {
                return greedy();
            }
            let max = (0..candidates.len())
                .map(logit)
                .fold(f32::NEG_INFINITY, f32::max);
            let mut probs: Vec<(usize, f64)> = (0..candidates.len())
                .map(|i| (i, (f64::from(logit(i) - max) / temperature).exp()))
                .collect();
            let total: f64 = probs.iter().map(|p| p.1).sum();
            if !(total > 0.0 && total.is_finite()) {
                return greedy();
            }
            probs.sort_by(|a, b| b.1.total_cmp(&a.1));
            let mut kept = Vec::new();
            let mut mass = 0.0;
            for (i, p) in probs {
                kept.push((i, p / total));
                mass += p / total;
                if mass >= top_p.clamp(0.0, 1.0) {
                    break;
                }
            }
            let mut draw = rng.next_f64() * mass;
            for (i, p) in &kept {
                if draw < *p {
                    return *i;
                }
                draw -= p;
            }
            kept.last().map_or(0, |k| k.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{LlarvaConfig, Tokenizer};
    use candle_core::{Device, IndexOp};
    use image::RgbImage;
    use llarva_prompt::{ImageSize, Instruction};

    /// Where a spread of three-digit values outweighs the single most likely token, greedy
    /// number decoding writes the middle of the spread; where one other token holds more than
    /// all of them, that token.
    #[test]
    fn number_decoding_takes_the_three_digit_values_as_one_choice() -> Result<()> {
        let tokenizer = Tokenizer::grammar()?;
        let vocab = ConstrainedVocab::new(&tokenizer);
        let id = |s: &str| -> u32 {
            tokenizer
                .surfaces()
                .iter()
                .position(|t| t == s)
                .map(|i| i as u32)
                .unwrap_or(u32::MAX)
        };
        let prefix = ResponsePrefix::new(AnswerShape::new(1, 1))?;
        let mut candidates: Vec<(u32, ResponsePrefix)> = (0..1000)
            .map(|v| (id(&format!("{v:03}")), prefix))
            .collect();
        candidates.push((id("05"), prefix));
        let mut scores = vec![f32::NEG_INFINITY; tokenizer.vocab_size()];
        // A Gaussian of 30 values around 600 over the three-digit tokens, each below `05`.
        for v in 0..1000 {
            let d = (f64::from(v) - 600.0) / 30.0;
            scores[candidates[v as usize].0 as usize] = (-0.5 * d * d) as f32;
        }
        scores[id("05") as usize] = 2.0;
        let greedy = choose(
            &scores,
            &candidates,
            Sampling::Greedy,
            &mut SplitMix64::new(0),
        );
        assert_eq!(candidates[greedy].0, id("05"));
        let pick = choose_number(&scores, &candidates, &vocab, 30.0).unwrap();
        assert_eq!(vocab.three_digit_value(candidates[pick].0), Some(600));
        // e^6 outweighs the Gaussian's mass (about 75).
        scores[id("05") as usize] = 6.0;
        let pick = choose_number(&scores, &candidates, &vocab, 30.0).unwrap();
        assert_eq!(candidates[pick].0, id("05"));
        // Fewer than two three-digit tokens: no number choice.
        assert!(choose_number(&scores, &candidates[999..], &vocab, 30.0).is_none());
        Ok(())
    }

    /// Jump-forward decoding through the KV cache writes the answer that uncached forwards
    /// write, and scores it with the same log-probability.
    #[test]
    fn skipping_forced_tokens_matches_one_forward_per_token() -> Result<()> {
        let tokenizer = Tokenizer::grammar()?;
        let config = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
        let model = Llarva::random(config, tokenizer, 3, false, &Device::Cpu)?;
        let image = RgbImage::from_fn(32, 32, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 8) as u8, 90])
        });
        let pixels = model.preprocess(&image)?;
        for order in [
            llarva_prompt::AnswerOrder::TraceFirst,
            llarva_prompt::AnswerOrder::ActionsFirst,
        ] {
            let instruction = Instruction::example();
            let size = ImageSize {
                width: 32,
                height: 32,
            };
            let mut shape = model.answer_shape(&instruction, size)?;
            shape.format.order = order;
            let prompt = model.prompt_ids(&instruction)?;
            let generation =
                model.generate(&pixels, &prompt, shape, &GenerationConfig::default())?;

            // One uncached forward per choice, forced text appended as tokenised: greedy, or
            // along `want`; returns the tokens, their log-probability renormalised over the
            // allowed tokens, and the count of forced tokens.
            let reference = |want: Option<&[u32]>| -> Result<(Vec<u32>, f64, usize)> {
                let mut prefix = ResponsePrefix::new(shape)?;
                let (mut ids, mut tokens, mut log_prob) = (prompt.clone(), vec![], 0f64);
                let mut forced = 0;
                while !prefix.is_complete() {
                    // The forced text as the tokenizer segments it, no logits needed.
                    let text = prefix.forced();
                    let run = match text.is_empty() {
                        true => None,
                        false => model
                            .tokenizer()
                            .forced_tokens(
                                tokens.last().copied(),
                                &text,
                                &continuations(prefix, &text),
                                &mut std::collections::HashMap::new(),
                            )?
                            .filter(|run| !run.is_empty()),
                    };
                    if let Some(run) = run {
                        for token in run {
                            let surface = &model.tokenizer().surfaces()[token as usize];
                            assert!(prefix.push_str(surface).is_ok(), "{surface:?}");
                            ids.push(token);
                            tokens.push(token);
                            forced += 1;
                        }
                        continue;
                    }
                    let logits = model.logits(&pixels, &ids)?;
                    let last: Vec<f32> = logits.i(logits.dim(0)? - 1)?.to_vec1()?;
                    let candidates = model.allowed_tokens(&prefix);
                    let logit = |i: usize| f64::from(last[candidates[i].0 as usize]);
                    let index = match want {
                        Some(want) => candidates
                            .iter()
                            .position(|c| Some(&c.0) == want.get(tokens.len()))
                            .ok_or_else(|| {
                                ModelError::Generation(format!(
                                    "{:?} is not allowed after {:?}",
                                    want.get(tokens.len())
                                        .map(|&w| model.tokenizer().surfaces()[w as usize].clone()),
                                    model.tokenizer().decode(&tokens)
                                ))
                            })?,
                        None => (0..candidates.len())
                            .max_by(|&a, &b| logit(a).total_cmp(&logit(b)))
                            .unwrap_or(0),
                    };
                    let max = logit(index).max(logit(0));
                    let total: f64 = (0..candidates.len()).map(|i| (logit(i) - max).exp()).sum();
                    log_prob += logit(index) - max - total.ln();
                    let (token, next) = candidates[index];
                    ids.push(token);
                    tokens.push(token);
                    prefix = next;
                }
                Ok((tokens, log_prob, forced))
            };
            let (greedy, _, forced) = reference(None)?;
            assert!(forced > 5, "{order:?}: only {forced} forced tokens");
            assert_eq!(generation.tokens, greedy, "{order:?}");
            let ids = model.tokenizer().encode(&generation.text)?;
            let (_, log_prob, _) = reference(Some(&ids))?;
            let scored = model.score_answer(&pixels, &prompt, shape, &generation.text)?;
            assert!(
                (scored - log_prob).abs() < 1e-3 * (1.0 + log_prob.abs()),
                "{order:?}: {scored} against {log_prob}"
            );
        }
        Ok(())
    }
}
