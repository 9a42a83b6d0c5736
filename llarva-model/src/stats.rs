//! Normalisation of actions and states, per robot and control mode.
//!
//! Statistics are computed at training time and saved with the checkpoint
//! (`normalization.json`). Instruction histories and answer actions are normalised before
//! numbers become text and un-normalised after parsing, so that numbers land on the
//! tokenizer's grid whatever their units (radians, metres). Actions are standardised (mean
//! 0, standard deviation 1) by default, or mapped onto `[0.05, 0.95]` ([`ActionScale`]), where
//! every value is `0.` and one three-digit token: one choice among 1 000 ordered values.
use std::collections::BTreeMap;
use std::path::Path;

use llarva_prompt::{Instruction, Response};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// How answer actions are normalised ([`LlarvaConfig::action_scale`](crate::LlarvaConfig::action_scale)).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionScale {
    /// Mean 0 and standard deviation 1 per dimension ([`Moments::of`]).
    #[default]
    Standard,
    /// The training range of each dimension onto `[0.05, 0.95]` ([`Moments::unit_range`]): a
    /// value is `0.` and one three-digit token, so that the number is a single choice among
    /// 1 000 ordered values, which [`LlarvaConfig::number_smoothing`](crate::LlarvaConfig::number_smoothing) smooths.
    UnitRange,
}

/// The affine map of each dimension, `(value - mean) / std`: by default the data's mean and
/// standard deviation ([`Moments::of`]); with [`ActionScale::UnitRange`] an offset and a scale
/// that put the data's range onto `[0.05, 0.95]` ([`Moments::unit_range`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Moments {
    /// Per-dimension mean (the offset).
    pub mean: Vec<f64>,
    /// Per-dimension standard deviation (the scale; at least a small floor, so constant
    /// dimensions such as a gripper that never moved do not blow up).
    pub std: Vec<f64>,
    /// What `mean` and `std` are: the data's moments, or the map of its range.
    #[serde(default)]
    pub scale: ActionScale,
}

impl Moments {
    /// The smallest standard deviation used.
    pub const MIN_STD: f64 = 1e-3;

    /// Moments of `rows` (all of one length). `None` when there are no rows.
    pub fn of(rows: &[&[f64]]) -> Option<Moments> {
        let dim = rows.first()?.len();
        let n = rows.len() as f64;
        let mut mean = vec![0.0; dim];
        for row in rows {
            for (m, v) in mean.iter_mut().zip(row.iter()) {
                *m += v / n;
            }
        }
        let mut var = vec![0.0; dim];
        for row in rows {
            for ((s, v), m) in var.iter_mut().zip(row.iter()).zip(&mean) {
                *s += (v - m) * (v - m) / n;
            }
        }
        let std = var.iter().map(|v| v.sqrt().max(Moments::MIN_STD)).collect();
        Some(Moments {
            mean,
            std,
            scale: ActionScale::Standard,
        })
    }

    /// The map that puts each dimension's range over `rows` onto `[0.05, 0.95]` (a constant
    /// dimension reads 0.05). `None` when there are no rows.
    ///
    /// ```
    /// let m = llarva_model::Moments::unit_range(&[&[1.0, 5.0], &[3.0, 5.0]]).unwrap();
    /// assert_eq!(m.scale, llarva_model::ActionScale::UnitRange);
    /// assert!(((1.0 - m.mean[0]) / m.std[0] - 0.05).abs() < 1e-12);
    /// assert!(((3.0 - m.mean[0]) / m.std[0] - 0.95).abs() < 1e-12);
    /// ```
    pub fn unit_range(rows: &[&[f64]]) -> Option<Moments> {
        let dim = rows.first()?.len();
        let mut lo = vec![f64::INFINITY; dim];
        let mut hi = vec![f64::NEG_INFINITY; dim];
        for row in rows {
            for (i, v) in row.iter().enumerate().take(dim) {
                lo[i] = lo[i].min(*v);
                hi[i] = hi[i].max(*v);
            }
        }
        let std: Vec<f64> = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| ((h - l) / 0.9).max(Moments::MIN_STD))
            .collect();
        let mean = lo.iter().zip(&std).map(|(l, s)| l - 0.05 * s).collect();
        Some(Moments {
            mean,
            std,
            scale: ActionScale::UnitRange,
        })
    }

    pub(crate) fn apply(&self, row: &[f64]) -> Vec<f64> {
        row.iter()
            .enumerate()
            .map(|(i, v)| match (self.mean.get(i), self.std.get(i)) {
                (Some(m), Some(s)) => (v - m) / s,
                _ => *v,
            })
            .collect()
    }

    fn undo(&self, row: &[f64]) -> Vec<f64> {
        row.iter()
            .enumerate()
            .map(|(i, v)| match (self.mean.get(i), self.std.get(i)) {
                (Some(m), Some(s)) => v * s + m,
                _ => *v,
            })
            .collect()
    }
}

/// The statistics of one robot and control mode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotStats {
    /// Statistics of the actions in answers.
    pub actions: Moments,
    /// Statistics of the states in instruction histories (`None` when every history was empty).
    pub states: Option<Moments>,
}

/// Normalisation statistics keyed by `"robot/control mode"`.
///
/// ```
/// use llarva_model::NormStats;
/// use llarva_prompt::{Instruction, Response};
///
/// let instruction = Instruction::example();
/// let mut a = Response::example();
/// let mut b = Response::example();
/// for v in &mut b.actions[0] { *v += 2.0; }
/// let stats = NormStats::from_samples([(&instruction, &a), (&instruction, &b)]);
/// let (_, normed) = stats.normalize(&instruction, &b)?;
/// assert!((normed.actions[0][0] - 1.0).abs() < 1e-9);
/// let back = stats.denormalize(&instruction, &normed)?;
/// assert!((back.actions[0][0] - b.actions[0][0]).abs() < 1e-9);
/// # Ok::<(), llarva_model::ModelError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NormStats {
    /// Statistics by `"robot/control mode"`.
    pub robots: BTreeMap<String, RobotStats>,
}

fn key(instruction: &Instruction) -> String {
    format!("{}/{}", instruction.robot, instruction.control)
}

impl NormStats {
    /// `known` with `fresh`'s pairs of robot and control mode that it lacks. A pair in both
    /// keeps `known`'s map; where that map is a unit range ([`ActionScale::UnitRange`]) that
    /// `fresh`'s actions leave (a base trained on reach_target, whose yaw and gripper never
    /// change, fine-tuned on tasks that turn and grasp), each such dimension is returned as a
    /// sentence naming the pair, the dimension and both ranges: those values fall outside
    /// `[0.05, 0.95]`, which the answer's `0.` and three digits cannot write.
    ///
    /// ```
    /// use llarva_model::{Moments, NormStats, RobotStats};
    /// let stats = |lo: f64, hi: f64| NormStats {
    ///     robots: [("Franka/keyframe".to_string(), RobotStats {
    ///         actions: Moments::unit_range(&[&[lo], &[hi]]).unwrap(),
    ///         states: None,
    ///     })]
    ///     .into(),
    /// };
    /// let (merged, gaps) = NormStats::extended(Some(&stats(0.0, 1.0)), stats(-2.0, 1.0));
    /// assert_eq!(merged, stats(0.0, 1.0));
    /// assert!(gaps[0].contains("dimension 0 spans [-2.0000, 1.0000]"), "{gaps:?}");
    /// assert!(NormStats::extended(Some(&stats(0.0, 1.0)), stats(0.2, 0.9)).1.is_empty());
    /// ```
    pub fn extended(known: Option<&NormStats>, fresh: NormStats) -> (NormStats, Vec<String>) {
        let mut stats = known.cloned().unwrap_or_default();
        let mut gaps = Vec::new();
        let range = |m: &Moments, i: usize| {
            let (mean, std) = (m.mean[i], m.std[i]);
            (mean + 0.05 * std, mean + 0.95 * std)
        };
        for (key, value) in fresh.robots {
            match stats.robots.get(&key) {
                Some(old) if old.actions.scale == ActionScale::UnitRange => {
                    let (a, b) = (&old.actions, &value.actions);
                    for i in 0..a.mean.len().min(b.mean.len()) {
                        let ((lo, hi), (new_lo, new_hi)) = (range(a, i), range(b, i));
                        let slack = 1e-3 * (hi - lo).abs().max(Moments::MIN_STD);
                        if new_lo < lo - slack || new_hi > hi + slack {
                            gaps.push(format!(
                                "{key}: action dimension {i} spans [{new_lo:.4}, {new_hi:.4}] in the data, outside the map of the statistics started from, [{lo:.4}, {hi:.4}]; start from a copy of the model without normalization.json to recompute them"
                            ));
                        }
                    }
                }
                Some(_) => {}
                None => {
                    stats.robots.insert(key, value);
                }
            }
        }
        (stats, gaps)
    }

    /// Statistics of the actions and states of `samples`, per robot and control mode, both
    /// standardised.
    pub fn from_samples<'a>(
        samples: impl IntoIterator<Item = (&'a Instruction, &'a Response)>,
    ) -> NormStats {
        NormStats::from_samples_scaled(samples, ActionScale::Standard)
    }

    /// [`NormStats::from_samples`] with the actions normalised as `scale` says (the states
    /// always standardised).
    pub fn from_samples_scaled<'a>(
        samples: impl IntoIterator<Item = (&'a Instruction, &'a Response)>,
        scale: ActionScale,
    ) -> NormStats {
        let mut actions: BTreeMap<String, Vec<&[f64]>> = BTreeMap::new();
        let mut states: BTreeMap<String, Vec<&[f64]>> = BTreeMap::new();
        for (instruction, response) in samples {
            let k = key(instruction);
            actions
                .entry(k.clone())
                .or_default()
                .extend(response.actions.iter().map(Vec::as_slice));
            states
                .entry(k)
                .or_default()
                .extend(instruction.history.iter().map(Vec::as_slice));
        }
        let robots = actions
            .into_iter()
            .filter_map(|(k, rows)| {
                let actions = match scale {
                    ActionScale::Standard => Moments::of(&rows)?,
                    ActionScale::UnitRange => Moments::unit_range(&rows)?,
                };
                let states = states.get(&k).and_then(|s| Moments::of(s));
                Some((k, RobotStats { actions, states }))
            })
            .collect();
        NormStats { robots }
    }

    /// The statistics for `instruction`'s robot and control mode.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`] naming the pair and the known ones.
    pub fn get(&self, instruction: &Instruction) -> Result<&RobotStats> {
        self.robots
            .get(&key(instruction))
            .ok_or_else(|| ModelError::MissingStats {
                robot: instruction.robot.clone(),
                control: instruction.control.to_string(),
                known: self.robots.keys().cloned().collect::<Vec<_>>().join(", "),
            })
    }

    /// The instruction with its history normalised (the text the model reads).
    ///
    /// # Errors
    /// [`ModelError::MissingStats`]; [`ModelError::StateDimension`] when a state of the
    /// history has another number of values than the states this robot and control mode were
    /// trained on (3 values on a 7-joint Franka, say).
    pub fn normalize_instruction(&self, instruction: &Instruction) -> Result<Instruction> {
        let stats = self.get(instruction)?;
        let mut out = instruction.clone();
        if let Some(states) = &stats.states {
            let dim = states.mean.len();
            if let Some((i, row)) = instruction
                .history
                .iter()
                .enumerate()
                .find(|(_, r)| r.len() != dim)
            {
                return Err(ModelError::StateDimension {
                    index: i,
                    found: row.len(),
                    expected: dim,
                    robot: instruction.robot.clone(),
                    control: instruction.control.to_string(),
                });
            }
            out.history = instruction
                .history
                .iter()
                .map(|r| states.apply(r))
                .collect();
        }
        Ok(out)
    }

    /// The instruction and answer as the model reads and writes them.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`].
    pub fn normalize(
        &self,
        instruction: &Instruction,
        response: &Response,
    ) -> Result<(Instruction, Response)> {
        let stats = self.get(instruction)?;
        let mut r = response.clone();
        r.actions = response
            .actions
            .iter()
            .map(|a| stats.actions.apply(a))
            .collect();
        Ok((self.normalize_instruction(instruction)?, r))
    }

    /// The model's answer in the robot's units.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`].
    pub fn denormalize(&self, instruction: &Instruction, response: &Response) -> Result<Response> {
        let stats = self.get(instruction)?;
        let mut r = response.clone();
        r.actions = response
            .actions
            .iter()
            .map(|a| stats.actions.undo(a))
            .collect();
        Ok(r)
    }

    /// The action dimension for `instruction`'s robot and control mode.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`].
    pub fn action_dim(&self, instruction: &Instruction) -> Result<usize> {
        Ok(self.get(instruction)?.actions.mean.len())
    }

    /// Reads `normalization.json`.
    ///
    /// # Errors
    /// [`ModelError::Json`] naming the file; [`ModelError::Nn`] naming it when it cannot be
    /// read, is not a regular file or holds more than [`llarva_nn::MAX_JSON_BYTES`].
    pub fn from_file(path: impl AsRef<Path>) -> Result<NormStats> {
        let path = path.as_ref();
        let text = llarva_nn::read_text_capped(path, llarva_nn::MAX_JSON_BYTES)?;
        serde_json::from_str(&text).map_err(|source| ModelError::Json {
            path: path.to_path_buf(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use llarva_prompt::{Instruction, Response};

    #[test]
    fn a_history_of_the_wrong_dimension_is_refused_by_name() {
        let trained = Instruction::example();
        let dim = trained.history[0].len();
        let answer = Response {
            trace: None,
            actions: vec![vec![0.0; 8]],
        };
        let stats = NormStats::from_samples([(&trained, &answer)]);
        assert!(stats.normalize_instruction(&trained).is_ok());
        let short = Instruction {
            history: vec![vec![1.0, 2.0, 3.0]],
            ..Instruction::example()
        };
        let err = stats.normalize_instruction(&short).unwrap_err();
        assert!(
            matches!(err, ModelError::StateDimension { index: 0, found: 3, expected, .. } if expected == dim),
            "{err}"
        );
        assert!(err.to_string().contains("has 3 values"), "{err}");
    }
}
