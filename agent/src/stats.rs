//! What an update reports: the statistics SB3 logs under `train/*`.

/// What one update measured (SB3's `train/*` metrics).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UpdateStats {
    /// `−mean(A·log π(a|s))`.
    pub policy_loss: f32,
    /// `mean((R − V)²)`.
    pub value_loss: f32,
    /// Mean policy entropy.
    pub entropy: f32,
    /// `1 − Var(R − V)/Var(R)` over the rollout.
    pub explained_variance: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Learning rate used.
    pub learning_rate: f32,
    /// PPO's own measures (None for A2C).
    pub ppo: Option<PpoStats>,
}

/// What a PPO update measured beyond [`UpdateStats`]' common part (SB3's tags).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PpoStats {
    /// `train/clip_fraction`: the share of minibatch rows whose ratio left `1 ± clip_range`.
    pub clip_fraction: f32,
    /// `train/approx_kl`: `mean((r − 1) − ln r)` over the last epoch's minibatches.
    pub approx_kl: f32,
    /// `train/clip_range`: the clip ε of this update.
    pub clip_range: f32,
    /// `train/clip_range_vf`: the value clip, when one is set.
    pub clip_range_vf: Option<f32>,
    /// `train/loss`: the total loss, averaged over the update's minibatch steps (SB3 logs the
    /// last minibatch's).
    pub loss: f32,
    /// Epochs run, counting the one a `target_kl` stop cut short (SB3's count; fewer than
    /// `n_epochs` when it stopped the update).
    pub epochs: u32,
}
