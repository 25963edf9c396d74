//! Deterministic evaluation of a policy on any environment (SB3's `evaluate_policy`): seeded
//! episodes, run in parallel, each episode's return and length.

use epersist_checkpoint::Policy;
use epersist_env::{Env, EnvError, Step};
use rayon::prelude::*;

/// One evaluation episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeReturn {
    /// The seed its environment was reset with.
    pub seed: u64,
    /// Sum of rewards.
    pub ret: f64,
    /// Steps taken.
    pub len: u32,
    /// Ended in a terminal state rather than by truncation (a time limit).
    pub terminated: bool,
}

/// The result of [`evaluate_policy`].
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// Each episode, in seed order.
    pub episodes: Vec<EpisodeReturn>,
    /// Mean return.
    pub mean_return: f64,
    /// Population standard deviation of the returns (numpy's `std`, as SB3 reports it).
    pub std_return: f64,
    /// Mean episode length, steps.
    pub mean_len: f64,
}

impl Evaluation {
    /// Summarises episodes.
    pub fn of(episodes: Vec<EpisodeReturn>) -> Self {
        let n = episodes.len().max(1) as f64;
        let mean_return = episodes.iter().map(|e| e.ret).sum::<f64>() / n;
        let var = episodes
            .iter()
            .map(|e| (e.ret - mean_return).powi(2))
            .sum::<f64>()
            / n;
        let mean_len = episodes.iter().map(|e| f64::from(e.len)).sum::<f64>() / n;
        Self {
            episodes,
            mean_return,
            std_return: var.sqrt(),
            mean_len,
        }
    }
}

/// Refuses an environment whose spaces are not the ones `policy` was trained on, before a
/// mismatched buffer could reach the policy.
pub fn check_fits<E: Env>(policy: &Policy, env: &E) -> Result<(), EnvError> {
    let obs = env.observation_space().dim();
    if obs != policy.actor().d_in() {
        return Err(EnvError::ObservationShape {
            expected: policy.actor().d_in(),
            got: obs,
        });
    }
    let act = env.action_space().flat_dim();
    if act != policy.action_spec().flat_dim() {
        return Err(EnvError::ActionShape {
            expected: policy.action_spec().flat_dim(),
            got: act,
        });
    }
    Ok(())
}

/// What one episode of [`run_episode`] calls around each step.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeHooks<B, A, S> {
    /// Before step `t` (0-based): a disturbance, a command.
    pub before_step: B,
    /// The action for the current observation.
    pub act: A,
    /// After step `t`, with what it returned and the action it took: a metric, a trace.
    pub after_step: S,
}

/// Runs one episode on `env`, already reset with `seed` (its first observation in `obs`), to its
/// end: every evaluation's loop, the robot's scenarios and metrics included (their hooks add the
/// disturbances and the traces). Refuses an episode that does not end within
/// [`MAX_EPISODE_STEPS`].
pub fn run_episode<E, B, A, S>(
    env: &mut E,
    seed: u64,
    obs: &mut [f32],
    action: &mut [f32],
    mut hooks: EpisodeHooks<B, A, S>,
) -> Result<EpisodeReturn, EnvError>
where
    E: Env,
    B: FnMut(&mut E, u32) -> Result<(), EnvError>,
    A: FnMut(&E, &[f32], &mut [f32]),
    S: FnMut(&E, &Step, &[f32], u32),
{
    let (mut ret, mut len) = (0.0, 0u32);
    loop {
        (hooks.before_step)(env, len)?;
        (hooks.act)(env, obs, action);
        let s = env.step(action, obs)?;
        ret += f64::from(s.reward);
        (hooks.after_step)(env, &s, action, len);
        len += 1;
        if s.done() {
            return Ok(EpisodeReturn {
                seed,
                ret,
                len,
                terminated: s.terminated,
            });
        }
        if len >= MAX_EPISODE_STEPS {
            return Err(EnvError::custom(format!(
                "evaluation episode with seed {seed} has not ended after {MAX_EPISODE_STEPS} steps: give the environment a time limit (TimeLimit)"
            )));
        }
    }
}

/// Steps in one evaluation episode beyond which it is refused as endless: an environment
/// without a time limit (wrap it in `TimeLimit`) would otherwise never end the evaluation.
pub const MAX_EPISODE_STEPS: u32 = 10_000_000;

/// Runs `episodes` deterministic episodes of `policy`, episode `i` on a fresh environment from
/// `make` reset with seed `seed + i`, in parallel; the result does not depend on the thread
/// count.
///
/// ```
/// use epersist_agent::a2c::A2c;
/// use epersist_agent::config::A2cConfig;
/// use epersist_agent::evaluation::evaluate_policy;
/// use epersist_env::CartPole;
///
/// let agent = A2c::new(A2cConfig::default(), &CartPole::new(), 1, 0).unwrap();
/// let e = evaluate_policy(&agent.policy(), CartPole::new, 5, 100).unwrap();
/// assert_eq!(e.episodes.len(), 5);
/// assert!(e.mean_return >= 1.0 && e.mean_return <= 500.0);
/// ```
pub fn evaluate_policy<E: Env, F: Fn() -> E + Sync>(
    policy: &Policy,
    make: F,
    episodes: usize,
    seed: u64,
) -> Result<Evaluation, EnvError> {
    if episodes == 0 {
        return Err(EnvError::custom("an evaluation needs at least one episode"));
    }
    check_fits(policy, &make())?;
    let episodes = (0..episodes as u64)
        .into_par_iter()
        .map(|i| {
            let seed = seed.wrapping_add(i);
            let mut env = make();
            let mut policy = policy.clone();
            let mut obs = vec![0.0; env.observation_space().dim()];
            let mut action = vec![0.0; env.action_space().flat_dim()];
            env.reset(Some(seed), &mut obs)?;
            run_episode(
                &mut env,
                seed,
                &mut obs,
                &mut action,
                EpisodeHooks {
                    before_step: |_: &mut E, _| Ok(()),
                    act: |_: &E, obs: &[f32], action: &mut [f32]| policy.act(obs, action),
                    after_step: |_: &E, _: &Step, _: &[f32], _| {},
                },
            )
        })
        .collect::<Result<Vec<_>, EnvError>>()?;
    Ok(Evaluation::of(episodes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spread_is_the_population_standard_deviation() {
        let ep = |ret| EpisodeReturn {
            seed: 0,
            ret,
            len: 10,
            terminated: true,
        };
        let e = Evaluation::of(vec![ep(1.0), ep(3.0)]);
        assert_eq!(e.mean_return, 2.0);
        assert_eq!(e.std_return, 1.0);
        assert_eq!(e.mean_len, 10.0);
    }
}
