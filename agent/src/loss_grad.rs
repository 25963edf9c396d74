//! The A2C loss's gradient with respect to the networks' outputs, written out on the plain
//! device: the forward is the tensor operations [`crate::update`]'s loss performs, each backward
//! step the operation burn-autodiff's backward of it performs, in autodiff's order where
//! gradients add up, so the result is autodiff's bit for bit (tested through the whole update).
//!
//! Why: the loss is ≈ 25 operations on `[40, 2]` tensors, and through autodiff (a graph node and
//! a global lock each, then the tape) they took ≈ 100 µs of a CartPole update's ≈ 280, on one
//! thread between the networks' two-thread passes. Written out, the actor's part runs on the
//! actor's thread and the critic's on the critic's. CAPS's terms still go through autodiff.

use burn::prelude::*;

use crate::distribution::HALF_LN_2PI;
use crate::gsde;

/// `mean(x)`'s backward: autodiff's `ones·(1/n)` times the gradient broadcast from `[1]`.
fn mean_backward(grad: Tensor<1>, rows: usize, device: &Device) -> Tensor<2> {
    let val = Tensor::<2>::ones([rows, 1], device).mul_scalar(1.0f64 / rows as f64);
    val * grad.reshape([1, 1])
}

/// `x.sum_dim(1)`'s backward for `x` `[rows, k]`: autodiff's `ones · sum_dim(grad, 1)`.
fn sum_dim1_backward(grad: Tensor<2>, rows: usize, k: usize, device: &Device) -> Tensor<2> {
    Tensor::<2>::ones([rows, k], device) * grad.sum_dim(1)
}

/// The policy term's and the entropy's parts of the loss: their values and the gradient of
/// `policy − ent_coef·entropy` with respect to the actor's outputs (and the log-std).
pub struct ActorTerms {
    /// `−mean(A·log π(a|s))`, `[1]`.
    pub policy: Tensor<1>,
    /// Mean entropy, `[1]`.
    pub entropy: Tensor<1>,
    /// Gradient with respect to the actor's outputs, `[rows, k]`.
    pub grad_out: Tensor<2>,
    /// Gradient with respect to the log-std, `[k]` (continuous actions without gSDE).
    pub grad_log_std: Option<Tensor<1>>,
    /// Gradient with respect to gSDE's log-std, `[latent, columns]`.
    pub grad_sde_log_std: Option<Tensor<2>>,
    /// Gradient with respect to the actor's features, `[rows, latent]` (gSDE with
    /// `learn_features`).
    pub grad_latent: Option<Tensor<2>>,
}

/// The rollout's part of a policy term: what was done and how much better it was.
pub enum Actions {
    /// Categorical: the actions one-hot, `[rows, n]`.
    OneHot(Tensor<2>),
    /// Gaussian: the (unclipped) actions `[rows, k]` and the log-std `[k]`.
    Gaussian {
        /// The sampled actions.
        actions: Tensor<2>,
        /// The state-independent log standard deviation.
        log_std: Tensor<1>,
    },
    /// gSDE ([`crate::gsde`]): the (unclipped) actions `[rows, k]`, the log-std
    /// `[latent, columns]` and the actor's features `[rows, latent]`.
    Sde {
        /// The sampled actions.
        actions: Tensor<2>,
        /// The exploration matrix's log standard deviation.
        log_std: Tensor<2>,
        /// The actor's last hidden activations.
        latent: Tensor<2>,
        /// SB3's `use_expln`.
        use_expln: bool,
        /// SB3's `learn_features`: the features' gradient is wanted.
        learn_features: bool,
    },
}

/// The actor's terms from its outputs `out` `[rows, k]`, the advantages `[rows, 1]` and the
/// actions, with `ent_coef` the entropy's weight in the loss.
pub fn actor_terms(out: Tensor<2>, adv: Tensor<2>, actions: Actions, ent_coef: f32) -> ActorTerms {
    let device = out.device();
    let [rows, k] = out.dims();
    let ones1 = Tensor::<1>::ones([1], &device);
    // The loss is `(policy + vf·value) + ent_coef·(−entropy)`; autodiff starts from ones.
    let g_policy = ones1.clone();
    let g_entropy = ones1.mul_scalar(ent_coef).neg();
    let grad_log_prob = |log_prob: &Tensor<2>| {
        let g_pm = g_policy.clone().neg();
        let g_pa = mean_backward(g_pm, rows, &device);
        let policy = (adv.clone() * log_prob.clone()).mean().neg();
        (policy, g_pa * adv.clone())
    };
    match actions {
        Actions::OneHot(one_hot) => {
            // log_softmax as Burn's backend writes it: x − max (detached), minus log Σ exp.
            let max = out.clone().max_dim(1);
            let shifted = out - max;
            let e1 = shifted.clone().exp();
            let se = e1.clone().sum_dim(1);
            let lp = shifted - se.clone().log();
            let e2 = lp.clone().exp();
            let entropy = (e2.clone() * lp.clone()).sum_dim(1).neg().mean();
            let log_prob = (lp.clone() * one_hot.clone()).sum_dim(1);
            let (policy, g_log_prob) = grad_log_prob(&log_prob);
            // Backward, in autodiff's order: the entropy's e·lp, then its exp(lp), then lp·onehot.
            let g_nm = mean_backward(g_entropy, rows, &device);
            let g_m = sum_dim1_backward(g_nm.neg(), rows, k, &device);
            let from_mul = g_m.clone() * e2.clone();
            let g_e2 = g_m * lp;
            let from_exp = g_e2 * e2;
            let from_one_hot = sum_dim1_backward(g_log_prob, rows, k, &device) * one_hot;
            let g_lp = from_one_hot + (from_exp + from_mul);
            let g_lse = g_lp.clone().neg().sum_dim(1);
            let g_se = g_lse * se.recip();
            let from_exp_shifted = sum_dim1_backward(g_se, rows, k, &device) * e1;
            ActorTerms {
                policy,
                entropy,
                grad_out: from_exp_shifted + g_lp,
                grad_log_std: None,
                grad_sde_log_std: None,
                grad_latent: None,
            }
        }
        Actions::Gaussian { actions, log_std } => {
            let ls = log_std.clone().reshape([1, k]);
            let enls = ls.clone().neg().exp();
            let diff = actions - out;
            let z = diff.clone() * enls.clone();
            let t1 = (z.clone() * z.clone()).mul_scalar(-0.5);
            let log_prob = (t1 - ls).sub_scalar(HALF_LN_2PI).sum_dim(1);
            let entropy = log_std.add_scalar(0.5 + HALF_LN_2PI).sum();
            let (policy, g_log_prob) = grad_log_prob(&log_prob);
            let g_t2 = sum_dim1_backward(g_log_prob, rows, k, &device);
            let g_ls_sub = g_t2.clone().neg().sum_dim(0);
            let g_zsq = g_t2.mul_scalar(-0.5);
            let g_z = (g_zsq.clone() * z.clone()) + (g_zsq * z);
            let g_diff = g_z.clone() * enls.clone();
            let g_enls = (g_z * diff).sum_dim(0);
            let g_ls_neg = (g_enls * enls).neg();
            let g_ls = g_ls_neg + g_ls_sub;
            let g_sum = Tensor::<1>::ones([k], &device) * g_entropy;
            ActorTerms {
                policy,
                entropy,
                grad_out: g_diff.neg(),
                grad_log_std: Some(g_sum + g_ls.reshape([k])),
                grad_sde_log_std: None,
                grad_latent: None,
            }
        }
        Actions::Sde {
            actions,
            log_std,
            latent,
            use_expln,
            learn_features,
        } => {
            // gsde::forward, then gsde::log_prob_and_entropy_t's operations.
            let f = gsde::forward(log_std.clone(), latent.clone(), k, use_expln);
            let ls = f.ls.clone();
            let enls = ls.clone().neg().exp();
            let diff = actions - out;
            let z = diff.clone() * enls.clone();
            let t1 = (z.clone() * z.clone()).mul_scalar(-0.5);
            let log_prob = (t1 - ls.clone()).sub_scalar(HALF_LN_2PI).sum_dim(1);
            let entropy = ls.add_scalar(0.5 + HALF_LN_2PI).sum_dim(1).mean();
            let (policy, g_log_prob) = grad_log_prob(&log_prob);
            let g_t2 = sum_dim1_backward(g_log_prob, rows, k, &device);
            let g_ls_sub = g_t2.clone().neg();
            let g_zsq = g_t2.mul_scalar(-0.5);
            let g_z = (g_zsq.clone() * z.clone()) + (g_zsq * z);
            let g_diff = g_z.clone() * enls.clone();
            let g_ls_neg = (g_z * diff * enls).neg();
            let g_ent =
                sum_dim1_backward(mean_backward(g_entropy, rows, &device), rows, k, &device);
            // Autodiff adds each new contribution to the sum so far, the latest operation's
            // first: the entropy's, the log-prob's subtraction, then exp(−ls).
            let g_ls = g_ls_neg + (g_ls_sub + g_ent);
            let (g_log_std, g_latent) = gsde::backward(&f, &log_std, &latent, g_ls, learn_features);
            ActorTerms {
                policy,
                entropy,
                grad_out: g_diff.neg(),
                grad_log_std: None,
                grad_sde_log_std: Some(g_log_std),
                grad_latent: g_latent,
            }
        }
    }
}

/// The value term `mean((R − V)²)` `[1]` and its gradient times `vf_coef` with respect to the
/// values `[rows, 1]`.
pub fn value_term(values: Tensor<2>, returns: Tensor<2>, vf_coef: f32) -> (Tensor<1>, Tensor<2>) {
    let device = values.device();
    let rows = values.dims()[0];
    let d = returns - values;
    let value = (d.clone() * d.clone()).mean();
    let g_value = Tensor::<1>::ones([1], &device).mul_scalar(vf_coef);
    let g_sq = mean_backward(g_value, rows, &device);
    let g_d = (g_sq.clone() * d.clone()) + (g_sq * d);
    (value, g_d.neg())
}
