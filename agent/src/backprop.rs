//! The MLPs' backward pass written out on the plain device, each step the operation
//! burn-autodiff's backward of that forward operation performs, so the parameter gradients are
//! bit for bit autodiff's (tested) without a graph node per operation.
//!
//! Why: the networks are ≈ 40 of the ≈ 50 operations of an update, and registering, ordering
//! and freeing their graph nodes (one global mutex per operation) cost more than the arithmetic
//! (docs/results/2026-12-24-measurements.md, "Where the CartPole time went"). The loss's gradient is written out the same way
//! ([`crate::loss_grad`]), or with CAPS on taken by autodiff from the networks' outputs.

use burn::prelude::*;
use burn::tensor::module::linear;
use epersist_checkpoint::Activation;

use crate::params::ParamStore;

/// One `Linear` layer's parameters on the plain device (weight `[d_in, d_out]`, bias `[d_out]`).
pub struct Layer {
    /// `[d_in, d_out]`, as Burn's `Linear` holds it.
    pub weight: Tensor<2>,
    /// `[d_out]`.
    pub bias: Tensor<1>,
}

/// A network's layers read from the store (`{prefix}.{k}.weight` / `.bias`).
pub fn layers(store: &ParamStore, prefix: &str, device: &Device) -> Vec<Layer> {
    (0..)
        .map_while(|k| {
            let w = store.data(&format!("{prefix}.{k}.weight"))?;
            let b = store.data(&format!("{prefix}.{k}.bias"))?;
            Some(Layer {
                weight: Tensor::from_data(w, device),
                bias: Tensor::from_data(b, device),
            })
        })
        .collect()
}

/// What the backward pass needs of one layer's forward: its input and, after a hidden layer,
/// the activation's intermediates.
struct Step {
    input: Tensor<2>,
    activation: Option<Saved>,
}

/// An activation's values its backward reads.
enum Saved {
    /// `e = exp(2y)` and `s = e + 1` of `tanh(y) = 1 − 2/s` ([`crate::network`]'s form).
    Tanh { e: Tensor<2>, s: Tensor<2> },
    /// The pre-activation `y`.
    Relu { y: Tensor<2> },
}

/// A forward pass kept for its backward.
pub struct Trace {
    steps: Vec<Step>,
}

impl Trace {
    /// The last layer's input: the last hidden layer's activations (gSDE's features).
    pub fn latent(&self) -> Option<Tensor<2>> {
        self.steps.last().map(|s| s.input.clone())
    }
}

/// `x → layers` with `activation` between them, as [`crate::network::Mlp::forward`] computes it
/// (the same operations in the same order, so the same values); returns the output and the trace.
pub fn forward(layers: &[Layer], activation: Activation, x: Tensor<2>) -> (Tensor<2>, Trace) {
    let n = layers.len();
    let mut steps = Vec::with_capacity(n);
    let mut h = x;
    for (k, layer) in layers.iter().enumerate() {
        let y = linear(h.clone(), layer.weight.clone(), Some(layer.bias.clone()));
        let input = h;
        if k + 1 == n {
            steps.push(Step {
                input,
                activation: None,
            });
            h = y;
            break;
        }
        let (out, saved) = match activation {
            Activation::Tanh => {
                let e = y.mul_scalar(2.0).exp();
                let s = e.clone().add_scalar(1.0);
                let t = s.clone().recip().mul_scalar(-2.0).add_scalar(1.0);
                (t, Saved::Tanh { e, s })
            }
            Activation::Relu => (burn::tensor::activation::relu(y.clone()), Saved::Relu { y }),
        };
        steps.push(Step {
            input,
            activation: Some(saved),
        });
        h = out;
    }
    (h, Trace { steps })
}

/// The loss's gradient with respect to every layer's weight and bias, given its gradient with
/// respect to the network's output; the input's gradient is not computed (observations are
/// constants of the loss).
pub fn backward(layers: &[Layer], trace: Trace, grad_out: Tensor<2>) -> Vec<Layer> {
    backward_with_latent(layers, trace, grad_out, None)
}

/// Where the loss reaches the last layer's input (gSDE's features with `learn_features`)
/// directly: its gradient there, `2·a` from the loss's `h·h`, and the order in which
/// burn-autodiff adds the three contributions at that node (the order its traversal reaches
/// them, which differs between the loss's graphs; the sums differ in the last bit).
pub enum LatentGrad {
    /// `dx + (a + a)`: the product's two sides first (the written-out loss's graph).
    ProductFirst(Tensor<2>),
    /// `a + (a + dx)`: the last layer's first (the graph with CAPS's terms).
    LayerFirst(Tensor<2>),
}

/// [`backward`] where the loss also reaches the last layer's input directly.
pub fn backward_with_latent(
    layers: &[Layer],
    trace: Trace,
    grad_out: Tensor<2>,
    grad_latent: Option<LatentGrad>,
) -> Vec<Layer> {
    let mut grad_latent = grad_latent;
    let mut grads: Vec<Layer> = Vec::with_capacity(layers.len());
    let mut g = grad_out;
    for (k, (layer, step)) in layers.iter().zip(trace.steps).enumerate().rev() {
        if let Some(saved) = step.activation {
            g = match saved {
                // Autodiff's steps from the output back: add_scalar passes the gradient,
                // mul_scalar(−2) scales it, recip multiplies by −s⁻², add_scalar passes,
                // exp multiplies by e, mul_scalar(2) scales.
                Saved::Tanh { e, s } => {
                    let g = g.mul_scalar(-2.0);
                    let g = g * s.powi_scalar(-2).neg();
                    let g = g * e;
                    g.mul_scalar(2.0)
                }
                Saved::Relu { y } => g.mask_fill(y.lower_equal_elem(0.0), 0.0),
            };
        }
        // Burn's `Linear` backward: dW = xᵀ·g, db = Σ_rows g, dx = g·Wᵀ (as a linear layer).
        let d_out = layer.bias.dims()[0];
        let weight = step.input.swap_dims(0, 1).matmul(g.clone());
        let bias = g.clone().sum_dim(0).reshape([d_out]);
        if k > 0 {
            g = linear(g, layer.weight.clone().swap_dims(0, 1), None);
            match grad_latent.take() {
                Some(LatentGrad::ProductFirst(twice)) => g = g + twice,
                Some(LatentGrad::LayerFirst(twice)) => {
                    // Halving `a + a` gives `a` exactly.
                    let a = twice.mul_scalar(0.5);
                    g = a.clone() + (a + g);
                }
                None => {}
            }
        }
        grads.push(Layer { weight, bias });
    }
    grads.reverse();
    grads
}
