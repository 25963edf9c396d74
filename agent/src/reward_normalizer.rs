//! Running reward normalisation with Stable-Baselines3 `VecNormalize`'s semantics: each reward
//! is divided by the running standard deviation of the discounted return and clipped.

/// The statistics of the discounted return (`ret_rms`) and each environment's return so far.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardNormalizer {
    mean: f64,
    var: f64,
    count: f64,
    gamma: f32,
    clip: f32,
    epsilon: f32,
    /// Each environment's discounted return since its episode began (SB3's `returns`).
    returns: Vec<f64>,
}

impl RewardNormalizer {
    /// SB3's `VecNormalize` epsilon added to the variance.
    pub const EPSILON: f32 = 1e-8;
    /// SB3's initial count, so the first batch is not divided by zero.
    pub const INITIAL_COUNT: f64 = 1e-4;

    /// A normaliser for `n_envs` environments discounting by `gamma`, clipping to `±clip`.
    pub fn new(n_envs: usize, gamma: f32, clip: f32) -> Self {
        Self {
            mean: 0.0,
            var: 1.0,
            count: Self::INITIAL_COUNT,
            gamma,
            clip,
            epsilon: Self::EPSILON,
            returns: vec![0.0; n_envs],
        }
    }

    /// A normaliser with saved statistics (from a checkpoint); the returns start at zero, as
    /// after SB3's `reset`.
    pub fn from_stats(
        n_envs: usize,
        gamma: f32,
        clip: f32,
        mean: f64,
        var: f64,
        count: f64,
    ) -> Self {
        Self {
            mean,
            var,
            count,
            ..Self::new(n_envs, gamma, clip)
        }
    }

    /// Running mean of the discounted return.
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// Running variance of the discounted return.
    pub fn var(&self) -> f64 {
        self.var
    }

    /// Returns seen (plus the initial count).
    pub fn count(&self) -> f64 {
        self.count
    }

    /// The discount.
    pub fn gamma(&self) -> f32 {
        self.gamma
    }

    /// Clip bound of the scaled rewards.
    pub fn clip(&self) -> f32 {
        self.clip
    }

    /// Epsilon added to the variance.
    pub fn epsilon(&self) -> f32 {
        self.epsilon
    }

    /// Forgets the environments' returns (the environments were reset).
    pub fn reset_returns(&mut self) {
        self.returns.iter_mut().for_each(|r| *r = 0.0);
    }

    /// Scales one rollout's rewards in place, step by step as `VecNormalize.step_wait` does for
    /// each vectorised step: every environment's return takes the step's reward, the statistics
    /// fold in the batch of returns, the rewards are divided by the new standard deviation and
    /// clipped, and the returns of episodes that ended are zeroed. `rewards` and `dones` are
    /// environment-major, `t_max` steps per environment.
    pub fn normalize_rollout(&mut self, rewards: &mut [f32], dones: &[bool], t_max: usize) {
        let n = self.returns.len();
        debug_assert_eq!(rewards.len(), n * t_max);
        for t in 0..t_max {
            for (j, ret) in self.returns.iter_mut().enumerate() {
                *ret = *ret * f64::from(self.gamma) + f64::from(rewards[j * t_max + t]);
            }
            self.update(n);
            let scale = (self.var + f64::from(self.epsilon)).sqrt();
            let clip = f64::from(self.clip);
            for (j, ret) in self.returns.iter_mut().enumerate() {
                let r = &mut rewards[j * t_max + t];
                *r = (f64::from(*r) / scale).clamp(-clip, clip) as f32;
                if dones[j * t_max + t] {
                    *ret = 0.0;
                }
            }
        }
    }

    /// Folds the environments' current returns into the statistics (Chan et al.'s parallel
    /// update, SB3's `RunningMeanStd.update`).
    fn update(&mut self, n: usize) {
        let k = n as f64;
        let batch_mean = self.returns.iter().sum::<f64>() / k;
        let batch_var = self
            .returns
            .iter()
            .map(|r| (r - batch_mean) * (r - batch_mean))
            .sum::<f64>()
            / k;
        let delta = batch_mean - self.mean;
        let total = self.count + k;
        self.mean += delta * k / total;
        let m2 = self.var * self.count + batch_var * k + delta * delta * self.count * k / total;
        self.var = m2 / total;
        self.count = total;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SB3's `VecNormalize` reward path written out directly: what `normalize_rollout` must give.
    fn sb3_reference(rewards: &[[f32; 2]], dones: &[[bool; 2]], gamma: f64) -> Vec<[f32; 2]> {
        let (mut mean, mut var, mut count) = (0.0f64, 1.0f64, 1e-4f64);
        let mut returns = [0.0f64; 2];
        let mut out = vec![];
        for (r, d) in rewards.iter().zip(dones) {
            for j in 0..2 {
                returns[j] = returns[j] * gamma + f64::from(r[j]);
            }
            let bm = (returns[0] + returns[1]) / 2.0;
            let bv = ((returns[0] - bm).powi(2) + (returns[1] - bm).powi(2)) / 2.0;
            let delta = bm - mean;
            let tot = count + 2.0;
            let new_mean = mean + delta * 2.0 / tot;
            let m2 = var * count + bv * 2.0 + delta.powi(2) * count * 2.0 / tot;
            (mean, var, count) = (new_mean, m2 / tot, tot);
            let s = (var + 1e-8f32 as f64).sqrt();
            out.push([
                (f64::from(r[0]) / s).clamp(-10.0, 10.0) as f32,
                (f64::from(r[1]) / s).clamp(-10.0, 10.0) as f32,
            ]);
            for j in 0..2 {
                if d[j] {
                    returns[j] = 0.0;
                }
            }
        }
        out
    }

    #[test]
    fn a_rollout_is_scaled_as_vec_normalize_scales_it_step_by_step() {
        let rewards = [
            [1.0, -1.0],
            [1.0, -1.0],
            [5.0, 0.5],
            [1.0, -1.0],
            [-3.0, 2.0],
        ];
        let dones = [
            [false, false],
            [true, false],
            [false, false],
            [false, true],
            [false, false],
        ];
        let want = sb3_reference(&rewards, &dones, 0.99);
        // Environment-major, as the rollout buffer holds them.
        let mut flat: Vec<f32> = (0..2)
            .flat_map(|j| rewards.iter().map(move |r| r[j]))
            .collect();
        let flat_dones: Vec<bool> = (0..2)
            .flat_map(|j| dones.iter().map(move |d| d[j]))
            .collect();
        let mut n = RewardNormalizer::new(2, 0.99, 10.0);
        n.normalize_rollout(&mut flat, &flat_dones, 5);
        for (t, w) in want.iter().enumerate() {
            assert_eq!([flat[t], flat[5 + t]], *w, "step {t}");
        }
        // The scale is the return's spread, not the reward's: a constant reward of 1 is
        // divided by the spread of the returns 1, 1.99, 2.97, … that it accumulates.
        assert!(n.count() > 10.0 - 1e-3 && n.var() > 0.0);
    }

    #[test]
    fn scaled_rewards_are_clipped() {
        let mut n = RewardNormalizer::new(1, 0.99, 2.0);
        let mut r = [1e6f32, -1e6];
        n.normalize_rollout(&mut r, &[false, false], 2);
        // 1e6 over the first return's spread (≈ 1e4) is 100: clipped to 2.
        assert_eq!(r[0], 2.0);
        assert!(r.iter().all(|v| v.abs() <= 2.0), "{r:?}");
    }
}
