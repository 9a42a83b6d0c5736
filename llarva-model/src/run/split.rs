//! The validation split: a seeded choice of whole episodes is held out, so that no frame of
//! a validation episode is trained on (neighbouring frames of one episode are near copies).
//!
//! It only partitions; which held-out records a validation pass reads is
//! [`crate::run::validation_loss`]'s choice.

use std::collections::HashSet;

use crate::run::data::TrainingItem;
use llarva_nn::SplitMix64;

/// Mixed into the seed of the split, so that it differs from the batch shuffle of one seed.
const SPLIT_SEED: u64 = 0x5EED_5A17;

/// Splits `items` into (train, validation) by episode: `fraction` of the episodes (rounded,
/// at least one and at most all but one when there are two or more) are held out; a
/// `fraction` of 0, or a single episode, holds out nothing.
pub fn split_by_episode(
    items: Vec<TrainingItem>,
    fraction: f64,
    seed: u64,
) -> (Vec<TrainingItem>, Vec<TrainingItem>) {
    let mut episodes: Vec<String> = items.iter().map(|i| i.episode.clone()).collect();
    episodes.sort();
    episodes.dedup();
    let held = if fraction <= 0.0 || episodes.len() < 2 {
        0
    } else {
        ((episodes.len() as f64 * fraction).round() as usize).clamp(1, episodes.len() - 1)
    };
    let mut rng = SplitMix64::new(seed ^ SPLIT_SEED);
    for i in (1..episodes.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        episodes.swap(i, j);
    }
    let val: HashSet<&String> = episodes[..held].iter().collect();
    let (val_items, train_items): (Vec<TrainingItem>, Vec<TrainingItem>) =
        items.into_iter().partition(|i| val.contains(&i.episode));
    (train_items, val_items)
}

#[cfg(test)]
mod tests {
    use super::*;
    use llarva_prompt::{Instruction, Response};
    use std::path::PathBuf;

    fn item(episode: &str) -> TrainingItem {
        TrainingItem {
            image: PathBuf::from("x.png").into(),
            episode: episode.into(),
            instruction: Instruction::example(),
            response: Response::example(),
        }
    }

    #[test]
    fn the_split_holds_out_whole_episodes() {
        let items: Vec<TrainingItem> = (0..40).map(|i| item(&format!("ep{}", i / 4))).collect();
        let (train, val) = split_by_episode(items, 0.2, 3);
        assert_eq!(val.len(), 8);
        assert_eq!(train.len(), 32);
        for v in &val {
            assert!(train.iter().all(|t| t.episode != v.episode));
        }
        let (train, val) = split_by_episode(vec![item("a"), item("a")], 0.5, 0);
        assert_eq!(
            (train.len(), val.len()),
            (2, 0),
            "one episode cannot be split"
        );
    }

    #[test]
    fn the_split_depends_on_the_seed_only() {
        let items = || {
            (0..40)
                .map(|i| item(&format!("ep{}", i / 4)))
                .collect::<Vec<_>>()
        };
        let held = |seed| {
            let (_, val) = split_by_episode(items(), 0.3, seed);
            val.into_iter().map(|i| i.episode).collect::<Vec<_>>()
        };
        assert_eq!(held(5), held(5));
        assert!((0..8).any(|seed| held(seed) != held(5)));
        let (train, val) = split_by_episode(items(), 0.0, 1);
        assert_eq!((train.len(), val.len()), (40, 0));
    }
}
