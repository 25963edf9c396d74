//! The fit: Nelder–Mead (argmin) on the shooting residuals, one run per candidate latency, the
//! best refined, then the uncertainty of each fitted value from the residuals' sensitivities.
//!
//! Each parameter moves in a normalised coordinate `z` (a relative change for the positive ones,
//! `e^z` times the starting value; a step of 0.1 in duty for the dead zone; 0.01 rad for the pitch
//! offset), so one simplex size suits them all. The covariance is the cluster-robust ("sandwich")
//! estimate `A⁻¹·B·A⁻¹` with `A = JᵀJ` and `B = Σ_s (J_sᵀ r_s)(J_sᵀ r_s)ᵀ` over segments `s`:
//! residuals within a segment are correlated (a prediction error carries on through the horizon),
//! segments are nearly independent, and the plain `s²(JᵀJ)⁻¹` would understate the spread.

use anyhow::{Context, bail};
use argmin::core::{CostFunction, Error as ArgminError, Executor};
use argmin::solver::neldermead::NelderMead;
use nalgebra::{DMatrix, DVector};

use super::model::{HORIZON, Model, PER_TICK, Predictor};

/// A value the fit can move.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Param {
    /// Both CoM heights (body and pendulum) scaled together, the masses as measured; reported
    /// as the chassis' CoM height.
    ComHeight,
    /// Motor stall torque at the gearbox output at the nominal voltage.
    StallTorque,
    /// Motor no-load speed at the gearbox output at the nominal voltage.
    NoLoadSpeed,
    /// Duty below which the motors do not turn.
    DeadZone,
    /// Logged minus true pitch.
    PitchOffset,
}

impl Param {
    /// Every continuous parameter, in report order.
    pub const ALL: [Param; 5] = [
        Self::ComHeight,
        Self::StallTorque,
        Self::NoLoadSpeed,
        Self::DeadZone,
        Self::PitchOffset,
    ];

    /// The `--fit` name.
    pub fn key(self) -> &'static str {
        match self {
            Self::ComHeight => "com_height",
            Self::StallTorque => "motor_stall_torque",
            Self::NoLoadSpeed => "motor_no_load_speed",
            Self::DeadZone => "motor_dead_zone",
            Self::PitchOffset => "pitch_offset",
        }
    }

    /// The parameter called `key`.
    pub fn from_key(key: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.key() == key)
    }

    /// Its unit as printed.
    pub fn unit(self) -> &'static str {
        match self {
            Self::ComHeight => "m",
            Self::StallTorque => "N·m",
            Self::NoLoadSpeed => "rad/s",
            Self::DeadZone => "duty",
            Self::PitchOffset => "°",
        }
    }

    /// Its value in `m`, in the printed unit.
    pub fn value(self, m: &Model) -> f64 {
        let p = &m.params;
        f64::from(match self {
            Self::ComHeight => p.chassis_com_height(),
            Self::StallTorque => p.motor_stall_torque,
            Self::NoLoadSpeed => p.motor_no_load_speed,
            Self::DeadZone => p.motor_dead_zone,
            Self::PitchOffset => m.pitch_offset.to_degrees(),
        })
    }

    /// The model's own relative error in it, added in quadrature to its statistical σ.
    pub fn model_error(self) -> f64 {
        match self {
            Self::ComHeight => COM_MODEL_ERROR,
            _ => MODEL_ERROR,
        }
    }

    /// Whether its coordinate is relative (`value = start·e^z`): then σ_z is the relative σ.
    fn relative(self) -> bool {
        matches!(
            self,
            Self::ComHeight | Self::StallTorque | Self::NoLoadSpeed
        )
    }

    /// d(value)/dz at `m` (printed units).
    fn slope(self, m: &Model) -> f64 {
        match self {
            _ if self.relative() => self.value(m),
            Self::DeadZone => 0.1,
            _ => 0.01f64.to_degrees(),
        }
    }

    /// `base` moved by `z` in this parameter's coordinate.
    fn apply(self, base: &Model, z: f64, m: &mut Model) {
        let s = z.clamp(-3.0, 3.0).exp() as f32;
        let p = &mut m.params;
        match self {
            Self::ComHeight => {
                p.body_com_height = base.params.body_com_height * s;
                p.pendulum_height = base.params.pendulum_height * s;
            }
            Self::StallTorque => p.motor_stall_torque = base.params.motor_stall_torque * s,
            Self::NoLoadSpeed => p.motor_no_load_speed = base.params.motor_no_load_speed * s,
            Self::DeadZone => {
                p.motor_dead_zone = (base.params.motor_dead_zone + 0.1 * z as f32).clamp(0.0, 0.9)
            }
            Self::PitchOffset => m.pitch_offset = base.pitch_offset + 0.01 * z as f32,
        }
    }
}

/// The model at coordinates `z` of `params` around `base`, with `latency`.
fn model_at(base: &Model, params: &[Param], z: &[f64], latency: u32) -> Model {
    let mut m = base.clone();
    m.latency = latency;
    for (p, z) in params.iter().zip(z) {
        p.apply(base, *z, &mut m);
    }
    m
}

/// One fitted value.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Which.
    pub param: Param,
    /// Before the fit (the starting model), printed units.
    pub start: f64,
    /// Fitted, printed units.
    pub value: f64,
    /// Standard deviation, printed units (infinite: the data does not constrain it): the
    /// statistical one and [`MODEL_ERROR`] in quadrature.
    pub sigma: f64,
    /// The statistical part alone, from the residuals.
    pub sigma_stat: f64,
    /// The log determines it: the statistical σ under 10 % of the value (σ under 0.25° for the
    /// pitch offset).
    pub identified: bool,
}

/// The predictor's own error, relative, added in quadrature to each fitted physical value's
/// statistical σ: the wheeled pendulum is not exactly the rapier robot the values are used on.
/// Measured by the synthetic tests (`trainer/tests/sysid.rs`, the rapier robot at its reference
/// physics): over five 60 s logs of a perturbed robot the fits were within 0.7 % of its true
/// values, and within 1.1 % on one whose dead zone the firmware over-compensates, while their
/// statistical σ was under 0.4 % (with 60 ms segments: 2.5 %, 4.7 %; a real robot is further
/// from the model than the simulator is, so the 5 % stays).
pub const MODEL_ERROR: f64 = 0.05;

/// The model's own error for the combined CoM height, relative: the fit scales the body's and
/// the pendulum's heights together, and a robot whose one part alone sits ±30 % off (the
/// coverage test, `trainer/sysid/tests/sysid.rs`, 20 robots that also differ in masses, stall
/// torque, dead zone and latency) was fitted 6.0–9.0 % off its true combined height, where the
/// other parameters stayed within 5 %. With it the stated interval covered the truth in 20 of 20
/// fits (with [`MODEL_ERROR`] alone, 0 of 20).
pub const COM_MODEL_ERROR: f64 = 0.10;

/// Largest relative statistical σ of a parameter reported as fitted.
pub const MAX_RELATIVE_SIGMA: f64 = 0.10;
/// Largest σ of the pitch offset reported as fitted, degrees.
pub const MAX_OFFSET_SIGMA_DEG: f64 = 0.25;

/// What the fit found.
#[derive(Debug, Clone)]
pub struct Fit {
    /// The fitted model (unidentified values left at their start).
    pub model: Model,
    /// One per fitted parameter.
    pub estimates: Vec<Estimate>,
    /// Cost (mean squared residual on the fitting segments, [`Predictor::cost`]) of the best fit at
    /// each candidate latency.
    pub latency_costs: Vec<(u32, f64)>,
    /// RMS rate prediction error on the held-out segments, rad/s, with the starting model.
    pub held_out_before: f64,
    /// The same with the fitted model.
    pub held_out_after: f64,
    /// Segments fitted on and held out.
    pub segments: (usize, usize),
    /// Cost evaluations spent.
    pub evaluations: u64,
}

struct Problem<'a> {
    predictor: &'a Predictor,
    base: &'a Model,
    params: &'a [Param],
    latency: u32,
    segs: std::ops::Range<usize>,
    count: &'a std::sync::atomic::AtomicU64,
}

impl CostFunction for Problem<'_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, z: &Vec<f64>) -> Result<f64, ArgminError> {
        self.count
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let m = model_at(self.base, self.params, z, self.latency);
        Ok(self.predictor.cost(&m, self.segs.clone()))
    }
}

fn nelder_mead(
    problem: Problem<'_>,
    start: &[f64],
    step: f64,
    iters: u64,
) -> anyhow::Result<(Vec<f64>, f64)> {
    let n = start.len();
    let mut simplex = vec![start.to_vec()];
    for i in 0..n {
        let mut v = start.to_vec();
        v[i] += step;
        simplex.push(v);
    }
    let solver = NelderMead::new(simplex)
        .with_sd_tolerance(1e-12)
        .map_err(|e| anyhow::anyhow!("setting up Nelder–Mead: {e}"))?;
    let res = Executor::new(problem, solver)
        .configure(|s| s.max_iters(iters))
        .run()
        .map_err(|e| anyhow::anyhow!("Nelder–Mead: {e}"))?;
    let state = res.state();
    let best = state
        .best_param
        .clone()
        .context("Nelder–Mead returned no parameters")?;
    Ok((best, state.best_cost))
}

/// Fits `params` (and the latency, from `latencies`) of `base` to `predictor`'s log: the first
/// 80 % of the segments are fitted, the last 20 % held out.
pub fn fit(
    predictor: &Predictor,
    base: &Model,
    params: &[Param],
    latencies: std::ops::RangeInclusive<u32>,
) -> anyhow::Result<Fit> {
    let n = predictor.segments();
    if n < 20 {
        bail!(
            "only {n} usable segments of {HORIZON} ticks: a fit needs at least 20 (about {:.0} s of balancing)",
            20.0 * HORIZON as f64 * f64::from(predictor.dt())
        );
    }
    let train = 0..n * 4 / 5;
    let held = n * 4 / 5..n;
    let count = std::sync::atomic::AtomicU64::new(0);
    let problem = |latency| Problem {
        predictor,
        base,
        params,
        latency,
        segs: train.clone(),
        count: &count,
    };
    let zero = vec![0.0; params.len()];
    // A coarse fit at each latency picks it; the best is refined from there.
    let mut latency_costs = Vec::new();
    let mut best: Option<(u32, Vec<f64>, f64)> = None;
    for lat in latencies {
        let (z, c) = if params.is_empty() {
            let m = model_at(base, params, &[], lat);
            (Vec::new(), predictor.cost(&m, train.clone()))
        } else {
            nelder_mead(problem(lat), &zero, 0.2, 150)?
        };
        latency_costs.push((lat, c));
        if best.as_ref().is_none_or(|b| c < b.2) {
            best = Some((lat, z, c));
        }
    }
    let (latency, mut z, mut cost) = best.context("no latency to try")?;
    if !params.is_empty() {
        for step in [0.1, 0.03] {
            let (z2, c2) = nelder_mead(problem(latency), &z, step, 300)?;
            if c2 <= cost {
                z = z2;
                cost = c2;
            }
        }
        if let Some(e) = latency_costs.iter_mut().find(|e| e.0 == latency) {
            e.1 = cost;
        }
    }
    if !cost.is_finite() {
        bail!("no parameters make the model follow this log (every candidate diverged)");
    }
    let fitted = model_at(base, params, &z, latency);
    let sigmas = sandwich_sigmas(predictor, base, params, &z, latency, train.clone())?;
    let mut model = fitted.clone();
    let mut estimates = Vec::new();
    for (i, p) in params.iter().enumerate() {
        let value = p.value(&fitted);
        let sigma_stat = sigmas[i] * p.slope(&fitted);
        let sigma = if *p == Param::PitchOffset {
            sigma_stat
        } else {
            sigma_stat.hypot(p.model_error() * value.abs())
        };
        // Whether the log determines it: its statistical σ (the model's own error is there
        // whatever the log).
        let identified = sigma.is_finite()
            && if *p == Param::PitchOffset {
                sigma < MAX_OFFSET_SIGMA_DEG
            } else {
                sigma_stat < MAX_RELATIVE_SIGMA * value.abs()
            };
        if !identified {
            // Never present as fitted what the data does not carry: the start value stands.
            p.apply(base, 0.0, &mut model);
        }
        estimates.push(Estimate {
            param: *p,
            start: p.value(base),
            value,
            sigma,
            sigma_stat,
            identified,
        });
    }
    let rms = |m: &Model| predictor.rate_rms(m, held.clone());
    Ok(Fit {
        held_out_before: rms(base),
        held_out_after: rms(&model),
        model,
        estimates,
        latency_costs,
        segments: (train.len(), held.len()),
        evaluations: count.into_inner(),
    })
}

/// σ of each coordinate `z` at the fit (cluster-robust over segments); infinite where the
/// residuals do not depend on it.
fn sandwich_sigmas(
    predictor: &Predictor,
    base: &Model,
    params: &[Param],
    z: &[f64],
    latency: u32,
    segs: std::ops::Range<usize>,
) -> anyhow::Result<Vec<f64>> {
    let k = params.len();
    if k == 0 {
        return Ok(Vec::new());
    }
    let residuals = |z: &[f64]| -> anyhow::Result<Vec<f64>> {
        let mut r = Vec::new();
        predictor
            .residuals(&model_at(base, params, z, latency), segs.clone(), &mut r)
            .context("the fitted model cannot be run")?;
        Ok(r)
    };
    let r0 = residuals(z)?;
    let n = r0.len();
    let h = 1e-3;
    let mut jac = DMatrix::<f64>::zeros(n, k);
    for j in 0..k {
        let (mut up, mut down) = (z.to_vec(), z.to_vec());
        up[j] += h;
        down[j] -= h;
        let (ru, rd) = (residuals(&up)?, residuals(&down)?);
        for i in 0..n {
            jac[(i, j)] = (ru[i] - rd[i]) / (2.0 * h);
        }
    }
    let a = jac.transpose() * &jac;
    let mut b = DMatrix::<f64>::zeros(k, k);
    let per_segment = HORIZON * PER_TICK;
    for s in 0..n / per_segment {
        let rows = s * per_segment..(s + 1) * per_segment;
        let js = jac.rows(rows.start, per_segment);
        let rs = DVector::from_column_slice(&r0[rows]);
        let g = js.transpose() * rs;
        b += &g * g.transpose();
    }
    let Some(a_inv) = a.clone().try_inverse() else {
        return Ok(vec![f64::INFINITY; k]);
    };
    // A near-singular A (a parameter the residuals barely see, or two that trade off) shows as
    // huge variances; a relative condition check catches exact trade-offs too.
    let eig = a.clone().symmetric_eigenvalues();
    let (lo, hi) = eig.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), e| {
        (lo.min(*e), hi.max(*e))
    });
    if lo.is_nan() || lo <= hi * 1e-12 {
        return Ok(vec![f64::INFINITY; k]);
    }
    let cov = &a_inv * b * &a_inv;
    Ok((0..k).map(|i| cov[(i, i)].max(0.0).sqrt()).collect())
}
