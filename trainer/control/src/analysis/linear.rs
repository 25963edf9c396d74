//! Linear systems for `epersist analyze`: transfer functions, polynomial roots and eigenvalues,
//! state space → transfer function (Faddeev–LeVerrier), pole classification, impulse responses.
//!
//! Polynomials are coefficient vectors in descending powers of s (MATLAB's convention).

use nalgebra::{DMatrix, DVector};
use serde::Serialize;

/// A complex number as `[re, im]`.
pub type Complex = [f64; 2];

/// A transfer function `num(s)/den(s)`, coefficients in descending powers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransferFunction {
    /// Numerator.
    pub num: Vec<f64>,
    /// Denominator.
    pub den: Vec<f64>,
}

impl TransferFunction {
    /// The poles: roots of the denominator.
    pub fn poles(&self) -> Vec<Complex> {
        roots(&self.den)
    }

    /// Cancels common factors of s (roots at exactly zero in both polynomials).
    pub fn cancel_zero_roots(mut self) -> Self {
        while self.num.len() > 1
            && self.den.len() > 1
            && self.num.last() == Some(&0.0)
            && self.den.last() == Some(&0.0)
        {
            self.num.pop();
            self.den.pop();
        }
        self
    }
}

/// Roots of a polynomial (descending coefficients) as eigenvalues of its companion matrix;
/// roots at exactly zero (trailing zero coefficients) are returned exactly.
pub fn roots(coeffs: &[f64]) -> Vec<Complex> {
    let mut c: Vec<f64> = coeffs.iter().copied().skip_while(|v| *v == 0.0).collect();
    let mut out = Vec::new();
    while c.len() > 1 && c.last() == Some(&0.0) {
        c.pop();
        out.push([0.0, 0.0]);
    }
    let n = c.len().saturating_sub(1);
    if n == 0 {
        return out;
    }
    let lead = c[0];
    let mut m = DMatrix::zeros(n, n);
    for j in 0..n {
        m[(0, j)] = -c[j + 1] / lead;
    }
    for i in 1..n {
        m[(i, i - 1)] = 1.0;
    }
    out.extend(eigenvalues(&m));
    out
}

/// Eigenvalues of a square matrix, sorted by real part (largest first).
pub fn eigenvalues(m: &DMatrix<f64>) -> Vec<Complex> {
    let mut v: Vec<Complex> = m
        .complex_eigenvalues()
        .iter()
        .map(|c| [c.re, c.im])
        .collect();
    v.sort_by(|a, b| b[0].total_cmp(&a[0]).then(b[1].total_cmp(&a[1])));
    v
}

/// Characteristic polynomial and the adjugate's matrix coefficients of `sI − A`
/// (Faddeev–LeVerrier): `det = Σ c[k]·s^(n−k)`, `adj = Σ M[k]·s^(n−1−k)`.
pub fn faddeev_leverrier(a: &DMatrix<f64>) -> (Vec<f64>, Vec<DMatrix<f64>>) {
    let n = a.nrows();
    let id = DMatrix::identity(n, n);
    let mut c = vec![1.0];
    let mut ms = Vec::with_capacity(n);
    let mut m = DMatrix::zeros(n, n);
    for k in 1..=n {
        m = a * &m + &id * c[k - 1];
        let ck = -(a * &m).trace() / k as f64;
        ms.push(m.clone());
        c.push(ck);
    }
    (c, ms)
}

/// The transfer function from input `b` to output `c·x` of `ẋ = A·x + b·u`.
pub fn state_space_tf(a: &DMatrix<f64>, b: &DVector<f64>, c: &DVector<f64>) -> TransferFunction {
    let (den, ms) = faddeev_leverrier(a);
    let mut num: Vec<f64> = ms.iter().map(|m| (c.transpose() * m * b)[(0, 0)]).collect();
    // Round-off below 1e-12 of the largest coefficient is an exact zero (e.g. the integrator).
    let scale = num.iter().fold(0.0f64, |s, v| s.max(v.abs())).max(1e-300);
    for v in &mut num {
        if v.abs() < 1e-12 * scale {
            *v = 0.0;
        }
    }
    let dscale = den.iter().fold(0.0f64, |s, v| s.max(v.abs()));
    let den = den
        .into_iter()
        .map(|v| if v.abs() < 1e-12 * dscale { 0.0 } else { v })
        .collect();
    let num = num
        .into_iter()
        .skip_while(|v| *v == 0.0)
        .collect::<Vec<_>>();
    TransferFunction {
        num: if num.is_empty() { vec![0.0] } else { num },
        den,
    }
    .cancel_zero_roots()
}

/// Poles smaller than this fraction of the largest are round-off of an exact zero.
pub const ZERO_TOLERANCE: f64 = 1e-7;

/// The magnitude below which a pole of `poles` counts as zero ([`ZERO_TOLERANCE`] of the largest).
pub fn zero_threshold(poles: &[Complex]) -> f64 {
    ZERO_TOLERANCE * poles.iter().map(|p| p[0].hypot(p[1])).fold(1.0, f64::max)
}

/// How many of `poles` are zero (below [`zero_threshold`]).
pub fn count_zero(poles: &[Complex]) -> usize {
    let tol = zero_threshold(poles);
    poles.iter().filter(|p| p[0].hypot(p[1]) < tol).count()
}

/// All poles strictly in the left half plane (a pole at zero, to round-off, is not).
pub fn all_stable(poles: &[Complex]) -> bool {
    let tol = zero_threshold(poles);
    poles.iter().all(|p| p[0] < -tol)
}

/// Impulse response of a transfer function (controllable canonical form), truncated at 1 rad.
pub fn tf_impulse(tf: &TransferFunction, t_end: f64) -> Vec<(f64, f64)> {
    let n = tf.den.len() - 1;
    let a0 = tf.den[0];
    let mut a = DMatrix::zeros(n, n);
    for j in 0..n {
        a[(0, j)] = -tf.den[j + 1] / a0;
    }
    for i in 1..n {
        a[(i, i - 1)] = 1.0;
    }
    // num padded to degree n−1: y = Σ num[k]·x[k − offset].
    let mut c = vec![0.0; n];
    let off = n - tf.num.len();
    for (k, v) in tf.num.iter().enumerate() {
        c[off + k] = v / a0;
    }
    let dt = 0.002;
    let phi = (a * dt).exp();
    let mut x = DVector::zeros(n);
    x[0] = 1.0;
    let mut out = Vec::new();
    for k in 0..=((t_end / dt) as usize) {
        let y: f64 = (0..n).map(|i| c[i] * x[i]).sum();
        out.push((k as f64 * dt, y));
        if y.abs() > 1.0 {
            break;
        }
        x = &phi * x;
    }
    out
}

/// The first pole in the right half-plane, if any.
pub fn unstable(poles: &[Complex]) -> Option<Complex> {
    poles.iter().copied().find(|p| p[0] > 1e-9)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roots_of_a_known_polynomial() {
        // (s − 2)(s + 1)(s + 3) s = s⁴ + 2s³ − 5s² − 6s.
        let mut r = roots(&[1.0, 2.0, -5.0, -6.0, 0.0]);
        r.sort_by(|a, b| a[0].total_cmp(&b[0]));
        let want = [-3.0, -1.0, 0.0, 2.0];
        for (got, w) in r.iter().zip(want) {
            assert!((got[0] - w).abs() < 1e-9 && got[1].abs() < 1e-9, "{r:?}");
        }
        // s² + 2s + 5: −1 ± 2i.
        let r = roots(&[1.0, 2.0, 5.0]);
        assert!(
            r.iter()
                .all(|c| (c[0] + 1.0).abs() < 1e-9 && (c[1].abs() - 2.0).abs() < 1e-9)
        );
    }

    #[test]
    fn state_space_tf_of_a_double_integrator() {
        // ẍ = u, y = x: 1/s².
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let tf = state_space_tf(
            &a,
            &DVector::from_row_slice(&[0.0, 1.0]),
            &DVector::from_row_slice(&[1.0, 0.0]),
        );
        assert_eq!(tf.num, vec![1.0]);
        assert_eq!(tf.den, vec![1.0, 0.0, 0.0]);
    }
}
