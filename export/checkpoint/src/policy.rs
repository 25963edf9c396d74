//! A checkpoint's deterministic policy in plain f32: normalise → actor → action.

use crate::checkpoint::{ActionSpec, Checkpoint};
use crate::error::ContentError;
use crate::mlp::{Mlp, MlpScratch};

/// The deterministic policy of a checkpoint, ready to act (no Burn, no autodiff).
#[derive(Debug, Clone)]
pub struct Policy {
    /// `(mean, 1/sqrt(var + eps), clip)` per observation, if normalised.
    norm: Option<(Vec<f32>, Vec<f32>, f32)>,
    actor: Mlp,
    action: ActionSpec,
    scratch: MlpScratch,
    x: Vec<f32>,
    y: Vec<f32>,
}

impl Policy {
    /// The policy of a checkpoint (already validated by [`Checkpoint::load`]).
    pub fn from_checkpoint(ck: &Checkpoint) -> Result<Self, ContentError> {
        let actor = ck.actor()?;
        let norm = match (ck.obs_norm_stats()?, &ck.meta.obs_norm) {
            (Some((mean, var)), Some(spec)) => Some((mean, var, spec.epsilon, spec.clip)),
            _ => None,
        };
        Ok(Self::new(actor, ck.meta.env.action.clone(), norm))
    }

    /// A policy from its parts, as a checkpoint stores them: the actor, the action space and the
    /// normaliser as `(mean, var, epsilon, clip)`, if any.
    pub fn new(actor: Mlp, action: ActionSpec, norm: Option<(&[f32], &[f32], f32, f32)>) -> Self {
        let norm = norm.map(|(mean, var, epsilon, clip)| {
            (
                mean.to_vec(),
                var.iter().map(|v| 1.0 / (v + epsilon).sqrt()).collect(),
                clip,
            )
        });
        Self {
            norm,
            x: vec![0.0; actor.d_in()],
            y: vec![0.0; actor.d_out()],
            actor,
            action,
            scratch: MlpScratch::default(),
        }
    }

    /// The actor network.
    pub fn actor(&self) -> &Mlp {
        &self.actor
    }

    /// The normaliser as `(mean, 1/sqrt(var + ε), clip)`, if the policy has one.
    pub fn normalizer(&self) -> Option<(&[f32], &[f32], f32)> {
        self.norm
            .as_ref()
            .map(|(m, s, c)| (m.as_slice(), s.as_slice(), *c))
    }

    /// The action space.
    pub fn action_spec(&self) -> &ActionSpec {
        &self.action
    }

    /// Normalises one observation as training did (identity without a normaliser).
    pub fn normalize(&self, obs: &[f32], out: &mut [f32]) {
        match &self.norm {
            Some((mean, inv_std, clip)) => {
                for (((o, x), m), s) in out.iter_mut().zip(obs).zip(mean).zip(inv_std) {
                    *o = ((x - m) * s).clamp(-clip, *clip);
                }
            }
            None => out.copy_from_slice(obs),
        }
    }

    /// The deterministic action for `obs`: the clipped Gaussian mean, or the arg-max index.
    pub fn act(&mut self, obs: &[f32], action: &mut [f32]) {
        let mut x = std::mem::take(&mut self.x);
        self.normalize(obs, &mut x);
        self.actor.forward(&x, &mut self.y, &mut self.scratch);
        self.x = x;
        self.action.deterministic_action(&self.y, action);
    }
}
