//! Deterministic evaluation of a controller on seeded episodes, episodes run in parallel: the
//! robot's scenarios and metrics as hooks of the generic episode loop
//! (`epersist_agent::evaluation::run_episode`, which `evaluate_policy` runs too).

use epersist_agent::evaluation::{EpisodeHooks, run_episode};
use epersist_checkpoint::Policy;
use epersist_env::Step;
use rayon::prelude::*;

use crate::envs::{Scenario, SimEnv};
use crate::metrics::{EpisodeMetrics, Sample, Trace};
use crate::paths::PathMetrics;
use epersist_control::controllers::{Controller, PolicyController};

/// The outcome of one evaluation episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeResult {
    /// The episode's seed.
    pub seed: u64,
    /// Sum of rewards.
    pub ret: f64,
    /// Steps taken.
    pub len: u32,
    /// Ended in a terminal state (fell) rather than by the time limit.
    pub terminated: bool,
    /// Horizontal distance at the end from where the speed command put the robot (its start,
    /// but on the speed track; a path's end in the path scenarios), m: the encoderless robot's
    /// drift.
    pub drift_m: f64,
    /// Settling, overshoot, distance, effort, smoothness.
    pub metrics: EpisodeMetrics,
    /// How the path was followed, in the path scenarios.
    pub path: Option<PathMetrics>,
    /// Seconds the metrics cover (from the disturbance to the end).
    pub metrics_seconds: f64,
    /// The whole trace, for the episodes asked for.
    pub trace: Option<Trace>,
}

/// Summary of a set of episodes.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct EvalSummary {
    /// Episodes run.
    pub episodes: usize,
    /// Mean return.
    pub mean_return: f64,
    /// Fraction of episodes that reached the time limit without terminating.
    pub success_rate: f64,
    /// Mean episode length in steps.
    pub mean_len: f64,
    /// Mean distance from the start at the episode end, m.
    pub mean_drift_m: f64,
    /// Largest distance from the start at an episode end, m.
    pub max_drift_m: f64,
    /// Mean speed RMS error of the episodes with a speed command (`track`), m/s; None without.
    pub speed_rms_error_mps: Option<f64>,
    /// How `best` is chosen: see [`EvalSummary::control_score`].
    pub control_score: f64,
}

/// Scales of the control score's terms, of the order of the classical controllers' figures and
/// the acceptance limits (LQR on the default robot: settling 0.1 s, 1.5 oscillations per s,
/// |Δu| 0.03, |Δduty| 0.14, drift 0.06 m; docs/results/2026-12-24-pid-vs-rl.md), so each term is between 0.3 and
/// 1.5 at LQR's quality and none dominates the others.
pub mod score_scale {
    /// Settling time, s.
    pub const SETTLING_S: f64 = 0.3;
    /// Oscillations per second.
    pub const OSCILLATIONS_PER_S: f64 = 2.0;
    /// Mean |Δu|.
    pub const SMOOTHNESS: f64 = 0.03;
    /// Mean |Δ duty|.
    pub const DUTY_SMOOTHNESS: f64 = 0.1;
    /// Motor reversals per second (LQR on the banded loop: 3.2).
    pub const REVERSALS_PER_S: f64 = 2.0;
    /// Drift, m.
    pub const DRIFT_M: f64 = 0.1;
    /// Speed RMS error under a speed command, m/s (LQR on `track`: 0.073), for the training
    /// evaluation's `track` episodes (`eval.track_episodes`).
    pub const SPEED_ERROR_MPS: f64 = 0.05;
}

impl EvalSummary {
    /// Summarises episode results. The control score, which picks a robot run's `best`, is
    /// `1000 × success rate − mean cost`, the cost summing settling time (the whole episode if
    /// never), oscillations per second, |Δu|, |Δduty|, motor reversals per second and drift,
    /// each over its
    /// [`score_scale`]: upright first, then the metrics the paper and the guide compare
    /// controllers by, none of which the return alone can trade away.
    pub fn of(results: &[EpisodeResult]) -> Self {
        let n = results.len().max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeResult) -> f64| results.iter().map(f).sum::<f64>() / n;
        let success_rate = results.iter().filter(|r| !r.terminated).count() as f64 / n;
        let cost = mean(&|r| {
            use score_scale::*;
            let m = &r.metrics;
            let seconds = r.metrics_seconds.max(1e-9);
            // An episode that never settled counts its whole length.
            m.settling_time_s.unwrap_or(seconds) / SETTLING_S
                + f64::from(m.oscillations) / seconds / OSCILLATIONS_PER_S
                + m.smoothness / SMOOTHNESS
                + m.duty_smoothness / DUTY_SMOOTHNESS
                + m.reversals_per_s / REVERSALS_PER_S
                + r.drift_m / DRIFT_M
        });
        let tracked: Vec<f64> = results
            .iter()
            .filter_map(|r| r.metrics.speed_rms_error_mps)
            .collect();
        Self {
            control_score: 1000.0 * success_rate - cost,
            episodes: results.len(),
            mean_return: mean(&|r| r.ret),
            success_rate,
            mean_len: mean(&|r| f64::from(r.len)),
            mean_drift_m: mean(&|r| r.drift_m),
            max_drift_m: results.iter().map(|r| r.drift_m).fold(0.0, f64::max),
            speed_rms_error_mps: (!tracked.is_empty())
                .then(|| tracked.iter().sum::<f64>() / tracked.len() as f64),
        }
    }
}

/// How to run a set of episodes.
#[derive(Debug, Clone, Copy, Default)]
pub struct EpisodeSpec<'a> {
    /// One episode per seed.
    pub seeds: &'a [u64],
    /// Start and disturbance (None: the environment's own resets).
    pub scenario: Option<Scenario>,
    /// Which episodes keep their whole trace.
    pub keep: Keep,
}

/// Which episodes of a set keep their trace.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Keep {
    /// None (metrics only).
    #[default]
    None,
    /// The episode with this index into the seeds.
    One(usize),
    /// Every episode.
    All,
}

/// Runs one episode per seed with a fresh controller from `controller` each, in parallel.
pub fn run_controlled<E, F, C>(
    make: F,
    controller: C,
    spec: EpisodeSpec<'_>,
) -> anyhow::Result<Vec<EpisodeResult>>
where
    E: SimEnv,
    F: Fn() -> E + Sync,
    C: Fn() -> Box<dyn Controller> + Sync,
{
    let from = f64::from(spec.scenario.map_or(0.0, Scenario::disturbance_time));
    spec.seeds
        .par_iter()
        .enumerate()
        .map(|(i, &seed)| {
            let mut env = make();
            let mut ctl = controller();
            ctl.reset();
            if let Some(gains) = ctl.cascade() {
                env.use_cascade(gains)?;
            }
            let mut obs = vec![0.0; env.observation_space().dim()];
            let mut action = vec![0.0; env.action_space().flat_dim()];
            env.begin(seed, spec.scenario, &mut obs)?;
            let dt = f64::from(env.step_seconds());
            let start_position = f64::from(env.sample().1);
            // Where the speed command puts the robot: the track's command moves it 0.6 m, and a
            // robot that follows it has not drifted.
            let mut commanded_m = 0.0;
            let mut trace = Trace::default();
            let record = |trace: &mut Trace, env: &E, len: u32, u: f64| {
                let (pitch, position) = env.sample();
                // The command the step that led here ran under.
                let applied_at = f64::from(len.saturating_sub(1)) * dt;
                let (truth, estimate, path_done) =
                    env.on_path().map_or(([0.0; 2], [0.0; 2], false), |p| {
                        (p.truth, p.estimate, p.done)
                    });
                let duties = env.applied_duty().map_or([u, u], |d| d.map(f64::from));
                trace.push(Sample {
                    x_m: f64::from(truth[0]),
                    y_m: f64::from(truth[1]),
                    est_x_m: f64::from(estimate[0]),
                    est_y_m: f64::from(estimate[1]),
                    path_done,
                    t: f64::from(len) * dt,
                    pitch_deg: f64::from(pitch).to_degrees(),
                    position_m: f64::from(position) - start_position,
                    u,
                    duty: duties[0],
                    duty_right: duties[1],
                    speed_mps: f64::from(env.true_speed().unwrap_or(0.0)),
                    command_mps: f64::from(
                        spec.scenario
                            .map_or(0.0, |s| s.speed_command(applied_at as f32)),
                    ),
                });
            };
            record(&mut trace, &env, 0, 0.0);
            // The generic episode loop, with the scenario's disturbances before each step and
            // the metrics' trace after it.
            let ep = run_episode(
                &mut env,
                seed,
                &mut obs,
                &mut action,
                EpisodeHooks {
                    before_step: |env: &mut E, t| env.disturb(seed, spec.scenario, t),
                    act: |env: &E, obs: &[f32], action: &mut [f32]| {
                        ctl.act(obs, env.estimate(), action)
                    },
                    after_step: |env: &E, _: &Step, action: &[f32], t: u32| {
                        commanded_m += f64::from(
                            spec.scenario
                                .map_or(0.0, |sc| sc.speed_command((f64::from(t) * dt) as f32)),
                        ) * dt;
                        let u = env.applied().unwrap_or(action[0]);
                        record(&mut trace, env, t + 1, f64::from(u));
                    },
                },
            )?;
            let path = spec
                .scenario
                .and_then(Scenario::path)
                .map(|p| PathMetrics::of(&trace, &p));
            let drift_m = match path {
                Some(p) => p.final_error_m,
                None => (f64::from(env.position().unwrap_or(0.0)) - commanded_m).abs(),
            };
            let metrics = EpisodeMetrics::of(&trace, from, ep.terminated);
            Ok(EpisodeResult {
                seed,
                ret: ep.ret,
                len: ep.len,
                terminated: ep.terminated,
                drift_m,
                metrics,
                path,
                metrics_seconds: (f64::from(ep.len) * dt - from).max(0.0),
                trace: match spec.keep {
                    Keep::All => Some(trace),
                    Keep::One(k) if k == i => Some(trace),
                    _ => None,
                },
            })
        })
        .collect()
}

/// Runs one deterministic episode per seed with `policy` on environments from `make`.
pub fn run_episodes<E: SimEnv, F: Fn() -> E + Sync>(
    make: F,
    policy: &Policy,
    seeds: &[u64],
) -> anyhow::Result<Vec<EpisodeResult>> {
    run_scenario(make, policy, seeds, None)
}

/// [`run_episodes`] of `scenario` (None: the environment's own resets); a scenario longer than
/// the environment's episodes (`track`) gets the time it needs.
pub fn run_scenario<E: SimEnv, F: Fn() -> E + Sync>(
    make: F,
    policy: &Policy,
    seeds: &[u64],
    scenario: Option<Scenario>,
) -> anyhow::Result<Vec<EpisodeResult>> {
    run_controlled(
        make,
        || Box::new(PolicyController(policy.clone())),
        EpisodeSpec {
            seeds,
            scenario,
            ..EpisodeSpec::default()
        },
    )
}
