//! LQR: the optimal linear state feedback the paper lacks, on the wheeled model's linearisation.
//!
//! The continuous model `ẋ = A·x + B·u` is discretised at the control period with a zero-order
//! hold (the exponential of the augmented matrix `[[A, B], [0, 0]]·dt`), and the discrete
//! algebraic Riccati equation `P = Q + AᵀPA − AᵀPB(R + BᵀPB)⁻¹BᵀPA` is solved by iterating it to
//! a fixed point; the gain is `K = (R + BᵀPB)⁻¹BᵀPA` and the law `u = −K·x`.

use nalgebra::DMatrix;

/// Why an LQR design failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LqrError {
    /// Matrix shapes do not fit together.
    #[error("LQR: {0}")]
    Shape(&'static str),
    /// `R + BᵀPB` became singular.
    #[error("LQR: R + BᵀPB is singular; R must be positive definite")]
    Singular,
    /// The iteration did not settle (an unstabilisable system or bad weights).
    #[error("LQR: the Riccati iteration did not converge in {0} iterations")]
    NoConvergence(usize),
    /// The gain leaves a closed-loop pole outside the unit circle.
    #[error(
        "LQR: the design does not stabilise the loop (a closed-loop pole of modulus {0:.6}, above 1): an unstable mode that no weight covers and the input cannot reach?"
    )]
    Unstable(f64),
}

/// Zero-order-hold discretisation of `ẋ = A·x + B·u` over `dt`.
pub fn discretize(a: &DMatrix<f64>, b: &DMatrix<f64>, dt: f64) -> (DMatrix<f64>, DMatrix<f64>) {
    let (n, m) = (a.nrows(), b.ncols());
    let mut aug = DMatrix::zeros(n + m, n + m);
    aug.view_mut((0, 0), (n, n)).copy_from(&(a * dt));
    aug.view_mut((0, n), (n, m)).copy_from(&(b * dt));
    let e = aug.exp();
    (
        e.view((0, 0), (n, n)).into_owned(),
        e.view((0, n), (n, m)).into_owned(),
    )
}

/// The stabilising solution of the discrete algebraic Riccati equation.
pub fn dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DMatrix<f64>, LqrError> {
    let n = a.nrows();
    if a.ncols() != n
        || b.nrows() != n
        || q.shape() != (n, n)
        || r.shape() != (b.ncols(), b.ncols())
    {
        return Err(LqrError::Shape("A n×n, B n×m, Q n×n, R m×m"));
    }
    const MAX_ITER: usize = 1_000_000;
    let mut p = q.clone();
    for _ in 0..MAX_ITER {
        let s = r + b.transpose() * &p * b;
        let s_inv = s.try_inverse().ok_or(LqrError::Singular)?;
        let next =
            q + a.transpose() * &p * a - a.transpose() * &p * b * s_inv * b.transpose() * &p * a;
        let change = (&next - &p).abs().max();
        p = next;
        // Relative to P alone: a floor (say, of 1) would stop at once for weights far below
        // one, before P has grown to the stabilising solution.
        if change <= 1e-13 * p.abs().max() {
            return Ok(p);
        }
    }
    Err(LqrError::NoConvergence(MAX_ITER))
}

/// A discrete LQR design: the gain `K` (`u = −K·x`), the Riccati solution and the discrete model.
#[derive(Debug, Clone)]
pub struct Lqr {
    /// Feedback gain, m×n.
    pub k: DMatrix<f64>,
    /// Riccati solution.
    pub p: DMatrix<f64>,
    /// Discrete A.
    pub ad: DMatrix<f64>,
    /// Discrete B.
    pub bd: DMatrix<f64>,
}

impl Lqr {
    /// Designs the controller for the continuous model `(a, b)` sampled every `dt` seconds.
    pub fn design(
        a: &DMatrix<f64>,
        b: &DMatrix<f64>,
        q: &DMatrix<f64>,
        r: &DMatrix<f64>,
        dt: f64,
    ) -> Result<Self, LqrError> {
        let (ad, bd) = discretize(a, b, dt);
        let p = dare(&ad, &bd, q, r)?;
        let s = r + bd.transpose() * &p * &bd;
        let k = s.try_inverse().ok_or(LqrError::Singular)? * bd.transpose() * &p * &ad;
        let design = Self { k, p, ad, bd };
        // The Riccati fixed point can be a non-stabilising one: an unstable mode left out of
        // Q that the input cannot reach costs nothing. A pole on the circle is an unweighted
        // integrator (a zero position weight leaves position marginal), not a failure.
        let worst = design.pole_moduli().into_iter().fold(0.0, f64::max);
        if worst.is_nan() || worst > 1.0 + 1e-9 {
            return Err(LqrError::Unstable(worst));
        }
        Ok(design)
    }

    /// Eigenvalues of the closed loop `A_d − B_d·K` (inside the unit circle when stable).
    pub fn closed_loop_poles(&self) -> Vec<(f64, f64)> {
        let cl = &self.ad - &self.bd * &self.k;
        cl.complex_eigenvalues()
            .iter()
            .map(|c| (c.re, c.im))
            .collect()
    }

    /// The moduli of [`Self::closed_loop_poles`] (below 1 when stable).
    pub fn pole_moduli(&self) -> Vec<f64> {
        self.closed_loop_poles()
            .iter()
            .map(|&(re, im)| re.hypot(im))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_riccati_matches_the_closed_form() {
        // a = 1.1, b = q = r = 1: p² − 1.21p − 1 = 0, p = (1.21 + √(1.21² + 4))/2.
        let one = DMatrix::from_element(1, 1, 1.0);
        let p = dare(&DMatrix::from_element(1, 1, 1.1), &one, &one, &one).unwrap();
        let want = (1.21 + (1.21f64 * 1.21 + 4.0).sqrt()) / 2.0;
        assert!((p[(0, 0)] - want).abs() < 1e-9, "{} vs {want}", p[(0, 0)]);
    }

    #[test]
    fn tiny_weights_still_stabilise_and_an_unweighted_unreachable_unstable_mode_is_refused() {
        // ẋ₁ = x₁ + u (unstable), ẋ₂ = u (an integrator).
        let a = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 0.0]);
        let b = DMatrix::from_column_slice(2, 1, &[1.0, 1.0]);
        let r = DMatrix::from_element(1, 1, 1.0);
        let q = |q1: f64, q2: f64| {
            DMatrix::from_diagonal(&nalgebra::DVector::from_row_slice(&[q1, q2]))
        };
        let worst = |d: &Lqr| d.pole_moduli().into_iter().fold(0.0, f64::max);
        // Any positive weight on the unstable state has a stabilising design, however small
        // against R (the iteration once stopped at P = Q, K ≈ 0, for weights below ~1e-12).
        // (The integrator, as weakly weighted, stays within rounding of the circle.)
        let d = Lqr::design(&a, &b, &q(1e-300, 1e-300), &r, 0.005).unwrap();
        let poles = d.pole_moduli();
        assert!(worst(&d) <= 1.0 + 1e-9, "{poles:?}");
        assert!(
            poles.iter().any(|&m| m < 0.999),
            "the unstable mode is left where it was: {poles:?}"
        );
        // Only the unstable state weighted: the integrator stays on the unit circle.
        let d = Lqr::design(&a, &b, &q(1.0, 0.0), &r, 0.005).unwrap();
        assert!(worst(&d) <= 1.0 + 1e-9, "{}", worst(&d));
        // An unstable mode the weights ignore and the input cannot reach: refused.
        let b = DMatrix::from_column_slice(2, 1, &[0.0, 1.0]);
        let e = Lqr::design(&a, &b, &q(0.0, 1.0), &r, 0.005).unwrap_err();
        assert!(matches!(e, LqrError::Unstable(m) if m > 1.0), "{e}");
    }

    #[test]
    fn zero_order_hold_of_an_integrator_is_exact() {
        // ẋ = u: A_d = 1, B_d = dt.
        let (ad, bd) = discretize(
            &DMatrix::zeros(1, 1),
            &DMatrix::from_element(1, 1, 1.0),
            0.005,
        );
        assert!((ad[(0, 0)] - 1.0).abs() < 1e-12 && (bd[(0, 0)] - 0.005).abs() < 1e-12);
    }
}
