//! The shipped controllers' closed loops on the wheeled model's linearisation: continuous-time
//! approximations of the 100 Hz discrete controllers (their poles are far below the 50 Hz
//! Nyquist frequency), their poles, and step responses to a pitch-sensor bias.

use epersist_robot::RobotParams;
use epersist_robot::loop_config::speed_estimator_config;
use epersist_robot::wheeled::linearize;
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use crate::analysis::linear::{Complex, all_stable, count_zero, eigenvalues};
use crate::controllers::PidConfig;

/// A closed loop's poles, and how many of them sit at s = 0.
#[derive(Debug, Clone, Serialize)]
pub struct LoopPoles {
    /// Poles of the closed loop without the true position (pitch, its rate, speed and the
    /// controller's states): exact, because nothing the controller sees depends on the position.
    pub pitch_loop: Vec<Complex>,
    /// PID only: the eq. 6 pitch PID alone, without the outer speed loop.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub inner_pid_only: Option<Vec<Complex>>,
    /// Poles of the whole closed loop with position and the estimator.
    pub full_state: Vec<Complex>,
    /// Full-state poles at s = 0: the true position is an integrator the encoderless robot
    /// cannot see, so it drifts with whatever speed error remains.
    pub integrators_at_zero: usize,
    /// All pitch-loop poles have negative real parts.
    pub pitch_loop_stable: bool,
}

/// The linear closed loops: plant `[θ, θ̇, p, ṗ]` plus controller states, as `ẋ = M·x + E·b`
/// with `b` a bias on the measured pitch.
pub struct ClosedLoop {
    /// The state matrix `M`.
    pub m: DMatrix<f64>,
    /// The bias input's column `E`.
    pub bias: DVector<f64>,
    /// Indices of the pitch-loop states in `m`.
    pub pitch_states: Vec<usize>,
}

/// One simulated sample: time (s), pitch (deg), position (m).
pub type Sample = (f64, f64, f64);

/// Builds a closed loop from its (linear) right-hand side `f(x, bias)`.
pub fn from_rhs(
    n: usize,
    pitch_states: Vec<usize>,
    f: impl Fn(&[f64], f64) -> Vec<f64>,
) -> ClosedLoop {
    let mut m = DMatrix::zeros(n, n);
    for j in 0..n {
        let mut x = vec![0.0; n];
        x[j] = 1.0;
        let col = f(&x, 0.0);
        for i in 0..n {
            m[(i, j)] = col[i];
        }
    }
    let bias = DVector::from_vec(f(&vec![0.0; n], 1.0));
    ClosedLoop {
        m,
        bias,
        pitch_states,
    }
}

/// The firmware speed estimator's constants for `p`: full speed (rad/s), wheel radius (m) and
/// time constant (s).
fn estimator_constants(p: &RobotParams) -> (f64, f64, f64) {
    let est = speed_estimator_config(p);
    (
        f64::from(est.full_speed),
        f64::from(est.wheel_radius),
        f64::from(est.time_constant),
    )
}

/// The plant's `ẋ = A·x + B·u` on the first four states of `x`.
fn plant_rhs(a: &[[f64; 4]; 4], b: &[f64; 4], x: &[f64], u: f64) -> Vec<f64> {
    (0..4)
        .map(|i| (0..4).map(|j| a[i][j] * x[j]).sum::<f64>() + b[i] * u)
        .collect()
}

/// The shipped cascade (or a plain pitch PID when the outer gains are 0) around `(a, b)`:
/// states `[θ, θ̇, p, ṗ, z, ω̂, p̂]`, z the integral of the pitch error, ω̂ and p̂ the estimator.
pub fn pid_loop(a: &[[f64; 4]; 4], b: &[f64; 4], pid: &PidConfig, p: &RobotParams) -> ClosedLoop {
    let (wf, r, tau) = estimator_constants(p);
    let (kp, ki, kd, kv, kx) = (
        f64::from(pid.kp),
        f64::from(pid.ki),
        f64::from(pid.kd),
        f64::from(pid.speed),
        f64::from(pid.position),
    );
    from_rhs(7, vec![0, 1, 3, 4, 5, 6], move |x, bias| {
        let v_hat = r * (x[5] + x[1]);
        let reference = -(kv * v_hat + kx * x[6]);
        let e = x[0] + bias - reference;
        let u = kp * e + ki * x[4] + kd * x[1];
        let mut dx = plant_rhs(a, b, x, u);
        dx.push(e);
        dx.push((u * wf - x[5]) / tau);
        dx.push(v_hat);
        dx
    })
}

/// LQR on `[θ + bias, θ̇, p̂, v̂]` around `(a, b)`: states `[θ, θ̇, p, ṗ, ω̂, p̂]`.
pub fn lqr_loop(a: &[[f64; 4]; 4], b: &[f64; 4], k: [f64; 4], p: &RobotParams) -> ClosedLoop {
    let (wf, r, tau) = estimator_constants(p);
    from_rhs(6, vec![0, 1, 3, 4, 5], move |x, bias| {
        let v_hat = r * (x[4] + x[1]);
        let u = -(k[0] * (x[0] + bias) + k[1] * x[1] + k[2] * x[5] + k[3] * v_hat);
        let mut dx = plant_rhs(a, b, x, u);
        dx.push((u * wf - x[4]) / tau);
        dx.push(v_hat);
        dx
    })
}

/// The square submatrix of `m` on the states `idx`, in that order.
pub fn submatrix(m: &DMatrix<f64>, idx: &[usize]) -> DMatrix<f64> {
    DMatrix::from_fn(idx.len(), idx.len(), |i, j| m[(idx[i], idx[j])])
}

impl ClosedLoop {
    /// The poles of the whole loop and of its pitch loop alone, with the inner PID loop's
    /// (`inner_pid_only`) where the caller has them.
    pub fn poles(&self, inner_pid_only: Option<Vec<Complex>>) -> LoopPoles {
        let full = eigenvalues(&self.m);
        let pitch_loop = eigenvalues(&submatrix(&self.m, &self.pitch_states));
        LoopPoles {
            inner_pid_only,
            pitch_loop_stable: all_stable(&pitch_loop),
            integrators_at_zero: count_zero(&full),
            pitch_loop,
            full_state: full,
        }
    }

    /// `θ` (deg) and `p` (m) over `t_end` seconds from `x0` with a constant pitch bias.
    pub fn simulate(&self, x0: &DVector<f64>, bias: f64, t_end: f64) -> Vec<Sample> {
        let dt = 0.005;
        let n = self.m.nrows();
        // Exact discretisation of ẋ = M·x + E·b with b held: the augmented exponential.
        let mut aug = DMatrix::zeros(n + 1, n + 1);
        aug.view_mut((0, 0), (n, n)).copy_from(&(&self.m * dt));
        aug.view_mut((0, n), (n, 1)).copy_from(&(&self.bias * dt));
        let e = aug.exp();
        let phi = e.view((0, 0), (n, n)).into_owned();
        let gam = e.view((0, n), (n, 1)).into_owned();
        let mut x = x0.clone();
        let mut out = Vec::new();
        let steps = (t_end / dt).round() as usize;
        for k in 0..=steps {
            out.push((k as f64 * dt, x[0].to_degrees(), x[2]));
            if x[0].abs() > 1.0 {
                break;
            }
            x = &phi * &x + &gam * bias;
        }
        out
    }
}

/// Poles of the eq. 6 pitch PID alone (no outer loop) on robot `p`: states `[θ, θ̇, ṗ, z]`.
/// The pitch-only loop has a constant term `−c₀ + g·Ki` (c₀ from gravity and back-EMF), so it
/// needs enough integral action to be stable by itself.
pub fn pid_pitch_only_poles(p: &RobotParams, pid: &PidConfig) -> Vec<Complex> {
    let (a, b) = linearize(p);
    inner_pid_poles(&a, &b, pid, p)
}

/// The poles of the pitch PID alone on the linearised plant `(a, b)`: the angle loop without
/// the speed loop around it.
pub fn inner_pid_poles(
    a: &[[f64; 4]; 4],
    b: &[f64; 4],
    pid: &PidConfig,
    p: &RobotParams,
) -> Vec<Complex> {
    let inner = PidConfig {
        speed: 0.0,
        position: 0.0,
        ..*pid
    };
    eigenvalues(&submatrix(&pid_loop(a, b, &inner, p).m, &[0, 1, 3, 4]))
}
