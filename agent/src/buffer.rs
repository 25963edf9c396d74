//! The rollout buffer (`n_steps × n_envs`, plain `Vec<f32>`) and GAE(λ).

/// One rollout of `n_steps` steps of `n_envs` environments, env-major: row `e * n_steps + t`,
/// so each environment's transitions are contiguous and a rollout chunk writes its own rows.
#[derive(Debug, Clone)]
pub struct RolloutBuffer {
    /// Steps per rollout.
    pub n_steps: usize,
    /// Environments.
    pub n_envs: usize,
    /// Observations the actions were taken in (normalised as the policy saw them), `[T·N × obs_dim]`.
    pub obs: Vec<f32>,
    /// Actions as taken (unclipped Gaussian samples, or discrete indices), `[T·N × act_dim]`.
    pub actions: Vec<f32>,
    /// Rewards, with `γ·V(final_obs)` already added on truncated steps.
    pub rewards: Vec<f32>,
    /// The episode ended at this step (terminated or truncated): no value flows across.
    pub dones: Vec<bool>,
    /// Critic values of `obs`.
    pub values: Vec<f32>,
    /// Log-probabilities of `actions` when taken.
    pub log_probs: Vec<f32>,
    /// GAE advantages (after [`RolloutBuffer::compute_gae`]).
    pub advantages: Vec<f32>,
    /// Value targets, `advantages + values`.
    pub returns: Vec<f32>,
}

impl RolloutBuffer {
    /// An empty buffer for `n_steps × n_envs` transitions.
    pub fn new(n_steps: usize, n_envs: usize, obs_dim: usize, act_dim: usize) -> Self {
        let n = n_steps * n_envs;
        Self {
            n_steps,
            n_envs,
            obs: vec![0.0; n * obs_dim],
            actions: vec![0.0; n * act_dim],
            rewards: vec![0.0; n],
            dones: vec![false; n],
            values: vec![0.0; n],
            log_probs: vec![0.0; n],
            advantages: vec![0.0; n],
            returns: vec![0.0; n],
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.n_steps * self.n_envs
    }

    /// True for a zero-sized buffer.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// GAE(λ) (Schulman et al. 2016) as SB3 computes it: `δ_t = r_t + γ·V_{t+1}·(1−done_t) − V_t`,
    /// `A_t = δ_t + γλ·(1−done_t)·A_{t+1}`, bootstrapping the last step from `last_values`
    /// (the critic on the observations after the rollout). Truncation was handled when the
    /// rewards were stored, so a `done` here never carries value across an episode boundary.
    pub fn compute_gae(&mut self, last_values: &[f32], gamma: f32, lambda: f32) {
        let steps = self.n_steps;
        for (e, &last) in last_values.iter().enumerate().take(self.n_envs) {
            let mut gae = 0.0f32;
            for t in (0..steps).rev() {
                let i = e * steps + t;
                let next_value = if t + 1 == steps {
                    last
                } else {
                    self.values[i + 1]
                };
                let not_done = if self.dones[i] { 0.0 } else { 1.0 };
                let delta = self.rewards[i] + gamma * next_value * not_done - self.values[i];
                gae = delta + gamma * lambda * not_done * gae;
                self.advantages[i] = gae;
                self.returns[i] = gae + self.values[i];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_matches_a_hand_computation_with_truncation_and_termination() {
        // One env, 4 steps, γ = 0.9, λ = 0.5.
        // t0: r=1, V=2; t1: r=1, V=3, truncated → reward stored as 1 + γ·V(final)=1+0.9·4=4.6;
        // t2: r=2, V=1; t3: r=0, V=5, terminated. last value (after the rollout) = 7 (unused).
        let mut b = RolloutBuffer::new(4, 1, 1, 1);
        b.rewards = vec![1.0, 4.6, 2.0, 0.0];
        b.values = vec![2.0, 3.0, 1.0, 5.0];
        b.dones = vec![false, true, false, true];
        b.compute_gae(&[7.0], 0.9, 0.5);
        // t3: δ = 0 − 5 = −5, A = −5.
        // t2: δ = 2 + 0.9·5 − 1 = 5.5, A = 5.5 + 0.45·(−5) = 3.25.
        // t1: δ = 4.6 − 3 = 1.6 (done: no bootstrap from t2), A = 1.6.
        // t0: δ = 1 + 0.9·3 − 2 = 1.7, A = 1.7 + 0.45·1.6 = 2.42.
        let want = [2.42, 1.6, 3.25, -5.0];
        for (i, w) in want.iter().enumerate() {
            assert!(
                (b.advantages[i] - w).abs() < 1e-5,
                "{:?} vs {want:?}",
                b.advantages
            );
            assert!((b.returns[i] - (w + b.values[i])).abs() < 1e-5);
        }
    }

    #[test]
    fn gae_bootstraps_the_unfinished_last_step() {
        let mut b = RolloutBuffer::new(1, 2, 1, 1);
        b.rewards = vec![1.0, 1.0];
        b.values = vec![0.0, 0.0];
        b.dones = vec![false, true];
        b.compute_gae(&[10.0, 10.0], 0.5, 1.0);
        assert_eq!(b.advantages, vec![6.0, 1.0]);
    }
}
