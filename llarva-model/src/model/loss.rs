//! The training loss: next-token cross-entropy on the answer tokens, plus the pointing head's
//! loss where an example points ([`crate::LlarvaConfig::pointing_weight`]), and the logits of a whole
//! sequence. The optimizer and its schedule are the trainer's.
use candle_core::{DType, Tensor};

use super::{Llarva, TrainExample};
use crate::error::{ModelError, Result};

/// The pointing head: query and key maps of the decoder's last states, whose scaled dot
/// products score the image tokens for one answer state.
#[derive(Debug, Clone)]
pub(super) struct PointingHead {
    pub(super) query: Tensor,
    pub(super) key: Tensor,
}

/// Width of the pointing head's queries and keys.
pub(super) const POINTING_WIDTH: usize = 64;

impl PointingHead {
    /// The scores of `image` (`n x tokens x hidden`, the decoder's states at the image
    /// tokens) from `answer` (`n x hidden`, the pointing states): `n x tokens`, the scaled
    /// dot products of their query and keys.
    pub(super) fn scores(&self, answer: &Tensor, image: &Tensor) -> candle_core::Result<Tensor> {
        let (n, tokens, hidden) = image.dims3()?;
        let query = answer
            .matmul(&self.query.t()?)?
            .reshape((n, 1, POINTING_WIDTH))?;
        let keys = image
            .reshape((n * tokens, hidden))?
            .matmul(&self.key.t()?)?
            .reshape((n, tokens, POINTING_WIDTH))?;
        (query.matmul(&keys.transpose(1, 2)?)? / (POINTING_WIDTH as f64).sqrt())?
            .reshape((n, tokens))
    }
}

/// A Gaussian of standard deviation `sigma` (a fraction of the image's side) at `at`
/// (fractions of width and height) over the centres of a `side x side` token grid, row-major,
/// summing to 1.
pub(super) fn gaussian_target(at: [f32; 2], side: usize, sigma: f64) -> Vec<f32> {
    let centre = |i: usize| (i as f64 + 0.5) / side as f64;
    let mut q: Vec<f64> = (0..side * side)
        .map(|k| {
            let (dx, dy) = (
                centre(k % side) - f64::from(at[0]),
                centre(k / side) - f64::from(at[1]),
            );
            (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let total: f64 = q.iter().sum();
    if total > 0.0 {
        q.iter_mut().for_each(|v| *v /= total);
    } else {
        // Far outside the grid: the nearest token.
        let nearest = super::Pointing {
            answer_token: 0,
            at,
            writes: 0,
        }
        .token(side);
        q[nearest] = 1.0;
    }
    q.into_iter().map(|v| v as f32).collect()
}

/// Where scores over a `side x side` token grid point: the peak token, then the
/// softmax-weighted mean of the token centres in its 3 x 3 neighbourhood, as fractions of
/// the image's width and height. Finer than a token: the neighbours' scores say where in the
/// peak token the point lies.
pub(super) fn read_point(scores: &[f32], side: usize) -> [f64; 2] {
    let peak = scores
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(k, _)| k);
    let (row, col) = ((peak / side) as i64, (peak % side) as i64);
    let top = f64::from(scores[peak]);
    let (mut sum, mut x, mut y) = (0.0, 0.0, 0.0);
    for r in (row - 1).max(0)..=(row + 1).min(side as i64 - 1) {
        for c in (col - 1).max(0)..=(col + 1).min(side as i64 - 1) {
            let w = (f64::from(scores[(r * side as i64 + c) as usize]) - top).exp();
            sum += w;
            x += w * (c as f64 + 0.5);
            y += w * (r as f64 + 0.5);
        }
    }
    [x / sum / side as f64, y / sum / side as f64]
}

impl Llarva {
    /// Mean next-token cross-entropy over the answer tokens of `batch` (right-padded; the
    /// language-model head runs only at supervised positions).
    ///
    /// # Errors
    /// [`ModelError::Data`] for an empty batch or an example without answer tokens.
    pub fn loss(&self, batch: &[TrainExample]) -> Result<Tensor> {
        if batch.is_empty() {
            return Err(ModelError::Data("empty batch".into()));
        }
        let images: Vec<&Tensor> = batch.iter().map(|e| &e.image).collect();
        let features = self.image_features(&Tensor::stack(&images, 0)?)?;
        let patches = features.dim(1)?;
        let hidden = self.config.text_config.hidden_size;
        let mut sequences = Vec::with_capacity(batch.len());
        let mut positions = Vec::new();
        let mut targets = Vec::new();
        let mut lengths = Vec::with_capacity(batch.len());
        for (i, example) in batch.iter().enumerate() {
            if example.answer.is_empty() {
                return Err(ModelError::Data(format!(
                    "example {i} has no answer tokens"
                )));
            }
            let ids: Vec<u32> = example
                .prompt
                .iter()
                .chain(&example.answer)
                .copied()
                .collect();
            let image = features.get(i)?;
            let mut seq = self.embed_sequence(&ids, &image)?;
            // Where the pointing head writes a point, the pointed token's image embedding
            // joins the point's first token (teacher forcing: the target's token).
            // Where an action sits at a point, the same embedding joins each of its tokens.
            let side = self.config.image_tokens_per_side();
            let first = example.prompt.len() - 1 + patches;
            let mut fed: Vec<(u32, u32)> = example
                .pointing
                .iter()
                .filter(|p| p.writes > 0)
                .map(|p| ((first + p.answer_token) as u32, p.token(side) as u32))
                .collect();
            for (point, answer_tokens) in &example.fed_actions {
                let p = example.pointing.get(*point).ok_or_else(|| {
                    ModelError::Data(format!(
                        "example {i} feeds its actions from point {point} of {}",
                        example.pointing.len()
                    ))
                })?;
                let token = p.token(side) as u32;
                fed.extend(answer_tokens.clone().map(|j| ((first + j) as u32, token)));
            }
            if !fed.is_empty() {
                let (at, tokens): (Vec<u32>, Vec<u32>) = fed.into_iter().unzip();
                let rows = image.index_select(&Tensor::new(tokens, &self.device)?, 0)?;
                seq = seq.index_add(&Tensor::new(at, &self.device)?, &rows, 0)?;
            }
            lengths.push(seq.dim(0)?);
            sequences.push(seq);
        }
        let max_len = lengths.iter().copied().max().unwrap_or(0);
        let mut padded = Vec::with_capacity(batch.len());
        for (i, (seq, len)) in sequences.into_iter().zip(&lengths).enumerate() {
            let example = &batch[i];
            // Answer token j sits at position prompt - 1 + patches + j in the expanded
            // sequence; the hidden state one before predicts it.
            let first = example.prompt.len() - 1 + patches;
            let written = |j: usize| {
                example
                    .pointing
                    .iter()
                    .any(|p| (p.answer_token..p.answer_token + p.writes).contains(&j))
            };
            for (j, token) in example.answer.iter().enumerate() {
                if written(j) {
                    continue;
                }
                positions.push((i * max_len + first + j - 1) as u32);
                targets.push(*token);
            }
            padded.push(if *len < max_len {
                let pad = Tensor::zeros((max_len - len, hidden), DType::F32, &self.device)?;
                Tensor::cat(&[&seq, &pad], 0)?
            } else {
                seq
            });
        }
        let x = Tensor::stack(&padded, 0)?;
        let states = self.language_model.forward_embeds(&x, None)?;
        let states = states.reshape((batch.len() * max_len, hidden))?;
        let positions = Tensor::new(positions, &self.device)?;
        let logits = self
            .language_model
            .logits(&states.index_select(&positions, 0)?)?;
        let loss = self.token_loss(&logits, &targets)?;
        match &self.pointing_head {
            Some(head) => match self.pointing_loss(head, batch, &states, max_len, patches)? {
                Some(pointing) => Ok((loss + (pointing * self.config.pointing_weight)?)?),
                None => Ok(loss),
            },
            None => Ok(loss),
        }
    }

    /// The next-token cross-entropy of `logits` (`positions x vocab`) against `targets`,
    /// with the three-digit number tokens' targets smoothed over their neighbours
    /// ([`crate::LlarvaConfig::number_smoothing`]).
    fn token_loss(&self, logits: &Tensor, targets: &[u32]) -> Result<Tensor> {
        let sigma = self.config.number_smoothing;
        let digits = self.vocab.three_digit_tokens();
        let smoothed: Vec<(usize, u32)> = match (sigma > 0.0, digits) {
            (true, Some(_)) => targets
                .iter()
                .enumerate()
                .filter_map(|(row, t)| {
                    self.vocab
                        .three_digit_value(*t)
                        .map(|value| (row, u32::from(value)))
                })
                .collect(),
            _ => Vec::new(),
        };
        let hard = Tensor::new(targets, &self.device)?;
        if smoothed.is_empty() {
            return Ok(candle_nn::loss::cross_entropy(logits, &hard)?);
        }
        let digits = digits.unwrap_or_default();
        let log_p = candle_nn::ops::log_softmax(logits, 1)?;
        // The plain rows' log-probability of their token (the smoothed rows masked out), and
        // the smoothed rows' expected log-probability under the Gaussian over the 1 000
        // three-digit tokens: no dense target over the whole vocabulary.
        let mut plain = vec![1f32; targets.len()];
        let mut q = Vec::with_capacity(smoothed.len() * 1000);
        for &(row, value) in &smoothed {
            plain[row] = 0.0;
            let weights: Vec<f64> = (0..1000)
                .map(|v| (-(f64::from(v) - f64::from(value)).powi(2) / (2.0 * sigma * sigma)).exp())
                .collect();
            let total: f64 = weights.iter().sum();
            q.extend(weights.iter().map(|w| (w / total) as f32));
        }
        let n = targets.len();
        let picked = log_p.gather(&hard.unsqueeze(1)?, 1)?.squeeze(1)?;
        let plain = (picked * Tensor::from_vec(plain, n, &self.device)?)?.sum_all()?;
        let rows: Vec<u32> = smoothed.iter().map(|(row, _)| *row as u32).collect();
        let soft_log_p = log_p
            .index_select(&Tensor::new(rows, &self.device)?, 0)?
            .index_select(&Tensor::new(digits, &self.device)?, 1)?;
        let q = Tensor::from_vec(q, (smoothed.len(), 1000), &self.device)?;
        let soft = (q * soft_log_p)?.sum_all()?;
        Ok(((plain + soft)? / n as f64)?.neg()?)
    }

    /// The pointing loss of the examples in `batch` that have a target: each one's answer
    /// state scores its image tokens through the pointing head, and the cross-entropy of
    /// those scores against the target: the token that holds the point, or a Gaussian around
    /// it ([`crate::LlarvaConfig::pointing_sigma_px`]). `None` when no example points.
    fn pointing_loss(
        &self,
        head: &PointingHead,
        batch: &[TrainExample],
        states: &Tensor,
        max_len: usize,
        patches: usize,
    ) -> Result<Option<Tensor>> {
        let image_id = self.config.image_token_index;
        let side = self.config.image_tokens_per_side();
        let (mut answer_at, mut image_at, mut targets) = (Vec::new(), Vec::new(), Vec::new());
        for (i, example) in batch.iter().enumerate() {
            for pointing in &example.pointing {
                if pointing.answer_token >= example.answer.len() {
                    return Err(ModelError::Data(format!(
                        "example {i} points from answer token {}, outside its {} answer tokens",
                        pointing.answer_token,
                        example.answer.len()
                    )));
                }
                let image = example.prompt.iter().position(|t| *t == image_id).ok_or(
                    ModelError::ImageToken {
                        token: image_id,
                        found: 0,
                    },
                )?;
                let first = i * max_len + example.prompt.len() - 1 + patches;
                answer_at.push((first + pointing.answer_token - 1) as u32);
                image_at.extend((0..patches).map(|p| (i * max_len + image + p) as u32));
                targets.push(*pointing);
            }
        }
        if targets.is_empty() {
            return Ok(None);
        }
        let n = targets.len();
        let answer = states.index_select(&Tensor::new(answer_at, &self.device)?, 0)?;
        let image = states.index_select(&Tensor::new(image_at, &self.device)?, 0)?;
        let scores = head.scores(&answer, &image.reshape((n, patches, ()))?)?;
        let sigma = self.config.pointing_sigma_px / self.config.vision_config.image_size as f64;
        if sigma > 0.0 {
            let soft: Vec<f32> = targets
                .iter()
                .flat_map(|p| gaussian_target(p.at, side, sigma))
                .collect();
            let soft = Tensor::from_vec(soft, (n, patches), &self.device)?;
            let log_p = candle_nn::ops::log_softmax(&scores, 1)?;
            return Ok(Some((soft * log_p)?.sum(1)?.mean(0)?.neg()?));
        }
        let hard: Vec<u32> = targets.iter().map(|p| p.token(side) as u32).collect();
        let hard = Tensor::new(hard, &self.device)?;
        Ok(Some(candle_nn::loss::cross_entropy(&scores, &hard)?))
    }

    /// Logits at every position of the sequence `ids` with `image` (`3 x size x size`) at the
    /// image token: `positions x vocab`.
    ///
    /// # Errors
    /// As [`Llarva::embed_sequence`].
    pub fn logits(&self, image: &Tensor, ids: &[u32]) -> Result<Tensor> {
        let features = self.image_features(&image.unsqueeze(0)?)?;
        let x = self.embed_sequence(ids, &features.get(0)?)?.unsqueeze(0)?;
        let states = self.language_model.forward_embeds(&x, None)?;
        Ok(self.language_model.logits(&states.get(0)?)?)
    }
}
