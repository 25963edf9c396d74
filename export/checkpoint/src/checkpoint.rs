//! The checkpoint file: named f32 tensors plus one JSON metadata document, in safetensors.

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::error::{CheckpointError, ContentError};
use crate::mlp::{Activation, Dense, Mlp};

/// The safetensors metadata key that holds the [`CheckpointMeta`] JSON.
pub const META_KEY: &str = "epersist";
/// The last field of a format 3 metadata document: the integrity hash ([`content_digest`]) of
/// the document before it and of every tensor. It is appended to the document's text and
/// stripped from it before checking, so the hash covers the stored text exactly (one metadata
/// entry keeps the file's bytes deterministic: safetensors orders several by a random hash).
pub const INTEGRITY_FIELD: &str = "integrity";
/// The format version this crate writes: 2 adds the typed loop contract (`loop`); 3 the
/// learner's kind and tagged configuration (`learner`), the planned step budget
/// (`planned_steps`), the reward normaliser (`reward_norm`) and the integrity hash
/// ([`INTEGRITY_FIELD`]).
pub const FORMAT_VERSION: u32 = 3;
/// The oldest version this crate reads: version 1 has no `loop`, but carries the resolved
/// training configuration it is derived from (`epersist_config::upgrade::load` converts it).
pub const OLDEST_FORMAT_VERSION: u32 = 1;

/// What the environment looked like to the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Environment name, e.g. `"cartpole"` or `"twsbr"`.
    pub name: String,
    /// Observation width.
    pub obs_dim: usize,
    /// The action space.
    pub action: ActionSpec,
    /// Largest possible episode return, for normalised scores.
    pub max_episode_return: Option<f32>,
}

/// The action space and how the policy's output maps onto it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum ActionSpec {
    /// Continuous: the actor outputs the Gaussian mean; the action is the mean clipped to `[low, high]`.
    Box {
        /// Lower bounds.
        low: Vec<f32>,
        /// Upper bounds.
        high: Vec<f32>,
    },
    /// Discrete: the actor outputs logits; the action is the arg-max index.
    Discrete {
        /// Number of actions.
        n: usize,
    },
}

impl ActionSpec {
    /// Width of the actor's output layer (means or logits).
    pub fn actor_outputs(&self) -> usize {
        match self {
            Self::Box { low, .. } => low.len(),
            Self::Discrete { n } => *n,
        }
    }

    /// The deterministic action for actor output `out`: the mean clipped to the box, or the
    /// index of the largest logit (the first one on ties).
    pub fn deterministic_action(&self, out: &[f32], action: &mut [f32]) {
        match self {
            Self::Box { low, high } => {
                for (((a, m), l), h) in action.iter_mut().zip(out).zip(low).zip(high) {
                    *a = m.clamp(*l, *h);
                }
            }
            Self::Discrete { .. } => {
                let best = out
                    .iter()
                    .enumerate()
                    .fold(
                        (0, f32::NEG_INFINITY),
                        |b, (i, v)| if *v > b.1 { (i, *v) } else { b },
                    );
                action[0] = best.0 as f32;
            }
        }
    }

    /// Checks the space itself: at least one action, finite bounds with `low ≤ high` per
    /// dimension (a reader clamps to them), at least one discrete choice.
    pub fn validate(&self) -> Result<(), ContentError> {
        match self {
            Self::Box { low, high } => {
                if low.is_empty() || low.len() != high.len() {
                    return Err(ContentError::ActionSpace(format!(
                        "a box needs as many upper as lower bounds, at least one: got {} and {}",
                        low.len(),
                        high.len()
                    )));
                }
                for (i, (l, h)) in low.iter().zip(high).enumerate() {
                    if !(l.is_finite() && h.is_finite() && l <= h) {
                        return Err(ContentError::ActionSpace(format!(
                            "bounds [{l}, {h}] of action {i} must be finite with low <= high"
                        )));
                    }
                }
                Ok(())
            }
            Self::Discrete { n: 0 } => Err(ContentError::ActionSpace(
                "a discrete space needs at least one action".into(),
            )),
            Self::Discrete { .. } => Ok(()),
        }
    }

    /// Values one action takes in a flat action buffer.
    pub fn flat_dim(&self) -> usize {
        match self {
            Self::Box { low, .. } => low.len(),
            Self::Discrete { .. } => 1,
        }
    }
}

/// Shapes of the two networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkSpec {
    /// Hidden widths of the actor.
    pub actor_hidden: Vec<usize>,
    /// Hidden widths of the critic.
    pub critic_hidden: Vec<usize>,
    /// Activation between hidden layers.
    pub activation: Activation,
}

/// Running observation normaliser settings; its mean and variance are the tensors
/// `obs_norm.mean` and `obs_norm.var`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsNormSpec {
    /// Normalised observations are clipped to `±clip`.
    pub clip: f32,
    /// Added to the variance before the square root.
    pub epsilon: f32,
    /// Number of observations the statistics were computed from.
    pub count: f64,
}

/// Which learner wrote a checkpoint, and its settings in that learner's own terms: a second
/// learner, or a new option of one, adds a kind or a field here, not a format version.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerSpec {
    /// The learner, e.g. `"a2c"`.
    pub kind: String,
    /// Its configuration, as the learner serialises it.
    pub config: serde_json::Value,
}

/// A running normaliser of rewards with Stable-Baselines3 `VecNormalize`'s semantics: rewards
/// are divided by the running standard deviation of the discounted return and clipped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RewardNormSpec {
    /// Discount of the return whose spread scales the rewards.
    pub gamma: f32,
    /// Scaled rewards are clipped to `±clip`.
    pub clip: f32,
    /// Added to the variance before the square root.
    pub epsilon: f32,
    /// Running mean of the discounted return.
    pub mean: f64,
    /// Running variance of the discounted return.
    pub var: f64,
    /// Returns the variance was computed from.
    pub count: f64,
}

/// Everything in a checkpoint besides its tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// [`FORMAT_VERSION`] for files this crate writes; [`OLDEST_FORMAT_VERSION`] when read from
    /// an older file and not yet converted.
    pub format_version: u32,
    /// The environment the policy was trained on.
    pub env: EnvSpec,
    /// Network shapes.
    pub network: NetworkSpec,
    /// The learner and its configuration (version 3 on; filled in when older files are
    /// upgraded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner: Option<LearnerSpec>,
    /// The step budget the run planned (its schedules decay over it; version 3 on).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planned_steps: Option<u64>,
    /// Observation normaliser, if training used one.
    pub obs_norm: Option<ObsNormSpec>,
    /// Reward normaliser, if training used one (version 3 on). A policy does not use it; it
    /// is kept so the run can go on with the same scaling.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward_norm: Option<RewardNormSpec>,
    /// The loop contract the policy was trained in (robot policies; version 2 on): what the
    /// exporter hands the chip.
    #[serde(default, rename = "loop", skip_serializing_if = "Option::is_none")]
    pub loop_config: Option<epersist_firmware::LoopConfig>,
    /// Environment steps taken so far.
    pub steps: u64,
    /// Gradient updates done so far.
    pub updates: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// The resolved training configuration.
    pub config: serde_json::Value,
    /// Trainer-owned resume state (optimizer step count, RNG streams, …).
    #[serde(default)]
    pub state: serde_json::Value,
}

/// The integrity hash of format 3: SHA-256, as hex, over the metadata document exactly as
/// stored and every tensor in name order (name, shape and little-endian data, each framed by
/// its length), so that any changed byte of either is found.
pub fn content_digest<'a>(
    meta_json: &str,
    tensors: impl Iterator<Item = (&'a str, &'a [usize], &'a [u8])>,
) -> String {
    let mut buf = Vec::new();
    let mut put = |b: &[u8]| {
        buf.extend_from_slice(&(b.len() as u64).to_le_bytes());
        buf.extend_from_slice(b);
    };
    put(b"epersist checkpoint");
    put(meta_json.as_bytes());
    for (name, shape, data) in tensors {
        put(name.as_bytes());
        let dims: Vec<u8> = shape
            .iter()
            .flat_map(|d| (*d as u64).to_le_bytes())
            .collect();
        put(&dims);
        put(data);
    }
    crate::digest::sha256_hex(&buf)
}

/// A format 3 document split into the text its hash covers (the document without its last
/// field) and the recorded hash; `None` if the last field is not the hash.
fn split_integrity(meta_json: &str) -> Option<(String, &str)> {
    let body = meta_json.strip_suffix("\"}")?;
    let (rest, digest) = body.rsplit_once(&format!(",\"{INTEGRITY_FIELD}\":\""))?;
    let is_hex = digest.len() == 64 && digest.bytes().all(|b| b.is_ascii_hexdigit());
    is_hex.then(|| (format!("{rest}}}"), digest))
}

/// The normaliser's `(mean, var)` slices.
pub type NormStats<'a> = (&'a [f32], &'a [f32]);

/// One f32 tensor: shape and row-major data.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values, row-major.
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor, if `data` fills `shape` exactly.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Option<Self> {
        (shape.iter().product::<usize>() == data.len()).then_some(Self { shape, data })
    }
}

/// A whole checkpoint in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// The metadata document.
    pub meta: CheckpointMeta,
    /// Tensors by name: `actor.<k>.weight` `[d_in, d_out]`, `actor.<k>.bias`, `log_std`,
    /// `critic.<k>.*`, `obs_norm.mean`, `obs_norm.var`, `optim.*`.
    pub tensors: BTreeMap<String, Tensor>,
}

impl Checkpoint {
    /// Serialises to safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, ContentError> {
        let ser = |e: &dyn std::fmt::Display| ContentError::Serialise(e.to_string());
        let mut meta = serde_json::to_string(&self.meta).map_err(|e| ser(&e))?;
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(k, t)| {
                let b = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                (k.clone(), t.shape.clone(), b)
            })
            .collect();
        let views = bytes
            .iter()
            .map(|(k, s, b)| Ok((k.as_str(), TensorView::new(Dtype::F32, s.clone(), b)?)))
            .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()
            .map_err(|e| ser(&e))?;
        if self.meta.format_version >= 3 {
            let digest = content_digest(
                &meta,
                bytes
                    .iter()
                    .map(|(k, s, b)| (k.as_str(), s.as_slice(), b.as_slice())),
            );
            // The document is an object: its closing brace gives way to the last field.
            meta.pop();
            meta.push_str(&format!(",\"{INTEGRITY_FIELD}\":\"{digest}\"}}"));
        }
        // safetensors' own map type (hashbrown's without its `std` feature).
        let info = [(META_KEY.to_string(), meta)].into_iter().collect();
        safetensors::serialize(views, Some(info)).map_err(|e| ser(&e))
    }

    /// Writes the checkpoint to `path` atomically (a reader never sees a half-written file).
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let bytes = self.to_bytes().map_err(|e| CheckpointError::Invalid {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        write_atomic(path, &bytes).map_err(|error| CheckpointError::Io {
            action: "write",
            path: path.to_path_buf(),
            error,
        })
    }

    /// Reads and checks a checkpoint file.
    pub fn load(path: &Path) -> Result<Self, CheckpointError> {
        let bytes =
            crate::atomic::read_bounded(path, crate::atomic::MAX_READ).map_err(|error| {
                CheckpointError::Io {
                    action: "read",
                    path: path.to_path_buf(),
                    error,
                }
            })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses and checks checkpoint bytes; `path` only names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, CheckpointError> {
        let corrupt = |reason: String| CheckpointError::Corrupt {
            path: path.to_path_buf(),
            reason,
        };
        let invalid = |reason: String| CheckpointError::Invalid {
            path: path.to_path_buf(),
            reason,
        };
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
        let meta_json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_KEY))
            .ok_or_else(|| {
                invalid(format!(
                    "no `{META_KEY}` metadata: not an Epersist checkpoint"
                ))
            })?;
        let meta: CheckpointMeta = serde_json::from_str(meta_json).map_err(|e| {
            invalid(format!(
                "metadata is not a valid checkpoint description: {e}"
            ))
        })?;
        if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&meta.format_version) {
            return Err(invalid(format!(
                "format version {} is not supported (this build reads versions {OLDEST_FORMAT_VERSION} to {FORMAT_VERSION})",
                meta.format_version
            )));
        }
        // Before anything else is read from the tensors, so that damage is reported as damage.
        // A hash is checked wherever it is, whatever version the document claims: a version
        // digit edited down must not switch the check off.
        // In name order: the hash's order, and the map's.
        let mut views: Vec<(String, TensorView<'_>)> = st.tensors();
        views.sort_by(|a, b| a.0.cmp(&b.0));
        match split_integrity(meta_json) {
            Some((hashed, recorded)) => {
                let actual = content_digest(
                    &hashed,
                    views.iter().map(|(k, v)| (k.as_str(), v.shape(), v.data())),
                );
                if recorded != actual {
                    return Err(corrupt(format!(
                        "its integrity check failed (the contents hash to sha256 {actual}, the file records {recorded}): it was changed or damaged after it was written"
                    )));
                }
                if meta.format_version < 3 {
                    return Err(invalid(format!(
                        "it says format {} but carries a format 3 integrity hash: its version was edited",
                        meta.format_version
                    )));
                }
            }
            None if meta.format_version >= 3 => {
                return Err(invalid(format!(
                    "a format {} checkpoint without its integrity hash (the metadata's last field, `{INTEGRITY_FIELD}`)",
                    meta.format_version
                )));
            }
            None => {}
        }
        if meta.format_version >= 3 && (meta.learner.is_none() || meta.planned_steps.is_none()) {
            return Err(invalid(format!(
                "a format {} checkpoint must name its learner and planned steps",
                meta.format_version
            )));
        }
        if meta.format_version == 1 && meta.loop_config.is_some() {
            return Err(invalid("a version 1 checkpoint cannot carry `loop`".into()));
        }
        if let Some(l) = &meta.loop_config {
            l.validate()
                .map_err(|e| invalid(format!("its loop contract: {e}")))?;
        }
        let mut tensors = BTreeMap::new();
        for (name, view) in views {
            if view.dtype() != Dtype::F32 {
                return Err(invalid(format!(
                    "tensor `{name}` is {:?}, expected F32",
                    view.dtype()
                )));
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                return Err(invalid(format!(
                    "tensor `{name}` holds a non-finite value at index {i}"
                )));
            }
            tensors.insert(
                name,
                Tensor {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        let ck = Self { meta, tensors };
        let content = |e: ContentError| invalid(e.to_string());
        ck.meta.env.action.validate().map_err(content)?;
        ck.actor().map_err(content)?;
        ck.critic().map_err(content)?;
        ck.obs_norm_stats().map_err(content)?;
        Ok(ck)
    }

    /// A tensor by name, with its expected shape checked.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<&Tensor, ContentError> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| ContentError::MissingTensor(name.into()))?;
        if t.shape != shape {
            return Err(ContentError::Shape {
                name: name.into(),
                got: t.shape.clone(),
                expected: shape.to_vec(),
            });
        }
        Ok(t)
    }

    fn mlp(&self, prefix: &str, hidden: &[usize], d_out: usize) -> Result<Mlp, ContentError> {
        let mut widths = vec![self.meta.env.obs_dim];
        widths.extend_from_slice(hidden);
        widths.push(d_out);
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(k, w)| {
                let weight = self.tensor(&format!("{prefix}.{k}.weight"), &[w[0], w[1]])?;
                let bias = self.tensor(&format!("{prefix}.{k}.bias"), &[w[1]])?;
                Ok(Dense {
                    d_in: w[0],
                    d_out: w[1],
                    weight: weight.data.clone(),
                    bias: bias.data.clone(),
                })
            })
            .collect::<Result<Vec<_>, ContentError>>()?;
        Ok(Mlp {
            layers,
            activation: self.meta.network.activation,
        })
    }

    /// The actor network (outputs Gaussian means or logits).
    pub fn actor(&self) -> Result<Mlp, ContentError> {
        let n = &self.meta.network;
        self.mlp(
            "actor",
            &n.actor_hidden,
            self.meta.env.action.actor_outputs(),
        )
    }

    /// The critic network (outputs one value).
    pub fn critic(&self) -> Result<Mlp, ContentError> {
        self.mlp("critic", &self.meta.network.critic_hidden, 1)
    }

    /// The normaliser's mean and variance, if the checkpoint has a normaliser.
    pub fn obs_norm_stats(&self) -> Result<Option<NormStats<'_>>, ContentError> {
        let Some(spec) = &self.meta.obs_norm else {
            return Ok(None);
        };
        if !(spec.clip.is_finite()
            && spec.clip > 0.0
            && spec.epsilon.is_finite()
            && spec.epsilon >= 0.0)
        {
            return Err(ContentError::Normaliser);
        }
        let d = self.meta.env.obs_dim;
        let mean = self.tensor("obs_norm.mean", &[d])?;
        let var = self.tensor("obs_norm.var", &[d])?;
        if let Some(i) = var.data.iter().position(|v| *v < 0.0) {
            return Err(ContentError::NegativeVariance(i));
        }
        Ok(Some((&mean.data, &var.data)))
    }
}
