//! Several keyframe models answering as one ([`KeyframeEnsemble`]).

use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use llarva_nn::{
    inside_folder, read_text_capped, shown_name, write_json, NnError, Result, MAX_JSON_BYTES,
};

use crate::readout::{read_out, QueryMaps};
use crate::{KeyframeConfig, KeyframeNet, KeyframeQuery, KeyframeReadout, KEYFRAME_CONFIG};

/// The file that makes a folder a [`KeyframeEnsemble`]: the member folders, relative to it.
pub const KEYFRAME_ENSEMBLE: &str = "keyframe_ensemble.json";

/// The most members an ensemble manifest may name (the shipped default has three): each is a
/// whole model in memory, so a manifest is refused before any member loads.
pub const MAX_ENSEMBLE_MEMBERS: usize = 16;

/// What [`KEYFRAME_ENSEMBLE`] holds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnsembleManifest {
    /// The member folders, relative to the ensemble's folder; `"."` is the folder itself
    /// (which then also holds a model of its own).
    pub members: Vec<String>,
}

/// Keyframe models trained alike (other seeds) that answer as one: their heat maps'
/// probabilities are averaged before the peak is taken, and their depth and yaw maps and their
/// heads' probabilities are averaged too, so that the readout is [`KeyframeNet`]'s on the mean
/// maps. Where members disagree on *which* object, the mean map keeps both peaks and the
/// readout takes the stronger, where a mean of their readouts would land between the two.
///
/// A folder is an ensemble when it holds [`KEYFRAME_ENSEMBLE`]; otherwise
/// [`KeyframeEnsemble::load`] loads the one model in it, and an ensemble of one answers exactly
/// as its model does.
#[derive(Debug)]
pub struct KeyframeEnsemble {
    members: Vec<KeyframeNet>,
}

impl KeyframeEnsemble {
    /// An ensemble of models that read out alike (the same image, map, readout window and yaw
    /// form).
    ///
    /// # Errors
    /// [`NnError::Config`] for no members, or members whose readouts differ in shape.
    pub fn new(members: Vec<KeyframeNet>) -> Result<KeyframeEnsemble> {
        let Some(first) = members.first() else {
            return Err(NnError::Config(
                "a keyframe ensemble needs at least one member".into(),
            ));
        };
        let a = first.config();
        for (i, m) in members.iter().enumerate().skip(1) {
            let b = m.config();
            let same = (a.image_size, a.map_size, a.readout_radius, a.yaw_vector)
                == (b.image_size, b.map_size, b.readout_radius, b.yaw_vector);
            if !same {
                return Err(NnError::Config(format!(
                    "keyframe ensemble member {i} reads out differently from member 0 (image {} / {}, map {} / {}, readout radius {} / {}, yaw vector {} / {})",
                    b.image_size, a.image_size, b.map_size, a.map_size, b.readout_radius,
                    a.readout_radius, b.yaw_vector, a.yaw_vector
                )));
            }
        }
        Ok(KeyframeEnsemble { members })
    }

    /// Whether `dir` holds a keyframe model or an ensemble of them.
    pub fn is_saved_in(dir: &Path) -> bool {
        dir.join(KEYFRAME_ENSEMBLE).is_file() || KeyframeNet::is_saved_in(dir)
    }

    /// The member folders of the ensemble saved in `dir` (`[dir]` for a folder with one model).
    ///
    /// # Errors
    /// [`NnError::Io`] or [`NnError::Json`] naming [`KEYFRAME_ENSEMBLE`], or its refusal as a
    /// file that is not regular, lies outside the folder or holds more than
    /// [`llarva_nn::MAX_JSON_BYTES`]; more than [`MAX_ENSEMBLE_MEMBERS`] members, a member
    /// named twice (once symlinks are followed), or one that leaves the folder (as written, or
    /// through a symlink: [`llarva_nn::inside_folder`]) or holds no model, as
    /// [`NnError::Config`] naming it.
    pub fn member_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
        let path = inside_folder(dir, KEYFRAME_ENSEMBLE)?;
        if !path.exists() {
            return Ok(vec![dir.to_path_buf()]);
        }
        let text = read_text_capped(&path, MAX_JSON_BYTES)?;
        let manifest: EnsembleManifest =
            serde_json::from_str(&text).map_err(|source| NnError::Json {
                path: path.clone(),
                source,
            })?;
        if manifest.members.is_empty() {
            return Err(NnError::Config(format!(
                "{}: the ensemble names no members",
                path.display()
            )));
        }
        if manifest.members.len() > MAX_ENSEMBLE_MEMBERS {
            return Err(NnError::Config(format!(
                "{}: the ensemble names {} members, more than the {MAX_ENSEMBLE_MEMBERS} accepted",
                path.display(),
                manifest.members.len()
            )));
        }
        let mut seen = std::collections::BTreeSet::new();
        manifest
            .members
            .iter()
            .map(|name| {
                // Inside the ensemble's folder as written and once symlinks are followed.
                let member = inside_folder(dir, name).map_err(|e| {
                    NnError::Config(format!(
                        "{}: member {:?} is not a folder inside the ensemble's ({e})",
                        path.display(),
                        shown_name(name)
                    ))
                })?;
                if !member.join(KEYFRAME_CONFIG).is_file() {
                    return Err(NnError::Config(format!(
                        "{}: member {:?} holds no keyframe model ({} has no {KEYFRAME_CONFIG})",
                        path.display(),
                        shown_name(name),
                        dir.join(shown_name(name)).display()
                    )));
                }
                // The same weights twice would only weigh that member double.
                let canonical = member.canonicalize().map_err(|e| NnError::io(&member, e))?;
                if !seen.insert(canonical) {
                    return Err(NnError::Config(format!(
                        "{}: member {:?} is named twice (once symlinks are followed)",
                        path.display(),
                        shown_name(name)
                    )));
                }
                Ok(member)
            })
            .collect()
    }

    /// Loads the ensemble saved in `dir`, or the one model there (for inference).
    ///
    /// # Errors
    /// As [`KeyframeEnsemble::member_dirs`], [`KeyframeNet::load`] and [`KeyframeEnsemble::new`].
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<KeyframeEnsemble> {
        let members = KeyframeEnsemble::member_dirs(dir.as_ref())?
            .iter()
            .map(|m| KeyframeNet::load(m, false, device))
            .collect::<Result<Vec<_>>>()?;
        KeyframeEnsemble::new(members)
    }

    /// Writes [`KEYFRAME_ENSEMBLE`] into `dir`, naming `members` (folders relative to `dir`
    /// that already hold models), atomically.
    ///
    /// # Errors
    /// As [`KeyframeEnsemble::member_dirs`] for the folder written.
    pub fn write_manifest(dir: &Path, members: &[String]) -> Result<()> {
        write_json(
            &dir.join(KEYFRAME_ENSEMBLE),
            &EnsembleManifest {
                members: members.to_vec(),
            },
        )?;
        KeyframeEnsemble::member_dirs(dir).map(|_| ())
    }

    /// The members.
    pub fn members(&self) -> &[KeyframeNet] {
        &self.members
    }

    /// The first member (its configuration is the ensemble's: words, image size, channels).
    pub fn first(&self) -> &KeyframeNet {
        &self.members[0]
    }

    /// The first member's configuration.
    pub fn config(&self) -> &KeyframeConfig {
        self.first().config()
    }

    /// Whether a member reads the depth image.
    pub fn reads_depth(&self) -> bool {
        self.members.iter().any(|m| m.config().depth_input)
    }

    /// Whether a member reads the episode's first frame ([`KeyframeConfig::first_frame`]).
    pub fn reads_first_frame(&self) -> bool {
        self.members.iter().any(|m| m.config().first_frame)
    }

    /// Whether a member reads heights along the camera's rays
    /// ([`KeyframeConfig::height_reading`]), and so needs [`KeyframeQuery::ray_depths_m`].
    pub fn reads_rays(&self) -> bool {
        self.members
            .iter()
            .any(|m| m.config().height_reading.is_some())
    }

    /// Reads out the next keyframe for each query from the members' mean maps.
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`].
    pub fn predict_many(&self, queries: &[KeyframeQuery<'_>]) -> Result<Vec<KeyframeReadout>> {
        if let [only] = self.members.as_slice() {
            return only.predict_many(queries);
        }
        let config = self.config();
        let mut sum: Vec<QueryMaps> = Vec::new();
        for member in &self.members {
            let maps = member.query_maps(queries)?;
            if sum.is_empty() {
                sum = maps.into_iter().map(probabilities).collect();
                continue;
            }
            for (s, m) in sum.iter_mut().zip(maps) {
                let m = probabilities(m);
                add(&mut s.logits, &m.logits);
                add(&mut s.depth, &m.depth);
                add(&mut s.yaw, &m.yaw);
                if let (Some(s), Some(m)) = (s.yaw_sin.as_mut(), m.yaw_sin.as_ref()) {
                    add(s, m);
                }
                s.hold += m.hold;
                s.gripper_open += m.gripper_open;
            }
        }
        let n = self.members.len() as f32;
        Ok(sum
            .into_iter()
            .map(|mut s| {
                // The mean probability as a log, for the readout's softmax-weighted window.
                s.logits
                    .iter_mut()
                    .for_each(|p| *p = (*p / n).max(1e-30).ln());
                for map in [Some(&mut s.depth), Some(&mut s.yaw), s.yaw_sin.as_mut()]
                    .into_iter()
                    .flatten()
                {
                    map.iter_mut().for_each(|v| *v /= n);
                }
                s.hold /= f64::from(n);
                s.gripper_open /= f64::from(n);
                read_out(config, &s)
            })
            .collect())
    }

    /// Reads out the next keyframe for one query.
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`].
    pub fn predict(&self, query: &KeyframeQuery<'_>) -> Result<KeyframeReadout> {
        crate::readout::only(self.predict_many(std::slice::from_ref(query))?)
    }

    /// The members' mean heat map of one query, as probabilities over the `map_size`² cells,
    /// row-major (for pictures).
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`].
    pub fn heat_map(&self, query: &KeyframeQuery<'_>) -> Result<Vec<f32>> {
        let mut mean: Vec<f32> = Vec::new();
        for member in &self.members {
            let map = member.heat_map(query)?;
            if mean.is_empty() {
                mean = map;
            } else {
                add(&mut mean, &map);
            }
        }
        let n = self.members.len() as f32;
        mean.iter_mut().for_each(|p| *p /= n);
        Ok(mean)
    }
}

/// One model is an ensemble of one, which answers exactly as the model does.
impl From<KeyframeNet> for KeyframeEnsemble {
    fn from(model: KeyframeNet) -> Self {
        KeyframeEnsemble {
            members: vec![model],
        }
    }
}

/// The heat map's logits as probabilities (softmax).
fn probabilities(mut m: QueryMaps) -> QueryMaps {
    let max = m.logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut total = 0.0f64;
    for v in &mut m.logits {
        *v = (*v - max).exp();
        total += f64::from(*v);
    }
    let total = total as f32;
    m.logits.iter_mut().for_each(|v| *v /= total);
    m
}

fn add(into: &mut [f32], from: &[f32]) {
    into.iter_mut().zip(from).for_each(|(a, b)| *a += b);
}
