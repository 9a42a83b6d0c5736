//! Whole predictions: the answer's shape for an instruction, [`Llarva::predict`] (normalise,
//! prompt, generate, parse, denormalise), and grounding answers ([`Llarva::point_at`]).
use candle_core::Tensor;
use image::RgbImage;
use llarva_prompt::{AnswerShape, Grounding, ImageSize, Instruction, Point, Response};

use super::{GenerationConfig, Llarva};
use crate::error::{ModelError, Result};

impl Llarva {
    /// The answer shape for an instruction as the model reads it and an image of `size`.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`] when the model has statistics but none for this robot.
    pub fn answer_shape(&self, instruction: &Instruction, size: ImageSize) -> Result<AnswerShape> {
        let action_dim = match &self.stats {
            Some(stats) => stats.action_dim(instruction)?,
            None => self.config.default_action_dim,
        };
        Ok(AnswerShape::for_instruction(instruction, action_dim, size)
            .with_format(self.config.answer_format))
    }

    /// Predicts the trace (in pixels of `image`) and the next actions (in the robot's units),
    /// greedily.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`] for a robot or control mode the checkpoint has no
    /// statistics for; [`ModelError::Generation`].
    pub fn predict(&self, image: &RgbImage, instruction: &Instruction) -> Result<Response> {
        self.predict_with(image, instruction, &GenerationConfig::default())
    }

    /// [`Llarva::predict`] with explicit generation settings.
    ///
    /// # Errors
    /// As [`Llarva::predict`].
    pub fn predict_with(
        &self,
        image: &RgbImage,
        instruction: &Instruction,
        generation: &GenerationConfig,
    ) -> Result<Response> {
        instruction.check()?;
        let normalized = match &self.stats {
            Some(stats) => stats.normalize_instruction(instruction)?,
            None => instruction.clone(),
        };
        let (width, height) = image.dimensions();
        let shape = self.answer_shape(instruction, ImageSize { width, height })?;
        let pixels = self.preprocess(image)?;
        let prompt = self.prompt_ids(&normalized)?;
        let out = self.generate(&pixels, &prompt, shape, generation)?;
        let response = Response::parse(&out.text)?;
        match &self.stats {
            Some(stats) => stats.denormalize(instruction, &response),
            None => Ok(response),
        }
    }

    /// Answers a grounding question: the most likely x among the integer tokens inside the
    /// image's width after `[`, then the most likely y inside its height after `x, ` (two
    /// forward passes). What a model co-trained on [`Llarva::grounding_example`]s has learnt
    /// to find.
    ///
    /// # Errors
    /// [`ModelError::Generation`] when the tokenizer has no integer tokens for the image's
    /// size; backend failures.
    pub fn point_at(&self, image: &RgbImage, question: &Grounding) -> Result<Point> {
        let pixels = self.preprocess(image)?;
        let (width, height) = image.dimensions();
        let mut ids = self.question_ids(&question.to_text())?;
        ids.extend(self.tokenizer.encode("[")?);
        let x = self.likeliest_integer(&pixels, &ids, width)?;
        ids.extend(self.tokenizer.encode(&format!("{x}, "))?);
        let y = self.likeliest_integer(&pixels, &ids, height)?;
        Ok(Point { x, y })
    }

    /// The integer token below `bound` (canonical digits, one token) the model ranks first
    /// after `ids`.
    fn likeliest_integer(&self, image: &Tensor, ids: &[u32], bound: u32) -> Result<i32> {
        let logits = self.logits(image, ids)?;
        let last = logits.get(logits.dim(0)? - 1)?.to_vec1::<f32>()?;
        let canonical = |s: &str| s == "0" || !s.starts_with('0');
        self.tokenizer
            .surfaces()
            .iter()
            .zip(&last)
            .filter_map(|(surface, score)| {
                let value = surface.parse::<u32>().ok()?;
                (canonical(surface) && value < bound).then_some((value, *score))
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(value, _)| value as i32)
            .ok_or_else(|| {
                ModelError::Generation(format!(
                    "the tokenizer has no integer tokens below {bound} to point with"
                ))
            })
    }
}
