//! The one error type of the core: a configuration value that cannot work.

use core::fmt;

/// A configuration value the core refuses, naming the field and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConfigError {
    /// The field that holds the bad value, e.g. `"filter.alpha"`.
    pub field: &'static str,
    /// What the value must be, e.g. `"in [0, 1)"`.
    pub expected: &'static str,
}

impl ConfigError {
    /// A refusal of `field`, which must be `expected`.
    pub const fn new(field: &'static str, expected: &'static str) -> Self {
        Self { field, expected }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid `{}`: must be {}", self.field, self.expected)
    }
}

impl core::error::Error for ConfigError {}

/// `Ok(v)` when `v` is finite and `lo <= v <= hi`, otherwise a [`ConfigError`] for `field`.
pub(crate) fn check_range(
    v: f32,
    lo: f32,
    hi: f32,
    field: &'static str,
    expected: &'static str,
) -> Result<f32, ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(v)
    } else {
        Err(ConfigError::new(field, expected))
    }
}
