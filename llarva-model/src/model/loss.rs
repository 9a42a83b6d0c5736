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
            let seq = self.embed_sequence(&ids, &features.get(i)?)?;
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
            for (j, token) in example.answer.iter().enumerate() {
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
        let targets = Tensor::new(targets, &self.device)?;
        let loss = candle_nn::loss::cross_entropy(&logits, &targets)?;
        match &self.pointing_head {
            Some(head) => match self.pointing_loss(head, batch, &states, max_len, patches)? {
                Some(pointing) => Ok((loss + (pointing * self.config.pointing_weight)?)?),
                None => Ok(loss),
            },
            None => Ok(loss),
        }
    }

    /// The pointing loss of the examples in `batch` that have a target: each one's answer
    /// state scores its image tokens through the pointing head, and the cross-entropy of
    /// those scores against the target patch. `None` when no example points.
    fn pointing_loss(
        &self,
        head: &PointingHead,
        batch: &[TrainExample],
        states: &Tensor,
        max_len: usize,
        patches: usize,
    ) -> Result<Option<Tensor>> {
        let image_id = self.config.image_token_index;
        let (mut answer_at, mut image_at, mut targets) = (Vec::new(), Vec::new(), Vec::new());
        for (i, example) in batch.iter().enumerate() {
            let Some(pointing) = example.pointing else {
                continue;
            };
            if pointing.answer_token >= example.answer.len() || pointing.patch as usize >= patches {
                return Err(ModelError::Data(format!(
                    "example {i} points from answer token {} at patch {}, outside its {} answer tokens and {patches} patches",
                    pointing.answer_token,
                    pointing.patch,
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
            targets.push(pointing.patch);
        }
        if targets.is_empty() {
            return Ok(None);
        }
        let n = targets.len();
        let answer = states.index_select(&Tensor::new(answer_at, &self.device)?, 0)?;
        let image = states.index_select(&Tensor::new(image_at, &self.device)?, 0)?;
        let query = answer
            .matmul(&head.query.t()?)?
            .reshape((n, 1, POINTING_WIDTH))?;
        let keys = image
            .matmul(&head.key.t()?)?
            .reshape((n, patches, POINTING_WIDTH))?;
        let scores = (query.matmul(&keys.transpose(1, 2)?)? / (POINTING_WIDTH as f64).sqrt())?
            .reshape((n, patches))?;
        let targets = Tensor::new(targets, &self.device)?;
        Ok(Some(candle_nn::loss::cross_entropy(&scores, &targets)?))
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
