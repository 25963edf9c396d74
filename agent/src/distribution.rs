//! Action distributions: closed forms on plain floats (for sampling and tests) and on tensors
//! (for the loss).
//!
//! Continuous actions: a diagonal Gaussian with a state-independent log-std. Samples are
//! unbounded; the environment receives them clipped to the action box, and the log-prob is the
//! one of the unclipped sample (SB3's convention, which keeps the gradient exact). The
//! deterministic action is the mean, clipped.

use burn::prelude::*;

/// `½·ln(2π)`.
pub const HALF_LN_2PI: f32 = 0.918_938_5;

/// Log-density of `x` under a diagonal Gaussian, summed over dimensions.
pub fn gaussian_log_prob(x: &[f32], mean: &[f32], log_std: &[f32]) -> f32 {
    x.iter()
        .zip(mean)
        .zip(log_std)
        .map(|((x, m), ls)| {
            let z = (x - m) * (-ls).exp();
            -0.5 * z * z - ls - HALF_LN_2PI
        })
        .sum()
}

/// Entropy of a diagonal Gaussian: `Σ ½ + ½·ln(2π) + log σ`.
pub fn gaussian_entropy(log_std: &[f32]) -> f32 {
    log_std.iter().map(|ls| 0.5 + HALF_LN_2PI + ls).sum()
}

/// Log-softmax of logits.
pub fn log_softmax(logits: &[f32], out: &mut [f32]) {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let lse = max + logits.iter().map(|l| (l - max).exp()).sum::<f32>().ln();
    for (o, l) in out.iter_mut().zip(logits) {
        *o = l - lse;
    }
}

/// Log-probability of action `a` under a categorical distribution with these logits.
pub fn categorical_log_prob(logits: &[f32], a: usize) -> f32 {
    let mut lp = vec![0.0; logits.len()];
    log_softmax(logits, &mut lp);
    lp[a]
}

/// Gaussian log-prob per row, `[batch, k]` actions and means, `[k]` log-std → `[batch, 1]`.
pub fn gaussian_log_prob_t(actions: Tensor<2>, mean: Tensor<2>, log_std: Tensor<1>) -> Tensor<2> {
    let ls = log_std.unsqueeze::<2>();
    let z = (actions - mean) * ls.clone().neg().exp();
    (z.square().mul_scalar(-0.5) - ls - HALF_LN_2PI).sum_dim(1)
}

/// Gaussian entropy (a scalar as `[1]`), state-independent.
pub fn gaussian_entropy_t(log_std: Tensor<1>) -> Tensor<1> {
    log_std.add_scalar(0.5 + HALF_LN_2PI).sum()
}

/// Categorical log-prob per row from logits `[batch, n]` and one-hot actions `[batch, n]` →
/// `[batch, 1]`; also the mean entropy as `[1]`.
pub fn categorical_t(logits: Tensor<2>, one_hot: Tensor<2>) -> (Tensor<2>, Tensor<1>) {
    let lp = burn::tensor::activation::log_softmax(logits, 1);
    let entropy = (lp.clone().exp() * lp.clone()).sum_dim(1).neg().mean();
    ((lp * one_hot).sum_dim(1), entropy)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_log_prob_and_entropy_match_the_closed_form() {
        // One dimension, σ = e^0.5, x − μ = 1: log p = −½(1/σ)² − 0.5 − ½ln2π.
        let lp = gaussian_log_prob(&[1.5], &[0.5], &[0.5]);
        let want = -0.5 * (-1.0f32).exp() - 0.5 - HALF_LN_2PI;
        assert!((lp - want).abs() < 1e-6, "{lp} vs {want}");
        // Standard normal at 0 in two dims: 2 × −½ln2π.
        assert!(
            (gaussian_log_prob(&[0.0, 0.0], &[0.0, 0.0], &[0.0, 0.0]) + 2.0 * HALF_LN_2PI).abs()
                < 1e-6
        );
        assert!((gaussian_entropy(&[0.0]) - 1.418_938_5).abs() < 1e-6);
        assert!((gaussian_entropy(&[0.3, -0.1]) - (2.0 * 1.418_938_5 + 0.2)).abs() < 1e-5);
    }

    #[test]
    fn categorical_log_prob_matches_the_closed_form() {
        let logits = [1.0f32, 2.0, 0.5];
        let z: f32 = logits.iter().map(|l| l.exp()).sum();
        for (a, l) in logits.iter().enumerate() {
            assert!((categorical_log_prob(&logits, a) - (l.exp() / z).ln()).abs() < 1e-6);
        }
        // Huge logits stay finite (the max is subtracted first).
        assert!(categorical_log_prob(&[1000.0, 0.0], 0).abs() < 1e-6);
    }
}
