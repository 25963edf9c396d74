//! Deterministic evaluation of a policy on seeded episodes, episodes run in parallel.

use epersist_env::{Env, EnvError};
use epersist_export::Policy;
use rayon::prelude::*;

/// The outcome of one evaluation episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeResult {
    /// The episode's seed.
    pub seed: u64,
    /// Sum of rewards.
    pub ret: f64,
    /// Steps taken.
    pub len: u32,
    /// Ended in a terminal state (fell) rather than by the time limit.
    pub terminated: bool,
    /// Horizontal distance from the start at the end, m (the encoderless robot's drift).
    pub drift_m: f64,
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
}

impl EvalSummary {
    /// Summarises episode results.
    pub fn of(results: &[EpisodeResult]) -> Self {
        let n = results.len().max(1) as f64;
        Self {
            episodes: results.len(),
            mean_return: results.iter().map(|r| r.ret).sum::<f64>() / n,
            success_rate: results.iter().filter(|r| !r.terminated).count() as f64 / n,
            mean_len: results.iter().map(|r| f64::from(r.len)).sum::<f64>() / n,
            mean_drift_m: results.iter().map(|r| r.drift_m).sum::<f64>() / n,
            max_drift_m: results.iter().map(|r| r.drift_m).fold(0.0, f64::max),
        }
    }
}

/// Runs one deterministic episode per seed with `policy` on environments from `make`.
pub fn run_episodes<E: Env, F: Fn() -> E + Sync>(
    make: F,
    policy: &Policy,
    seeds: &[u64],
) -> Result<Vec<EpisodeResult>, EnvError> {
    seeds
        .par_iter()
        .map_init(
            || policy.clone(),
            |policy, &seed| {
                let mut env = make();
                let mut obs = vec![0.0; env.observation_space().dim()];
                let mut action = vec![0.0; env.action_space().flat_dim()];
                env.reset(Some(seed), &mut obs)?;
                let (mut ret, mut len) = (0.0, 0u32);
                loop {
                    policy.act(&obs, &mut action);
                    let s = env.step(&action, &mut obs)?;
                    ret += f64::from(s.reward);
                    len += 1;
                    if s.done() {
                        let drift_m = f64::from(env.position().unwrap_or(0.0).abs());
                        return Ok(EpisodeResult {
                            seed,
                            ret,
                            len,
                            terminated: s.terminated,
                            drift_m,
                        });
                    }
                }
            },
        )
        .collect()
}
