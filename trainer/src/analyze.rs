//! `epersist analyze`: the paper's model analysis (eq. 1–4), the same for our wheeled model, and
//! the closed loops of the shipped controllers: poles, transfer functions, step and impulse
//! responses.
//!
//! Polynomials are coefficient vectors in descending powers of s (MATLAB's convention). Closed
//! loops are continuous-time approximations of the 100 Hz discrete controllers (their poles are
//! far below the 50 Hz Nyquist frequency); the LQR's design poles are the exact discrete ones
//! mapped by s = ln(z)/T.

use std::path::PathBuf;

use epersist_env::RobotParams;
use epersist_env::robot::motor::speed_estimator_config;
use epersist_env::robot::wheeled::linearize;
use epersist_firmware::units::STANDARD_GRAVITY;
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use crate::config::{EnvName, TrainConfig};
use crate::control::{ControlConfig, PAPER_PID, PidConfig, decision_dt, design_lqr};
use crate::plot::{self, Panel, Series};

/// Arguments of `epersist analyze`.
#[derive(Debug, Clone, clap::Args)]
pub struct AnalyzeArgs {
    /// Robot parameters (TOML, keys of `[sim.robot]`; default: Table 1 and the documented
    /// assumptions).
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Control file with the PID gains and LQR weights (default: the shipped ones).
    #[arg(long, value_name = "FILE")]
    pub control: Option<PathBuf>,
    /// Print one JSON object on the last line.
    #[arg(long)]
    pub json: bool,
    /// Write step and impulse responses as PNG and SVG into DIR.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
}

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

/// The paper's cart–pendulum parameters (eq. 1–2), mapped from the robot's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CartParams {
    /// Cart mass m1: the main body, kg (Table 1: 135 g).
    pub m1: f64,
    /// Pendulum mass m2, kg (Table 1: 60 g).
    pub m2: f64,
    /// Distance to the pendulum's centre of mass l, m (assumption: `pendulum_height`).
    pub l: f64,
    /// Pendulum inertia about its centre of mass I2, kg·m² (0: a point mass, as our model has).
    pub i2: f64,
    /// Cart friction f, N·s/m (assumption: the motors' back-EMF and gear damping seen at the
    /// ground, 2·(k + b)/r²; the paper's "static friction 1.15" is a coefficient, not this).
    pub f: f64,
    /// Gravity, m/s².
    pub g: f64,
}

impl CartParams {
    /// The mapping from robot parameters (documented on each field).
    pub fn from_robot(p: &RobotParams) -> Self {
        let r = f64::from(p.wheel_radius());
        Self {
            m1: f64::from(p.body_mass),
            m2: f64::from(p.pendulum_mass),
            l: f64::from(p.pendulum_height),
            i2: 0.0,
            f: 2.0 * f64::from(p.motor_damping() + p.gear_friction) / (r * r),
            g: f64::from(STANDARD_GRAVITY),
        }
    }

    /// q = (m1 + m2)(I2 + m2·l²) − (m2·l)², which the paper uses without defining.
    pub fn q(&self) -> f64 {
        (self.m1 + self.m2) * (self.i2 + self.m2 * self.l * self.l) - (self.m2 * self.l).powi(2)
    }

    /// Eq. 3 (pitch) and eq. 4 (cart position, the paper's "yaw"); `printed` uses the paper's
    /// (m2 + m1)·m1·g·l, otherwise the derivation's (m1 + m2)·m2·g·l.
    pub fn transfer_functions(&self, printed: bool) -> (TransferFunction, TransferFunction) {
        let Self {
            m1,
            m2,
            l,
            i2,
            f,
            g,
        } = *self;
        let q = self.q();
        let j = i2 + m2 * l * l;
        let stiff = if printed {
            (m2 + m1) * m1 * g * l
        } else {
            (m1 + m2) * m2 * g * l
        };
        let pitch = TransferFunction {
            num: vec![m2 * l / q, 0.0],
            den: vec![1.0, f * j / q, -stiff / q, -f * m2 * g * l / q],
        };
        let yaw = TransferFunction {
            num: vec![j / q, 0.0, -g * m2 * l / q],
            den: vec![1.0, f * j / q, -stiff / q, -f * m2 * g * l / q, 0.0],
        };
        (pitch, yaw)
    }
}

/// Characteristic polynomial and the adjugate's matrix coefficients of `sI − A`
/// (Faddeev–LeVerrier): `det = Σ c[k]·s^(n−k)`, `adj = Σ M[k]·s^(n−1−k)`.
fn faddeev_leverrier(a: &DMatrix<f64>) -> (Vec<f64>, Vec<DMatrix<f64>>) {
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
struct ClosedLoop {
    m: DMatrix<f64>,
    bias: DVector<f64>,
    /// Indices of the pitch-loop states in `m`.
    pitch_states: Vec<usize>,
}

/// One simulated sample: time (s), pitch (deg), position (m).
type Sample = (f64, f64, f64);

/// Builds a closed loop from its (linear) right-hand side `f(x, bias)`.
fn from_rhs(n: usize, pitch_states: Vec<usize>, f: impl Fn(&[f64], f64) -> Vec<f64>) -> ClosedLoop {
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

/// The shipped cascade (or a plain pitch PID when the outer gains are 0) around `(a, b)`:
/// states `[θ, θ̇, p, ṗ, z, ω̂, p̂]`, z the integral of the pitch error, ω̂ and p̂ the estimator.
fn pid_loop(a: &[[f64; 4]; 4], b: &[f64; 4], pid: &PidConfig, p: &RobotParams) -> ClosedLoop {
    let est = speed_estimator_config(p);
    let (wf, r, tau) = (
        f64::from(est.full_speed),
        f64::from(est.wheel_radius),
        f64::from(est.time_constant),
    );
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
        let mut dx: Vec<f64> = (0..4)
            .map(|i| (0..4).map(|j| a[i][j] * x[j]).sum::<f64>() + b[i] * u)
            .collect();
        dx.push(e);
        dx.push((u * wf - x[5]) / tau);
        dx.push(v_hat);
        dx
    })
}

/// LQR on `[θ + bias, θ̇, p̂, v̂]` around `(a, b)`: states `[θ, θ̇, p, ṗ, ω̂, p̂]`.
fn lqr_loop(a: &[[f64; 4]; 4], b: &[f64; 4], k: [f64; 4], p: &RobotParams) -> ClosedLoop {
    let est = speed_estimator_config(p);
    let (wf, r, tau) = (
        f64::from(est.full_speed),
        f64::from(est.wheel_radius),
        f64::from(est.time_constant),
    );
    from_rhs(6, vec![0, 1, 3, 4, 5], move |x, bias| {
        let v_hat = r * (x[4] + x[1]);
        let u = -(k[0] * (x[0] + bias) + k[1] * x[1] + k[2] * x[5] + k[3] * v_hat);
        let mut dx: Vec<f64> = (0..4)
            .map(|i| (0..4).map(|j| a[i][j] * x[j]).sum::<f64>() + b[i] * u)
            .collect();
        dx.push((u * wf - x[4]) / tau);
        dx.push(v_hat);
        dx
    })
}

/// Poles smaller than this fraction of the largest are round-off of an exact zero.
const ZERO_TOLERANCE: f64 = 1e-7;

fn zero_threshold(poles: &[Complex]) -> f64 {
    ZERO_TOLERANCE * poles.iter().map(|p| p[0].hypot(p[1])).fold(1.0, f64::max)
}

fn count_zero(poles: &[Complex]) -> usize {
    let tol = zero_threshold(poles);
    poles.iter().filter(|p| p[0].hypot(p[1]) < tol).count()
}

/// All poles strictly in the left half plane (a pole at zero, to round-off, is not).
pub fn all_stable(poles: &[Complex]) -> bool {
    let tol = zero_threshold(poles);
    poles.iter().all(|p| p[0] < -tol)
}

fn submatrix(m: &DMatrix<f64>, idx: &[usize]) -> DMatrix<f64> {
    DMatrix::from_fn(idx.len(), idx.len(), |i, j| m[(idx[i], idx[j])])
}

impl ClosedLoop {
    fn poles(&self, inner_pid_only: Option<Vec<Complex>>) -> LoopPoles {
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
    fn simulate(&self, x0: &DVector<f64>, bias: f64, t_end: f64) -> Vec<Sample> {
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

/// Transfer functions of one model.
#[derive(Debug, Clone, Serialize)]
pub struct ModelTfs {
    /// Input to pitch.
    pub pitch: TransferFunction,
    /// Input to position (the paper calls it yaw).
    pub position: TransferFunction,
    /// Open-loop poles (of the pitch transfer function's denominator before cancellation).
    pub poles: Vec<Complex>,
    /// The pole in the right half plane: the robot falls.
    pub unstable_pole: Option<Complex>,
}

/// Everything `analyze` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Analysis {
    /// The cart–pendulum parameters the paper's formulas were evaluated with.
    pub cart_params: CartParams,
    /// q = (m1 + m2)(I2 + m2·l²) − (m2·l)².
    pub q: f64,
    /// Eq. 3–4 as printed, with (m2 + m1)·m1·g·l.
    pub paper_printed: ModelTfs,
    /// Eq. 3–4 as derived, with (m1 + m2)·m2·g·l.
    pub paper_derived: ModelTfs,
    /// Our wheeled model's linearisation (input: controller output u ∈ [−1, 1]).
    pub wheeled: ModelTfs,
    /// The wheeled model's state matrix' eigenvalues.
    pub open_loop_poles: Vec<Complex>,
    /// Closed-loop poles per controller.
    pub closed_loop_poles: std::collections::BTreeMap<String, LoopPoles>,
    /// The LQR gain K on `[θ, θ̇, p, ṗ]`.
    pub lqr_gain: [f64; 4],
    /// The LQR design's closed-loop poles on the true state (s = ln z / T).
    pub lqr_design_poles: Vec<Complex>,
}

/// Poles of the eq. 6 pitch PID alone (no outer loop) on robot `p`: states `[θ, θ̇, ṗ, z]`.
/// The pitch-only loop has a constant term `−c₀ + g·Ki` (c₀ from gravity and back-EMF), so it
/// needs enough integral action to be stable by itself.
pub fn pid_pitch_only_poles(p: &RobotParams, pid: &PidConfig) -> Vec<Complex> {
    let (a, b) = linearize(p);
    inner_pid_poles(&a, &b, pid, p)
}

fn inner_pid_poles(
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

fn unstable(poles: &[Complex]) -> Option<Complex> {
    poles.iter().copied().find(|p| p[0] > 1e-9)
}

fn model(pitch: TransferFunction, position: TransferFunction) -> ModelTfs {
    let poles = pitch.poles();
    ModelTfs {
        unstable_pole: unstable(&poles),
        pitch,
        position,
        poles,
    }
}

/// Runs the analysis (printing it) and writes plots when asked.
pub fn analyze(args: &AnalyzeArgs) -> anyhow::Result<Analysis> {
    let params = match &args.params {
        Some(p) => RobotParams::load(p)?,
        None => RobotParams::default(),
    };
    let control = match &args.control {
        Some(p) => ControlConfig::load(p)?,
        None => ControlConfig::default(),
    };
    let mut sim = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    sim.robot = params.clone();
    let dt = decision_dt(&sim);

    let cart = CartParams::from_robot(&params);
    let (pp, yp) = cart.transfer_functions(true);
    let (pd, yd) = cart.transfer_functions(false);
    let (a, b) = linearize(&params);
    let am = DMatrix::from_fn(4, 4, |i, j| a[i][j]);
    let bv = DVector::from_row_slice(&b);
    let unit = |k: usize| DVector::from_fn(4, |i, _| if i == k { 1.0 } else { 0.0 });
    let wheeled = model(
        state_space_tf(&am, &bv, &unit(0)),
        state_space_tf(&am, &bv, &unit(2)),
    );
    let open_loop_poles = eigenvalues(&am);

    let lqr = design_lqr(&params, dt, &control.lqr)?;
    let k: [f64; 4] = std::array::from_fn(|j| lqr.k[(0, j)]);
    let mut lqr_design_poles: Vec<Complex> = lqr
        .closed_loop_poles()
        .into_iter()
        .map(|(re, im)| {
            let z = nalgebra::Complex::new(re, im).ln() / f64::from(dt);
            [z.re, z.im]
        })
        .collect();
    lqr_design_poles.sort_by(|x, y| y[0].total_cmp(&x[0]));
    let paper = PidConfig {
        kp: PAPER_PID.kp,
        ki: PAPER_PID.ki,
        kd: PAPER_PID.kd,
        speed: 0.0,
        position: 0.0,
        max_lean_deg: 0.0,
    };
    let loops = [
        ("pid", pid_loop(&a, &b, &control.pid, &params)),
        ("pid:paper", pid_loop(&a, &b, &paper, &params)),
        ("lqr", lqr_loop(&a, &b, k, &params)),
    ];
    let mut closed = std::collections::BTreeMap::new();
    for (name, l) in &loops {
        let inner = match *name {
            "pid" => Some(inner_pid_poles(&a, &b, &control.pid, &params)),
            "pid:paper" => Some(inner_pid_poles(&a, &b, &paper, &params)),
            _ => None,
        };
        closed.insert(name.to_string(), l.poles(inner));
    }
    let analysis = Analysis {
        q: cart.q(),
        cart_params: cart,
        paper_printed: model(pp, yp),
        paper_derived: model(pd, yd),
        wheeled,
        open_loop_poles,
        closed_loop_poles: closed,
        lqr_gain: k,
        lqr_design_poles,
    };
    print(&analysis);
    if let Some(dir) = &args.plot {
        let files = plots(dir, &analysis, &loops, &bv)?;
        println!("plots: {}", files.join(", "));
    }
    if args.json {
        println!("{}", serde_json::to_string(&analysis)?);
    }
    Ok(analysis)
}

fn poly(c: &[f64]) -> String {
    let n = c.len().saturating_sub(1);
    c.iter()
        .enumerate()
        .filter(|(_, v)| **v != 0.0)
        .map(|(i, v)| match n - i {
            0 => format!("{v:+.4e}"),
            1 => format!("{v:+.4e}·s"),
            k => format!("{v:+.4e}·s^{k}"),
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn poles(p: &[Complex]) -> String {
    p.iter()
        .map(|c| {
            if c[1].abs() < 1e-9 {
                format!("{:.4}", c[0])
            } else {
                format!("{:.4}{:+.4}i", c[0], c[1])
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// Prints a model's pitch and position transfer functions, the position one named `position`.
fn print_tfs(m: &ModelTfs, position: &str) {
    let width = position.len();
    for (name, tf) in [("G_pitch(s)", &m.pitch), (position, &m.position)] {
        println!(
            "    {name:<width$} = [{}] / [{}]",
            poly(&tf.num),
            poly(&tf.den)
        );
    }
}

fn print(a: &Analysis) {
    let c = &a.cart_params;
    println!(
        "Paper eq. 1–4 (cart–pendulum): m1 = {:.4} kg (main body), m2 = {:.4} kg (pendulum), l = {:.4} m, I2 = {}, f = {:.4} N·s/m, q = {:.4e}",
        c.m1, c.m2, c.l, c.i2, c.f, a.q
    );
    for (name, m) in [
        ("as printed, (m2+m1)·m1·g·l", &a.paper_printed),
        ("as derived, (m1+m2)·m2·g·l", &a.paper_derived),
    ] {
        println!("  {name}:");
        print_tfs(m, "G_yaw(s)  ");
        println!("    poles: {}", poles(&m.poles));
        if let Some(u) = m.unstable_pole {
            println!(
                "    unstable pole at s = {:.4} (right half plane: it falls, time constant {:.3} s)",
                u[0],
                1.0 / u[0]
            );
        }
    }
    let w = &a.wheeled;
    println!("Wheeled model (motor torque between body and wheels; input u ∈ [−1, 1]):");
    print_tfs(w, "G_position(s)");
    println!("    open-loop poles: {}", poles(&a.open_loop_poles));
    if let Some(u) = unstable(&a.open_loop_poles) {
        println!(
            "    unstable pole at s = {:.4} (right half plane); the pole at 0 is position (an integrator)",
            u[0]
        );
    }
    println!("Closed loops (continuous approximation of the 100 Hz controllers):");
    for (name, l) in &a.closed_loop_poles {
        println!(
            "  {name:<10} pitch loop: {} [{}]",
            poles(&l.pitch_loop),
            if l.pitch_loop_stable {
                "all in the left half plane"
            } else {
                "NOT all in the left half plane"
            }
        );
        if let Some(inner) = &l.inner_pid_only {
            println!("  {:<10} eq. 6 PID alone: {}", "", poles(inner));
        }
        println!(
            "  {:<10} full state: {}{}",
            "",
            poles(&l.full_state),
            if l.integrators_at_zero > 0 {
                format!(
                    " ({} at s = 0: the true position, which no encoder measures)",
                    l.integrators_at_zero
                )
            } else {
                String::new()
            }
        );
    }
    println!(
        "  LQR gain K = [{:.4}, {:.4}, {:.4}, {:.4}] on [θ, θ̇, p, ṗ]; design poles on the true state: {}",
        a.lqr_gain[0],
        a.lqr_gain[1],
        a.lqr_gain[2],
        a.lqr_gain[3],
        poles(&a.lqr_design_poles)
    );
}

/// Impulse response of a transfer function (controllable canonical form), truncated at 1 rad.
fn tf_impulse(tf: &TransferFunction, t_end: f64) -> Vec<(f64, f64)> {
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

fn plots(
    dir: &std::path::Path,
    a: &Analysis,
    loops: &[(&str, ClosedLoop)],
    b: &DVector<f64>,
) -> anyhow::Result<Vec<String>> {
    let mut files = Vec::new();
    let open = Panel {
        title: "Open-loop impulse response of G_pitch (truncated at 1 rad)".into(),
        x_label: "time (s)".into(),
        y_label: "pitch (rad)".into(),
        series: [
            ("eq. 3 as printed", &a.paper_printed.pitch),
            ("eq. 3 as derived", &a.paper_derived.pitch),
            ("wheeled model", &a.wheeled.pitch),
        ]
        .iter()
        .map(|(l, tf)| Series {
            label: l.to_string(),
            points: tf_impulse(tf, 1.0),
        })
        .collect(),
    };
    files.extend(plot::write(dir, "open_loop_impulse", &[open])?);
    let run = |name: &str, title: &str, x0: &dyn Fn(usize) -> DVector<f64>, bias: f64| {
        let traces: Vec<(String, Vec<Sample>)> = loops
            .iter()
            .map(|(n, l)| (n.to_string(), l.simulate(&x0(l.m.nrows()), bias, 5.0)))
            .collect();
        let panel = |title: String, y: &str, f: fn(&Sample) -> f64| Panel {
            title,
            x_label: "time (s)".into(),
            y_label: y.into(),
            series: traces
                .iter()
                .map(|(n, tr)| Series {
                    label: n.clone(),
                    points: tr.iter().map(|p| (p.0, f(p))).collect(),
                })
                .collect(),
        };
        plot::write(
            dir,
            name,
            &[
                panel(format!("{title}: pitch"), "pitch (deg)", |p| p.1),
                panel(format!("{title}: position"), "position (m)", |p| p.2),
            ],
        )
    };
    // Impulse: a unit impulse at the input puts the state at B.
    let impulse = |n: usize| {
        let mut x = DVector::zeros(n);
        for i in 0..4 {
            x[i] = 0.1 * b[i];
        }
        x
    };
    files.extend(run(
        "closed_loop_impulse",
        "Closed loop, impulse of 0.1 at the input",
        &impulse,
        0.0,
    )?);
    files.extend(run(
        "closed_loop_step",
        "Closed loop, 1° step of pitch-sensor bias",
        &|n| DVector::zeros(n),
        1f64.to_radians(),
    )?);
    Ok(files.iter().map(|p| p.display().to_string()).collect())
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
