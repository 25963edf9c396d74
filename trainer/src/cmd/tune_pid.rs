//! `epersist tune-pid`: the shipped PID cascade's gains by search in simulation, instead of the
//! paper's trial and error.
//!
//! The cost of a gain set is its mean over randomised episodes (common to every candidate, so
//! candidates are compared on the same robots, sensors and starts; with several `--scenario`s,
//! the mean of each scenario's mean) of
//!
//! ```text
//! ITAE/(T²/2)/0.02 rad + overshoot/2° + w·|drift|/0.2 m + effort/0.25 + smoothness/0.05
//!     + 10·(unfinished fraction)
//! ```
//!
//! (`w` is `--drift-weight`, 1 by default.)
//!
//! ITAE = ∫ t·|θ| dt penalises slow settling and lingering tilt, but hardly a swing past upright
//! early in the episode: the overshoot term (the `eval` metric) does. Each term is scaled by what
//! is "acceptable" (0.02 rad mean tilt, 2° overshoot, 0.2 m drift — the shipped gains drift 0.18 m
//! on their own robot —, a quarter of full effort, 5 % output change per step), and a fall costs
//! 10 times the fraction of the episode it cut off, so any candidate that stays up beats one that
//! falls. Without the overshoot term and with 0.5 m drift, gains tuned on a small-dead-zone
//! robot swung 2.05° past upright from a tilt against the shipped gains' 0.97° (the guide's sysid chapter, "Fit
//! the simulator to your robot", "A robot whose motors start sooner"). The search works in
//! log-gain space: a seeded random search over wide ranges, then a (1+1) evolution strategy
//! with the 1/5th success rule around the best.
//!
//! The cost weighs the measures against each other, so the gains it finds may trade one of
//! them for the rest. `--no-regression` ranks candidates first by how far they fall short of
//! the starting gains (run on the loop those were tuned on, on this robot, on the same
//! episodes) on their worst `eval` measure ([`epersist_evaluation::shortfall`]), then by cost: what a user
//! who retunes a robot that works wants, no measure worse than before.

use std::path::{Path, PathBuf};

use anyhow::Context;
use rand::{RngExt, SeedableRng};
use serde::Serialize;

use epersist_config::train::{EnvName, TrainConfig};
use epersist_control::controllers::{
    ControlConfig, Controller, PidConfig, PidController, TuneSettings, TunedLoop,
};
use epersist_evaluation::envs::{Scenario, SimEnv, WithEnv, with_env_loop};
use epersist_evaluation::episodes::{EpisodeResult, EpisodeSpec, Keep, run_controlled};
use epersist_evaluation::shortfall::Measures;
use epersist_firmware::LoopConfig;
use epersist_robot::RobotEnvConfig;

/// Tuning episodes start here, disjoint from training, `best` selection and `eval` seeds.
pub const TUNE_SEED_OFFSET: u64 = 3_000_000;

/// Arguments of `epersist tune-pid`.
#[derive(Debug, Clone, clap::Args)]
pub struct TuneArgs {
    /// Seed of the search and of its episode set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Randomised episodes each candidate is scored on.
    #[arg(long, default_value_t = 24, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub episodes: u32,
    /// Candidates drawn at random before the local search.
    #[arg(long, default_value_t = 60, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub random: u32,
    /// Local-search candidates after the random ones.
    #[arg(long, default_value_t = 150, value_parser = clap::value_parser!(u32).range(0..=100_000))]
    pub local: u32,
    /// Environment to tune on (default: the configuration's, else twsbr).
    #[arg(long, value_enum)]
    pub env: Option<EnvName>,
    /// Where to write the control file with the tuned gains (an existing file is not
    /// overwritten).
    #[arg(long, value_name = "FILE", default_value = "runs/tuned-pid.toml")]
    pub out: PathBuf,
    /// Start the search from this control file's gains (default: the shipped ones).
    #[arg(long, value_name = "FILE")]
    pub control: Option<PathBuf>,
    /// Tune on this configuration's robot (e.g. the robot file `sysid` wrote) instead of the
    /// defaults.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Change one setting of the configuration tuned on, e.g. `sim.robot.KEY=VALUE`
    /// (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Score every candidate on each of these `eval` scenarios, the cost averaged over them
    /// (repeatable; default `tilt10`, what the shipped gains were tuned on): e.g. `--scenario
    /// tilt10 --scenario track` for gains that must also follow speed commands.
    #[arg(long = "scenario", value_enum, value_name = "SCENARIO")]
    pub scenarios: Vec<Scenario>,
    /// Keep to gains at least as good as the starting ones (`--control`, else the shipped
    /// gains, run on the loop they were tuned on) on every `eval` measure of every scored
    /// scenario's tuning episodes; the lowest cost among those. Without any, the gains that
    /// fall least short, and the measures they lose are printed. The measures of episodes that
    /// fell end with the fall, as in `eval`: on a scenario the start falls on in every tuning
    /// episode (the shipped gains on `track`) only the upright and settled rates are held, as
    /// staying up longer would count more oscillations and drift than the falls had.
    #[arg(long)]
    pub no_regression: bool,
    /// Search the loop's estimator time constant (`sim.estimator_time_constant_scale`, over
    /// 0.3–3 × the model's at random, then locally) beside the gains. The control file's
    /// `[tuned_on]` records it; train the policy with the `--set` printed, so both controllers
    /// run one loop.
    #[arg(long)]
    pub search_estimator: bool,
    /// How much the cost weighs drift: its term is this × |drift| / 0.2 m (1: the shipped
    /// gains' cost). Raise it for gains that hold their place, e.g. to compare smoothness with
    /// LQR's at equal position holding.
    #[arg(long, default_value_t = 1.0, value_parser = drift_weight)]
    pub drift_weight: f64,
    /// Length of the tuning episodes, s (default: the training configuration's, 10 s, raised
    /// to a scenario's own length where it needs one; given, it must be at least that); drift
    /// grows with it, so gains meant to hold their place over `eval --duration 30` are best
    /// tuned on as long.
    #[arg(long)]
    pub duration: Option<f32>,
}

/// A `--drift-weight`: finite, in [0, 1000].
fn drift_weight(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if (0.0..=1000.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("`{s}`: a weight in [0, 1000]"))
    }
}

/// The searched gains in log space, with their ranges for the random phase.
const RANGES: [(f32, f32); 5] = [
    (0.5, 60.0),   // kp per rad
    (0.01, 60.0),  // ki per rad·s
    (0.005, 2.0),  // kd per rad/s
    (0.005, 2.0),  // speed, rad per m/s
    (0.0005, 1.0), // position, rad per m
];

/// A search point: the log gains and the log of the estimator's time-constant scale.
type Candidate = ([f32; 5], f32);

/// The estimator scales `--search-estimator` draws from at random (log-uniform).
const ESTIMATOR_SCALE_RANGE: (f32, f32) = (0.3, 3.0);

/// A searched log scale as a valid `sim.estimator_time_constant_scale`.
fn estimator_scale(ln_scale: f32) -> f32 {
    let range = epersist_config::ranges::rule("sim.estimator_time_constant_scale")
        .expect("the validation table bounds the estimator's scale");
    ln_scale.exp().clamp(range.lo as f32, range.hi as f32)
}

fn to_pid(x: &[f32; 5], max_lean_deg: f32) -> PidConfig {
    let g = x.map(f32::exp);
    PidConfig {
        kp: g[0],
        ki: g[1],
        kd: g[2],
        speed: g[3],
        position: g[4],
        max_lean_deg,
    }
}

fn from_pid(p: &PidConfig) -> [f32; 5] {
    [p.kp, p.ki, p.kd, p.speed, p.position].map(|v| v.max(1e-6).ln())
}

/// The cost of one episode (see the module docs), its drift term weighted `drift_weight`.
pub fn episode_cost(r: &EpisodeResult, max_len: u32, drift_weight: f64) -> f64 {
    let tr = r.trace.as_ref();
    let (itae, horizon) = match tr {
        Some(t) => {
            let dt = t.t.get(1).copied().unwrap_or(0.0);
            let itae: f64 =
                t.t.iter()
                    .zip(&t.pitch_deg)
                    .map(|(t, p)| t * p.to_radians().abs() * dt)
                    .sum();
            (itae, dt * f64::from(max_len))
        }
        None => (0.0, 1.0),
    };
    let unfinished = if r.terminated {
        1.0 - f64::from(r.len) / f64::from(max_len.max(1))
    } else {
        0.0
    };
    itae / (horizon * horizon / 2.0).max(1e-9) / 0.02
        + r.metrics.overshoot_deg / 2.0
        + drift_weight * r.drift_m / 0.2
        + r.metrics.effort / 0.25
        + r.metrics.smoothness / 0.05
        + 10.0 * unfinished
}

/// A tuning result.
#[derive(Debug, Clone, Serialize)]
pub struct TuneReport {
    /// The gains found.
    pub pid: PidConfig,
    /// Mean cost on the tuning episodes.
    pub cost: f64,
    /// Fraction of tuning episodes kept upright.
    pub success_rate: f64,
    /// Candidates evaluated.
    pub candidates: u32,
    /// The control file written.
    pub out: String,
    /// With `--no-regression`: each measure on which the gains found are worse than the
    /// starting ones on the tuning episodes (empty: none).
    pub regressions: Vec<String>,
    /// The loop's estimator time-constant scale the gains were tuned with (searched with
    /// `--search-estimator`, else the configuration's).
    pub estimator_time_constant_scale: f32,
}

/// A candidate's score over the scored scenarios.
#[derive(Debug, Clone, Default)]
struct Score {
    /// Mean cost (see the module docs).
    cost: f64,
    /// With `--no-regression`: the worst shortfall against the starting gains, else 0.
    shortfall: f64,
    /// The `eval` measures on each scenario, in the order scored.
    measures: Vec<Measures>,
}

impl Score {
    /// Fraction of the tuning episodes kept upright (the scenarios' mean).
    fn upright(&self) -> f64 {
        let n = self.measures.len() as f64;
        self.measures.iter().map(|m| m.success_rate / n).sum()
    }

    /// The worst shortfall on any scenario against `base`'s measures.
    fn shortfall_against(&self, base: &Self) -> f64 {
        self.measures
            .iter()
            .zip(&base.measures)
            .map(|(m, b)| m.shortfall(b))
            .fold(0.0, f64::max)
    }

    /// Orders candidates: the smaller shortfall first, then the lower cost.
    fn rank(&self, other: &Self) -> std::cmp::Ordering {
        self.shortfall
            .total_cmp(&other.shortfall)
            .then(self.cost.total_cmp(&other.cost))
    }
}

struct Scorer<'a> {
    candidates: &'a [PidConfig],
    seeds: &'a [u64],
    scenario: Scenario,
    drift_weight: f64,
}

/// What one candidate scored on one scenario: its cost and the `eval` measures.
type Scored = (f64, Measures);

impl WithEnv for Scorer<'_> {
    type Output = Vec<Scored>;
    fn run<E: SimEnv, F: Fn() -> E + Sync>(self, make: F) -> anyhow::Result<Self::Output> {
        let proto = make();
        let sim = proto
            .robot()
            .context("tune-pid needs a robot environment (twsbr, wheeled)")?
            .clone();
        let max_len = sim.decisions_per_episode();
        let mut out = Vec::with_capacity(self.candidates.len());
        for c in self.candidates {
            let ctl = PidController::new(c.gains(), &sim)?;
            let n = self.seeds.len();
            // Every episode's trace is kept: the cost needs the whole pitch history.
            let results = run_controlled(
                &make,
                || Box::new(ctl.clone()) as Box<dyn Controller>,
                EpisodeSpec {
                    seeds: self.seeds,
                    scenario: Some(self.scenario),
                    keep: Keep::All,
                },
            )?;
            let cost = results
                .iter()
                .map(|r| episode_cost(r, max_len, self.drift_weight))
                .sum::<f64>()
                / n as f64;
            out.push((cost, Measures::of(&results)));
        }
        Ok(out)
    }
}

/// Runs the search, prints the gains and writes the control file.
pub fn tune(args: &TuneArgs) -> anyhow::Result<TuneReport> {
    super::check_new_file(&args.out, COMMAND, WHAT)?;
    let mut control = match &args.control {
        Some(p) => ControlConfig::load(p)?,
        None => ControlConfig::default(),
    };
    let cfg = epersist_config::train::resolve(
        args.config.as_deref(),
        &args.sets,
        args.env,
        EnvName::Twsbr,
    )?;
    let env = cfg.env;
    if !matches!(env, EnvName::Twsbr | EnvName::Wheeled) {
        anyhow::bail!("tune-pid needs a robot environment (twsbr, wheeled)");
    }
    let mut cfg = cfg;
    if let Some(d) = args.duration {
        cfg.sim.episode_seconds = d;
        cfg.validate().context("--duration")?;
    }
    let seeds: Vec<u64> = (0..u64::from(args.episodes))
        .map(|i| TUNE_SEED_OFFSET + args.seed * 10_000 + i)
        .collect();
    let lean = control.pid.max_lean_deg;
    let scenarios = if args.scenarios.is_empty() {
        vec![Scenario::Tilt10]
    } else {
        args.scenarios.clone()
    };
    // Each scenario on its own episode length: the speed track needs its whole command, a
    // path its time to be driven.
    let mut sims: Vec<(Scenario, RobotEnvConfig)> = Vec::new();
    for &sc in &scenarios {
        let mut sim = cfg.sim.clone();
        sim.episode_seconds =
            crate::cmd::eval::scenario_seconds(sc, sim.episode_seconds, args.duration.is_some())?;
        if let Some(why) = sc.ends_too_soon(sim.episode_seconds) {
            anyhow::bail!("{why} (sim.episode_seconds): nothing to tune on");
        }
        sims.push((sc, sim));
    }
    // The search's result must not be lost to an unwritable --out: checked before it, once
    // everything else has been.
    super::ensure_out_dir(&args.out, COMMAND)?;
    let score_on = |candidates: &[PidConfig],
                    scale: Option<f32>,
                    contract: &dyn Fn(&RobotEnvConfig) -> anyhow::Result<Option<LoopConfig>>|
     -> anyhow::Result<Vec<Score>> {
        let mut total: Vec<Score> = vec![Score::default(); candidates.len()];
        for (scenario, sim) in &sims {
            let mut sim = sim.clone();
            if let Some(scale) = scale {
                sim.estimator_time_constant_scale = scale;
            }
            let scored = with_env_loop(
                env,
                &sim,
                contract(&sim)?,
                Scorer {
                    candidates,
                    seeds: &seeds,
                    scenario: *scenario,
                    drift_weight: args.drift_weight,
                },
            )?;
            for (t, s) in total.iter_mut().zip(scored) {
                t.cost += s.0 / sims.len() as f64;
                t.measures.push(s.1);
            }
        }
        Ok(total)
    };
    // The starting gains on the loop they were tuned on (the defaults', for the shipped ones):
    // what `--no-regression` holds every candidate to, on this robot and these episodes.
    let baseline = if args.no_regression {
        let start = control
            .tuned_on
            .unwrap_or_else(|| TunedLoop::of(&TrainConfig::defaults_for(env).sim));
        // The start as the search holds it (log gains, exact to an ulp): candidate 0 is then
        // the same controller, which falls short of itself by exactly nothing on one loop.
        let pid = to_pid(&from_pid(&control.pid), lean);
        let gains = pid.gains();
        let origin = args.control.as_ref().map_or_else(
            || "the shipped gains on the defaults' loop".to_string(),
            |p| format!("control file {}", p.display()),
        );
        let run = score_on(&[pid], None, &|sim| {
            start
                .loop_config(sim, gains)
                .map(Some)
                .with_context(|| format!("the start of --no-regression ({origin})"))
        })?;
        run.into_iter().next()
    } else {
        None
    };
    // A candidate: log gains, and (with --search-estimator) the log of its estimator scale.
    let score = |xs: &[Candidate]| -> anyhow::Result<Vec<Score>> {
        let mut scores = if args.search_estimator {
            // Each candidate on its own loop.
            let mut v = Vec::with_capacity(xs.len());
            for (x, ln_scale) in xs {
                let scale = Some(estimator_scale(*ln_scale));
                v.extend(score_on(&[to_pid(x, lean)], scale, &|_| Ok(None))?);
            }
            v
        } else {
            let candidates: Vec<PidConfig> = xs.iter().map(|(x, _)| to_pid(x, lean)).collect();
            score_on(&candidates, None, &|_| Ok(None))?
        };
        if let Some(base) = &baseline {
            for s in &mut scores {
                s.shortfall = s.shortfall_against(base);
            }
        }
        Ok(scores)
    };
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(args.seed);
    let start_scale = cfg.sim.estimator_time_constant_scale.ln();
    let mut pool: Vec<Candidate> = vec![(from_pid(&control.pid), start_scale)];
    for _ in 0..args.random {
        let x = std::array::from_fn(|j| {
            let (lo, hi) = RANGES[j];
            rng.random_range(lo.ln()..=hi.ln())
        });
        // Drawn only when searched, so the plain search's stream is what it was.
        let ln_scale = if args.search_estimator {
            let (lo, hi) = ESTIMATOR_SCALE_RANGE;
            rng.random_range(lo.ln()..=hi.ln())
        } else {
            start_scale
        };
        pool.push((x, ln_scale));
    }
    let scores = score(&pool)?;
    let (best, mut best_score) = pool
        .iter()
        .zip(scores)
        .min_by(|a, b| a.1.rank(&b.1))
        .context("no candidates")?;
    let mut best = *best;
    let mut sigma = 0.5f32;
    let mut evaluated = pool.len() as u32;
    // (1+1)-ES in batches of two (one per core) with the 1/5th success rule.
    let mut left = args.local;
    while left > 0 {
        let batch = left.min(2);
        let xs: Vec<Candidate> = (0..batch)
            .map(|_| {
                let x = std::array::from_fn(|j| {
                    let z: f32 = rng.sample(rand_distr::StandardNormal);
                    best.0[j] + sigma * z
                });
                let ln_scale = if args.search_estimator {
                    let z: f32 = rng.sample(rand_distr::StandardNormal);
                    best.1 + sigma * z
                } else {
                    best.1
                };
                (x, ln_scale)
            })
            .collect();
        let s = score(&xs)?;
        evaluated += batch;
        left -= batch;
        let mut improved = false;
        for (x, sc) in xs.iter().zip(s) {
            if sc.rank(&best_score).is_lt() {
                best = *x;
                best_score = sc;
                improved = true;
            }
        }
        sigma *= if improved { 1.5 } else { 0.9 };
        sigma = sigma.clamp(0.02, 2.0);
    }
    control.pid = to_pid(&best.0, lean);
    let mut tuned_sim = cfg.sim.clone();
    if args.search_estimator {
        tuned_sim.estimator_time_constant_scale = estimator_scale(best.1);
    }
    control.tuned_on = Some(TunedLoop::of(&tuned_sim));
    control.tuned_with = Some(TuneSettings {
        env: cfg.env,
        seed: args.seed,
        episodes: args.episodes,
        random: args.random,
        local: args.local,
        scenarios: scenarios.iter().map(|sc| sc.name().to_string()).collect(),
        drift_weight: args.drift_weight,
        duration: args.duration,
        no_regression: args.no_regression,
        search_estimator: args.search_estimator,
        config: args.config.as_ref().map(|p| p.display().to_string()),
        control: args.control.as_ref().map(|p| p.display().to_string()),
        sets: args.sets.clone(),
    });
    let p = control.pid;
    // Printed before the file is written, so a write that fails does not lose them.
    let scored: Vec<&str> = scenarios.iter().map(|sc| sc.name()).collect();
    println!(
        "tuned on {} episodes of each of {} ({} candidates): kp={:.4} ki={:.4} kd={:.4} speed={:.4} position={:.5} max_lean_deg={}",
        args.episodes,
        scored.join(", "),
        evaluated,
        p.kp,
        p.ki,
        p.kd,
        p.speed,
        p.position,
        p.max_lean_deg
    );
    println!(
        "cost {:.4}, upright in {:.1}% of the tuning episodes",
        best_score.cost,
        100.0 * best_score.upright()
    );
    if args.search_estimator {
        println!(
            "estimator time constant: {:.4} × the model's ({:.4} s); train the policy with --set sim.estimator_time_constant_scale={:.4} so both run this loop",
            tuned_sim.estimator_time_constant_scale,
            control.tuned_on.map_or(0.0, |t| t.estimator.time_constant),
            tuned_sim.estimator_time_constant_scale
        );
    }
    let mut regressions = Vec::new();
    if let Some(base) = &baseline {
        for ((scenario, _), (m, b)) in sims
            .iter()
            .zip(best_score.measures.iter().zip(&base.measures))
        {
            for s in m.shortfalls(b) {
                regressions.push(format!("{} {s}", scenario.name()));
            }
        }
        if regressions.is_empty() {
            println!(
                "no regression: at least as good as the starting gains (on the loop they were tuned on) on every measure of every scenario's tuning episodes"
            );
        } else {
            println!(
                "no gains found at least as good as the starting ones on every measure; the closest fall short on: {}",
                regressions.join("; ")
            );
        }
    }
    if best_score.upright() == 0.0 {
        anyhow::bail!(
            "no candidate kept the robot up in any tuning episode, so no control file was written: widen the search (--random, --local), or check that the cascade can balance this robot (--config, --set)"
        );
    }
    write_control(&args.out, &control)?;
    println!(
        "control file: {} (use with `epersist eval --control {}`)",
        args.out.display(),
        args.out.display()
    );
    Ok(TuneReport {
        pid: p,
        cost: best_score.cost,
        success_rate: best_score.upright(),
        candidates: evaluated,
        regressions,
        estimator_time_constant_scale: tuned_sim.estimator_time_constant_scale,
        out: args.out.display().to_string(),
    })
}

/// Writes the control file into the directory `ensure_out_dir` made before the search.
fn write_control(path: &Path, c: &ControlConfig) -> anyhow::Result<()> {
    let text = format!(
        "# Written by `epersist tune-pid`; load with `--control {}`.\n{}",
        path.display(),
        toml::to_string_pretty(c)?
    );
    epersist_checkpoint::atomic::write_new_atomic(path, text.as_bytes())
        .map_err(|e| super::no_clobber_error(path, e, COMMAND, WHAT))
}

/// How the no-overwrite refusal names this command and its output.
const COMMAND: &str = "tune-pid";
const WHAT: &str = "control file";

#[cfg(test)]
mod tests {
    use super::*;
    use epersist_evaluation::metrics::EpisodeMetrics;

    fn result(overshoot_deg: f64, drift_m: f64, len: u32, terminated: bool) -> EpisodeResult {
        EpisodeResult {
            seed: 0,
            ret: 0.0,
            len,
            terminated,
            drift_m,
            metrics: EpisodeMetrics {
                settling_time_s: Some(0.1),
                overshoot_deg,
                rms_pitch_deg: Some(0.0),
                ..EpisodeMetrics::EMPTY
            },
            path: None,
            metrics_seconds: 10.0,
            trace: None,
        }
    }

    #[test]
    fn a_smaller_shortfall_outranks_a_lower_cost() {
        let score = |shortfall: f64, cost: f64| Score {
            cost,
            shortfall,
            measures: Vec::new(),
        };
        use std::cmp::Ordering::*;
        assert_eq!(score(0.0, 5.0).rank(&score(0.1, 1.0)), Less);
        assert_eq!(score(0.0, 1.0).rank(&score(0.0, 2.0)), Less);
        // Without --no-regression every shortfall is 0: the cost alone ranks, as before.
        assert_eq!(score(0.0, 2.0).rank(&score(0.0, 1.0)), Greater);
    }

    #[test]
    fn a_swing_past_upright_drift_and_a_fall_each_cost_their_scale() {
        let calm = episode_cost(&result(0.0, 0.0, 1000, false), 1000, 1.0);
        assert_eq!(calm, 0.0);
        // 2° past upright and 0.2 m of drift are each one "acceptable" unit.
        let swung = episode_cost(&result(2.0, 0.0, 1000, false), 1000, 1.0);
        assert!((swung - 1.0).abs() < 1e-12, "{swung}");
        let drifted = episode_cost(&result(0.0, 0.2, 1000, false), 1000, 1.0);
        assert!((drifted - 1.0).abs() < 1e-12, "{drifted}");
        // A fall halfway through costs five units.
        let fell = episode_cost(&result(0.0, 0.0, 500, true), 1000, 1.0);
        assert!((fell - 5.0).abs() < 1e-12, "{fell}");
        // A weight is a finite number in [0, 1000].
        assert!(drift_weight("5").is_ok() && drift_weight("0").is_ok());
        for bad in ["-1", "NaN", "inf", "1e9", "x"] {
            assert!(drift_weight(bad).is_err(), "{bad}");
        }
        // A drift weight scales the drift term alone.
        let weighted = episode_cost(&result(2.0, 0.2, 1000, false), 1000, 10.0);
        assert!((weighted - 11.0).abs() < 1e-12, "{weighted}");
    }
}
