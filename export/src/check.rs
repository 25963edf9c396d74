//! The export gate: how a fixed-point policy compares with the float one, and whether that is
//! close enough to ship.

use epersist_checkpoint::Policy;

use crate::quantize::{
    ARGMAX_AGREEMENT_TARGET, ArgmaxAgreement, QFormat, Quantized, RECORD_PREFIX, action_errors,
    argmax_agreement,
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
    /// A discrete policy's agreement of choices (absent for a continuous one).
    #[serde(skip_serializing_if = "Option::is_none")]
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
        if self.states == 0 {
            return Some("no rollout states to compare the fixed-point policy with".into());
        }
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

impl ExportCheck {
    /// The record line of this check of a `format` export: `passed (…)` with the measurement,
    /// or `failed: …` with why ([`Self::failure`]); only a passed record is embedded.
    pub fn record(&self, format: QFormat) -> String {
        if let Some(why) = self.failure(format) {
            return format!("{RECORD_PREFIX}failed: {why}");
        }
        match self.argmax {
            Some(a) => format!(
                "{RECORD_PREFIX}passed ({} chooses as the float policy on {:.3} % of {} rollout states, {} clear disagreements; gate {:.1} %, none clear)",
                format.name(),
                100.0 * a.agreement,
                a.states,
                a.clear_disagreements,
                100.0 * ARGMAX_AGREEMENT_TARGET
            ),
            None => format!(
                "{RECORD_PREFIX}passed ({} action within {:.4} % of the action range of the float policy's, mean {:.4} %, on {} rollout states; gate {:.0} %)",
                format.name(),
                100.0 * self.max_abs_error_frac,
                100.0 * self.mean_abs_error_frac,
                self.states,
                100.0 * ERROR_TARGET
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::embed::quantized_from_source;
    use crate::quantize::{HeadData, policy_source, quantize_policy};
    use epersist_checkpoint::{ActionSpec, Activation, Dense, Mlp};

    /// A small tanh network of `d_out` outputs over 3 observations, with a normaliser.
    fn network(d_out: usize, action: ActionSpec) -> Policy {
        let mut seed = 0x2545_F491_4F6C_DD1Du64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        };
        let mut dense = |d_in: usize, d_out: usize| Dense {
            d_in,
            d_out,
            weight: (0..d_in * d_out).map(|_| next()).collect(),
            bias: (0..d_out).map(|_| 0.2 * next()).collect(),
        };
        let actor = Mlp {
            layers: vec![dense(3, 16), dense(16, d_out)],
            activation: Activation::Tanh,
        };
        let (mean, var) = ([0.1, -0.2, 0.0], [0.5, 2.0, 1.0]);
        Policy::new(actor, action, Some((&mean, &var, 1e-8, 10.0)))
    }

    fn states() -> Vec<Vec<f32>> {
        (0..2000)
            .map(|k| {
                let t = k as f32 * 0.01;
                vec![t.sin(), 2.0 * (1.3 * t).cos(), (0.7 * t).sin() * t.cos()]
            })
            .collect()
    }

    #[test]
    fn several_continuous_actions_export_and_read_back_within_the_error_target() {
        let action = ActionSpec::Box {
            low: vec![-1.0, -2.0],
            high: vec![1.0, 0.5],
        };
        let policy = network(2, action);
        let q = quantize_policy(&policy, QFormat::Q15, Some(&states())).unwrap();
        let check = ExportCheck::measure(&q, &policy, &states());
        assert!(check.failure(QFormat::Q15).is_none(), "{check:?}");
        assert!(check.max_abs_error_frac > 0.0 && check.argmax.is_none());
        let source = policy_source(&q, "a test network", &check.record(QFormat::Q15));
        assert!(source.contains("epersist_qmlp::q_policy!") && source.contains("actions: ["));
        assert!(
            crate::quantize::check_record(&source).is_ok(),
            "the check is recorded"
        );
        assert!(!source.contains("epersist_firmware"));
        let back = quantized_from_source(&source).unwrap();
        assert_eq!(back.layers, q.layers);
        let (HeadData::Box { q: a, .. }, HeadData::Box { q: b, .. }) = (&back.head, &q.head) else {
            panic!("a Box head")
        };
        assert_eq!(a, b);
        // Both actions are clipped to their own bounds.
        q.with_policy(|p| {
            let (mut input, mut scratch, mut out) = ([0i16; 3], [0i16; 32], [0.0f32; 2]);
            p.act_into(&[1e6, -1e6, 1e6], &mut input, &mut scratch, &mut out)
                .unwrap();
            assert!((-1.0..=1.0).contains(&out[0]) && (-2.0..=0.5).contains(&out[1]));
        });
    }

    #[test]
    fn a_discrete_policy_exports_with_an_argmax_head_that_chooses_as_the_float_one() {
        let policy = network(3, ActionSpec::Discrete { n: 3 });
        let q = quantize_policy(&policy, QFormat::Q15, Some(&states())).unwrap();
        let a = argmax_agreement(&q, &policy, &states()).unwrap();
        assert_eq!(a.states, 2000);
        assert!(
            a.agreement >= ARGMAX_AGREEMENT_TARGET && a.clear_disagreements == 0,
            "{a:?}"
        );
        let check = ExportCheck::measure(&q, &policy, &states());
        let source = policy_source(&q, "a test network", &check.record(QFormat::Q15));
        assert!(source.contains("\n    argmax,\n"));
        assert!(source.contains("// Export check: passed (q15 chooses as the float policy"));
        let back = quantized_from_source(&source).unwrap();
        assert_eq!(back.head, HeadData::Argmax { n: 3 });
        // A network whose weights were scrambled after calibration chooses otherwise: the gate
        // sees it.
        let mut wrong = q.clone();
        wrong.layers[1].bias.reverse();
        let a = argmax_agreement(&wrong, &policy, &states()).unwrap();
        let check = ExportCheck {
            states: a.states,
            max_abs_error_frac: 0.0,
            mean_abs_error_frac: 0.0,
            argmax: Some(a),
        };
        assert!(check.failure(QFormat::Q15).is_some(), "{a:?}");
    }
}
