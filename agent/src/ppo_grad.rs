//! PPO's minibatch gradient on plain `f32` slices: the networks' forward and backward passes as
//! matrix products (matrixmultiply's kernels, which burn-ndarray also uses) with the activation
//! and the clipped loss fused around them, the actor on one thread and the critic on another.
//!
//! Why: a PPO update is many small minibatch steps (CartPole's recipe: 20 epochs of one
//! 256-row minibatch per 256 steps), and through Burn tensors each step was ≈ 60 operations,
//! each allocating its result and walking it once: elementwise passes, `exp` calls and
//! allocations took most of the time, the products a fifth (perf, CartPole recipe). Here each
//! layer is one product and one pass, `tanh` is a branch-free polynomial the compiler
//! vectorises, and nothing but the layer activations is kept. The result agrees with
//! the Burn formulation in `ppo_loss.rs` (the tests' reference) to rounding: the operations are
//! the same mathematics in a different order.

use epersist_checkpoint::{ActionSpec, Activation};

use crate::a2c::{A2c, AgentError, sde_shape};
use crate::distribution::HALF_LN_2PI;
use crate::gsde;
use crate::params::ParamStore;

/// PPO's settings for one minibatch.
pub(crate) struct Clip {
    /// The surrogate's ε.
    pub(crate) range: f32,
    /// The value clip, if any.
    pub(crate) range_vf: Option<f32>,
    /// Normalise the minibatch's advantages.
    pub(crate) normalize_advantage: bool,
}

/// What a minibatch's loss measured.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Measured {
    /// The clipped surrogate's value (the policy loss).
    pub(crate) policy: f32,
    /// `mean((R − V')²)`.
    pub(crate) value: f32,
    /// Mean entropy.
    pub(crate) entropy: f32,
    /// `mean((r − 1) − ln r)`.
    pub(crate) approx_kl: f32,
    /// Share of rows with `|r − 1| > ε`.
    pub(crate) clip_fraction: f32,
}

/// `C ← A·B + β·C` for row-major `A` (`m×k`, or stored `k×m` and transposed with `a_t`), `B`
/// (`k×n`, or stored `n×k` with `b_t`) and `C` (`m×n`).
#[allow(clippy::too_many_arguments)]
fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    beta: f32,
    c: &mut [f32],
) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    let (rsa, csa) = if a_t {
        (1, m as isize)
    } else {
        (k as isize, 1)
    };
    let (rsb, csb) = if b_t {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    // SAFETY: the strides address `m×k`, `k×n` and `m×n` elements within the slices' lengths
    // (asserted above), and `c` is a distinct mutable slice, so nothing aliases it.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa,
            csa,
            b.as_ptr(),
            rsb,
            csb,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// `e^x`, branch-free so that loops over it vectorise: `2^n·p(r)` with `r = x − n·ln 2`,
/// `|r| ≤ ln 2 / 2`, and `p` the degree-6 Taylor polynomial (relative error below 2·10⁻⁷);
/// `x` is clamped to `[−87, 88]`, where `e^x` is a normal `f32`.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding and subtracting 1.5·2²³ rounds to the nearest integer without a rounding call.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    // The integer n in the low mantissa bits (no float-to-int conversion, whose saturating
    // semantics keep the loop from vectorising).
    let n_int = shifted.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(((n_int + 127) << 23) as u32) * p
}

/// `tanh(y) = 1 − 2/(e^{2y} + 1)`, the form [`crate::network`] computes.
#[inline(always)]
fn tanh(y: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * y) + 1.0)
}

/// Applies `f` to every element of `v`, compiled for the widest vector unit this CPU has: the
/// crate is built for the baseline x86-64 (4-wide SSE), where the activation's loops ran at a
/// quarter of the width the matrix kernels (which choose at run time too) use. Every path runs
/// the same operations, unfused, so an activation is the same bits on every CPU (the matrix
/// kernels' sums are not: matrixmultiply's AVX-512, FMA and SSE kernels add in other orders).
#[inline(always)]
fn map_wide(v: &mut [f32], f: impl Fn(f32) -> f32 + Copy) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(v: &mut [f32], f: impl Fn(f32) -> f32) {
            v.iter_mut().for_each(|x| *x = f(*x));
        }
        #[target_feature(enable = "avx2")]
        fn avx2(v: &mut [f32], f: impl Fn(f32) -> f32) {
            v.iter_mut().for_each(|x| *x = f(*x));
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the feature the function is compiled for (checked above).
            return unsafe { avx512(v, f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above.
            return unsafe { avx2(v, f) };
        }
    }
    v.iter_mut().for_each(|x| *x = f(*x));
}

/// One dense layer of a network in the store: where its parameters are.
struct Dense {
    d_in: usize,
    d_out: usize,
    weight: std::ops::Range<usize>,
    bias: std::ops::Range<usize>,
}

/// A network's layers (`{prefix}.{k}.weight` `[d_in, d_out]`, `.bias`) in the store.
fn dense_layers(store: &ParamStore, prefix: &str) -> Vec<Dense> {
    (0..)
        .map_while(|k| {
            let w = store.slot(&format!("{prefix}.{k}.weight"))?;
            let b = store.slot(&format!("{prefix}.{k}.bias"))?;
            Some(Dense {
                d_in: w.shape[0],
                d_out: w.shape[1],
                weight: w.range(),
                bias: b.range(),
            })
        })
        .collect()
}

/// A forward pass kept for its backward: every layer's input (after the previous activation),
/// then the output.
struct Pass {
    /// `acts[k]`: layer `k`'s input, `[rows, d_in]`; the last entry is the network's output.
    acts: Vec<Vec<f32>>,
}

impl Pass {
    /// The network's output, `[rows, d_out]`.
    fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], Vec::as_slice)
    }

    /// The last layer's input: the last hidden activations (gSDE's features).
    fn latent(&self) -> &[f32] {
        let n = self.acts.len();
        if n >= 2 { &self.acts[n - 2] } else { &[] }
    }
}

/// `x` (`[rows, d_in]`) through `layers` with `activation` between them.
fn forward(
    values: &[f32],
    layers: &[Dense],
    activation: Activation,
    x: Vec<f32>,
    rows: usize,
) -> Pass {
    let mut acts = Vec::with_capacity(layers.len() + 1);
    acts.push(x);
    for (k, layer) in layers.iter().enumerate() {
        let bias = &values[layer.bias.clone()];
        let mut y = Vec::with_capacity(rows * layer.d_out);
        for _ in 0..rows {
            y.extend_from_slice(bias);
        }
        let input = acts.last().map_or(&[][..], Vec::as_slice);
        gemm(
            rows,
            layer.d_in,
            layer.d_out,
            input,
            false,
            &values[layer.weight.clone()],
            false,
            1.0,
            &mut y,
        );
        if k + 1 < layers.len() {
            match activation {
                Activation::Tanh => map_wide(&mut y, tanh),
                Activation::Relu => map_wide(&mut y, |v| v.max(0.0)),
            }
        }
        acts.push(y);
    }
    Pass { acts }
}

/// The parameter gradients of `layers` into `grad` (the store's layout) from the loss's
/// gradient `g` at the output, adding `g_latent` at the last layer's input (gSDE's features
/// with `learn_features`).
#[allow(clippy::too_many_arguments)]
fn backward(
    values: &[f32],
    layers: &[Dense],
    activation: Activation,
    pass: &Pass,
    mut g: Vec<f32>,
    mut g_latent: Option<Vec<f32>>,
    rows: usize,
    grad: &mut [f32],
) {
    for (k, layer) in layers.iter().enumerate().rev() {
        let input = &pass.acts[k];
        let (d_in, d_out) = (layer.d_in, layer.d_out);
        // dW = xᵀ·g, db = Σ_rows g.
        gemm(
            d_in,
            rows,
            d_out,
            input,
            true,
            &g,
            false,
            0.0,
            &mut grad[layer.weight.clone()],
        );
        let db = &mut grad[layer.bias.clone()];
        db.fill(0.0);
        for row in g.chunks_exact(d_out) {
            db.iter_mut().zip(row).for_each(|(d, v)| *d += v);
        }
        if k == 0 {
            break;
        }
        // dx = g·Wᵀ, through the activation that made x.
        let (mut dx, beta) = match g_latent.take() {
            Some(g) => (g, 1.0),
            None => (vec![0.0; rows * d_in], 0.0),
        };
        gemm(
            rows,
            d_out,
            d_in,
            &g,
            false,
            &values[layer.weight.clone()],
            true,
            beta,
            &mut dx,
        );
        match activation {
            Activation::Tanh => dx
                .iter_mut()
                .zip(input)
                .for_each(|(d, t)| *d *= 1.0 - t * t),
            Activation::Relu => dx
                .iter_mut()
                .zip(input)
                .for_each(|(d, h)| *d = if *h > 0.0 { *d } else { 0.0 }),
        }
        g = dx;
    }
}

/// The minibatch's advantages, normalised as SB3 does (`(A − mean)/(std + 1e-8)`, the unbiased
/// std) when asked.
pub(crate) fn advantages(all: &[f32], rows: &[usize], normalize: bool) -> Vec<f32> {
    let mut adv: Vec<f32> = rows.iter().map(|&r| all[r]).collect();
    let n = adv.len();
    if normalize && n > 1 {
        let m = adv.iter().sum::<f32>() / n as f32;
        let s = (adv.iter().map(|a| (a - m) * (a - m)).sum::<f32>() / (n - 1) as f32).sqrt();
        adv.iter_mut().for_each(|a| *a = (*a - m) / (s + 1e-8));
    }
    adv
}

/// The clipped surrogate's part for one row: `(min(A·r, A·clip(r)), d/d log π)` with the
/// derivative already divided by the rows (the mean).
#[inline]
fn surrogate(adv: f32, ratio: f32, lo: f32, hi: f32, rows: f32) -> (f32, f32) {
    let (free, clipped) = (adv * ratio, adv * ratio.clamp(lo, hi));
    if free <= clipped {
        (free, -free / rows)
    } else {
        (clipped, 0.0)
    }
}

/// What the actor's side of the loss gives: its gradient at the actor's outputs, its parts of
/// the loss, the spread's gradient and (gSDE with `learn_features`) the features'.
struct ActorSide {
    g_out: Vec<f32>,
    g_spread: Vec<f32>,
    g_latent: Option<Vec<f32>>,
    measured: Measured,
}

impl A2c {
    /// The gradient of PPO's loss on the rollout's `rows` (flat, in store order) with what the
    /// loss measured, at the current parameters.
    pub(crate) fn ppo_minibatch_gradient(
        &self,
        rows: &[usize],
        clip: &Clip,
        ent_coef: f32,
        vf_coef: f32,
    ) -> Result<(Vec<f32>, Measured), AgentError> {
        let b = rows.len();
        let values = &self.store.values;
        let activation = self.config.activation;
        let (actor, critic) = (
            dense_layers(&self.store, "actor"),
            dense_layers(&self.store, "critic"),
        );
        let d = self.obs_dim;
        let mut obs = Vec::with_capacity(b * d);
        for &r in rows {
            obs.extend_from_slice(&self.buffer.obs[r * d..(r + 1) * d]);
        }
        // The actor's side writes the whole gradient's vector (its layers and the spread), the
        // critic's its own layers, which are then copied in.
        let spread = if self.config.use_sde {
            "sde_log_std"
        } else {
            "log_std"
        };
        let actor_obs = obs.clone();
        let (actor_side, critic_side) = rayon::join(
            || -> Result<_, AgentError> {
                let pass = forward(values, &actor, activation, actor_obs, b);
                let side = self.ppo_actor_side(&pass, rows, clip, ent_coef)?;
                let mut g = vec![0.0f32; values.len()];
                backward(
                    values,
                    &actor,
                    activation,
                    &pass,
                    side.g_out,
                    side.g_latent,
                    b,
                    &mut g,
                );
                if let Some(slot) = self
                    .store
                    .slot(spread)
                    .filter(|_| !side.g_spread.is_empty())
                {
                    g[slot.range()].copy_from_slice(&side.g_spread);
                }
                Ok((g, side.measured))
            },
            || {
                let pass = forward(values, &critic, activation, obs, b);
                let (value, g_v) = self.ppo_value_side(pass.output(), rows, clip, vf_coef);
                let mut g = vec![0.0f32; values.len()];
                backward(values, &critic, activation, &pass, g_v, None, b, &mut g);
                (g, value)
            },
        );
        let ((mut grad, measured), (g_critic, value)) = (actor_side?, critic_side);
        for layer in &critic {
            for r in [layer.weight.clone(), layer.bias.clone()] {
                grad[r.clone()].copy_from_slice(&g_critic[r]);
            }
        }
        Ok((grad, Measured { value, ..measured }))
    }

    /// The value term `mean((R − V')²)` and its gradient times `vf_coef` at the critic's outputs.
    fn ppo_value_side(
        &self,
        v: &[f32],
        rows: &[usize],
        clip: &Clip,
        vf_coef: f32,
    ) -> (f32, Vec<f32>) {
        let n = rows.len() as f32;
        let mut g = vec![0.0f32; rows.len()];
        let mut sum = 0.0f32;
        for (i, &r) in rows.iter().enumerate() {
            let old = self.buffer.values[r];
            let (predicted, passes) = match clip.range_vf {
                None => (v[i], true),
                Some(c) => {
                    let change = v[i] - old;
                    (old + change.clamp(-c, c), change.abs() <= c)
                }
            };
            let diff = self.buffer.returns[r] - predicted;
            sum += diff * diff;
            if passes {
                g[i] = -2.0 * vf_coef * diff / n;
            }
        }
        (sum / n, g)
    }

    /// The policy's side of the loss (surrogate and entropy) from the actor's pass.
    fn ppo_actor_side(
        &self,
        pass: &Pass,
        rows: &[usize],
        clip: &Clip,
        ent_coef: f32,
    ) -> Result<ActorSide, AgentError> {
        let b = rows.len();
        let n = b as f32;
        let k = self.action.actor_outputs();
        let out = pass.output();
        let adv = advantages(&self.buffer.advantages, rows, clip.normalize_advantage);
        let (lo, hi) = (1.0 - clip.range, 1.0 + clip.range);
        let mut m = Measured::default();
        let mut g_out = vec![0.0f32; b * k];
        let mut g_latent = None;
        // Per row: the log-probability, then the surrogate's derivative with respect to it.
        let score = |i: usize, log_prob: f32, m: &mut Measured| -> f32 {
            let log_ratio = log_prob - self.buffer.log_probs[rows[i]];
            let ratio = log_ratio.exp();
            let (s, g) = surrogate(adv[i], ratio, lo, hi, n);
            m.policy -= s / n;
            m.approx_kl += ((ratio - 1.0) - log_ratio) / n;
            if (ratio - 1.0).abs() > clip.range {
                m.clip_fraction += 1.0 / n;
            }
            g
        };
        let g_spread = match &self.action {
            ActionSpec::Discrete { .. } => {
                let mut lp = vec![0.0f32; k];
                for i in 0..b {
                    let o = &out[i * k..(i + 1) * k];
                    let max = o.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let lse = max + o.iter().map(|v| (v - max).exp()).sum::<f32>().ln();
                    lp.iter_mut().zip(o).for_each(|(l, v)| *l = v - lse);
                    let entropy: f32 = -lp.iter().map(|l| l.exp() * l).sum::<f32>();
                    m.entropy += entropy / n;
                    let a = self.buffer.actions[rows[i]] as usize;
                    let g_lp = score(i, lp[a], &mut m);
                    for (j, (g, l)) in g_out[i * k..(i + 1) * k].iter_mut().zip(&lp).enumerate() {
                        let p = l.exp();
                        let one_hot = if j == a { 1.0 } else { 0.0 };
                        *g = g_lp * (one_hot - p) + ent_coef / n * p * (l + entropy);
                    }
                }
                Vec::new()
            }
            ActionSpec::Box { .. } if !self.config.use_sde => {
                let log_std = self.store.get("log_std").ok_or_else(|| {
                    AgentError::Unsupported("continuous policy without log_std".into())
                })?;
                let inv_std: Vec<f32> = log_std.iter().map(|l| (-l).exp()).collect();
                let entropy: f32 = log_std.iter().map(|l| l + 0.5 + HALF_LN_2PI).sum();
                m.entropy = entropy;
                let mut g_ls = vec![-ent_coef; k];
                let mut z = vec![0.0f32; k];
                for i in 0..b {
                    let a = &self.buffer.actions[rows[i] * k..(rows[i] + 1) * k];
                    let mut log_prob = 0.0;
                    for j in 0..k {
                        z[j] = (a[j] - out[i * k + j]) * inv_std[j];
                        log_prob += -0.5 * z[j] * z[j] - log_std[j] - HALF_LN_2PI;
                    }
                    let g_lp = score(i, log_prob, &mut m);
                    for j in 0..k {
                        g_out[i * k + j] = g_lp * z[j] * inv_std[j];
                        g_ls[j] += g_lp * (z[j] * z[j] - 1.0);
                    }
                }
                g_ls
            }
            ActionSpec::Box { .. } => {
                let [latent_dim, columns] = sde_shape(&self.config, k);
                let log_std = self.store.get("sde_log_std").ok_or_else(|| {
                    AgentError::Unsupported("gSDE policy without sde_log_std".into())
                })?;
                let std = gsde::std_matrix(log_std, latent_dim, k, self.config.use_expln);
                let s2: Vec<f32> = std.iter().map(|s| s * s).collect();
                let latent = pass.latent();
                // h² (rows × latent), var = h²·s² + ε (rows × k).
                let h2: Vec<f32> = latent.iter().map(|h| h * h).collect();
                let mut var = vec![gsde::EPSILON; b * k];
                gemm(b, latent_dim, k, &h2, false, &s2, false, 1.0, &mut var);
                // The loss's gradient at var, g_ls/(2·var).
                let mut g_var = vec![0.0f32; b * k];
                let (mut z, mut inv) = (vec![0.0f32; k], vec![0.0f32; k]);
                for i in 0..b {
                    let a = &self.buffer.actions[rows[i] * k..(rows[i] + 1) * k];
                    let mut log_prob = 0.0;
                    for j in 0..k {
                        let ls = 0.5 * var[i * k + j].ln();
                        inv[j] = (-ls).exp();
                        z[j] = (a[j] - out[i * k + j]) * inv[j];
                        log_prob += -0.5 * z[j] * z[j] - ls - HALF_LN_2PI;
                        m.entropy += (ls + 0.5 + HALF_LN_2PI) / n;
                    }
                    let g_lp = score(i, log_prob, &mut m);
                    for j in 0..k {
                        g_out[i * k + j] = g_lp * z[j] * inv[j];
                        let g_ls = g_lp * (z[j] * z[j] - 1.0) - ent_coef / n;
                        g_var[i * k + j] = g_ls / (2.0 * var[i * k + j]);
                    }
                }
                // d/ds² = h²ᵀ·g_var (latent × k), then through s² = σ(log_std)².
                let mut g_s2 = vec![0.0f32; latent_dim * k];
                gemm(latent_dim, b, k, &h2, true, &g_var, false, 0.0, &mut g_s2);
                let mut g_ls = vec![0.0f32; latent_dim * columns];
                for h in 0..latent_dim {
                    for j in 0..k {
                        let c = if columns == k { j } else { 0 };
                        let l = log_std[h * columns + c];
                        let sigma = std[h * k + j];
                        let d_sigma = if !self.config.use_expln || l <= 0.0 {
                            sigma
                        } else {
                            1.0 / (1.0 + l + gsde::EPSILON)
                        };
                        g_ls[h * columns + c] += g_s2[h * k + j] * 2.0 * sigma * d_sigma;
                    }
                }
                if self.config.learn_features {
                    // d var_ij / d h_il = 2·h_il·s²_lj.
                    let mut g_h = vec![0.0f32; b * latent_dim];
                    gemm(b, k, latent_dim, &g_var, false, &s2, true, 0.0, &mut g_h);
                    g_h.iter_mut().zip(latent).for_each(|(g, h)| *g *= 2.0 * h);
                    g_latent = Some(g_h);
                }
                g_ls
            }
        };
        Ok(ActorSide {
            g_out,
            g_spread,
            g_latent,
            measured: m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vectorisable_exp_and_tanh_agree_with_the_standard_library() {
        let mut worst = (0.0f32, 0.0f32);
        for i in -8_700..=8_800 {
            let x = i as f32 * 0.01;
            let rel = (exp(x) - x.exp()).abs() / x.exp();
            worst.0 = worst.0.max(rel);
            worst.1 = worst.1.max((tanh(x) - x.tanh()).abs());
        }
        assert!(worst.0 < 5e-7, "exp's worst relative error {}", worst.0);
        assert!(worst.1 < 2e-7, "tanh's worst absolute error {}", worst.1);
        assert_eq!(tanh(100.0), 1.0);
        assert_eq!(tanh(-100.0), -1.0);
    }
}
