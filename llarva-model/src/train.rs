//! The LLaVA-style model as a [`Trainable`]: what llarva-nn's [`llarva_nn::Trainer`] trains in
//! step 1 (every weight after [`Llarva::random`] with `trainable`) and step 2 (the LoRA
//! adapter and projector after [`Llarva::with_new_adapter`], base frozen).
use std::path::Path;

use candle_core::{Tensor, Var};
use llarva_nn::{recover_checkpoint, Augment, NnError, SplitMix64, Trainable, Trainer};

use crate::error::Result;
use crate::model::{Llarva, TrainExample};

impl Trainable for Llarva {
    type Example = TrainExample;

    fn named_trainable_vars(&self) -> Vec<(String, Var)> {
        Llarva::named_trainable_vars(self)
    }

    fn loss(&self, batch: &[TrainExample]) -> llarva_nn::Result<Tensor> {
        Llarva::loss(self, batch).map_err(NnError::model)
    }

    /// Colour jitter only: the answer's trace is tokens by now (and the pointing target a
    /// patch), so a shift would move the image under them; `max_shift_px` is not used.
    fn augment(
        &self,
        example: &TrainExample,
        augment: &Augment,
        rng: &mut SplitMix64,
    ) -> llarva_nn::Result<TrainExample> {
        let mut out = example.clone();
        if let Some(raw) = &example.source {
            let jitter = Augment {
                max_shift_px: 0,
                ..*augment
            };
            out.image = self
                .preprocess(&jitter.apply(raw, rng))
                .map_err(NnError::model)?;
        }
        Ok(out)
    }

    fn set_training(&self, seed: u64, training: bool) {
        if training {
            self.mode().reseed(seed);
        }
        self.mode().set_training(training);
    }

    fn set_frozen(&self, prefixes: &[String]) {
        self.set_vision_frozen(
            prefixes
                .iter()
                .any(|p| crate::model::VISION_TOWER.starts_with(p.as_str())),
        );
    }

    fn save_to(&self, dir: &Path) -> llarva_nn::Result<()> {
        self.save(dir).map_err(NnError::model)
    }
}

/// Loads a checkpoint written by [`Trainer::save_checkpoint`]: the model (trainable as it
/// was: adapter or all weights) and a trainer at the saved step with the saved moments.
///
/// # Errors
/// As [`Llarva::load`], plus the trainer's files.
pub fn resume_training(dir: &Path, device: &candle_core::Device) -> Result<(Llarva, Trainer)> {
    recover_checkpoint(dir)?;
    let model = if dir.join("adapter_config.json").exists() {
        Llarva::load(dir, device)?
    } else {
        Llarva::load_trainable(dir, device)?
    };
    let trainer = Trainer::resume_for(&model, dir, device)?;
    Ok((model, trainer))
}
