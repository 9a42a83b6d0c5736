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
pub(crate) const POINTING_WIDTH: usize = 64;

/// The seed of the fed-value head's directions: the same in every model.
const FED_VALUE_SEED: u64 = 0xfed0_a1e5;

/// The fed-value head ([`crate::LlarvaConfig::fed_value_weight`]): `default_action_dim`
/// fixed orthonormal directions of the image embedding, whose components are the values of
/// the action fed it. Fixed, so the whole gradient goes into the tower and the projector,
/// which learn to write the values there (a learnt head from zero moves at the learning
/// rate, far too slowly).
#[derive(Debug, Clone)]
pub(super) struct FedValueHead {
    /// `default_action_dim x hidden`.
    directions: Tensor,
}

impl FedValueHead {
    /// The head of `config`'s widths.
    pub(super) fn new(config: &crate::LlarvaConfig, device: &candle_core::Device) -> Result<Self> {
        let hidden = config.text_config.hidden_size;
        let out = config.default_action_dim;
        let values: Vec<f32> = super::orthonormal(hidden, out, FED_VALUE_SEED)
            .into_iter()
            .flatten()
            .map(|v| v as f32)
            .collect();
        Ok(FedValueHead {
            directions: Tensor::from_vec(values, (out, hidden), device)?,
        })
    }

    /// The values the head reads from `embeddings` (`n x hidden`): `n x default_action_dim`.
    pub(super) fn read(&self, embeddings: &Tensor) -> candle_core::Result<Tensor> {
        embeddings.matmul(&self.directions.t()?)
    }
}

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

/// The image token (row-major) whose embedding `action` of example `i` is fed: the token
/// its point's target holds.
fn fed_token(
    example: &TrainExample,
    action: &super::FedAction,
    side: usize,
    i: usize,
) -> Result<u32> {
    let p = example.pointing.get(action.point).ok_or_else(|| {
        ModelError::Data(format!(
            "example {i} feeds an action from point {} of {}",
            action.point,
            example.pointing.len()
        ))
    })?;
    Ok(p.token(side) as u32)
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
            for action in &example.fed_actions {
                let token = fed_token(example, action, side, i)?;
                fed.extend(action.tokens.clone().map(|j| ((first + j) as u32, token)));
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
        let mut loss = self.token_loss(&logits, &targets)?;
        if let Some(head) = &self.fed_value_head {
            if let Some(fed) = self.fed_value_loss(head, batch, &features)? {
                loss = (loss + (fed * self.config.fed_value_weight)?)?;
            }
        }
        match &self.pointing_head {
            Some(head) => match self.pointing_loss(head, batch, &states, max_len, patches)? {
                Some(pointing) => Ok((loss + (pointing * self.config.pointing_weight)?)?),
                None => Ok(loss),
            },
            None => Ok(loss),
        }
    }

    /// The fed-value loss of `batch`: the squared error of what the fed-value head reads from
    /// the image embedding (from `features`, `batch x tokens x hidden`) each action is fed,
    /// against the action's values (at most `default_action_dim`), summed over the values and
    /// averaged over the actions: a sum, so that the one value that varies (the height, where
    /// the others are constant) is not diluted by those that do not. `None` when no example
    /// feeds an action.
    fn fed_value_loss(
        &self,
        head: &FedValueHead,
        batch: &[TrainExample],
        features: &Tensor,
    ) -> Result<Option<Tensor>> {
        let side = self.config.image_tokens_per_side();
        let (_, patches, hidden) = features.dims3()?;
        let width = head.directions.dim(0)?;
        let (mut rows, mut target, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        for (i, example) in batch.iter().enumerate() {
            for action in &example.fed_actions {
                let token = fed_token(example, action, side, i)?;
                rows.push((i * patches) as u32 + token);
                target.extend((0..width).map(|d| action.values.get(d).copied().unwrap_or(0.0)));
                mask.extend((0..width).map(|d| f32::from(u8::from(d < action.values.len()))));
            }
        }
        if rows.is_empty() {
            return Ok(None);
        }
        let n = rows.len();
        let embeddings = features
            .reshape((batch.len() * patches, hidden))?
            .index_select(&Tensor::new(rows, &self.device)?, 0)?;
        let predicted = head.read(&embeddings)?;
        let target = Tensor::from_vec(target, (n, width), &self.device)?;
        let mask = Tensor::from_vec(mask, (n, width), &self.device)?;
        let squared = ((predicted - target)?.sqr()? * mask)?.sum_all()?;
        Ok(Some((squared / n as f64)?))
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

    /// What the fed-value directions read from the image embedding of the token that holds
    /// pixel `at` of `image` ([`crate::LlarvaConfig::fed_value_weight`]): after training, the
    /// normalised values of an action sitting there. `None` for a model without them.
    ///
    /// # Errors
    /// Backend failures of the preprocessing and the vision tower.
    pub fn fed_values_at(
        &self,
        image: &image::RgbImage,
        at: llarva_prompt::Point,
    ) -> Result<Option<Vec<f32>>> {
        let Some(head) = &self.fed_value_head else {
            return Ok(None);
        };
        let features = self.image_features(&self.preprocess(image)?.unsqueeze(0)?)?;
        let side = self.config.image_tokens_per_side();
        let token = super::Pointing::at_pixel(0, at, image.dimensions()).token(side);
        let embedding = features.get(0)?.get(token)?.unsqueeze(0)?;
        Ok(Some(head.read(&embedding)?.squeeze(0)?.to_vec1()?))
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
