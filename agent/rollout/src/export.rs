//! Export of any policy from code: calibrate on rollouts of the user's own environment,
//! quantise, check the result against the float policy ([`epersist_export::check`]), and get the
//! source a microcontroller crate includes (it depends on `epersist-qmlp` alone), as RLtools'
//! `save_code` does for C++.

use epersist_checkpoint::Policy;
use epersist_env::{Env, EnvError, Step};
use epersist_export::check::ExportCheck;
use epersist_export::quantize::{
    QFormat, QuantizeError, Quantized, policy_source, quantize_policy,
};
use rayon::prelude::*;

use crate::evaluation::{EpisodeHooks, run_episode};

/// The observations of the deterministic `policy`'s rollouts on environments from `make`, one
/// episode per seed (each episode's states in order, the episodes in seed order), run in
/// parallel. Episodes must end (wrap an endless environment in `TimeLimit`).
pub fn rollout_states<E: Env, F: Fn() -> E + Sync>(
    policy: &Policy,
    make: F,
    seeds: &[u64],
) -> Result<Vec<Vec<f32>>, EnvError> {
    crate::evaluation::check_fits(policy, &make())?;
    let per: Vec<Vec<Vec<f32>>> = seeds
        .par_iter()
        .map(|&seed| -> Result<Vec<Vec<f32>>, EnvError> {
            let mut env = make();
            let mut p = policy.clone();
            let mut obs = vec![0.0; env.observation_space().dim()];
            let mut a = vec![0.0; env.action_space().flat_dim()];
            env.reset(Some(seed), &mut obs)?;
            let mut out = Vec::new();
            // Every state an action is taken in: the first, and each one an episode goes on from.
            run_episode(
                &mut env,
                seed,
                &mut obs,
                &mut a,
                EpisodeHooks {
                    before_step: |_: &mut E, t: u32| {
                        if t as usize >= MAX_STATES_PER_EPISODE {
                            return Err(EnvError::custom(format!(
                                "the calibration episode with seed {seed} has not ended after {MAX_STATES_PER_EPISODE} steps: give the environment a time limit (TimeLimit)"
                            )));
                        }
                        Ok(())
                    },
                    act: |_: &E, obs: &[f32], a: &mut [f32]| {
                        out.push(obs.to_vec());
                        p.act(obs, a);
                    },
                    after_step: |_: &E, _: &Step, _: &[f32], _| {},
                },
            )?;
            Ok(out)
        })
        .collect::<Result<_, _>>()?;
    Ok(per.into_iter().flatten().collect())
}

/// Steps one calibration episode may take before it is refused as endless.
pub const MAX_STATES_PER_EPISODE: usize = 1_000_000;

/// Why an export from code failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The calibration or check rollouts failed.
    #[error("rollouts of the environment: {0}")]
    Env(#[from] EnvError),
    /// The policy cannot be quantised.
    #[error(transparent)]
    Quantize(#[from] QuantizeError),
    /// The fixed-point policy is too far from the float one: nothing to use.
    #[error("{0}; nothing exported (a weight or normaliser value too large for the format?)")]
    Gate(String),
}

/// An exported policy: its source and what the check measured.
#[derive(Debug, Clone)]
pub struct Exported {
    /// The Rust source for `include!` in a crate that depends on `epersist-qmlp`.
    pub source: String,
    /// The quantised policy (for host-side runs and sizes).
    pub quantized: Quantized,
    /// The comparison with the float policy on held-out rollouts.
    pub check: ExportCheck,
}

/// Exports `policy` in `format` for any microcontroller: calibrated on `episodes` rollouts of
/// environments from `make` (seeds `seed..`), checked on as many more (the following seeds)
/// against the float policy, refused if it misses the gate ([`ExportCheck::failure`]).
///
/// ```
/// use epersist_agent::{a2c::A2c, config::A2cConfig, export::export_policy};
/// use epersist_env::{CartPole, VecEnv};
/// use epersist_export::quantize::QFormat;
///
/// let mut envs = VecEnv::from_fn(8, |_| CartPole::new()).unwrap();
/// let mut agent = A2c::new(A2cConfig::default(), &CartPole::new(), 8, 0).unwrap();
/// agent.learn(&mut envs, 10_000, 0, &mut []).unwrap();
/// let exported = export_policy(&agent.policy(), QFormat::Q15, CartPole::new, 5, 100).unwrap();
/// assert!(exported.source.contains("epersist_qmlp::q_policy!"));
/// assert!(exported.check.argmax.unwrap().agreement >= 0.999);
/// ```
pub fn export_policy<E: Env, F: Fn() -> E + Sync>(
    policy: &Policy,
    format: QFormat,
    make: F,
    episodes: u32,
    seed: u64,
) -> Result<Exported, ExportError> {
    if episodes == 0 {
        return Err(ExportError::Gate(
            "an export needs at least one calibration episode".into(),
        ));
    }
    let n = u64::from(episodes);
    let calib: Vec<u64> = (0..n).map(|i| seed.wrapping_add(i)).collect();
    let held: Vec<u64> = (n..2 * n).map(|i| seed.wrapping_add(i)).collect();
    let calibration = rollout_states(policy, &make, &calib)?;
    let held_out = rollout_states(policy, &make, &held)?;
    let quantized = quantize_policy(policy, format, Some(&calibration))?;
    let check = ExportCheck::measure(&quantized, policy, &held_out);
    if let Some(why) = check.failure(format) {
        return Err(ExportError::Gate(why));
    }
    let source = policy_source(
        &quantized,
        &format!(
            "a policy; ranges from {} rollout states of {episodes} episodes (seeds from {seed})",
            calibration.len()
        ),
        &check.record(format),
    );
    Ok(Exported {
        source,
        quantized,
        check,
    })
}
