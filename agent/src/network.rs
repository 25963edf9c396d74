//! The actor and critic as Burn modules: two similar MLPs, as the paper describes.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use epersist_checkpoint::Activation;

/// An MLP: `Linear` layers with one activation between them (none after the last).
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    #[module(skip)]
    activation: Activation,
}

impl Mlp {
    /// A `d_in → hidden… → d_out` MLP on `device` (weights are overwritten from a
    /// [`crate::params::ParamStore`], so the initializer here does not matter).
    pub fn new(
        d_in: usize,
        hidden: &[usize],
        d_out: usize,
        activation: Activation,
        device: &Device,
    ) -> Self {
        let mut widths = vec![d_in];
        widths.extend_from_slice(hidden);
        widths.push(d_out);
        let layers = widths
            .windows(2)
            .map(|w| LinearConfig::new(w[0], w[1]).init(device))
            .collect();
        Self { layers, activation }
    }

    /// Forward pass: `[batch, d_in]` → `[batch, d_out]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        self.forward_with_latent(x).1
    }

    /// Forward pass that also returns the last layer's input (the last hidden layer's
    /// activations, gSDE's features): `([batch, latent], [batch, d_out])`.
    pub fn forward_with_latent(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let n = self.layers.len();
        let mut h = x;
        let mut latent = h.clone();
        for (k, layer) in self.layers.iter().enumerate() {
            if k + 1 == n {
                latent = h.clone();
            }
            h = layer.forward(h);
            if k + 1 < n {
                h = match self.activation {
                    Activation::Tanh => tanh_via_exp(h),
                    Activation::Relu => burn::tensor::activation::relu(h),
                };
            }
        }
        (latent, h)
    }
}

/// `tanh(x) = 1 − 2/(e^{2x} + 1)`, in f32 throughout. burn-ndarray 0.22 evaluates `tanh` through
/// f64 (`(a as f64).tanh()`), which was a third of a robot training run's time; this form costs
/// one f32 `exp` per element and saturates correctly (e^{2x} → ∞ gives 1, → 0 gives −1).
fn tanh_via_exp(x: Tensor<2>) -> Tensor<2> {
    let e = x.mul_scalar(2.0).exp();
    e.add_scalar(1.0).recip().mul_scalar(-2.0).add_scalar(1.0)
}

/// Actor (action means or logits), critic (state value) and, for continuous actions, the log
/// standard deviation of the Gaussian policy: state-independent, or with gSDE that of the
/// exploration matrix's entries.
#[derive(Module, Debug)]
pub struct ActorCritic {
    /// Policy network.
    pub actor: Mlp,
    /// Value network.
    pub critic: Mlp,
    /// Log-std per action dimension (continuous actions without gSDE).
    pub log_std: Option<Param<Tensor<1>>>,
    /// gSDE's log-std, `[latent, actions]` (`full_std`) or `[latent, 1]` (continuous actions
    /// with `use_sde`).
    pub sde_log_std: Option<Param<Tensor<2>>>,
}
