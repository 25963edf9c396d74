//! Optimizers on the flat parameter vector, with PyTorch's semantics (which SB3 relies on),
//! and global-norm gradient clipping (Burn's clipping is per tensor; SB3 clips the global norm).

pub use epersist_config::optimizer::OptimizerConfig;

/// An optimizer's state over a flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Optimizer {
    config: OptimizerConfig,
    /// RMSprop: square average. Adam: first moment.
    s1: Vec<f32>,
    /// Adam: second moment (empty for RMSprop).
    s2: Vec<f32>,
    steps: u64,
}

impl Optimizer {
    /// Fresh state for `n` parameters.
    pub fn new(config: OptimizerConfig, n: usize) -> Self {
        let s2 = match config {
            OptimizerConfig::Adam { .. } => vec![0.0; n],
            OptimizerConfig::Rmsprop { .. } => Vec::new(),
        };
        Self {
            config,
            s1: vec![0.0; n],
            s2,
            steps: 0,
        }
    }

    /// Restores saved state; `None` if the lengths do not fit `n` parameters.
    pub fn from_state(
        config: OptimizerConfig,
        n: usize,
        s1: Vec<f32>,
        s2: Vec<f32>,
        steps: u64,
    ) -> Option<Self> {
        let want2 = if matches!(config, OptimizerConfig::Adam { .. }) {
            n
        } else {
            0
        };
        (s1.len() == n && s2.len() == want2).then_some(Self {
            config,
            s1,
            s2,
            steps,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &OptimizerConfig {
        &self.config
    }

    /// Updates taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The state vectors (first slot, second slot), for checkpoints.
    pub fn state(&self) -> (&[f32], &[f32]) {
        (&self.s1, &self.s2)
    }

    /// One update of `params` with gradient `grads` at learning rate `lr`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32], lr: f32) {
        self.steps += 1;
        match self.config {
            OptimizerConfig::Rmsprop { alpha, eps } => {
                for ((p, g), v) in params.iter_mut().zip(grads).zip(&mut self.s1) {
                    *v = alpha * *v + (1.0 - alpha) * g * g;
                    *p -= lr * g / (v.sqrt() + eps);
                }
            }
            OptimizerConfig::Adam { beta1, beta2, eps } => {
                let t = self.steps as i32;
                let c1 = 1.0 - beta1.powi(t);
                let c2 = 1.0 - beta2.powi(t);
                for (((p, g), m), v) in params
                    .iter_mut()
                    .zip(grads)
                    .zip(&mut self.s1)
                    .zip(&mut self.s2)
                {
                    *m = beta1 * *m + (1.0 - beta1) * g;
                    *v = beta2 * *v + (1.0 - beta2) * g * g;
                    *p -= lr * (*m / c1) / ((*v / c2).sqrt() + eps);
                }
            }
        }
    }
}

/// Scales `grads` so their global L2 norm is at most `max_norm` (as `torch.nn.utils.
/// clip_grad_norm_`); returns the norm before clipping.
pub fn clip_global_norm(grads: &mut [f32], max_norm: f32) -> f32 {
    let norm = grads
        .iter()
        .map(|g| f64::from(*g) * f64::from(*g))
        .sum::<f64>()
        .sqrt() as f32;
    let scale = max_norm / (norm + 1e-6);
    if scale < 1.0 {
        grads.iter_mut().for_each(|g| *g *= scale);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn global_norm_clipping_bounds_the_norm() {
        let mut g = vec![3.0, 4.0, 0.0, 12.0];
        let before = clip_global_norm(&mut g, 0.5);
        assert!((before - 13.0).abs() < 1e-5);
        let after: f32 = g.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!(after <= 0.5 + 1e-6 && after > 0.49, "{after}");
        // Direction kept.
        assert!((g[1] / g[0] - 4.0 / 3.0).abs() < 1e-5);
        let mut small = vec![0.1, 0.1];
        clip_global_norm(&mut small, 0.5);
        assert_eq!(small, vec![0.1, 0.1]);
    }

    #[test]
    fn rmsprop_first_step_matches_torch() {
        // torch.optim.RMSprop(lr=0.01, alpha=0.99, eps=1e-5): v = 0.01·g², step = lr·g/(|g|·0.1 + eps).
        let mut o = Optimizer::new(OptimizerConfig::default(), 1);
        let mut p = [1.0f32];
        o.step(&mut p, &[2.0], 0.01);
        let want = 1.0 - 0.01 * 2.0 / ((0.01f32 * 4.0).sqrt() + 1e-5);
        assert!((p[0] - want).abs() < 1e-6, "{} vs {want}", p[0]);
    }

    #[test]
    fn adam_first_step_is_lr_times_sign() {
        let mut o = Optimizer::new(
            OptimizerConfig::Adam {
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
            },
            2,
        );
        let mut p = [0.0f32, 0.0];
        o.step(&mut p, &[5.0, -0.3], 0.1);
        assert!(
            (p[0] + 0.1).abs() < 1e-5 && (p[1] - 0.1).abs() < 1e-5,
            "{p:?}"
        );
    }

    #[test]
    fn bad_hyper_parameters_are_named() {
        let c = crate::config::A2cConfig {
            optimizer: OptimizerConfig::Rmsprop {
                alpha: 1.5,
                eps: 1e-5,
            },
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().key, "agent.optimizer.alpha");
        let nan = crate::config::A2cConfig {
            gamma: f32::NAN,
            ..Default::default()
        };
        let e = nan.validate().unwrap_err();
        assert_eq!(e.key, "agent.gamma");
        assert!(e.reason.contains("NaN"), "{e}");
    }
}
