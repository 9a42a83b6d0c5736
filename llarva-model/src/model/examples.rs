//! Training examples: an instruction and its answer tokenised ([`Llarva::example`]), from camera
//! images or dataset records, and grounding questions with a pointing target. The loss that
//! reads them is the `loss` module's.
use candle_core::Tensor;
use image::RgbImage;
use llarva_prompt::{Grounding, Instruction, Point, Response};

use super::{load_image, Llarva};
use crate::error::{ModelError, Result};

/// One training example, tokenised: the preprocessed image, the prompt ids (with one image
/// token) and the answer ids (end-of-sequence included), which alone are supervised.
#[derive(Debug, Clone)]
pub struct TrainExample {
    /// `3 x size x size`, normalised.
    pub image: Tensor,
    /// The prompt, beginning-of-sequence and one image token included.
    pub prompt: Vec<u32>,
    /// The answer, end-of-sequence included.
    pub answer: Vec<u32>,
    /// The camera image before preprocessing, kept for augmentation (`None`: never augmented).
    pub source: Option<std::sync::Arc<RgbImage>>,
    /// Where the answer points, for the decoder's pointing loss
    /// ([`Config::pointing_weight`](crate::Config::pointing_weight);
    /// `None`: no pointing target).
    pub pointing: Option<Pointing>,
}

/// Where an example's answer points: the target of the decoder's pointing loss
/// ([`Config::pointing_weight`](crate::Config::pointing_weight)).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pointing {
    /// The answer token (index into [`TrainExample::answer`]) whose predicting state points:
    /// the state one position before it (for token 0, the prompt's last), which must know
    /// where the answer goes.
    pub answer_token: usize,
    /// The image token the answer is about (patch index, row-major).
    pub patch: u32,
}

impl Llarva {
    /// A training example of a grounding question ([`Grounding`]): where in `image` the named
    /// object is, answered with the point `at` (pixels of `image`). Co-trained with the robot
    /// records, it teaches the decoder to find what a task names in its image tokens, with a
    /// short sequence and a dense target.
    ///
    /// ```
    /// use llarva_model::{Config, Llarva, Tokenizer};
    /// use llarva_prompt::{Grounding, Point};
    /// let tokenizer = Tokenizer::grammar()?;
    /// let model = Llarva::random(Config::llarva_micro(tokenizer.vocab_size()), tokenizer, 0, true, &candle_core::Device::Cpu)?;
    /// let image = image::RgbImage::new(32, 32);
    /// let example = model.grounding_example(image, &Grounding::new("red sphere"), Point { x: 3, y: 20 })?;
    /// assert_eq!(model.tokenizer().decode(&example.answer)?, "[3, 20]</s>");
    /// # Ok::<(), llarva_model::ModelError>(())
    /// ```
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`]; backend failures of the preprocessing.
    pub fn grounding_example(
        &self,
        image: RgbImage,
        question: &Grounding,
        at: Point,
    ) -> Result<TrainExample> {
        let prompt = self.question_ids(&question.to_text())?;
        let mut answer = self.tokenizer.encode(&Grounding::answer_text(at))?;
        answer.extend(self.config.text_config.eos_token_id);
        // The state after `[` writes x: it is the one that must know where the object is.
        let pointing = Pointing {
            answer_token: self.tokenizer.encode("[")?.len(),
            patch: self.patch_of(at, image.dimensions()),
        };
        Ok(TrainExample {
            image: self.preprocess(&image)?,
            prompt,
            answer,
            source: Some(std::sync::Arc::new(image)),
            pointing: Some(pointing),
        })
    }

    /// The image token (row-major patch index) that shows pixel `at` of an image of `size`.
    pub(super) fn patch_of(&self, at: Point, (width, height): (u32, u32)) -> u32 {
        let side = self.config.vision_config.patches_per_side();
        let cell = |v: i32, extent: u32| {
            let v = (f64::from(v.max(0)) + 0.5) / f64::from(extent.max(1)) * side as f64;
            (v as usize).min(side - 1)
        };
        (cell(at.y, height) * side + cell(at.x, width)) as u32
    }

    /// Tokenises one example: the instruction and answer normalised with the model's
    /// statistics (when it has some) and written in the model's answer format.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`] or [`ModelError::Tokenizer`].
    pub fn example(
        &self,
        image: Tensor,
        instruction: &Instruction,
        response: &Response,
    ) -> Result<TrainExample> {
        let (instruction, response) = match &self.stats {
            Some(stats) => stats.normalize(instruction, response)?,
            None => (instruction.clone(), response.clone()),
        };
        let prompt = self.prompt_ids(&instruction)?;
        let mut answer = self
            .tokenizer
            .encode(&response.to_text(&self.config.answer_format))?;
        answer.extend(self.config.text_config.eos_token_id);
        Ok(TrainExample {
            image,
            prompt,
            answer,
            source: None,
            pointing: None,
        })
    }

    /// [`Llarva::example`] from a camera image, kept so that training can augment it.
    ///
    /// # Errors
    /// As [`Llarva::example`].
    pub fn example_from_image(
        &self,
        image: RgbImage,
        instruction: &Instruction,
        response: &Response,
    ) -> Result<TrainExample> {
        let mut example = self.example(self.preprocess(&image)?, instruction, response)?;
        // Before it writes anything, the answer's first state should know where the episode
        // ends: the trace's last point.
        if let Some(end) = response.trace.as_ref().and_then(|t| t.last()) {
            example.pointing = Some(Pointing {
                answer_token: 0,
                patch: self.patch_of(*end, image.dimensions()),
            });
        }
        example.source = Some(std::sync::Arc::new(image));
        Ok(example)
    }

    /// Training examples from parsed dataset records (llarva-prompt's [`Sample`]s with an
    /// answer), images read from `image_root` and confined to it
    /// ([`llarva_prompt::resolve_image`]). Records without answer are skipped.
    ///
    /// [`Sample`]: llarva_prompt::Sample
    ///
    /// # Errors
    /// [`ModelError::Data`] for a record without image or whose image path leaves the root,
    /// [`llarva_nn::NnError::Image`] naming an image that does not load.
    pub fn examples_from_samples(
        &self,
        samples: &[llarva_prompt::Sample],
        image_root: &std::path::Path,
    ) -> Result<Vec<TrainExample>> {
        let mut out = Vec::with_capacity(samples.len());
        for sample in samples {
            let Some(response) = &sample.response else {
                continue;
            };
            let Some(relative) = &sample.image else {
                return Err(ModelError::Data(format!(
                    "record {:?} has no image",
                    sample.id
                )));
            };
            let path = llarva_prompt::resolve_image(image_root, relative)
                .map_err(|e| ModelError::Data(format!("record {:?}: {e}", sample.id)))?;
            let image = load_image(&path)?;
            out.push(self.example_from_image(image, &sample.instruction, response)?);
        }
        Ok(out)
    }
}
