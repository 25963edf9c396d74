//! Observation and action spaces.

/// A box in ℝⁿ: per-dimension bounds (infinite bounds allowed).
#[derive(Debug, Clone, PartialEq)]
pub struct BoxSpace {
    low: Vec<f32>,
    high: Vec<f32>,
}

impl BoxSpace {
    /// A box with the given bounds; `None` if their lengths differ or some `low > high` or NaN.
    pub fn new(low: Vec<f32>, high: Vec<f32>) -> Option<Self> {
        let ok = low.len() == high.len()
            && low
                .iter()
                .zip(&high)
                .all(|(l, h)| !l.is_nan() && !h.is_nan() && l <= h);
        ok.then_some(Self { low, high })
    }

    /// A box with the same bounds `[low, high]` in each of `dim` dimensions.
    pub fn uniform(dim: usize, low: f32, high: f32) -> Self {
        Self {
            low: vec![low; dim],
            high: vec![high; dim],
        }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Lower bounds.
    pub fn low(&self) -> &[f32] {
        &self.low
    }

    /// Upper bounds.
    pub fn high(&self) -> &[f32] {
        &self.high
    }

    /// True when `x` has the right length and lies inside the bounds.
    pub fn contains(&self, x: &[f32]) -> bool {
        x.len() == self.dim()
            && x.iter()
                .zip(self.low.iter().zip(&self.high))
                .all(|(v, (l, h))| *v >= *l && *v <= *h)
    }
}

/// An action space: continuous box or a discrete set `{0, …, n−1}`.
///
/// Actions always travel as `&[f32]`: a box action is its vector, a discrete action is one value
/// holding the index (exactly an integer), so [`crate::VecEnv`] keeps one flat action buffer.
#[derive(Debug, Clone, PartialEq)]
pub enum Space {
    /// Continuous actions inside a box; environments clip to the bounds.
    Box(BoxSpace),
    /// `n` discrete actions.
    Discrete(usize),
}

impl Space {
    /// Number of `f32` values one action takes in a flat buffer.
    pub fn flat_dim(&self) -> usize {
        match self {
            Self::Box(b) => b.dim(),
            Self::Discrete(_) => 1,
        }
    }
}
