//! Generalized state-dependent exploration (gSDE; Raffin et al. 2021, "Smooth Exploration for
//! Robotic Reinforcement Learning"), with the semantics of SB3's
//! `StateDependentNoiseDistribution`.
//!
//! The noise of an action is `h·E`, the actor's last hidden features `h` (`[latent]`) times an
//! exploration matrix `E` (`[latent, actions]`) whose entries are drawn from `N(0, σ_ij²)`, one
//! matrix per environment, kept for a rollout (or `sde_sample_freq` steps): the noise changes as
//! smoothly as the state, where per-step Gaussian noise "leads to jerky motion patterns on real
//! robots" (the paper's point). Marginally the action is Gaussian around the mean with variance
//! `Σ_i h_i²·σ_ij² + ε` per action, which is what the log-probability and the entropy use. The
//! deterministic action is the mean, so an exported policy is the actor alone.
//!
//! `σ = exp(log_std)`, or with `use_expln` `exp(log_std)` below 0 and `log1p(log_std) + 1` above;
//! without `full_std` one σ per feature serves every action. Unless `learn_features` is on, the
//! features are constants of the noise (SB3 detaches them).

use burn::prelude::*;
use rand::RngExt;
use rand_distr::StandardNormal;

use crate::distribution::HALF_LN_2PI;

/// SB3's ε: added to the variance, and to a positive log-std before `log1p` with `use_expln`.
pub const EPSILON: f32 = 1e-6;

/// The standard deviation an entry of the log-std gives.
pub fn std_of(log_std: f32, use_expln: bool) -> f32 {
    if !use_expln {
        return log_std.exp();
    }
    if log_std <= 0.0 {
        log_std.exp()
    } else {
        (log_std + EPSILON).ln_1p() + 1.0
    }
}

/// The `[latent, actions]` standard deviations (row-major) of a `[latent, columns]` log-std,
/// `columns` being `actions` (`full_std`) or 1 (one per feature, repeated for every action).
pub fn std_matrix(log_std: &[f32], latent: usize, actions: usize, use_expln: bool) -> Vec<f32> {
    let columns = log_std.len() / latent.max(1);
    let mut out = Vec::with_capacity(latent * actions);
    for i in 0..latent {
        for j in 0..actions {
            let c = if columns == actions { j } else { 0 };
            out.push(std_of(log_std[i * columns + c], use_expln));
        }
    }
    out
}

/// Draws an exploration matrix: entry `(i, j)` from `N(0, std_ij²)`, row-major, in order.
pub fn draw_exploration<R: rand::Rng>(std: &[f32], rng: &mut R, out: &mut [f32]) {
    for (e, s) in out.iter_mut().zip(std) {
        let z: f32 = rng.sample(StandardNormal);
        *e = s * z;
    }
}

/// Per action, the log standard deviation `½·ln(Σ_i h_i²·std_ij² + ε)` of the action's
/// distribution at features `latent`.
pub fn log_std_of(latent: &[f32], std: &[f32], out: &mut [f32]) {
    let k = out.len();
    for (j, o) in out.iter_mut().enumerate() {
        let var: f32 = latent
            .iter()
            .enumerate()
            .map(|(i, h)| h * h * std[i * k + j] * std[i * k + j])
            .sum();
        *o = 0.5 * (var + EPSILON).ln();
    }
}

/// Samples an action `mean + latent·exploration` into `action`; returns its log-probability.
pub fn sample(
    mean: &[f32],
    latent: &[f32],
    std: &[f32],
    exploration: &[f32],
    action: &mut [f32],
) -> f32 {
    let k = mean.len();
    for (j, a) in action.iter_mut().enumerate() {
        let noise: f32 = latent
            .iter()
            .enumerate()
            .map(|(i, h)| h * exploration[i * k + j])
            .sum();
        *a = mean[j] + noise;
    }
    log_prob(action, mean, latent, std)
}

/// Log-density of `action` under the distribution at features `latent`, summed over actions.
pub fn log_prob(action: &[f32], mean: &[f32], latent: &[f32], std: &[f32]) -> f32 {
    let mut ls = vec![0.0; mean.len()];
    log_std_of(latent, std, &mut ls);
    crate::distribution::gaussian_log_prob(action, mean, &ls)
}

/// Entropy of the distribution at features `latent`, summed over actions.
pub fn entropy(latent: &[f32], std: &[f32], actions: usize) -> f32 {
    let mut ls = vec![0.0; actions];
    log_std_of(latent, std, &mut ls);
    crate::distribution::gaussian_entropy(&ls)
}

/// The tensors from the log-std to the per-row log standard deviations, kept for the backward
/// pass of [`crate::loss_grad`].
pub struct Forward {
    /// `σ`, `[latent, columns]`.
    pub std: Tensor<2>,
    /// `σ` for every action, `[latent, actions]`.
    pub s: Tensor<2>,
    /// `s²`.
    pub s2: Tensor<2>,
    /// The features squared, `[rows, latent]`.
    pub h2: Tensor<2>,
    /// `h²·s² + ε`, `[rows, actions]`.
    pub var: Tensor<2>,
    /// Masks of `log_std ≤ 0` and `> 0` with `use_expln`.
    pub masks: Option<(Tensor<2>, Tensor<2>)>,
    /// `½·ln(var)`, `[rows, actions]`: each row's log standard deviations.
    pub ls: Tensor<2>,
}

/// The per-row log standard deviations `[rows, actions]` from the log-std `[latent, columns]`
/// and the features `[rows, latent]`, as tensor operations (differentiated by autodiff in the
/// loss, and by hand in [`backward`]).
pub fn forward(log_std: Tensor<2>, latent: Tensor<2>, actions: usize, use_expln: bool) -> Forward {
    let device = log_std.device();
    let [d, columns] = log_std.dims();
    let (std, masks) = if use_expln {
        let below = log_std.clone().lower_equal_elem(0.0).float();
        let above = log_std.clone().greater_elem(0.0).float();
        let low = log_std.clone().exp() * below.clone();
        let safe = (log_std * above.clone()).add_scalar(EPSILON);
        let high = safe.log1p().add_scalar(1.0) * above.clone();
        (low + high, Some((below, above)))
    } else {
        (log_std.exp(), None)
    };
    let s = if columns == actions {
        std.clone()
    } else {
        Tensor::<2>::ones([d, actions], &device) * std.clone()
    };
    let s2 = s.clone() * s.clone();
    let h2 = latent.clone() * latent;
    let var = h2.clone().matmul(s2.clone()).add_scalar(EPSILON);
    let ls = var.clone().log().mul_scalar(0.5);
    Forward {
        std,
        s,
        s2,
        h2,
        var,
        masks,
        ls,
    }
}

/// [`forward`]'s backward: from the gradient with respect to `ls` to those with respect to the
/// log-std `[latent, columns]` and, with `learn_features`, the features `[rows, latent]`; each
/// step the operation burn-autodiff's backward performs, so the result is autodiff's bit for bit.
pub fn backward(
    f: &Forward,
    log_std: &Tensor<2>,
    latent: &Tensor<2>,
    g_ls: Tensor<2>,
    learn_features: bool,
) -> (Tensor<2>, Option<Tensor<2>>) {
    let columns = log_std.dims()[1];
    let actions = f.s.dims()[1];
    let g_log = g_ls.mul_scalar(0.5);
    let g_var = g_log * f.var.clone().recip();
    let g_s2 = f.h2.clone().swap_dims(0, 1).matmul(g_var.clone());
    let g_latent = learn_features.then(|| {
        let g_h2 = g_var.matmul(f.s2.clone().swap_dims(0, 1));
        let one = g_h2.clone() * latent.clone();
        one.clone() + one
    });
    let one = g_s2 * f.s.clone();
    let g_s = one.clone() + one;
    let g_std = if columns == actions {
        g_s
    } else {
        let device = g_s.device();
        let [d, k] = g_s.dims();
        (g_s * Tensor::<2>::ones([d, k], &device)).sum_dim(1)
    };
    let g_log_std = match &f.masks {
        None => g_std * f.std.clone(),
        Some((below, above)) => {
            let g_low = g_std.clone() * below.clone();
            let from_exp = g_low * log_std.clone().exp();
            let g_high = g_std * above.clone();
            let safe = (log_std.clone() * above.clone()).add_scalar(EPSILON);
            let g_safe = g_high * safe.add_scalar(1.0).recip();
            let from_safe = g_safe * above.clone();
            from_safe + from_exp
        }
    };
    (g_log_std, g_latent)
}

/// The log-probability `[rows, 1]` of `actions` `[rows, k]` under means `mean` and per-row log
/// standard deviations `ls` `[rows, k]`, and the mean entropy `[1]`.
pub fn log_prob_and_entropy_t(
    actions: Tensor<2>,
    mean: Tensor<2>,
    ls: Tensor<2>,
) -> (Tensor<2>, Tensor<1>) {
    let enls = ls.clone().neg().exp();
    let z = (actions - mean) * enls;
    let t1 = (z.clone() * z).mul_scalar(-0.5);
    let log_prob = (t1 - ls.clone()).sub_scalar(HALF_LN_2PI).sum_dim(1);
    let entropy = ls.add_scalar(0.5 + HALF_LN_2PI).sum_dim(1).mean();
    (log_prob, entropy)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device;

    /// Features, means and actions of two rows, three features, two actions, and log-stds with
    /// entries below, at and above 0: the fixture the expected values were computed on with
    /// SB3 2.9.2's `StateDependentNoiseDistribution` (`proba_distribution`, `log_prob`,
    /// `entropy`) in float64.
    const LATENT: [f32; 6] = [0.3, -0.7, 0.1, 0.9, 0.2, -0.4];
    const MEAN: [f32; 4] = [0.5, -0.2, -1.0, 0.3];
    const ACTIONS: [f32; 4] = [0.7, -0.1, -0.6, 0.0];
    const FULL: [f32; 6] = [-2.0, 0.4, 0.0, -1.0, 1.5, -0.5];
    const PER_FEATURE: [f32; 3] = [-2.0, 0.4, 1.5];

    /// A log-std, `use_expln`, and SB3's log-probabilities and entropies of the two rows.
    type Case = (&'static [f32], bool, [f64; 2], [f64; 2]);

    fn cases() -> [Case; 3] {
        [
            (
                &FULL,
                false,
                [-1.047_411_329, -2.790_781_902],
                [2.000_032_202, 3.742_202_699],
            ),
            (
                &PER_FEATURE,
                false,
                [-2.114_192_087, -3.074_780_354],
                [3.094_857_504, 4.037_101_881],
            ),
            (
                &FULL,
                true,
                [-0.845_206_186_8, -1.977_316_311],
                [1.785_685_389, 2.822_999_908],
            ),
        ]
    }

    #[test]
    fn log_prob_and_entropy_are_sb3s_on_the_fixture() {
        for (log_std, expln, want_lp, want_ent) in cases() {
            let std = std_matrix(log_std, 3, 2, expln);
            for row in 0..2 {
                let h = &LATENT[row * 3..row * 3 + 3];
                let (m, a) = (&MEAN[row * 2..row * 2 + 2], &ACTIONS[row * 2..row * 2 + 2]);
                let lp = log_prob(a, m, h, &std);
                let ent = entropy(h, &std, 2);
                assert!(
                    (f64::from(lp) - want_lp[row]).abs() < 1e-5,
                    "expln {expln}, {} columns, row {row}: log-prob {lp} vs {}",
                    log_std.len() / 3,
                    want_lp[row]
                );
                assert!(
                    (f64::from(ent) - want_ent[row]).abs() < 1e-5,
                    "expln {expln}, row {row}: entropy {ent} vs {}",
                    want_ent[row]
                );
            }
        }
    }

    #[test]
    fn the_tensor_form_gives_the_plain_forms_values() {
        let dev = device::cpu();
        for (log_std, expln, _, _) in cases() {
            let columns = log_std.len() / 3;
            let t = |v: &[f32], shape: [usize; 2]| {
                Tensor::<2>::from_data(TensorData::new(v.to_vec(), shape), &dev)
            };
            let f = forward(t(log_std, [3, columns]), t(&LATENT, [2, 3]), 2, expln);
            let (lp, ent) = log_prob_and_entropy_t(t(&ACTIONS, [2, 2]), t(&MEAN, [2, 2]), f.ls);
            let lp = lp.into_data().try_into_vec::<f32>().unwrap();
            let ent = ent.into_data().try_into_vec::<f32>().unwrap()[0];
            let std = std_matrix(log_std, 3, 2, expln);
            let mut want_ent = 0.0;
            for row in 0..2 {
                let h = &LATENT[row * 3..row * 3 + 3];
                let want = log_prob(
                    &ACTIONS[row * 2..row * 2 + 2],
                    &MEAN[row * 2..row * 2 + 2],
                    h,
                    &std,
                );
                assert!((lp[row] - want).abs() < 1e-5, "{} vs {want}", lp[row]);
                want_ent += entropy(h, &std, 2) / 2.0;
            }
            assert!((ent - want_ent).abs() < 1e-5, "{ent} vs {want_ent}");
        }
    }

    /// The noise is linear in the features: the same state gets the same noise for as long as
    /// the matrix is kept, and nearby states nearby noise.
    #[test]
    fn the_noise_is_the_features_times_the_matrix() {
        let std = std_matrix(&FULL, 3, 2, false);
        let mut rng = <crate::a2c::AgentRng as rand::SeedableRng>::seed_from_u64(4);
        let mut e = vec![0.0; 6];
        draw_exploration(&std, &mut rng, &mut e);
        let mut a = [0.0; 2];
        sample(&[0.0, 0.0], &LATENT[..3], &std, &e, &mut a);
        for (j, a) in a.iter().enumerate() {
            let want: f32 = (0..3).map(|i| LATENT[i] * e[i * 2 + j]).sum();
            assert_eq!(*a, want);
        }
        let mut b = [0.0; 2];
        sample(&[0.0, 0.0], &LATENT[..3], &std, &e, &mut b);
        assert_eq!(a, b, "the same features, the same matrix: the same noise");
    }
}
