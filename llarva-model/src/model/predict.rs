//! Whole predictions: the answer's shape for an instruction, [`Llarva::predict`] (normalise,
//! prompt, generate, parse, denormalise), and grounding answers ([`Llarva::point_at`]).
use candle_core::Tensor;
use image::RgbImage;
use llarva_prompt::{AnswerShape, Grounding, ImageSize, Instruction, Point, Response};

use super::loss::{read_point, PointingHead};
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
        let mut shape = AnswerShape::for_instruction(instruction, action_dim, size)
            .with_format(self.config.answer_format);
        if self.config.action_scale == crate::ActionScale::UnitRange {
            // Values mapped onto [0.05, 0.95] need one integer digit, even a little outside.
            shape.max_integer_digits = 1;
        }
        Ok(
            match self.actions_sit_at_points(instruction) && shape.trace {
                // Point 0 is the gripper now; action k sits at point k + 1.
                true => shape.with_min_trace_points((shape.steps + 1).min(shape.max_trace_points)),
                false => shape,
            },
        )
    }

    /// Whether `instruction`'s actions sit at its answer's trace points
    /// ([`crate::LlarvaConfig::actions_at_points`]: keyframe control only).
    pub fn actions_sit_at_points(&self, instruction: &Instruction) -> bool {
        self.config.actions_at_points
            && instruction.control == llarva_prompt::ControlPhrase::EndEffectorKeyframe
    }

    /// What the fed-value head must read at the token of an object at `position` (world
    /// frame, metres): the position normalised as a keyframe action's first three values
    /// are written (by the statistics of Franka's keyframe control, or else the first
    /// keyframe pair's), so that every object of a grounding frame trains the directions an
    /// action at it reads ([`crate::LlarvaConfig::fed_value_weight`]). `None` without the
    /// fed-value loss or keyframe statistics.
    pub fn object_fed_values(&self, position: [f64; 3]) -> Option<Vec<f32>> {
        if self.config.fed_value_weight <= 0.0 || !self.config.actions_at_points {
            return None;
        }
        let control = llarva_prompt::ControlPhrase::EndEffectorKeyframe.to_string();
        let robots = &self.stats.as_ref()?.robots;
        let stats = robots.get(&format!("Franka/{control}")).or_else(|| {
            robots
                .iter()
                .find(|(k, _)| k.ends_with(&format!("/{control}")))
                .map(|(_, v)| v)
        })?;
        Some(
            stats
                .actions
                .apply(&position)
                .into_iter()
                .map(|v| v as f32)
                .collect(),
        )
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

    /// Answers a grounding question. A model whose pointing head writes its points
    /// ([`LlarvaConfig::pointing_writes`](crate::LlarvaConfig::pointing_writes)) points: the
    /// state after `[` scores the image tokens, and the point is the peak token refined by its
    /// neighbours' scores (one forward pass). Otherwise the most likely x among the integer
    /// tokens inside the image's width after `[`, then the most likely y inside its height
    /// after `x, ` (two forward passes). What a model co-trained on
    /// [`Llarva::grounding_example`]s has learnt to find.
    ///
    /// # Errors
    /// [`ModelError::Generation`] when the tokenizer has no integer tokens for the image's
    /// size; backend failures.
    pub fn point_at(&self, image: &RgbImage, question: &Grounding) -> Result<Point> {
        let pixels = self.preprocess(image)?;
        let (width, height) = image.dimensions();
        let mut ids = self.question_ids(&question.to_text())?;
        ids.extend(self.tokenizer.encode("[")?);
        if let Some(head) = self
            .pointing_head
            .as_ref()
            .filter(|_| self.config.pointing_writes)
        {
            let scores = self.pointing_scores(head, &pixels, &ids)?;
            let [fx, fy] = read_point(&scores, self.config.image_tokens_per_side());
            let pixel = |f: f64, extent: u32| {
                ((f * f64::from(extent)).floor() as i32).clamp(0, extent as i32 - 1)
            };
            return Ok(Point {
                x: pixel(fx, width),
                y: pixel(fy, height),
            });
        }
        let x = self.likeliest_integer(&pixels, &ids, width)?;
        ids.extend(self.tokenizer.encode(&format!("{x}, "))?);
        let y = self.likeliest_integer(&pixels, &ids, height)?;
        Ok(Point { x, y })
    }

    /// The pointing head's scores over the image tokens (row-major over the
    /// [`LlarvaConfig::image_tokens_per_side`](crate::LlarvaConfig::image_tokens_per_side)
    /// grid) for a grounding question: where the model looks for the object, which
    /// [`Llarva::point_at`] reads its point from. Their softmax is the pointing distribution.
    ///
    /// # Errors
    /// [`ModelError::Config`] for a model without a pointing head; backend failures.
    pub fn grounding_scores(&self, image: &RgbImage, question: &Grounding) -> Result<Vec<f32>> {
        let head = self.pointing_head.as_ref().ok_or_else(|| {
            ModelError::Config("the model has no pointing head (pointing_weight is 0)".into())
        })?;
        let mut ids = self.question_ids(&question.to_text())?;
        ids.extend(self.tokenizer.encode("[")?);
        self.pointing_scores(head, &self.preprocess(image)?, &ids)
    }

    /// The pointing scores of the state at the end of `ids` over the image tokens.
    fn pointing_scores(
        &self,
        head: &PointingHead,
        image: &Tensor,
        ids: &[u32],
    ) -> Result<Vec<f32>> {
        let features = self.image_features_inference(&image.unsqueeze(0)?)?;
        let patches = features.dim(1)?;
        let x = self.embed_sequence(ids, &features.get(0)?)?.unsqueeze(0)?;
        let states = self.language_model.forward_embeds_fused(&x, None)?.get(0)?;
        let image_at = ids
            .iter()
            .position(|t| *t == self.config.image_token_index)
            .ok_or(ModelError::ImageToken {
                token: self.config.image_token_index,
                found: 0,
            })?;
        let last = states.dim(0)? - 1;
        let scores = head.scores(
            &states.narrow(0, last, 1)?,
            &states.narrow(0, image_at, patches)?.unsqueeze(0)?,
        )?;
        Ok(scores.flatten_all()?.to_vec1::<f32>()?)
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
