//! Initialisation from the agent's seeded generator: orthogonal, as SB3 does it (gain √2 for
//! hidden layers, 0.01 for the policy head, 1 for the value head, zero biases), or without
//! `ortho_init` PyTorch's default for `nn.Linear`, which SB3 then keeps.

use rand::RngExt;
use rand_distr::StandardNormal;

use crate::params::ParamStore;

/// Gain for hidden layers (SB3: `np.sqrt(2)`).
pub const HIDDEN_GAIN: f32 = std::f32::consts::SQRT_2;
/// Gain for the policy head (SB3: 0.01, so the initial policy is near uniform / near zero mean).
pub const POLICY_GAIN: f32 = 0.01;
/// Gain for the value head (SB3: 1).
pub const VALUE_GAIN: f32 = 1.0;

/// A `rows × cols` (row-major) matrix with orthonormal rows or columns (whichever are fewer),
/// scaled by `gain`: QR of a Gaussian matrix by modified Gram–Schmidt, sign-fixed so the
/// distribution is uniform (Haar), as `torch.nn.init.orthogonal_`.
pub fn orthogonal(rows: usize, cols: usize, gain: f32, rng: &mut impl rand::Rng) -> Vec<f32> {
    // Orthonormalise the vectors of the shorter side, each of the longer side's length.
    let (k, n) = if rows <= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    let mut q: Vec<Vec<f64>> = (0..k)
        .map(|_| {
            (0..n)
                .map(|_| rng.sample::<f64, _>(StandardNormal))
                .collect()
        })
        .collect();
    for i in 0..k {
        let (done, rest) = q.split_at_mut(i);
        let qi = &mut rest[0];
        for qj in done.iter() {
            let d: f64 = qi.iter().zip(qj).map(|(a, b)| a * b).sum();
            qi.iter_mut().zip(qj).for_each(|(a, b)| *a -= d * b);
        }
        let norm = qi.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
        qi.iter_mut().for_each(|v| *v /= norm);
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let v = if rows <= cols { q[r][c] } else { q[c][r] };
            out[r * cols + c] = (v as f32) * gain;
        }
    }
    out
}

/// Re-initialises `prefix.<k>.weight` orthogonally and `prefix.<k>.bias` to zero for every layer
/// `k` of one network, the last layer with `head_gain`.
pub fn init_network(
    store: &mut ParamStore,
    prefix: &str,
    head_gain: f32,
    rng: &mut impl rand::Rng,
) {
    let layers = (0..)
        .take_while(|k| store.slot(&format!("{prefix}.{k}.weight")).is_some())
        .count();
    for k in 0..layers {
        let name = format!("{prefix}.{k}.weight");
        let shape = store
            .slot(&name)
            .map(|s| s.shape.clone())
            .unwrap_or_default();
        let gain = if k + 1 == layers {
            head_gain
        } else {
            HIDDEN_GAIN
        };
        // Burn stores [d_in, d_out]; torch's orthogonal_ works on [d_out, d_in]. Orthogonality of
        // the transpose is the same property, so draw [d_out, d_in] and transpose.
        let (d_in, d_out) = (shape[0], shape[1]);
        let m = orthogonal(d_out, d_in, gain, rng);
        if let Some(w) = store.get_mut(&name) {
            for i in 0..d_in {
                for o in 0..d_out {
                    w[i * d_out + o] = m[o * d_in + i];
                }
            }
        }
        if let Some(b) = store.get_mut(&format!("{prefix}.{k}.bias")) {
            b.fill(0.0);
        }
    }
}

/// Re-initialises every layer of one network as PyTorch's `nn.Linear` does by default (what SB3
/// keeps with `ortho_init=False`): weights and biases uniform in `±1/√d_in` (`kaiming_uniform_`
/// with `a = √5` gives that bound).
pub fn default_init_network(store: &mut ParamStore, prefix: &str, rng: &mut impl rand::Rng) {
    for k in 0.. {
        let name = format!("{prefix}.{k}.weight");
        let Some(d_in) = store.slot(&name).map(|s| s.shape[0]) else {
            break;
        };
        let bound = 1.0 / (d_in as f32).sqrt();
        for name in [name, format!("{prefix}.{k}.bias")] {
            if let Some(v) = store.get_mut(&name) {
                v.iter_mut()
                    .for_each(|x| *x = rng.random_range(-bound..bound));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn gram(m: &[f32], rows: usize, cols: usize, by_rows: bool) -> Vec<f32> {
        let k = if by_rows { rows } else { cols };
        let mut g = vec![0.0; k * k];
        for a in 0..k {
            for b in 0..k {
                g[a * k + b] = if by_rows {
                    (0..cols).map(|c| m[a * cols + c] * m[b * cols + c]).sum()
                } else {
                    (0..rows).map(|r| m[r * cols + a] * m[r * cols + b]).sum()
                };
            }
        }
        g
    }

    #[test]
    fn orthogonal_init_is_orthogonal() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        for (rows, cols, gain) in [(64, 64, 1.0), (2, 64, 0.01), (64, 4, 1.41)] {
            let m = orthogonal(rows, cols, gain, &mut rng);
            let g = gram(&m, rows, cols, rows <= cols);
            let k = rows.min(cols);
            for a in 0..k {
                for b in 0..k {
                    let want = if a == b { gain * gain } else { 0.0 };
                    assert!(
                        (g[a * k + b] - want).abs() < 1e-4 * (1.0 + gain * gain),
                        "{rows}x{cols} at {a},{b}: {}",
                        g[a * k + b]
                    );
                }
            }
        }
    }
}
