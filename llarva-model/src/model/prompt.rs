//! The prompt's stages: the image preprocessed and encoded to embeddings at the decoder's width,
//! the instruction's prompt ids around one image token, and the decoder's input with the image
//! embeddings spliced in. No decoding and no loss here.
use std::sync::atomic::Ordering;

use candle_core::Tensor;
use image::RgbImage;
use llarva_prompt::Instruction;

use super::Llarva;
use crate::error::{ModelError, Result};
use crate::tokenizer::IMAGE_TOKEN;

impl Llarva {
    /// Preprocesses an image for this model (pad to square, resize, normalise).
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn preprocess(&self, image: &RgbImage) -> Result<Tensor> {
        llarva_nn::preprocess(
            image,
            self.config.vision_config.image_size as u32,
            self.config.image_mean,
            self.config.image_std,
            &self.device,
        )
        .map_err(ModelError::from)
    }

    /// Image embeddings at the decoder's width: `batch x patches x hidden` for `images`
    /// (`batch x 3 x size x size`).
    ///
    /// # Errors
    /// When the images have the wrong size.
    pub fn image_features(&self, images: &Tensor) -> Result<Tensor> {
        let frozen = self.vision_frozen.load(Ordering::Relaxed);
        // A tower that does not train (frozen, or a frozen base under a LoRA adapter) keeps
        // its BatchNorms' running statistics and normalises by them.
        let trains = self.mode.is_training() && !frozen && self.base.is_trainable();
        let mut features = self.vision.forward(images, trains)?;
        if frozen {
            // No gradient flows into a tower the optimizer skips: its backward pass is saved.
            features = features.detach();
        }
        Ok(self.projector.forward(&features)?)
    }

    /// [`Llarva::image_features`] without a backward pass: the vision encoder's layers each
    /// run as one function over their weights in place (what prediction uses).
    pub(crate) fn image_features_inference(&self, images: &Tensor) -> Result<Tensor> {
        Ok(self
            .projector
            .forward(&self.vision.forward_inference(images)?)?)
    }

    /// The prompt ids for an instruction as the model reads it (already normalised): the
    /// beginning-of-sequence token, then the template with one image token.
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`].
    pub fn prompt_ids(&self, instruction: &Instruction) -> Result<Vec<u32>> {
        self.question_ids(&instruction.to_text(&self.config.answer_format))
    }

    /// The prompt ids for any question text: beginning of sequence, then the template around
    /// the text with one image token.
    pub(super) fn question_ids(&self, text: &str) -> Result<Vec<u32>> {
        let prompt = self.config.prompt_template.prompt(IMAGE_TOKEN, text);
        let mut ids: Vec<u32> = self.config.text_config.bos_token_id.into_iter().collect();
        ids.extend(self.tokenizer.encode(&prompt)?);
        Ok(ids)
    }

    /// The decoder's input for `ids` with `features` (`patches x hidden`) in place of the one
    /// image token: `(ids.len() - 1 + patches) x hidden`.
    ///
    /// # Errors
    /// [`ModelError::ImageToken`] unless `ids` holds exactly one image token.
    pub fn embed_sequence(&self, ids: &[u32], features: &Tensor) -> Result<Tensor> {
        let token = self.config.image_token_index;
        let positions: Vec<usize> = ids
            .iter()
            .enumerate()
            .filter(|(_, id)| **id == token)
            .map(|(i, _)| i)
            .collect();
        let [at] = positions[..] else {
            return Err(ModelError::ImageToken {
                token,
                found: positions.len(),
            });
        };
        let vocab = self.config.text_config.vocab_size as u32;
        if let Some(bad) = ids.iter().find(|id| **id >= vocab && **id != token) {
            return Err(ModelError::Config(format!(
                "token id {bad} is outside the vocabulary of {vocab}"
            )));
        }
        // The image token itself may lie outside the embedding table (llava-hf's 32000 does
        // not, but a tokenizer's added token might): it is never embedded.
        let mut parts = Vec::with_capacity(3);
        if at > 0 {
            parts.push(self.embed_ids(&ids[..at])?);
        }
        parts.push(features.clone());
        if at + 1 < ids.len() {
            parts.push(self.embed_ids(&ids[at + 1..])?);
        }
        Ok(Tensor::cat(&parts, 0)?)
    }

    pub(super) fn embed_ids(&self, ids: &[u32]) -> Result<Tensor> {
        let t = Tensor::new(ids, &self.device)?;
        Ok(self.language_model.embed(&t)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{LlarvaConfig, Tokenizer};
    use candle_core::Device;

    /// The vision encoder's inference path matches its per-op forward, over a batch of two,
    /// with 3 heads and 10 positions.
    #[test]
    fn vision_inference_path_matches_the_per_op_forward() -> Result<()> {
        let tokenizer = Tokenizer::grammar()?;
        let mut config = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
        let v = &mut config.vision_config;
        (v.hidden_size, v.intermediate_size, v.num_hidden_layers) = (48, 80, 2);
        (v.num_attention_heads, v.image_size) = (3, 48);
        let model = Llarva::random(config, tokenizer, 5, false, &Device::Cpu)?;
        let images = Tensor::randn(0f32, 1.0, (2, 3, 48, 48), &Device::Cpu)?;
        let want = model.vision.forward(&images, false)?;
        let got = model.vision.forward_inference(&images)?;
        assert_eq!(got.dims(), want.dims());
        let err = (&got - &want)?.sqr()?.sum_all()?.to_scalar::<f32>()?.sqrt();
        let norm = want.sqr()?.sum_all()?.to_scalar::<f32>()?.sqrt();
        assert!(err <= 1e-5 * norm, "{err} against {norm}");
        Ok(())
    }
}
