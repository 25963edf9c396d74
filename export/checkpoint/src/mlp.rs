//! A plain f32 multilayer perceptron: the float reference the fixed-point export is measured
//! against, and the fast path for rollouts and evaluation (no autodiff, no allocation per call).

use serde::{Deserialize, Serialize};

/// Hidden-layer activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// Hyperbolic tangent (SB3's default for A2C).
    #[default]
    Tanh,
    /// Rectified linear unit: cheaper on CPUs and in fixed point on the chip.
    Relu,
}

impl Activation {
    /// Applies the activation to one value.
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            // The same f32 form the Burn network uses (one `exp`; libm's tanhf is slower):
            // 1 − 2/(e^{2x} + 1), which saturates to ±1 without overflow trouble.
            Self::Tanh => 1.0 - 2.0 / ((2.0 * x).exp() + 1.0),
            Self::Relu => x.max(0.0),
        }
    }
}

/// One fully connected layer, `y = x·W + b`, with `W` stored `[d_in, d_out]` row-major as Burn's
/// `nn::Linear` stores it.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    /// Input width.
    pub d_in: usize,
    /// Output width.
    pub d_out: usize,
    /// `d_in × d_out` weights, `weight[i * d_out + o]`.
    pub weight: Vec<f32>,
    /// `d_out` biases.
    pub bias: Vec<f32>,
}

impl Dense {
    /// `out = x·W + b` for one input row: each output is `b + x₀w₀ + x₁w₁ + …`, summed in
    /// that order (so every blocking below gives the same bits).
    #[inline]
    pub fn forward(&self, x: &[f32], out: &mut [f32]) {
        let mut start = 0;
        // Blocks of outputs accumulated in registers across the whole input (32 outputs are
        // eight 4-lane accumulators, enough to hide the adds' latency), then the rest.
        while start + 32 <= self.d_out {
            self.block::<32>(x, out, start);
            start += 32;
        }
        while start + 8 <= self.d_out {
            self.block::<8>(x, out, start);
            start += 8;
        }
        while start < self.d_out {
            self.block::<1>(x, out, start);
            start += 1;
        }
    }

    /// Outputs `start..start + N` of [`Dense::forward`].
    #[inline(always)]
    fn block<const N: usize>(&self, x: &[f32], out: &mut [f32], start: usize) {
        let mut acc = [0.0f32; N];
        acc.copy_from_slice(&self.bias[start..start + N]);
        for (xi, row) in x.iter().zip(self.weight.chunks_exact(self.d_out)) {
            let w: &[f32; N] = row[start..start + N].try_into().expect("N weights");
            for (a, w) in acc.iter_mut().zip(w) {
                *a += xi * w;
            }
        }
        out[start..start + N].copy_from_slice(&acc);
    }
}

/// Dense layers with one activation between them (none after the last).
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// The layers, input first.
    pub layers: Vec<Dense>,
    /// Activation after every layer but the last.
    pub activation: Activation,
}

impl Mlp {
    /// Input width.
    pub fn d_in(&self) -> usize {
        self.layers.first().map_or(0, |l| l.d_in)
    }

    /// Output width.
    pub fn d_out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.d_out)
    }

    /// The widest layer output, the scratch size [`Mlp::forward`] needs per buffer.
    pub fn max_width(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.d_out)
            .max()
            .unwrap_or(0)
            .max(self.d_in())
    }

    /// Multiply-accumulates per forward pass.
    pub fn macs(&self) -> usize {
        self.layers.iter().map(|l| l.d_in * l.d_out).sum()
    }

    /// One forward pass of row `x` into `out`, using `scratch` (two buffers of
    /// [`Mlp::max_width`]) for the hidden activations.
    pub fn forward(&self, x: &[f32], out: &mut [f32], scratch: &mut MlpScratch) {
        let n = self.layers.len();
        let (a, b) = (&mut scratch.a, &mut scratch.b);
        a.resize(self.max_width(), 0.0);
        b.resize(self.max_width(), 0.0);
        a[..x.len()].copy_from_slice(x);
        let mut width = x.len();
        for (k, layer) in self.layers.iter().enumerate() {
            let dst = &mut b[..layer.d_out];
            layer.forward(&a[..width], dst);
            if k + 1 < n {
                for v in dst.iter_mut() {
                    *v = self.activation.apply(*v);
                }
            }
            width = layer.d_out;
            std::mem::swap(a, b);
        }
        out.copy_from_slice(&a[..width]);
    }

    /// The last layer's input in the latest [`Mlp::forward`] with `scratch`: the last hidden
    /// layer's activations (gSDE's features), or the input itself without hidden layers.
    pub fn last_input<'s>(&self, scratch: &'s MlpScratch) -> &'s [f32] {
        let width = self.layers.last().map_or(0, |l| l.d_in);
        // `forward` swaps its buffers after each layer: the last layer read `a`, now `b`.
        &scratch.b[..width.min(scratch.b.len())]
    }

    /// Every layer's output before its activation for input `x` (for calibrating the
    /// fixed-point export).
    pub fn pre_activations(&self, x: &[f32], scratch: &mut MlpScratch) -> Vec<Vec<f32>> {
        let n = self.layers.len();
        let mut out = Vec::with_capacity(n);
        let a = &mut scratch.a;
        a.clear();
        a.extend_from_slice(x);
        for (k, layer) in self.layers.iter().enumerate() {
            let mut y = vec![0.0; layer.d_out];
            layer.forward(a, &mut y);
            out.push(y.clone());
            if k + 1 < n {
                for v in &mut y {
                    *v = self.activation.apply(*v);
                }
            }
            *a = y;
        }
        out
    }

    /// Forward passes of `rows` inputs laid out `[rows × d_in]` into `[rows × d_out]`.
    pub fn forward_batch(&self, x: &[f32], out: &mut [f32], scratch: &mut MlpScratch) {
        let (di, d_o) = (self.d_in(), self.d_out());
        for (xi, oi) in x.chunks_exact(di).zip(out.chunks_exact_mut(d_o)) {
            self.forward(xi, oi, scratch);
        }
    }
}

/// Reusable hidden-activation buffers for [`Mlp::forward`].
#[derive(Debug, Clone, Default)]
pub struct MlpScratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every width through the 32-, 8- and 1-output blocks gives each output's plain sum
    /// `b + x₀w₀ + x₁w₁ + …` bit for bit (the rollout's actions and the reference training
    /// depend on these bits).
    #[test]
    fn a_dense_layer_sums_each_output_in_input_order() {
        let value = |i: usize| ((i * 7919 % 1000) as f32 - 500.0) * 1.37e-3;
        for d_out in [1, 2, 7, 8, 9, 31, 32, 33, 41, 64, 65, 96, 100] {
            let d_in = 5 + d_out % 3;
            let layer = Dense {
                d_in,
                d_out,
                weight: (0..d_in * d_out).map(|i| value(i + 3)).collect(),
                bias: (0..d_out).map(|i| value(i * 13 + 1)).collect(),
            };
            let x: Vec<f32> = (0..d_in).map(|i| value(i * 31 + 2) * 40.0).collect();
            let mut out = vec![f32::NAN; d_out];
            layer.forward(&x, &mut out);
            for (o, got) in out.iter().enumerate() {
                let mut want = layer.bias[o];
                for (i, xi) in x.iter().enumerate() {
                    want += xi * layer.weight[i * d_out + o];
                }
                assert_eq!(got.to_bits(), want.to_bits(), "d_out {d_out}, output {o}");
            }
        }
    }

    #[test]
    fn tanh_form_is_accurate_everywhere() {
        let mut worst = 0.0f64;
        for k in -200_000..=200_000 {
            let x = k as f32 * 1e-4;
            let err = (f64::from(Activation::Tanh.apply(x)) - f64::from(x).tanh()).abs();
            worst = worst.max(err);
        }
        assert!(worst < 2e-7, "worst absolute error {worst}");
        assert_eq!(Activation::Tanh.apply(1e4), 1.0);
        assert_eq!(Activation::Tanh.apply(-1e4), -1.0);
    }

    #[test]
    fn forward_matches_a_hand_computation() {
        let mlp = Mlp {
            layers: vec![
                Dense {
                    d_in: 2,
                    d_out: 2,
                    weight: vec![1.0, -1.0, 0.5, 2.0],
                    bias: vec![0.0, 0.1],
                },
                Dense {
                    d_in: 2,
                    d_out: 1,
                    weight: vec![1.0, 1.0],
                    bias: vec![-0.2],
                },
            ],
            activation: Activation::Relu,
        };
        // h = relu([1*1 + 2*0.5, 1*-1 + 2*2 + 0.1]) = [2, 3.1]; y = 2 + 3.1 - 0.2
        let mut out = [0.0];
        let mut scratch = MlpScratch::default();
        mlp.forward(&[1.0, 2.0], &mut out, &mut scratch);
        assert!((out[0] - 4.9).abs() < 1e-6);
        assert_eq!(mlp.macs(), 6);
        assert_eq!(
            mlp.last_input(&scratch),
            [2.0, 3.1],
            "the hidden layer's activations"
        );
    }
}
