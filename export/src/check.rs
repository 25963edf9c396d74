//! The export gate: how a fixed-point policy compares with the float one, and whether that is
//! close enough to ship.

use epersist_checkpoint::Policy;

use crate::quantize::{
    ARGMAX_AGREEMENT_TARGET, ArgmaxAgreement, QFormat, Quantized, action_errors, argmax_agreement,
};

/// Largest |fixed − float| continuous action an export accepts, as a fraction of the action's
/// range: 1 % (the exporter's design target; the robot's reference policy exports at 0.03 %).
pub const ERROR_TARGET: f64 = 0.01;

/// How the fixed-point policy compares with the float one on held-out states.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ExportCheck {
    /// States compared (from episodes not used for calibration).
    pub states: usize,
    /// Largest |fixed − float| continuous action, as a fraction of its range (0 for a discrete
    /// policy).
    pub max_abs_error_frac: f64,
    /// Mean of the same.
    pub mean_abs_error_frac: f64,
    /// A discrete policy's agreement of choices.
    pub argmax: Option<ArgmaxAgreement>,
}

impl ExportCheck {
    /// Measures `q` against `float` on `states`.
    pub fn measure(q: &Quantized, float: &Policy, states: &[Vec<f32>]) -> Self {
        let (max, mean) = action_errors(q, float, states);
        Self {
            states: states.len(),
            max_abs_error_frac: max,
            mean_abs_error_frac: mean,
            argmax: argmax_agreement(q, float, states),
        }
    }

    /// Why the export fails its gate, if it does: a continuous action more than
    /// [`ERROR_TARGET`] off (NaN counts as off), or a discrete choice that differs on more than
    /// 0.1 % of the states or on any state that is not a near-tie.
    pub fn failure(&self, format: QFormat) -> Option<String> {
        if let Some(a) = self.argmax {
            return (a.agreement < ARGMAX_AGREEMENT_TARGET || a.clear_disagreements > 0).then(|| {
                format!(
                    "the {} policy chooses as the float policy on {:.2} % of {} rollout states ({} clear disagreements), below the {:.1} % target with none clear",
                    format.name(),
                    100.0 * a.agreement,
                    a.states,
                    a.clear_disagreements,
                    100.0 * ARGMAX_AGREEMENT_TARGET
                )
            });
        }
        (self.max_abs_error_frac.is_nan() || self.max_abs_error_frac > ERROR_TARGET).then(|| {
            format!(
                "the {} policy's action differs from the float policy's by up to {:.2} % of the action range on {} rollout states, above the {:.0} % target",
                format.name(),
                100.0 * self.max_abs_error_frac,
                self.states,
                100.0 * ERROR_TARGET
            )
        })
    }
}
