//! How far one controller falls short of another on the measures `eval` reports, over one set
//! of episodes: what `tune-pid --no-regression` holds its candidates to.
//!
//! "At least as good on every measure" is each mean `eval` prints (upright and settled rates,
//! settling time, overshoot, oscillations, distance, drift, effort, |Δu|, |Δduty|, RMS pitch,
//! speed error) no worse than the other's. A shortfall is the worst of them: ten times a rate's
//! drop in points (base − value: one fall in 24 episodes is 0.42, as the tuning cost makes a
//! fall outweigh any measure), else a measure's excess relative to the other's value (0.5 is
//! 50 % worse). Relative excesses are taken over a floor per measure, the smallest value that
//! still means something (a 1 ms settling time is not ten times better than 10 ms), so a
//! near-zero measure does not turn a negligible difference into a large one. Settling time,
//! distance and RMS pitch are means over the settled episodes, as `eval` reports them. A set
//! that fell in every episode holds another to its rates alone: its other measures end with its
//! falls, so one that stays up longer would "lose" oscillations, drift and effort to them (the
//! shipped gains fall on every speed track).

use crate::episodes::{EpisodeResult, EvalSummary};
use crate::metrics::{EpisodeMetrics, MetricsSummary};

/// The `eval` measures of one set of episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measures {
    /// Fraction of episodes that stayed up (`eval`'s `success_rate`).
    pub success_rate: f64,
    /// Mean drift at the end, m.
    pub drift_m: f64,
    /// The per-episode metrics' means, as `eval` averages them.
    pub summary: MetricsSummary,
}

/// One measure on which a set of episodes is worse than another's.
#[derive(Debug, Clone, PartialEq)]
pub struct Shortfall {
    /// The measure, as `eval`'s CSV names it.
    pub measure: &'static str,
    /// This set's value.
    pub value: f64,
    /// The other set's value.
    pub other: f64,
    /// How much worse: ten times a rate's drop in points, else the excess relative to the
    /// other's value.
    pub by: f64,
}

impl std::fmt::Display for Shortfall {
    /// `measure value against other (by)`: a rate's drop in points, else the relative excess.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} {:.4} against {:.4} ",
            self.measure, self.value, self.other
        )?;
        if self.measure.ends_with("_rate") {
            write!(f, "({:.1} points)", 100.0 * (self.other - self.value))
        } else {
            write!(f, "(+{:.1} %)", 100.0 * self.by)
        }
    }
}

/// A rate's drop in points counts this many times over (see the module docs).
const RATE_WEIGHT: f64 = 10.0;

/// One measure of a set of episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasureValue {
    /// The measure, as `eval`'s CSV names it.
    pub measure: &'static str,
    /// Higher is better (the rates); else lower is.
    pub higher_is_better: bool,
    /// The smallest value that still means something, for relative differences (see the
    /// module docs; 0 for the rates, whose differences are absolute).
    pub floor: f64,
    /// Its value; None where it has none (nothing settled, no command).
    pub value: Option<f64>,
}

/// Whether `value` is worse than `other` on a measure oriented so.
pub fn is_worse(higher_is_better: bool, value: f64, other: f64) -> bool {
    if higher_is_better {
        value < other
    } else {
        value > other
    }
}

/// A measure lower values of which are better: its CSV name, its floor (see the module docs)
/// and where it is read.
type LowerIsBetter = (&'static str, f64, fn(&Measures) -> Option<f64>);

const LOWER_IS_BETTER: [LowerIsBetter; 12] = [
    ("settling_time_s", 0.01, |m| m.summary.settling_time_s),
    ("overshoot_deg", 0.01, |m| Some(m.summary.overshoot_deg)),
    ("oscillations", 0.1, |m| Some(m.summary.oscillations)),
    ("distance_m", 1e-3, |m| m.summary.distance_m),
    ("drift_m", 1e-3, |m| Some(m.drift_m)),
    ("effort", 1e-5, |m| Some(m.summary.effort)),
    ("smoothness", 1e-5, |m| Some(m.summary.smoothness)),
    ("duty_smoothness", 1e-5, |m| Some(m.summary.duty_smoothness)),
    ("reversals_per_s", 0.01, |m| Some(m.summary.reversals_per_s)),
    ("steady_duty_smoothness", 1e-5, |m| {
        Some(m.summary.steady_duty_smoothness)
    }),
    ("rms_pitch_deg", 0.01, |m| m.summary.rms_pitch_deg),
    ("speed_rms_error_mps", 1e-3, |m| {
        m.summary.speed_rms_error_mps
    }),
];

impl Measures {
    /// The measures of `results`, as `eval` reports them.
    pub fn of(results: &[EpisodeResult]) -> Self {
        let summary = EvalSummary::of(results);
        let metrics: Vec<EpisodeMetrics> = results.iter().map(|r| r.metrics).collect();
        Self {
            success_rate: summary.success_rate,
            drift_m: summary.mean_drift_m,
            summary: MetricsSummary::of(&metrics),
        }
    }

    /// Every measure `eval` reports, in its table's order, with its value (None where it has
    /// none: nothing settled, no command).
    pub fn values(&self) -> Vec<MeasureValue> {
        let rate = |measure, value| MeasureValue {
            measure,
            higher_is_better: true,
            floor: 0.0,
            value: Some(value),
        };
        let mut out = vec![
            rate("success_rate", self.success_rate),
            rate("settled_rate", self.summary.settled_rate),
        ];
        out.extend(
            LOWER_IS_BETTER
                .iter()
                .map(|&(measure, floor, read)| MeasureValue {
                    measure,
                    higher_is_better: false,
                    floor,
                    value: read(self),
                }),
        );
        out
    }

    /// [`Measures::values`] as far as another set can be held to them: a set that fell in every
    /// episode has only its rates, its other measures ending with its falls.
    pub fn held_values(&self) -> Vec<MeasureValue> {
        let fell = self.success_rate == 0.0;
        self.values()
            .into_iter()
            .map(|mut v| {
                if fell && !v.higher_is_better {
                    v.value = None;
                }
                v
            })
            .collect()
    }

    /// Every measure on which these are worse than `other`'s, worst first.
    pub fn shortfalls(&self, other: &Self) -> Vec<Shortfall> {
        let mut out = Vec::new();
        for (mine, theirs) in self.values().into_iter().zip(other.held_values()) {
            // A measure the other set has not got (none settled, no command, only falls) holds
            // nothing to; one it has and this set lacks is a settling lost, which the rate
            // counts.
            let (Some(value), Some(base)) = (mine.value, theirs.value) else {
                continue;
            };
            if !is_worse(mine.higher_is_better, value, base) {
                continue;
            }
            out.push(Shortfall {
                measure: mine.measure,
                value,
                other: base,
                by: if mine.higher_is_better {
                    RATE_WEIGHT * (base - value)
                } else {
                    (value - base) / base.abs().max(mine.floor)
                },
            });
        }
        out.sort_by(|a, b| b.by.total_cmp(&a.by));
        out
    }

    /// The worst shortfall against `other`: 0 when at least as good on every measure.
    pub fn shortfall(&self, other: &Self) -> f64 {
        self.shortfalls(other).first().map_or(0.0, |s| s.by)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn measures(upright: f64, settling: Option<f64>, overshoot: f64, drift: f64) -> Measures {
        Measures {
            success_rate: upright,
            drift_m: drift,
            summary: MetricsSummary {
                settled_rate: upright,
                settling_time_s: settling,
                max_settling_time_s: settling,
                overshoot_deg: overshoot,
                oscillations: 4.0,
                distance_m: settling.map(|_| 0.01),
                effort: 0.01,
                smoothness: 0.01,
                duty_smoothness: 0.02,
                reversals_per_s: 0.0,
                steady_duty_smoothness: 0.02,
                rms_pitch_deg: settling.map(|_| 0.3),
                speed_rms_error_mps: None,
            },
        }
    }

    #[test]
    fn every_measure_counts_relative_to_the_other_and_a_lost_rate_absolutely() {
        let base = measures(1.0, Some(0.5), 2.0, 0.10);
        assert_eq!(base.shortfall(&base), 0.0);
        // Better on one, worse on none: no shortfall, whichever is better elsewhere.
        assert_eq!(measures(1.0, Some(0.4), 2.0, 0.10).shortfall(&base), 0.0);
        // 25 % more overshoot and 10 % more drift: the worst is named first.
        let worse = measures(1.0, Some(0.4), 2.5, 0.11);
        let s = worse.shortfalls(&base);
        assert_eq!(
            s.iter().map(|s| s.measure).collect::<Vec<_>>(),
            ["overshoot_deg", "drift_m"]
        );
        assert!((s[0].by - 0.25).abs() < 1e-12 && (s[1].by - 0.1).abs() < 1e-9);
        // 4 points of the episodes lost weigh 0.4, more than the 25 % overshoot above.
        assert!((measures(0.96, Some(0.5), 2.0, 0.10).shortfall(&base) - 0.4).abs() < 1e-12);
        // Never settling where the other settles is counted by the rate, not skipped.
        assert_eq!(measures(0.0, None, 2.0, 0.1).shortfall(&base), 10.0);
        // A near-zero measure is compared over its floor: 0.0001° against 0 is not infinite.
        let zero = measures(1.0, Some(0.5), 0.0, 0.10);
        let tiny = measures(1.0, Some(0.5), 0.0001, 0.10);
        assert!((tiny.shortfall(&zero) - 0.01).abs() < 1e-12);
        // Against a set that fell every time only the rates count: staying up longer, with
        // more drift and overshoot than its falls had, is no shortfall; falling as often and
        // settling less is.
        let fell = measures(0.0, None, 2.0, 0.10);
        assert_eq!(measures(0.5, Some(0.5), 9.0, 0.9).shortfall(&fell), 0.0);
        assert_eq!(measures(0.0, None, 9.0, 0.9).shortfall(&fell), 0.0);
        let mut settled_less = fell;
        settled_less.summary.settled_rate = 0.2;
        assert!((measures(0.0, None, 2.0, 0.1).shortfall(&settled_less) - 2.0).abs() < 1e-12);
    }
}
