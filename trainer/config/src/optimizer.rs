//! The optimizer's settings (the optimizer itself is `epersist_agent::optim::Optimizer`).

use serde::{Deserialize, Serialize};

/// Optimizer choice and its hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum OptimizerConfig {
    /// RMSprop without momentum or centering: `v ← αv + (1−α)g²; p ← p − lr·g/(√v + ε)`.
    Rmsprop {
        /// Smoothing constant (SB3 A2C: 0.99).
        #[serde(default = "default_alpha")]
        alpha: f32,
        /// Added to the root (SB3 A2C: 1e-5).
        #[serde(default = "default_rms_eps")]
        eps: f32,
    },
    /// Adam with bias correction: `p ← p − lr·m̂/(√v̂ + ε)`.
    Adam {
        /// First-moment decay (0.9).
        #[serde(default = "default_beta1")]
        beta1: f32,
        /// Second-moment decay (0.999).
        #[serde(default = "default_beta2")]
        beta2: f32,
        /// Added to the root (1e-8).
        #[serde(default = "default_adam_eps")]
        eps: f32,
    },
}

fn default_alpha() -> f32 {
    0.99
}
fn default_rms_eps() -> f32 {
    1e-5
}
fn default_beta1() -> f32 {
    0.9
}
fn default_beta2() -> f32 {
    0.999
}
fn default_adam_eps() -> f32 {
    1e-8
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        Self::Rmsprop {
            alpha: default_alpha(),
            eps: default_rms_eps(),
        }
    }
}
