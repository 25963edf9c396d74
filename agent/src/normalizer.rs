//! Running observation normalisation (SB3's `RunningMeanStd` + `VecNormalize` observation path).

/// Running mean and variance of observations, updated batch by batch (Chan et al.'s parallel
/// algorithm), and the clipped normalisation they define.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsNormalizer {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: f64,
    clip: f32,
    epsilon: f32,
}

impl ObsNormalizer {
    /// SB3's initial count, so the first batch is not divided by zero.
    pub const INITIAL_COUNT: f64 = 1e-4;
    /// SB3's `VecNormalize` epsilon added to the variance.
    pub const EPSILON: f32 = 1e-8;

    /// A normaliser of `dim`-wide observations clipping to `±clip`.
    pub fn new(dim: usize, clip: f32) -> Self {
        Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: Self::INITIAL_COUNT,
            clip,
            epsilon: Self::EPSILON,
        }
    }

    /// A normaliser with given statistics (from a checkpoint).
    pub fn from_stats(mean: Vec<f64>, var: Vec<f64>, count: f64, clip: f32, epsilon: f32) -> Self {
        Self {
            mean,
            var,
            count,
            clip,
            epsilon,
        }
    }

    /// Running mean.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Running variance.
    pub fn var(&self) -> &[f64] {
        &self.var
    }

    /// Observations seen (plus the initial count).
    pub fn count(&self) -> f64 {
        self.count
    }

    /// Clip bound.
    pub fn clip(&self) -> f32 {
        self.clip
    }

    /// Epsilon added to the variance.
    pub fn epsilon(&self) -> f32 {
        self.epsilon
    }

    /// Folds a batch `[rows × dim]` into the statistics.
    pub fn update(&mut self, batch: &[f32]) {
        let d = self.mean.len();
        let n = (batch.len() / d) as f64;
        if n == 0.0 {
            return;
        }
        for j in 0..d {
            let col = batch.iter().skip(j).step_by(d).map(|&v| f64::from(v));
            let bm = col.clone().sum::<f64>() / n;
            let bv = col.map(|v| (v - bm) * (v - bm)).sum::<f64>() / n;
            let delta = bm - self.mean[j];
            let tot = self.count + n;
            self.mean[j] += delta * n / tot;
            let m2 = self.var[j] * self.count + bv * n + delta * delta * self.count * n / tot;
            self.var[j] = m2 / tot;
        }
        self.count += n;
    }

    /// Normalises `[rows × dim]` in place: `clip((x − μ)/√(σ² + ε), ±clip)`.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.mean.len();
        for row in x.chunks_exact_mut(d) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.var) {
                let z = (f64::from(*v) - m) / (s + f64::from(self.epsilon)).sqrt();
                *v = (z as f32).clamp(-self.clip, self.clip);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batched_statistics_equal_the_whole_sample() {
        let mut n = ObsNormalizer::new(2, 10.0);
        let data: Vec<f32> = (0..200).map(|i| ((i * 37) % 101) as f32 * 0.1).collect();
        for chunk in data.chunks(20) {
            n.update(chunk);
        }
        for j in 0..2 {
            let col: Vec<f64> = data
                .iter()
                .skip(j)
                .step_by(2)
                .map(|&v| f64::from(v))
                .collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            let v = col.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / col.len() as f64;
            assert!((n.mean()[j] - m).abs() < 1e-3 && (n.var()[j] - v).abs() < 1e-2 * v);
        }
        let mut x = [1e6f32, -1e6];
        n.normalize(&mut x);
        assert_eq!(x, [10.0, -10.0]);
    }
}
