//! The safety supervisor: decides every tick whether the motors may run.
//!
//! Rules (each has a test):
//! - motors off at boot until the gyro is zeroed and the robot has been near upright
//!   (|pitch| < `rearm_deg`) for `rearm_ticks` consecutive ticks;
//! - tilt cut-off past `cutoff_deg` (45°, a hardware limit beyond the simulator's 30° episode
//!   end), re-armed only by the same near-upright hold;
//! - an IMU read error or a stale sample cuts the motors in that same tick;
//! - a tick that comes too late (software watchdog: the loop overran) cuts the motors; the
//!   board's hardware watchdog resets the chip if the loop stops altogether;
//! - battery below `undervoltage_v` cuts the motors until it is back above `rearm_v`;
//! - `STOP` from the link cuts the motors until `START`;
//! - no command on the link for `command_timeout_ticks` stops moving (speed and turn setpoints
//!   return to zero) but keeps balancing — cutting the motors of a balancing robot drops it.

use crate::error::{ConfigError, check_range};

/// Supervisor settings.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct SafetyConfig {
    /// Tilt cut-off, degrees.
    pub cutoff_deg: f32,
    /// Near-upright band for arming, degrees.
    pub rearm_deg: f32,
    /// Ticks the robot must stay in the band before the motors arm.
    pub rearm_ticks: u32,
    /// Identical consecutive raw samples that count as a frozen sensor.
    pub stale_ticks: u32,
    /// A tick more than this many microseconds after the previous one trips the watchdog.
    pub max_tick_gap_us: u32,
    /// Ticks without a link command before speed and turn return to zero.
    pub command_timeout_ticks: u32,
    /// Undervoltage cut-off, V.
    pub undervoltage_v: f32,
    /// Voltage to re-arm after an undervoltage cut, V.
    pub rearm_v: f32,
}

impl Default for SafetyConfig {
    /// The limits at the 200 Hz loop ([`Self::at_tick`] of 5 ms).
    fn default() -> Self {
        Self::at_tick(0.005)
    }
}

impl SafetyConfig {
    /// The limits for a loop ticking every `dt` seconds: 0.5 s upright hold, 100 ms frozen
    /// sensor, 2 periods of lateness, 1 s link timeout; 2S Li-ion: cut at 6.4 V (3.2 V/cell),
    /// re-arm at 6.8 V.
    pub fn at_tick(dt: f32) -> Self {
        let ticks = |s: f32| (libm::roundf(s / dt) as u32).max(1);
        Self {
            cutoff_deg: 45.0,
            rearm_deg: 5.0,
            rearm_ticks: ticks(0.5),
            stale_ticks: ticks(0.1),
            max_tick_gap_us: libm::roundf(2.0 * dt * 1e6) as u32,
            command_timeout_ticks: ticks(1.0),
            undervoltage_v: 6.4,
            rearm_v: 6.8,
        }
    }

    /// Checks the limits; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_range(
            self.cutoff_deg,
            1.0,
            90.0,
            "safety.cutoff_deg",
            "in [1, 90] degrees",
        )?;
        check_range(
            self.rearm_deg,
            0.1,
            self.cutoff_deg,
            "safety.rearm_deg",
            "in [0.1, cutoff_deg] degrees",
        )?;
        for (v, field) in [
            (self.rearm_ticks, "safety.rearm_ticks"),
            (self.stale_ticks, "safety.stale_ticks"),
            (self.max_tick_gap_us, "safety.max_tick_gap_us"),
            (self.command_timeout_ticks, "safety.command_timeout_ticks"),
        ] {
            if v == 0 {
                return Err(ConfigError::new(field, "at least 1"));
            }
        }
        check_range(
            self.undervoltage_v,
            0.0,
            100.0,
            "safety.undervoltage_v",
            "in [0, 100] V",
        )?;
        check_range(
            self.rearm_v,
            self.undervoltage_v,
            100.0,
            "safety.rearm_v",
            "in [undervoltage_v, 100] V",
        )?;
        Ok(())
    }
}

/// Why the motors are off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trip {
    /// Still zeroing the gyro.
    Calibrating,
    /// Gyro zeroing gave up: too noisy for the motion limit, or never held still (`START`
    /// zeroes again).
    ZeroingFailed,
    /// Waiting to be held near upright.
    NotUpright,
    /// Tilted past the cut-off.
    Tilt,
    /// The IMU did not answer.
    ImuError,
    /// The IMU returned the same sample too long.
    StaleSample,
    /// A tick came too late.
    Watchdog,
    /// The battery is too low.
    Undervoltage,
    /// Stopped from the link.
    Stopped,
}

impl Trip {
    /// A short name for telemetry.
    pub fn name(self) -> &'static str {
        match self {
            Self::Calibrating => "CALIB",
            Self::ZeroingFailed => "NOZERO",
            Self::NotUpright => "WAIT",
            Self::Tilt => "TILT",
            Self::ImuError => "IMUERR",
            Self::StaleSample => "STALE",
            Self::Watchdog => "WDOG",
            Self::Undervoltage => "LOWBAT",
            Self::Stopped => "STOP",
        }
    }
}

/// The supervisor's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafetyState {
    /// Motors may run.
    Armed,
    /// Motors off, and why.
    Off(Trip),
}

impl SafetyState {
    /// A short name for telemetry.
    pub fn name(self) -> &'static str {
        match self {
            Self::Armed => "RUN",
            Self::Off(t) => t.name(),
        }
    }
}

/// What the supervisor saw this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyInput {
    /// The IMU read succeeded.
    pub imu_ok: bool,
    /// The sample equals the previous one.
    pub same_sample: bool,
    /// Filtered pitch, degrees (None while calibrating).
    pub pitch_deg: Option<f32>,
    /// Gyro zeroing gave up.
    pub zeroing_failed: bool,
    /// Microseconds since the previous tick.
    pub tick_gap_us: u32,
    /// Battery voltage, if measured.
    pub battery_v: Option<f32>,
    /// A valid command arrived on the link since the previous tick.
    pub command_seen: bool,
}

/// The decision for this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyDecision {
    /// Motors may run.
    pub motors: bool,
    /// The motors were just armed: controllers should start fresh.
    pub just_armed: bool,
    /// The link timed out: speed and turn setpoints go to zero.
    pub link_timeout: bool,
}

/// The supervisor.
#[derive(Debug, Clone)]
pub struct Safety {
    config: SafetyConfig,
    state: SafetyState,
    upright_ticks: u32,
    same_ticks: u32,
    quiet_ticks: u32,
    stopped: bool,
    low_battery: bool,
}

impl Safety {
    /// Starts with the motors off until calibrated and upright.
    pub fn new(config: SafetyConfig) -> Self {
        Self {
            config,
            state: SafetyState::Off(Trip::Calibrating),
            upright_ticks: 0,
            same_ticks: 0,
            quiet_ticks: 0,
            stopped: false,
            low_battery: false,
        }
    }

    /// The current state.
    pub fn state(&self) -> SafetyState {
        self.state
    }

    /// `STOP` (true) or `START` (false) from the link.
    pub fn set_stopped(&mut self, stopped: bool) {
        self.stopped = stopped;
        if stopped {
            self.state = SafetyState::Off(Trip::Stopped);
            self.upright_ticks = 0;
        }
    }

    fn cut(&mut self, trip: Trip) -> SafetyDecision {
        self.state = SafetyState::Off(trip);
        self.upright_ticks = 0;
        SafetyDecision {
            motors: false,
            just_armed: false,
            link_timeout: self.quiet_ticks >= self.config.command_timeout_ticks,
        }
    }

    /// One tick's decision.
    pub fn update(&mut self, i: &SafetyInput) -> SafetyDecision {
        let c = self.config;
        self.quiet_ticks = if i.command_seen {
            0
        } else {
            self.quiet_ticks.saturating_add(1)
        };
        self.same_ticks = if i.imu_ok && i.same_sample {
            self.same_ticks.saturating_add(1)
        } else {
            0
        };
        if let Some(v) = i.battery_v {
            if !v.is_finite() || v < c.undervoltage_v {
                self.low_battery = true;
            } else if v > c.rearm_v {
                self.low_battery = false;
            }
        }
        if !i.imu_ok {
            return self.cut(Trip::ImuError);
        }
        if i.zeroing_failed {
            return self.cut(Trip::ZeroingFailed);
        }
        if self.same_ticks >= c.stale_ticks {
            return self.cut(Trip::StaleSample);
        }
        if i.tick_gap_us > c.max_tick_gap_us {
            return self.cut(Trip::Watchdog);
        }
        if self.low_battery {
            return self.cut(Trip::Undervoltage);
        }
        if self.stopped {
            return self.cut(Trip::Stopped);
        }
        let Some(pitch) = i.pitch_deg.filter(|p| p.is_finite()) else {
            return self.cut(Trip::Calibrating);
        };
        let link_timeout = self.quiet_ticks >= c.command_timeout_ticks;
        match self.state {
            SafetyState::Armed if pitch.abs() > c.cutoff_deg => self.cut(Trip::Tilt),
            SafetyState::Armed => SafetyDecision {
                motors: true,
                just_armed: false,
                link_timeout,
            },
            SafetyState::Off(trip) => {
                if pitch.abs() < c.rearm_deg {
                    self.upright_ticks += 1;
                } else {
                    self.upright_ticks = 0;
                    // Leaving the band after a tilt keeps the reason; otherwise wait.
                    if trip != Trip::Tilt {
                        self.state = SafetyState::Off(Trip::NotUpright);
                    }
                }
                if self.upright_ticks >= c.rearm_ticks {
                    self.state = SafetyState::Armed;
                    self.upright_ticks = 0;
                    SafetyDecision {
                        motors: true,
                        just_armed: true,
                        link_timeout,
                    }
                } else {
                    SafetyDecision {
                        motors: false,
                        just_armed: false,
                        link_timeout,
                    }
                }
            }
        }
    }
}

/// Scales a duty for battery sag: the policy and gains were tuned at `nominal_v`, so the duty is
/// multiplied by `nominal_v / battery_v` (at most ×1.5, and the result at most 1).
pub fn compensate(duty: f32, nominal_v: f32, battery_v: Option<f32>) -> f32 {
    match battery_v {
        Some(v) if v.is_finite() && v > 0.0 => (duty * (nominal_v / v).clamp(0.5, 1.5)).min(1.0),
        _ => duty,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok(pitch: f32) -> SafetyInput {
        SafetyInput {
            imu_ok: true,
            same_sample: false,
            pitch_deg: Some(pitch),
            zeroing_failed: false,
            tick_gap_us: 5_000,
            battery_v: Some(7.4),
            command_seen: true,
        }
    }

    fn armed() -> Safety {
        let mut s = Safety::new(SafetyConfig::default());
        for _ in 0..100 {
            s.update(&ok(1.0));
        }
        assert_eq!(s.state(), SafetyState::Armed);
        s
    }

    #[test]
    fn motors_stay_off_until_calibrated_and_held_upright() {
        let mut s = Safety::new(SafetyConfig::default());
        let calibrating = SafetyInput {
            pitch_deg: None,
            zeroing_failed: false,
            ..ok(0.0)
        };
        assert!(!s.update(&calibrating).motors);
        // Tilted 20°: never arms.
        for _ in 0..500 {
            assert!(!s.update(&ok(20.0)).motors);
        }
        assert_eq!(s.state(), SafetyState::Off(Trip::NotUpright));
        for k in 0..100 {
            let d = s.update(&ok(2.0));
            assert_eq!(d.motors, k == 99);
            assert_eq!(d.just_armed, k == 99);
        }
    }

    #[test]
    fn tilt_cuts_past_45_degrees_and_rearms_only_near_upright() {
        let mut s = armed();
        assert!(s.update(&ok(44.0)).motors);
        assert!(!s.update(&ok(46.0)).motors);
        assert_eq!(s.state(), SafetyState::Off(Trip::Tilt));
        // Back to 20°: still off, still a tilt trip.
        for _ in 0..300 {
            assert!(!s.update(&ok(20.0)).motors);
        }
        assert_eq!(s.state(), SafetyState::Off(Trip::Tilt));
        let armed_after = (0..200).position(|_| s.update(&ok(0.5)).motors);
        assert_eq!(armed_after, Some(99));
    }

    #[test]
    fn an_imu_error_or_a_frozen_sample_cuts_the_motors_at_once() {
        let mut s = armed();
        let err = SafetyInput {
            imu_ok: false,
            pitch_deg: None,
            zeroing_failed: false,
            ..ok(0.0)
        };
        assert!(!s.update(&err).motors);
        assert_eq!(s.state(), SafetyState::Off(Trip::ImuError));
        let mut s = armed();
        let same = SafetyInput {
            same_sample: true,
            ..ok(0.0)
        };
        let cut = (0..100).position(|_| !s.update(&same).motors);
        assert_eq!(cut, Some(19));
        assert_eq!(s.state(), SafetyState::Off(Trip::StaleSample));
    }

    #[test]
    fn a_late_tick_trips_the_watchdog() {
        let mut s = armed();
        let late = SafetyInput {
            tick_gap_us: 25_000,
            ..ok(0.0)
        };
        assert!(!s.update(&late).motors);
        assert_eq!(s.state(), SafetyState::Off(Trip::Watchdog));
    }

    #[test]
    fn undervoltage_cuts_with_hysteresis() {
        let mut s = armed();
        let bat = |v| SafetyInput {
            battery_v: Some(v),
            ..ok(0.0)
        };
        assert!(s.update(&bat(6.5)).motors);
        assert!(!s.update(&bat(6.3)).motors);
        for _ in 0..200 {
            assert!(
                !s.update(&bat(6.6)).motors,
                "re-armed inside the hysteresis"
            );
        }
        assert_eq!(s.state(), SafetyState::Off(Trip::Undervoltage));
        let back = (0..200).position(|_| s.update(&bat(7.0)).motors);
        assert_eq!(back, Some(99));
        assert!(compensate(0.5, 7.4, Some(6.8)) > 0.5);
        assert_eq!(compensate(0.9, 7.4, Some(5.0)), 1.0);
        assert_eq!(compensate(0.5, 7.4, None), 0.5);
    }

    #[test]
    fn stop_and_link_timeout() {
        let mut s = armed();
        s.set_stopped(true);
        assert!(!s.update(&ok(0.0)).motors);
        s.set_stopped(false);
        assert_eq!((0..200).position(|_| s.update(&ok(0.0)).motors), Some(99));
        let quiet = SafetyInput {
            command_seen: false,
            ..ok(0.0)
        };
        let timeout = (0..300).position(|_| s.update(&quiet).link_timeout);
        assert_eq!(timeout, Some(199));
        // Timing out keeps balancing.
        assert!(s.update(&quiet).motors);
    }
}
