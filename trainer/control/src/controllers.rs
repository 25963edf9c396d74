//! Controllers `eval` drives on the same episodes: the shipped PID cascade, the paper's PID gains,
//! LQR, and trained policies. All of them run through the firmware's own control loop, which the
//! robot environment steps: the cascades are that loop's [`Balance`] deciding by itself; LQR and
//! policies give it their action, computed from what the firmware computes (its observation and
//! its speed estimator), never the simulator's truth.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use epersist_checkpoint::{Checkpoint, Policy};
#[cfg(doc)]
use epersist_firmware::SpeedEstimator;
use epersist_firmware::{Balance, BalanceGains, PidGains};
use epersist_robot::loop_config::estimator_config;
use epersist_robot::wheeled::linearize;
use epersist_robot::{RobotEnvConfig, RobotParams};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::lqr::Lqr;

/// Something that turns an observation into an action, with memory between steps.
pub trait Controller: Send {
    /// Forgets everything from the previous episode.
    fn reset(&mut self);
    /// Gains for the firmware loop's own PID cascade, for controllers that are that cascade:
    /// the environment's loop then decides by itself and [`Self::act`] is not called.
    fn cascade(&self) -> Option<BalanceGains> {
        None
    }
    /// The action for `obs`, with the firmware loop's `[speed, position]` estimate (robot
    /// environments).
    fn act(&mut self, obs: &[f32], estimate: Option<[f32; 2]>, action: &mut [f32]);
}

/// The shipped PID cascade's gains (`[pid]` in a control file); the output is the controller
/// output in [−1, 1], pitch in radians.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PidConfig {
    /// Pitch loop Kp, per rad.
    pub kp: f32,
    /// Pitch loop Ki, per rad·s.
    pub ki: f32,
    /// Pitch loop Kd, per rad/s.
    pub kd: f32,
    /// Outer loop: pitch setpoint per m/s of estimated speed, rad·s/m.
    pub speed: f32,
    /// Outer loop: pitch setpoint per m of estimated position, rad/m.
    pub position: f32,
    /// Largest pitch setpoint of the outer loop, degrees.
    pub max_lean_deg: f32,
}

impl Default for PidConfig {
    /// The gains `epersist tune-pid --seed 0` found on the simulator of issue 6 (24 randomised
    /// ±10° episodes, 211 candidates, started from kp 6, ki 2, kd 0.25, speed 0.15, position
    /// 0.05; the guide's control chapter). The position gain went to almost nothing: the
    /// position estimate integrates the speed estimate's model error, so holding it costs more
    /// than it saves.
    fn default() -> Self {
        let g = epersist_firmware::defaults::SHIPPED_GAINS;
        Self {
            kp: g.pitch.kp,
            ki: g.pitch.ki,
            kd: g.pitch.kd,
            speed: g.speed,
            position: g.position,
            max_lean_deg: g.max_lean.to_degrees(),
        }
    }
}

impl PidConfig {
    /// The firmware gains.
    pub fn gains(&self) -> BalanceGains {
        BalanceGains {
            pitch: PidGains {
                kp: self.kp,
                ki: self.ki,
                kd: self.kd,
            },
            speed: self.speed,
            position: self.position,
            max_lean: self.max_lean_deg.to_radians(),
        }
    }
}

/// The paper's gains (Kp 1970, Ki 21950, Kd 19.5), read as: error in radians, output in 8-bit
/// PWM counts (±255 full scale), sampled at our decision period; no outer loop, as in the paper.
pub const PAPER_PID: PidGains = PidGains {
    kp: 1970.0 / 255.0,
    ki: 21950.0 / 255.0,
    kd: 19.5 / 255.0,
};

/// LQR weights (`[lqr]` in a control file) on the state `[θ, θ̇, p, ṗ]` and the output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LqrConfig {
    /// Diagonal of Q for `[θ (rad), θ̇ (rad/s), p (m), ṗ (m/s)]`.
    pub q: [f64; 4],
    /// R, the weight of the output u ∈ [−1, 1].
    pub r: f64,
}

impl Default for LqrConfig {
    /// Bryson's rule: 1/(largest acceptable value)² with 0.1 rad, 1 rad/s, 0.3 m, 0.3 m/s, u 1.
    fn default() -> Self {
        Self {
            q: [100.0, 1.0, 11.0, 11.0],
            r: 1.0,
        }
    }
}

/// A control file: the shipped PID gains and the LQR weights.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlConfig {
    /// The shipped PID cascade.
    pub pid: PidConfig,
    /// The LQR design.
    pub lqr: LqrConfig,
    /// The firmware loop `tune-pid` tuned the gains on (none: the shipped gains, made for the
    /// defaults' loop).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tuned_on: Option<TunedLoop>,
    /// How `tune-pid` searched for the gains (none: not written by `tune-pid`, or by one from
    /// before it was recorded), so a file says how to reproduce it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tuned_with: Option<TuneSettings>,
}

/// The settings of the `tune-pid` run that wrote a control file: its command line's, each
/// with its default filled in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TuneSettings {
    /// The environment tuned on.
    pub env: epersist_config::train::EnvName,
    /// `--seed`: the search's and its episode set's.
    pub seed: u64,
    /// `--episodes`: randomised episodes each candidate was scored on.
    pub episodes: u32,
    /// `--random`: candidates drawn at random.
    pub random: u32,
    /// `--local`: local-search candidates after them.
    pub local: u32,
    /// `--scenario`s scored (their `eval` names).
    pub scenarios: Vec<String>,
    /// `--drift-weight`: the weight of the cost's drift term.
    pub drift_weight: f64,
    /// `--duration`, s (none: the training configuration's episode length).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration: Option<f32>,
    /// `--no-regression`.
    pub no_regression: bool,
    /// `--search-estimator`.
    pub search_estimator: bool,
    /// `--config`: the configuration (robot file) tuned on, as given (none: the defaults).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<String>,
    /// `--control`: the control file the search started from, as given (none: the shipped
    /// gains).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control: Option<String>,
    /// `--set`s on the configuration tuned on, as given.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sets: Vec<String>,
}

/// What of the firmware loop a PID's gains depend on beyond the robot: the dead-zone
/// compensation, the reversal band and the speed estimator's motor model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TunedLoop {
    /// The firmware's dead-zone compensation, duty.
    pub dead_zone_compensation: f32,
    /// The speed estimator's motor model.
    pub estimator: epersist_firmware::SpeedEstimatorConfig,
    /// The loop's reversal band (`sim.reversal_band`; 0, none, is left out of control files).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub reversal_band: f32,
}

/// Whether a band is 0 (left out of control files, which then read as before it existed).
fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

impl TunedLoop {
    /// The loop the robot configuration `sim` builds.
    pub fn of(sim: &RobotEnvConfig) -> Self {
        Self {
            dead_zone_compensation: sim.dead_zone_compensation,
            estimator: estimator_config(sim),
            reversal_band: sim.reversal_band,
        }
    }

    /// The firmware loop of `sim` with `gains`, compensating this dead zone and estimating
    /// speed with this motor model instead of `sim`'s: the loop the gains were tuned on.
    pub fn loop_config(
        &self,
        sim: &RobotEnvConfig,
        gains: BalanceGains,
    ) -> anyhow::Result<epersist_firmware::LoopConfig> {
        let mut c = epersist_robot::loop_config(sim, gains)?;
        c.actuation =
            epersist_firmware::Actuation::new(self.dead_zone_compensation, sim.drive_mode)
                .map_err(|e| anyhow::anyhow!("tuned_on.dead_zone_compensation: {e}"))?
                .with_reversal_band(self.reversal_band)
                .map_err(|e| anyhow::anyhow!("tuned_on.reversal_band: {e}"))?;
        c.estimator = self.estimator;
        c.validate()
            .map_err(|e| anyhow::anyhow!("the loop of tuned_on: {e}"))?;
        Ok(c)
    }
}

impl ControlConfig {
    /// Reads a control file (see `configs/control.toml`); unknown keys are refused.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = epersist_checkpoint::atomic::read_text(path)
            .with_context(|| format!("cannot read control file {}", path.display()))?;
        // `lqr.q` is four weights; TOML arrays of another length would be cut silently.
        let raw: toml::Table =
            toml::from_str(&text).with_context(|| format!("control file {}", path.display()))?;
        if let Some(q) = raw
            .get("lqr")
            .and_then(|l| l.get("q"))
            .and_then(|q| q.as_array())
            && q.len() != 4
        {
            bail!(
                "control file {}: invalid `lqr.q`: must be four weights [θ, θ̇, p, ṗ], got {}",
                path.display(),
                q.len()
            );
        }
        let c: Self = raw
            .try_into()
            .with_context(|| format!("control file {}", path.display()))?;
        c.validate()
            .with_context(|| format!("control file {}", path.display()))?;
        Ok(c)
    }

    /// Checks the values against the validation table ([`epersist_config::ranges`]); the error names the
    /// key.
    pub fn validate(&self) -> anyhow::Result<()> {
        epersist_config::ranges::check(&serde_json::to_value(self)?)?;
        let p = &self.pid;
        for (k, v) in [
            ("pid.kp", p.kp),
            ("pid.ki", p.ki),
            ("pid.kd", p.kd),
            ("pid.speed", p.speed),
            ("pid.position", p.position),
        ] {
            if !v.is_finite() {
                bail!("invalid `{k}`: must be a finite number");
            }
        }
        if !(p.max_lean_deg.is_finite() && (0.0..=45.0).contains(&p.max_lean_deg)) {
            bail!("invalid `pid.max_lean_deg`: must be in [0, 45]");
        }
        if self.lqr.q[0] <= 0.0 || self.lqr.q[0].is_nan() {
            bail!(
                "invalid `lqr.q`: the pitch weight (first) must be positive, or LQR does not balance"
            );
        }
        if !self.lqr.q.iter().all(|v| v.is_finite() && *v >= 0.0) {
            bail!("invalid `lqr.q`: must be four non-negative numbers");
        }
        if !(self.lqr.r.is_finite() && self.lqr.r > 0.0) {
            bail!("invalid `lqr.r`: must be a positive number");
        }
        if let Some(t) = &self.tuned_on {
            epersist_firmware::Actuation::new(t.dead_zone_compensation, Default::default())
                .map_err(|e| anyhow::anyhow!("invalid `tuned_on.dead_zone_compensation`: {e}"))?;
            epersist_firmware::Actuation::default()
                .with_reversal_band(t.reversal_band)
                .map_err(|e| anyhow::anyhow!("invalid `tuned_on.reversal_band`: {e}"))?;
            epersist_firmware::SpeedEstimator::new(
                t.estimator,
                RobotEnvConfig::default().control_dt,
            )
            .map_err(|e| {
                let c = t.estimator;
                anyhow::anyhow!(
                    "invalid `tuned_on.estimator` (full_speed {:?}, wheel_radius {:?}, time_constant {:?}): {e}",
                    c.full_speed,
                    c.wheel_radius,
                    c.time_constant
                )
            })?;
        }
        Ok(())
    }
}

/// A controller named on the command line.
#[derive(Debug, Clone, PartialEq)]
pub enum ControllerSpec {
    /// The shipped PID cascade (`pid`).
    Pid,
    /// The paper's gains on pitch alone (`pid:paper`).
    PaperPid,
    /// LQR on the estimated state (`lqr`).
    Lqr,
    /// A trained policy checkpoint, loaded once when parsed.
    Checkpoint {
        /// The file as given.
        path: PathBuf,
        /// Its content.
        checkpoint: Box<Checkpoint>,
    },
}

impl ControllerSpec {
    /// Parses `pid`, `pid:paper`, `lqr` or a checkpoint path (which must exist and load).
    pub fn parse(s: &str) -> anyhow::Result<Self> {
        Ok(match s {
            "pid" => Self::Pid,
            "pid:paper" => Self::PaperPid,
            "lqr" => Self::Lqr,
            other => {
                let path = PathBuf::from(other);
                match std::fs::metadata(&path) {
                    Ok(m) if m.is_file() => {}
                    Ok(_) => bail!(
                        "controller `{other}` is not a regular file (a directory, a device or a pipe): give pid, pid:paper, lqr or a checkpoint file"
                    ),
                    Err(_) => bail!(
                        "unknown controller `{other}`: expected pid, pid:paper, lqr or a checkpoint file (no such file)"
                    ),
                }
                let checkpoint =
                    Box::new(epersist_config::upgrade::load(&path).context("loading controller")?);
                Self::Checkpoint { path, checkpoint }
            }
        })
    }

    /// The name as given.
    pub fn name(&self) -> String {
        match self {
            Self::Pid => "pid".into(),
            Self::PaperPid => "pid:paper".into(),
            Self::Lqr => "lqr".into(),
            Self::Checkpoint { path, .. } => path.display().to_string(),
        }
    }
}

/// The firmware's PID cascade with `gains`, run by the environment's own loop.
#[derive(Debug, Clone)]
pub struct PidController {
    gains: BalanceGains,
}

impl PidController {
    /// The cascade with `gains` (checked as the firmware checks them, for the nominal robot of
    /// `sim`).
    pub fn new(gains: BalanceGains, sim: &RobotEnvConfig) -> anyhow::Result<Self> {
        Balance::new(gains, estimator_config(sim), sim.decision_seconds())
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(Self { gains })
    }
}

impl Controller for PidController {
    fn reset(&mut self) {}
    fn cascade(&self) -> Option<BalanceGains> {
        Some(self.gains)
    }
    fn act(&mut self, _: &[f32], _: Option<[f32; 2]>, action: &mut [f32]) {
        // Never called: the loop's cascade decides.
        action[0] = 0.0;
    }
}

/// LQR state feedback on `[filtered pitch, gyro rate, estimated position, estimated speed]`,
/// the estimates being the firmware loop's own (the PID cascade's [`SpeedEstimator`]).
#[derive(Debug, Clone)]
pub struct LqrController {
    k: [f32; 4],
}

/// The LQR design for the nominal robot of `sim`, at its decision period.
pub fn design_lqr(params: &RobotParams, dt: f32, weights: &LqrConfig) -> anyhow::Result<Lqr> {
    let (a, b) = linearize(params);
    let a = DMatrix::from_fn(4, 4, |i, j| a[i][j]);
    let b = DMatrix::from_fn(4, 1, |i, _| b[i]);
    let q = DMatrix::from_diagonal(&DVector::from_row_slice(&weights.q));
    let r = DMatrix::from_element(1, 1, weights.r);
    Lqr::design(&a, &b, &q, &r, f64::from(dt)).with_context(|| {
        format!(
            "the LQR weights lqr.q = {:?}, lqr.r = {}",
            weights.q, weights.r
        )
    })
}

impl LqrController {
    /// LQR with `weights` for the nominal robot of `sim`.
    pub fn new(weights: &LqrConfig, sim: &RobotEnvConfig) -> anyhow::Result<Self> {
        let l = design_lqr(&sim.robot, sim.decision_seconds(), weights)?;
        Ok(Self {
            k: std::array::from_fn(|j| l.k[(0, j)] as f32),
        })
    }

    /// The gain `K` (`u = −K·x`).
    pub fn gain(&self) -> [f32; 4] {
        self.k
    }
}

impl Controller for LqrController {
    fn reset(&mut self) {}
    fn act(&mut self, obs: &[f32], estimate: Option<[f32; 2]>, action: &mut [f32]) {
        let [speed, position] = estimate.unwrap_or_default();
        let x = [obs[0], obs[1], position, speed];
        let u = -self.k.iter().zip(x).map(|(k, x)| k * x).sum::<f32>();
        // The loop clamps it too; clamped here so the trace records what was applied.
        action[0] = if u.is_finite() {
            u.clamp(-1.0, 1.0)
        } else {
            0.0
        };
    }
}

/// A trained policy (deterministic action).
#[derive(Debug, Clone)]
pub struct PolicyController(pub Policy);

impl Controller for PolicyController {
    fn reset(&mut self) {}
    fn act(&mut self, obs: &[f32], _: Option<[f32; 2]>, action: &mut [f32]) {
        self.0.act(obs, action);
    }
}

/// Builds a fresh controller; `Send + Sync` so episodes can each clone one.
pub type ControllerFactory = Box<dyn Fn() -> Box<dyn Controller> + Send + Sync>;

/// The factory for `spec` on robot `sim` (None for a non-robot environment, which only
/// checkpoints can control).
pub fn factory(
    spec: &ControllerSpec,
    control: &ControlConfig,
    sim: Option<&RobotEnvConfig>,
) -> anyhow::Result<ControllerFactory> {
    let need_robot = |what: &str| {
        sim.with_context(|| {
            format!("`{what}` controls the robot environments (twsbr, wheeled) only")
        })
    };
    Ok(match spec {
        ControllerSpec::Pid => {
            let c = PidController::new(control.pid.gains(), need_robot("pid")?)?;
            Box::new(move || Box::new(c.clone()))
        }
        ControllerSpec::PaperPid => {
            let gains = BalanceGains {
                pitch: PAPER_PID,
                speed: 0.0,
                position: 0.0,
                max_lean: 0.0,
            };
            let c = PidController::new(gains, need_robot("pid:paper")?)?;
            Box::new(move || Box::new(c.clone()))
        }
        ControllerSpec::Lqr => {
            let c = LqrController::new(&control.lqr, need_robot("lqr")?)?;
            Box::new(move || Box::new(c.clone()))
        }
        ControllerSpec::Checkpoint { path, checkpoint } => {
            let p = Policy::from_checkpoint(checkpoint)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            Box::new(move || Box::new(PolicyController(p.clone())))
        }
    })
}
