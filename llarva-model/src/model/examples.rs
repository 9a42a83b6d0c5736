//! Training examples: an instruction and its answer tokenised ([`Llarva::example`]), from camera
//! images or dataset records, and grounding questions with a pointing target. The loss that
//! reads them is the `loss` module's.
use candle_core::Tensor;
use image::RgbImage;
use llarva_prompt::{Grounding, Instruction, Point, Response};

use super::Llarva;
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
    /// ([`LlarvaConfig::pointing_weight`](crate::LlarvaConfig::pointing_weight);
    /// empty: no pointing target).
    pub pointing: Vec<Pointing>,
    /// Answer tokens that also take a pointed token's image embedding: each keyframe
    /// action's, from the point it sits at
    /// ([`LlarvaConfig::actions_at_points`](crate::LlarvaConfig::actions_at_points)).
    pub fed_actions: Vec<FedAction>,
}

/// One action of an answer that sits at a trace point
/// ([`LlarvaConfig::actions_at_points`](crate::LlarvaConfig::actions_at_points)): its tokens
/// take the image embedding of the token that point's pointing target holds.
#[derive(Debug, Clone, PartialEq)]
pub struct FedAction {
    /// The point, an index into [`TrainExample::pointing`].
    pub point: usize,
    /// The action's answer tokens.
    pub tokens: std::ops::Range<usize>,
    /// The action's values as the answer writes them (normalised): the fed-value head's
    /// target ([`LlarvaConfig::fed_value_weight`](crate::LlarvaConfig::fed_value_weight)).
    pub values: Vec<f32>,
}

/// Where an example's answer points: the target of the decoder's pointing loss
/// ([`LlarvaConfig::pointing_weight`](crate::LlarvaConfig::pointing_weight)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pointing {
    /// The answer token (index into [`TrainExample::answer`]) whose predicting state points:
    /// the state one position before it (for token 0, the prompt's last), which must know
    /// where the answer goes.
    pub answer_token: usize,
    /// Where the answer points, as fractions of the image's width and height (the pixel's
    /// centre: `(x + 0.5) / width`); the image token that holds it is the hard target, a
    /// Gaussian around it the soft one
    /// ([`LlarvaConfig::pointing_sigma_px`](crate::LlarvaConfig::pointing_sigma_px)).
    pub at: [f32; 2],
    /// How many answer tokens from `answer_token` on the pointing head writes (the point's
    /// digits and the separator between them;
    /// [`LlarvaConfig::pointing_writes`](crate::LlarvaConfig::pointing_writes)): they are left
    /// out of the next-token loss, and the pointed token's image embedding is added to the
    /// first one's. 0 for a training-only target.
    pub writes: usize,
}

impl Pointing {
    /// The pointing target at pixel `at` of an image of `(width, height)`.
    pub fn at_pixel(answer_token: usize, at: Point, (width, height): (u32, u32)) -> Pointing {
        let frac =
            |v: i32, extent: u32| ((f64::from(v.max(0)) + 0.5) / f64::from(extent.max(1))) as f32;
        Pointing {
            answer_token,
            at: [frac(at.x, width), frac(at.y, height)],
            writes: 0,
        }
    }

    /// The image token (row-major) that holds the point, on a `side x side` grid.
    pub fn token(&self, side: usize) -> usize {
        let cell = |f: f32| ((f.clamp(0.0, 1.0) * side as f32) as usize).min(side - 1);
        cell(self.at[1]) * side + cell(self.at[0])
    }
}

impl Llarva {
    /// A training example of a grounding question ([`Grounding`]): where in `image` the named
    /// object is, answered with the point `at` (pixels of `image`). Co-trained with the robot
    /// records, it teaches the decoder to find what a task names in its image tokens, with a
    /// short sequence and a dense target.
    ///
    /// ```
    /// use llarva_model::{LlarvaConfig, Llarva, Tokenizer};
    /// use llarva_prompt::{Grounding, Point};
    /// let tokenizer = Tokenizer::grammar()?;
    /// let model = Llarva::random(LlarvaConfig::llarva_micro(tokenizer.vocab_size()), tokenizer, 0, true, &candle_core::Device::Cpu)?;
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
        let text = Grounding::answer_text(at);
        let mut pointing =
            Pointing::at_pixel(self.tokenizer.encode("[")?.len(), at, image.dimensions());
        if self.config.pointing_writes {
            // "[x, y]": the point's x starts after the bracket and its y ends before the last.
            let x = 1..1 + at.x.to_string().len();
            let y = text.len() - 1 - at.y.to_string().len()..text.len() - 1;
            pointing = self.written_point(&answer, [x, y], at, image.dimensions())?;
        }
        Ok(TrainExample {
            image: self.preprocess(&image)?,
            prompt,
            answer,
            source: Some(std::sync::Arc::new(image)),
            pointing: vec![pointing],
            fed_actions: Vec::new(),
        })
    }

    /// The pointing target of a point that the pointing head writes: the answer token that
    /// starts at the x digits' byte range `span[0]` and the tokens up to the end of the y
    /// digits' `span[1]`, in the text of `answer`'s tokens.
    fn written_point(
        &self,
        answer: &[u32],
        span: [std::ops::Range<usize>; 2],
        at: Point,
        size: (u32, u32),
    ) -> Result<Pointing> {
        let surfaces = self.tokenizer.surfaces();
        let mut start = 0;
        let (mut first, mut last) = (None, None);
        for (i, id) in answer.iter().enumerate() {
            if start == span[0].start {
                first = Some(i);
            }
            start += surfaces.get(*id as usize).map_or(0, String::len);
            if start == span[1].end {
                last = Some(i);
            }
        }
        match (first, last) {
            (Some(first), Some(last)) if last >= first => Ok(Pointing {
                writes: last + 1 - first,
                ..Pointing::at_pixel(first, at, size)
            }),
            _ => Err(ModelError::Tokenizer(format!(
                "the tokenizer does not start a token at the point {at:?}'s digits, so the \
                 pointing head cannot write them"
            ))),
        }
    }

    /// The answer tokens that cover the byte range `span` of `answer`'s text (each token that
    /// overlaps it).
    fn token_range(
        &self,
        answer: &[u32],
        span: std::ops::Range<usize>,
    ) -> Result<std::ops::Range<usize>> {
        let surfaces = self.tokenizer.surfaces();
        let (mut start, mut first, mut last) = (0, None, None);
        for (i, id) in answer.iter().enumerate() {
            let end = start + surfaces.get(*id as usize).map_or(0, String::len);
            if end > span.start && start < span.end {
                first.get_or_insert(i);
                last = Some(i);
            }
            start = end;
        }
        match (first, last) {
            (Some(first), Some(last)) => Ok(first..last + 1),
            _ => Err(ModelError::Tokenizer(format!(
                "no answer token covers bytes {span:?} of the answer"
            ))),
        }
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
            pointing: Vec::new(),
            fed_actions: Vec::new(),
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
        let size = image.dimensions();
        let points = response.trace.as_deref().unwrap_or_default();
        if self.config.pointing_writes {
            // Every trace point is pointed at, where the answer's text (normalised, as
            // `example` wrote it) has it.
            let written = match &self.stats {
                Some(stats) => stats.normalize(instruction, response)?.1,
                None => response.clone(),
            };
            let spans = written.trace_spans(&self.config.answer_format);
            for (span, at) in spans.into_iter().zip(points) {
                let p = self.written_point(&example.answer, span, *at, size)?;
                example.pointing.push(p);
            }
            if self.actions_sit_at_points(instruction) {
                // Action k's tokens take the embedding of trace point k + 1's token.
                let spans = written.action_spans(&self.config.answer_format);
                if spans.len() + 1 > example.pointing.len() {
                    return Err(ModelError::Data(format!(
                        "{} actions need {} trace points to sit at (point 0 is the gripper \
                         now), and the answer has {}",
                        spans.len(),
                        spans.len() + 1,
                        example.pointing.len()
                    )));
                }
                for (k, (span, values)) in spans.into_iter().zip(&written.actions).enumerate() {
                    example.fed_actions.push(FedAction {
                        point: k + 1,
                        tokens: self.token_range(&example.answer, span)?,
                        values: values.iter().map(|v| *v as f32).collect(),
                    });
                }
            }
        } else if let Some(end) = points.last() {
            // Before it writes anything, the answer's first state should know where the
            // episode ends: the trace's last point.
            example.pointing.push(Pointing::at_pixel(0, *end, size));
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
    /// As [`llarva_nn::read_rgb`] for an image that does not load.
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
            let image = llarva_nn::read_rgb(&path)?;
            out.push(self.example_from_image(image, &sample.instruction, response)?);
        }
        Ok(out)
    }
}
