//! What the paper compares controllers by, computed from one episode's trace.
//!
//! Definitions (all from the simulator's true pitch and position, from the disturbance on):
//! - settling time: the first time after which |pitch| stays within [`SETTLING_BAND_DEG`] to
//!   the end of the episode (none if it never does or the robot fell);
//! - overshoot: the largest pitch on the far side of upright from the initial excursion;
//! - oscillations: sign changes of pitch, counted with a ±[`CROSSING_HYSTERESIS_DEG`] band so
//!   that sensor-noise chatter around zero does not count;
//! - distance: the path length travelled (∫|ṗ| dt) until settled, or to the end if never;
//! - effort: mean u²; smoothness: mean |Δu| per step (lower is smoother);
//! - duty smoothness: mean |Δ signed duty| per step after dead-zone compensation (what the motors
//!   see: chattering around u = 0 jumps the duty by the whole dead zone, which |Δu| hides);
//! - reversals per second: sign changes of that duty (zero duties, motors off, skipped) per
//!   second; each costs the motor at least twice the dead-zone compensation's jump;
//! - steady duty smoothness: mean |Δ signed duty| over the steps without a reversal (what is
//!   left of the chatter once the reversals are counted apart);
//! - RMS pitch: after settling, degrees (none if never settled);
//! - speed RMS error: true forward speed against the command, from 1 s after each change of
//!   command ([`SPEED_SETTLE_S`]); only where a command was given.

use serde::Serialize;

/// |pitch| under this counts as settled, degrees.
pub const SETTLING_BAND_DEG: f64 = 2.0;
/// A zero crossing counts once pitch has gone this far past zero, degrees.
pub const CROSSING_HYSTERESIS_DEG: f64 = 0.25;
/// Speed tracking is scored from this long after each change of command, s.
pub const SPEED_SETTLE_S: f64 = 1.0;

/// One episode, one sample per controller decision.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Trace {
    /// Time of each sample, s.
    pub t: Vec<f64>,
    /// True pitch, degrees.
    pub pitch_deg: Vec<f64>,
    /// True position, m.
    pub position_m: Vec<f64>,
    /// Controller output.
    pub u: Vec<f64>,
    /// Left motor's signed duty after dead-zone compensation (robot envs; else the output):
    /// what the chatter measures count.
    pub duty: Vec<f64>,
    /// Right motor's signed duty likewise (the turn mixed in the other way).
    pub duty_right: Vec<f64>,
    /// True forward speed, m/s (robot envs; else 0).
    pub speed_mps: Vec<f64>,
    /// Commanded forward speed, m/s.
    pub command_mps: Vec<f64>,
    /// True ground position along the path's x (ahead at its start), m (path scenarios; else 0).
    pub x_m: Vec<f64>,
    /// True ground position along the path's y (left at its start), m.
    pub y_m: Vec<f64>,
    /// The firmware loop's dead-reckoned x in the same frame, m.
    pub est_x_m: Vec<f64>,
    /// The firmware loop's dead-reckoned y, m.
    pub est_y_m: Vec<f64>,
    /// The follower had reached the path's end.
    pub path_done: Vec<bool>,
}

/// One sample of a [`Trace`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Sample {
    /// Time, s.
    pub t: f64,
    /// True pitch, degrees.
    pub pitch_deg: f64,
    /// True position, m.
    pub position_m: f64,
    /// Controller output.
    pub u: f64,
    /// Left motor's signed duty after dead-zone compensation.
    pub duty: f64,
    /// Right motor's signed duty after dead-zone compensation.
    pub duty_right: f64,
    /// True forward speed, m/s.
    pub speed_mps: f64,
    /// Commanded forward speed, m/s.
    pub command_mps: f64,
    /// True x on the path's frame, m.
    pub x_m: f64,
    /// True y on the path's frame, m.
    pub y_m: f64,
    /// Estimated x, m.
    pub est_x_m: f64,
    /// Estimated y, m.
    pub est_y_m: f64,
    /// The path's end was reached.
    pub path_done: bool,
}

impl Trace {
    /// Appends one sample.
    pub fn push(&mut self, s: Sample) {
        self.t.push(s.t);
        self.pitch_deg.push(s.pitch_deg);
        self.position_m.push(s.position_m);
        self.u.push(s.u);
        self.duty.push(s.duty);
        self.duty_right.push(s.duty_right);
        self.speed_mps.push(s.speed_mps);
        self.command_mps.push(s.command_mps);
        self.x_m.push(s.x_m);
        self.y_m.push(s.y_m);
        self.est_x_m.push(s.est_x_m);
        self.est_y_m.push(s.est_y_m);
        self.path_done.push(s.path_done);
    }
}

/// Mean |Δx| per step.
fn mean_abs_step(x: &[f64]) -> f64 {
    if x.len() > 1 {
        x.windows(2).map(|w| (w[1] - w[0]).abs()).sum::<f64>() / (x.len() - 1) as f64
    } else {
        0.0
    }
}

/// The metrics of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EpisodeMetrics {
    /// Seconds from the disturbance until |pitch| stays in the band; None if never.
    pub settling_time_s: Option<f64>,
    /// Largest pitch past upright on the side opposite the first excursion, degrees.
    pub overshoot_deg: f64,
    /// Zero crossings of pitch (with hysteresis).
    pub oscillations: u32,
    /// Path length until settled (or to the end), m.
    pub distance_m: f64,
    /// Mean u².
    pub effort: f64,
    /// Mean |Δu| per step.
    pub smoothness: f64,
    /// Mean |Δ signed duty| per step after dead-zone compensation.
    pub duty_smoothness: f64,
    /// Sign changes of the signed duty per second (zero duties skipped).
    pub reversals_per_s: f64,
    /// Mean |Δ signed duty| over the steps without a reversal.
    pub steady_duty_smoothness: f64,
    /// RMS pitch after settling, degrees; None if never settled.
    pub rms_pitch_deg: Option<f64>,
    /// RMS of true speed minus command from [`SPEED_SETTLE_S`] after each change of command,
    /// m/s; None without a non-zero command.
    pub speed_rms_error_mps: Option<f64>,
}

impl EpisodeMetrics {
    /// The metrics of an episode without samples: no settling, every amount 0.
    pub const EMPTY: Self = Self {
        settling_time_s: None,
        overshoot_deg: 0.0,
        oscillations: 0,
        distance_m: 0.0,
        effort: 0.0,
        smoothness: 0.0,
        duty_smoothness: 0.0,
        reversals_per_s: 0.0,
        steady_duty_smoothness: 0.0,
        rms_pitch_deg: None,
        speed_rms_error_mps: None,
    };

    /// Metrics of `trace` counted from time `from` (the disturbance); `fell` marks an episode
    /// that ended by falling (never settled).
    pub fn of(trace: &Trace, from: f64, fell: bool) -> Self {
        let start = trace
            .t
            .iter()
            .position(|&t| t >= from)
            .unwrap_or(trace.t.len());
        let t = &trace.t[start..];
        let th = &trace.pitch_deg[start..];
        let p = &trace.position_m[start..];
        let u = &trace.u[start..];
        let n = t.len();
        if n == 0 {
            return Self::EMPTY;
        }
        // The last sample outside the band; settled from the next one on.
        let settled_index = match th.iter().rposition(|v| v.abs() > SETTLING_BAND_DEG) {
            None => Some(0),
            Some(i) if i + 1 < n => Some(i + 1),
            Some(_) => None,
        };
        let settled_index = if fell { None } else { settled_index };
        let settling_time_s = settled_index.map(|i| t[i] - from);
        let first_sign = th
            .iter()
            .find(|v| v.abs() > CROSSING_HYSTERESIS_DEG)
            .map_or(0.0, |v| v.signum());
        let overshoot_deg = th.iter().map(|v| -first_sign * v).fold(0.0, f64::max);
        let mut oscillations = 0;
        let mut side = 0.0;
        for &v in th {
            if v.abs() > CROSSING_HYSTERESIS_DEG {
                let s = v.signum();
                if side != 0.0 && s != side {
                    oscillations += 1;
                }
                side = s;
            }
        }
        let end = settled_index.unwrap_or(n - 1);
        let distance_m = p[..=end].windows(2).map(|w| (w[1] - w[0]).abs()).sum();
        let effort = u.iter().map(|v| v * v).sum::<f64>() / n as f64;
        let smoothness = mean_abs_step(u);
        let duty_smoothness = mean_abs_step(&trace.duty[start..]);
        let (reversals_per_s, steady_duty_smoothness) = reversals(&trace.duty[start..], t);
        let rms = |v: &mut dyn Iterator<Item = f64>| {
            let (sum, k) = v.fold((0.0, 0usize), |(s, k), x| (s + x * x, k + 1));
            (k > 0).then(|| (sum / k as f64).sqrt())
        };
        let rms_pitch_deg = settled_index.and_then(|i| rms(&mut th[i..].iter().copied()));
        // Speed error from SPEED_SETTLE_S after each change of command.
        let cmd = &trace.command_mps;
        let speed_rms_error_mps = if cmd.iter().any(|c| *c != 0.0) {
            let mut changed_at = trace.t.first().copied().unwrap_or(0.0);
            let mut errors = Vec::new();
            for i in 0..trace.t.len() {
                if i > 0 && cmd[i] != cmd[i - 1] {
                    changed_at = trace.t[i];
                }
                if trace.t[i] >= changed_at + SPEED_SETTLE_S {
                    errors.push(trace.speed_mps[i] - cmd[i]);
                }
            }
            // A robot that fell before the end is scored on what it tracked, and counted as
            // fallen by the success rate.
            rms(&mut errors.into_iter())
        } else {
            None
        };
        Self {
            settling_time_s,
            overshoot_deg,
            oscillations,
            distance_m,
            effort,
            smoothness,
            duty_smoothness,
            reversals_per_s,
            steady_duty_smoothness,
            rms_pitch_deg,
            speed_rms_error_mps,
        }
    }
}

/// Reversals of `duty` per second over the times `t`, and the mean |Δduty| over the steps that
/// are not one. A reversal is a duty whose sign differs from the last non-zero duty's.
fn reversals(duty: &[f64], t: &[f64]) -> (f64, f64) {
    let (mut count, mut last_sign) = (0u32, 0.0);
    let (mut steady_sum, mut steady_steps) = (0.0, 0u32);
    for (i, &d) in duty.iter().enumerate() {
        let reversed = d != 0.0 && last_sign != 0.0 && d.signum() != last_sign;
        if reversed {
            count += 1;
        } else if i > 0 {
            steady_sum += (d - duty[i - 1]).abs();
            steady_steps += 1;
        }
        if d != 0.0 {
            last_sign = d.signum();
        }
    }
    let span = match (t.first(), t.last()) {
        (Some(a), Some(b)) if b > a => b - a,
        _ => 0.0,
    };
    (
        if span > 0.0 {
            f64::from(count) / span
        } else {
            0.0
        },
        if steady_steps > 0 {
            steady_sum / f64::from(steady_steps)
        } else {
            0.0
        },
    )
}

/// Means over episodes (settling time and distance over the settled ones).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MetricsSummary {
    /// Fraction of episodes that settled.
    pub settled_rate: f64,
    /// Mean settling time of the settled episodes, s (None if none settled).
    pub settling_time_s: Option<f64>,
    /// Largest settling time of the settled episodes, s.
    pub max_settling_time_s: Option<f64>,
    /// Mean overshoot, degrees.
    pub overshoot_deg: f64,
    /// Mean zero crossings.
    pub oscillations: f64,
    /// Mean path length until settled, over the settled episodes, m.
    pub distance_m: Option<f64>,
    /// Mean u².
    pub effort: f64,
    /// Mean |Δu|.
    pub smoothness: f64,
    /// Mean |Δ signed duty|.
    pub duty_smoothness: f64,
    /// Mean reversals of the signed duty per second.
    pub reversals_per_s: f64,
    /// Mean |Δ signed duty| over the steps without a reversal.
    pub steady_duty_smoothness: f64,
    /// Mean RMS pitch after settling, over the settled episodes, degrees.
    pub rms_pitch_deg: Option<f64>,
    /// Mean speed RMS error over the episodes with a command, m/s.
    pub speed_rms_error_mps: Option<f64>,
}

impl MetricsSummary {
    /// Summarises per-episode metrics.
    pub fn of(m: &[EpisodeMetrics]) -> Self {
        let n = m.len().max(1) as f64;
        let settled: Vec<&EpisodeMetrics> =
            m.iter().filter(|e| e.settling_time_s.is_some()).collect();
        let mean_settled = |f: &dyn Fn(&EpisodeMetrics) -> f64| {
            (!settled.is_empty())
                .then(|| settled.iter().map(|e| f(e)).sum::<f64>() / settled.len() as f64)
        };
        Self {
            settled_rate: settled.len() as f64 / n,
            settling_time_s: mean_settled(&|e| e.settling_time_s.unwrap_or(0.0)),
            max_settling_time_s: settled
                .iter()
                .filter_map(|e| e.settling_time_s)
                .reduce(f64::max),
            overshoot_deg: m.iter().map(|e| e.overshoot_deg).sum::<f64>() / n,
            oscillations: m.iter().map(|e| f64::from(e.oscillations)).sum::<f64>() / n,
            distance_m: mean_settled(&|e| e.distance_m),
            effort: m.iter().map(|e| e.effort).sum::<f64>() / n,
            smoothness: m.iter().map(|e| e.smoothness).sum::<f64>() / n,
            duty_smoothness: m.iter().map(|e| e.duty_smoothness).sum::<f64>() / n,
            reversals_per_s: m.iter().map(|e| e.reversals_per_s).sum::<f64>() / n,
            steady_duty_smoothness: m.iter().map(|e| e.steady_duty_smoothness).sum::<f64>() / n,
            rms_pitch_deg: mean_settled(&|e| e.rms_pitch_deg.unwrap_or(0.0)),
            speed_rms_error_mps: {
                let v: Vec<f64> = m.iter().filter_map(|e| e.speed_rms_error_mps).collect();
                (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace(pitch: &[f64], pos: &[f64], u: &[f64]) -> Trace {
        let mut tr = Trace::default();
        for i in 0..pitch.len() {
            tr.push(Sample {
                t: i as f64 * 0.5,
                pitch_deg: pitch[i],
                position_m: pos[i],
                u: u[i],
                duty: u[i],
                ..Sample::default()
            });
        }
        tr
    }

    #[test]
    fn duty_smoothness_sees_dead_zone_chatter_and_tracking_is_scored_after_each_step() {
        // Chattering around u = 0 through a 0.2 dead zone: |Δu| is small, the duty jumps.
        let mut tr = Trace::default();
        for i in 0..10 {
            let u = if i % 2 == 0 { 0.01 } else { -0.01 };
            tr.push(Sample {
                t: f64::from(i) * 0.5,
                u,
                duty: 0.2 * u.signum() + 0.8 * u,
                // Command 0.1 from 1 s; the robot reaches it at 2.5 s.
                command_mps: if i >= 2 { 0.1 } else { 0.0 },
                speed_mps: if i >= 5 { 0.1 } else { 0.0 },
                ..Sample::default()
            });
        }
        let m = EpisodeMetrics::of(&tr, 0.0, false);
        assert!((m.smoothness - 0.02).abs() < 1e-12);
        // Every step reverses: 9 reversals over 4.5 s, and no steady step.
        assert!(
            (m.reversals_per_s - 2.0).abs() < 1e-12,
            "{}",
            m.reversals_per_s
        );
        assert_eq!(m.steady_duty_smoothness, 0.0);
        assert!(
            (m.duty_smoothness - 0.416).abs() < 1e-9,
            "{}",
            m.duty_smoothness
        );
        assert_eq!(m.rms_pitch_deg, Some(0.0));
        // Scored from 2.0 s (index 4, error 0.1) on: errors [0.1, 0, 0, 0, 0, 0] plus the
        // samples before 1 s after the first step are left out.
        let e = m.speed_rms_error_mps.unwrap();
        assert!((e - (0.01f64 / 6.0).sqrt()).abs() < 1e-12, "{e}");
        assert_eq!(
            EpisodeMetrics::of(&trace(&[0.0], &[0.0], &[0.0]), 0.0, false).speed_rms_error_mps,
            None
        );
    }

    #[test]
    fn reversals_are_sign_changes_across_zero_duties_and_the_rest_is_steady() {
        // +0.3, 0 (off), −0.3: one reversal across the stop; then −0.3 → −0.5 steady.
        let duty = [0.3, 0.0, -0.3, -0.5, -0.5];
        let t = [0.0, 0.5, 1.0, 1.5, 2.0];
        let (per_s, steady) = reversals(&duty, &t);
        assert_eq!(per_s, 0.5);
        // Steady steps: 0.3 → 0 (0.3), −0.3 → −0.5 (0.2), −0.5 → −0.5 (0).
        assert!((steady - 0.5 / 3.0).abs() < 1e-12, "{steady}");
        assert_eq!(reversals(&[0.0, 0.2, 0.4], &[0.0, 1.0, 2.0]).0, 0.0);
        assert_eq!(reversals(&[], &[]), (0.0, 0.0));
    }

    #[test]
    fn a_known_trace_gives_known_metrics() {
        // Starts at +10°, crosses to −3° (overshoot 3), back to +1 (second crossing), settles.
        let pitch = [10.0, 4.0, -3.0, -1.0, 1.0, 0.5, 0.2, 0.1];
        let pos = [0.0, 0.1, 0.3, 0.2, 0.2, 0.25, 0.25, 0.25];
        let u = [1.0, 0.5, -0.5, 0.0, 0.0, 0.0, 0.0, 0.0];
        let m = EpisodeMetrics::of(&trace(&pitch, &pos, &u), 0.0, false);
        // Last sample outside ±2° is index 2 (−3°): settled from index 3, t = 1.5 s.
        assert_eq!(m.settling_time_s, Some(1.5));
        assert_eq!(m.overshoot_deg, 3.0);
        assert_eq!(m.oscillations, 2);
        // Path until index 3: 0.1 + 0.2 + 0.1.
        assert!((m.distance_m - 0.4).abs() < 1e-12);
        assert!((m.effort - 1.5 / 8.0).abs() < 1e-12);
        assert!((m.smoothness - 2.0 / 7.0).abs() < 1e-12);
    }

    #[test]
    fn a_fall_or_a_late_excursion_never_settles() {
        let m = EpisodeMetrics::of(&trace(&[1.0, 5.0], &[0.0, 0.0], &[0.0, 0.0]), 0.0, false);
        assert_eq!(m.settling_time_s, None);
        let m = EpisodeMetrics::of(&trace(&[1.0, 1.0], &[0.0, 0.0], &[0.0, 0.0]), 0.0, true);
        assert_eq!(m.settling_time_s, None);
        // Noise within the hysteresis band is not an oscillation.
        let m = EpisodeMetrics::of(
            &trace(&[0.1, -0.1, 0.2, -0.2], &[0.0; 4], &[0.0; 4]),
            0.0,
            false,
        );
        assert_eq!((m.oscillations, m.settling_time_s), (0, Some(0.0)));
    }

    #[test]
    fn metrics_count_from_the_disturbance() {
        // Upright until 1 s, pushed to 4°, back by 2 s.
        let pitch = [0.0, 0.0, 4.0, 3.0, 1.0, 0.0];
        let m = EpisodeMetrics::of(&trace(&pitch, &[0.0; 6], &[0.0; 6]), 1.0, false);
        assert_eq!(m.settling_time_s, Some(1.0));
        let s = MetricsSummary::of(&[
            m,
            EpisodeMetrics {
                settling_time_s: None,
                ..m
            },
        ]);
        assert_eq!((s.settled_rate, s.settling_time_s), (0.5, Some(1.0)));
    }
}
