//! The loop contract: every setting the simulator and the chip must agree on to run the same
//! control loop — tick period and decision cadence, the observation a policy sees, sensing (the
//! MPU6050's ranges and low-pass filter as the driver programs them, mounting, filter α, gyro
//! zeroing), actuation (dead-zone compensation, drive mode), the encoderless speed estimator,
//! the cascade's gains, battery compensation and the tick-counted safety limits — as one value.
//!
//! [`crate::ControlLoop::from_config`] is the only way a loop is built: the board builds it from
//! the `LOOP` const the exporter writes beside the weights, the simulator from its training
//! configuration, the software-in-the-loop tests from either. Checkpoints store it (as JSON,
//! with the `serde` feature); exported sources store it as [`LoopConfig::encode`]'s words, which
//! [`LoopConfig::decode`] reads back in a `const`.

use crate::actuation::{Actuation, DriveMode};
use crate::axes::{Axis, AxisMap};
use crate::balance::{Balance, BalanceGains, SpeedEstimatorConfig};
use crate::error::{ConfigError, check_range};
use crate::imu::Dlpf;
use crate::imu::{AccelRange, GyroRange};
use crate::pid::PidGains;
use crate::safety::SafetyConfig;
use crate::sensing::{Sensing, SensingConfig};

/// Most past actions a policy observation can carry.
pub const MAX_HISTORY: usize = 8;

/// Most values an observation can hold.
pub const MAX_OBS: usize = 16;

/// One value of a policy's observation, computed by the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum Feature {
    /// Filtered pitch (eq. 5), rad.
    Pitch,
    /// Zeroed gyro pitch rate, rad/s.
    PitchRate,
    /// The loop's output `k + 1` decisions ago (0: the last one), in [−1, 1].
    PastAction(u8),
    /// The encoderless ground-speed estimate ([`crate::SpeedEstimator`]), m/s.
    EstimatedSpeed,
    /// The estimated position minus the setpoint that integrates the speed command, m.
    PositionError,
    /// The commanded forward speed (`SPEED`), m/s.
    SpeedCommand,
}

impl Feature {
    /// The feature's name as reports print it (`past_action` carries its index separately).
    pub const fn name(self) -> &'static str {
        match self {
            Self::Pitch => "pitch",
            Self::PitchRate => "pitch_rate",
            Self::PastAction(_) => "past_action",
            Self::EstimatedSpeed => "estimated_speed",
            Self::PositionError => "position_error",
            Self::SpeedCommand => "speed_command",
        }
    }

    const fn code(self) -> u32 {
        match self {
            Self::Pitch => 0,
            Self::PitchRate => 1,
            Self::EstimatedSpeed => 2,
            Self::PositionError => 3,
            Self::SpeedCommand => 4,
            Self::PastAction(k) => 0x100 + k as u32,
        }
    }

    const fn from_code(c: u32) -> Option<Self> {
        Some(match c {
            0 => Self::Pitch,
            1 => Self::PitchRate,
            2 => Self::EstimatedSpeed,
            3 => Self::PositionError,
            4 => Self::SpeedCommand,
            0x100..0x110 => Self::PastAction((c - 0x100) as u8),
            _ => return None,
        })
    }
}

/// The observation layout: which [`Feature`]s, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Observation {
    features: [Feature; MAX_OBS],
    len: u8,
}

impl Observation {
    /// `[pitch, pitch rate, a₋₁, …, a₋ₖ]`, the layout policies were first trained on.
    pub const fn standard(history: usize) -> Self {
        let mut features = [Feature::Pitch; MAX_OBS];
        features[1] = Feature::PitchRate;
        let mut k = 0;
        while k < history && 2 + k < MAX_OBS {
            features[2 + k] = Feature::PastAction(k as u8);
            k += 1;
        }
        Self {
            features,
            len: (2 + k) as u8,
        }
    }

    /// A layout of `features`; refuses more than [`MAX_OBS`], repeats, and past actions that are
    /// not `0, 1, …, k−1` each once or reach beyond [`MAX_HISTORY`].
    pub fn new(features: &[Feature]) -> Result<Self, ConfigError> {
        if features.is_empty() || features.len() > MAX_OBS {
            return Err(ConfigError::new(
                "loop.observation",
                "between 1 and 16 features",
            ));
        }
        let mut o = Self {
            features: [Feature::Pitch; MAX_OBS],
            len: features.len() as u8,
        };
        o.features[..features.len()].copy_from_slice(features);
        o.validate()?;
        Ok(o)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let f = self.features();
        if f.is_empty() {
            return Err(ConfigError::new("loop.observation", "at least one feature"));
        }
        for (i, a) in f.iter().enumerate() {
            if f[..i].contains(a) {
                return Err(ConfigError::new(
                    "loop.observation",
                    "each feature at most once",
                ));
            }
            if let Feature::PastAction(k) = a
                && usize::from(*k) >= self.history()
            {
                return Err(ConfigError::new(
                    "loop.observation",
                    "past actions 0, 1, … k−1 without gaps",
                ));
            }
        }
        if self.history() > MAX_HISTORY {
            return Err(ConfigError::new(
                "loop.observation",
                "at most 8 past actions",
            ));
        }
        Ok(())
    }

    /// The features in order.
    pub fn features(&self) -> &[Feature] {
        &self.features[..usize::from(self.len).min(MAX_OBS)]
    }

    /// Values in an observation.
    pub const fn len(&self) -> usize {
        self.len as usize
    }

    /// Never true for a valid layout.
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// How many past actions the loop must remember.
    pub fn history(&self) -> usize {
        self.features()
            .iter()
            .filter(|f| matches!(f, Feature::PastAction(_)))
            .count()
    }
}

#[cfg(feature = "serde")]
impl serde::Serialize for Observation {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.features())
    }
}

#[cfg(feature = "serde")]
impl<'de> serde::Deserialize<'de> for Observation {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Seq;
        impl<'de> serde::de::Visitor<'de> for Seq {
            type Value = Observation;
            fn expecting(&self, f: &mut core::fmt::Formatter) -> core::fmt::Result {
                f.write_str("a list of at most 16 observation features")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<Observation, A::Error> {
                let mut buf = [Feature::Pitch; MAX_OBS];
                let mut n = 0;
                while let Some(f) = a.next_element::<Feature>()? {
                    if n == MAX_OBS {
                        return Err(serde::de::Error::invalid_length(n + 1, &self));
                    }
                    buf[n] = f;
                    n += 1;
                }
                Observation::new(&buf[..n]).map_err(serde::de::Error::custom)
            }
        }
        d.deserialize_seq(Seq)
    }
}

/// Everything the control loop runs by (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct LoopConfig {
    /// Sensing: the tick period (`dt`), the MPU6050's ranges and DLPF, mounting, filter α, zeroing.
    pub sensing: SensingConfig,
    /// Ticks per decision of the controller (policy or PID cascade); the output holds between.
    pub decision_ticks: u32,
    /// What a policy sees, in order.
    pub observation: Observation,
    /// Dead-zone compensation and the L298N drive mode.
    pub actuation: Actuation,
    /// The encoderless speed estimator's motor model.
    pub estimator: SpeedEstimatorConfig,
    /// The PID cascade's gains (the `MODE PID` controller and the fallback).
    pub gains: BalanceGains,
    /// Battery voltage the controllers were tuned at; duty is scaled for sag, V.
    pub nominal_battery_v: f32,
    /// The safety supervisor's limits (tick counts at this loop's tick period).
    pub safety: SafetyConfig,
}

/// Words in [`LoopConfig::encode`]'s form.
pub const LOOP_WORDS: usize = 31 + MAX_OBS;

/// First word of the encoded form: "LC" and the encoding's version, 1.
const LOOP_MAGIC: u32 = 0x4C43_0001;

/// The first word of a loop with a reversal band: version 2 holds it in the drive-mode word's
/// upper bits (in steps of 1e-4, [`Actuation::REVERSAL_BAND_STEPS`]), which version 1 leaves 0. A loop without
/// one is written as version 1, word for word as before.
const LOOP_MAGIC_V2: u32 = 0x4C43_0002;

impl LoopConfig {
    /// The control tick period, s.
    pub fn tick_dt(&self) -> f32 {
        self.sensing.dt
    }

    /// Time between decisions, s.
    pub fn decision_dt(&self) -> f32 {
        self.sensing.dt * self.decision_ticks as f32
    }

    /// Ticks per second, rounded.
    pub fn tick_hz(&self) -> u32 {
        libm::roundf(1.0 / self.sensing.dt) as u32
    }

    /// Checks every value the way the loop's parts do; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        Sensing::new(self.sensing)?;
        if self.decision_ticks == 0 || self.decision_ticks > 100 {
            return Err(ConfigError::new("loop.decision_ticks", "in 1..=100"));
        }
        self.observation.validate()?;
        Actuation::new(self.actuation.dead_zone(), self.actuation.drive_mode())?
            .with_reversal_band(self.actuation.reversal_band())?;
        let g = &self.gains;
        for (v, hi, field) in [
            (g.pitch.kp, 1e4, "loop.gains.pitch.kp"),
            (g.pitch.ki, 1e4, "loop.gains.pitch.ki"),
            (g.pitch.kd, 1e4, "loop.gains.pitch.kd"),
            (g.speed, 1e3, "loop.gains.speed"),
            (g.position, 1e3, "loop.gains.position"),
        ] {
            check_range(
                v,
                0.0,
                hi,
                field,
                "a non-negative gain within the link's limits",
            )?;
        }
        Balance::new(self.gains, self.estimator, self.decision_dt())?;
        check_range(
            self.nominal_battery_v,
            1.0,
            100.0,
            "loop.nominal_battery_v",
            "a battery voltage in [1, 100] V",
        )?;
        self.safety.validate()
    }

    /// The settings as words, for generated code (see [`Self::decode`]).
    pub fn encode(&self) -> [u32; LOOP_WORDS] {
        let s = &self.sensing;
        let g = &self.gains;
        let z = &self.safety;
        let axis = |a: Axis| a as u32;
        let mut w = [0u32; LOOP_WORDS];
        let band_steps =
            libm::roundf(self.actuation.reversal_band() * Actuation::REVERSAL_BAND_STEPS) as u32;
        let head = [
            if band_steps == 0 {
                LOOP_MAGIC
            } else {
                LOOP_MAGIC_V2
            },
            s.dt.to_bits(),
            self.decision_ticks,
            s.accel_range as u32,
            s.gyro_range as u32,
            s.dlpf as u32,
            axis(s.axes.axle) | axis(s.axes.forward) << 2 | axis(s.axes.up) << 4,
            s.axes.sign.to_bits(),
            s.alpha.to_bits(),
            u32::from(s.zeroing_samples) | u32::from(s.zeroing_max_restarts) << 16,
            s.zeroing_max_spread as u16 as u32,
            self.actuation.dead_zone().to_bits(),
            self.actuation.drive_mode() as u32 | band_steps << 8,
            self.estimator.full_speed.to_bits(),
            self.estimator.wheel_radius.to_bits(),
            self.estimator.time_constant.to_bits(),
            g.pitch.kp.to_bits(),
            g.pitch.ki.to_bits(),
            g.pitch.kd.to_bits(),
            g.speed.to_bits(),
            g.position.to_bits(),
            g.max_lean.to_bits(),
            self.nominal_battery_v.to_bits(),
            z.cutoff_deg.to_bits(),
            z.rearm_deg.to_bits(),
            z.rearm_ticks,
            z.stale_ticks,
            z.max_tick_gap_us,
            z.command_timeout_ticks,
            z.undervoltage_v.to_bits(),
            z.rearm_v.to_bits(),
        ];
        w[..head.len()].copy_from_slice(&head);
        w[head.len()] = self.observation.len() as u32;
        for (i, f) in self.observation.features().iter().enumerate() {
            w[head.len() + 1 + i] = f.code();
        }
        w
    }

    /// Reads [`Self::encode`]'s words back, in a `const` if need be; refuses words of another
    /// encoding or with unknown codes. Values are checked when a loop is built from it.
    pub const fn decode(w: &[u32; LOOP_WORDS]) -> Result<Self, ConfigError> {
        const fn bad(what: &'static str) -> ConfigError {
            ConfigError::new("loop.encoding", what)
        }
        const fn axis(c: u32) -> Option<Axis> {
            match c & 3 {
                0 => Some(Axis::X),
                1 => Some(Axis::Y),
                2 => Some(Axis::Z),
                _ => None,
            }
        }
        const fn f(bits: u32) -> f32 {
            f32::from_bits(bits)
        }
        if w[0] != LOOP_MAGIC && w[0] != LOOP_MAGIC_V2 {
            return Err(bad(
                "words written by this version of `epersist export` (LC v1 or v2)",
            ));
        }
        // Version 1 has no band: its drive-mode word is the mode alone.
        let (mode_word, band_steps) = if w[0] == LOOP_MAGIC {
            (w[12], 0)
        } else {
            (w[12] & 0xFF, w[12] >> 8)
        };
        let accel_range = match w[3] {
            0 => AccelRange::G2,
            1 => AccelRange::G4,
            2 => AccelRange::G8,
            3 => AccelRange::G16,
            _ => return Err(bad("a known accelerometer range code")),
        };
        let gyro_range = match w[4] {
            0 => GyroRange::Dps250,
            1 => GyroRange::Dps500,
            2 => GyroRange::Dps1000,
            3 => GyroRange::Dps2000,
            _ => return Err(bad("a known gyro range code")),
        };
        let dlpf = if (w[5] as usize) < Dlpf::ALL.len() {
            Dlpf::ALL[w[5] as usize]
        } else {
            return Err(bad("a known DLPF code"));
        };
        let (Some(axle), Some(forward), Some(up)) = (axis(w[6]), axis(w[6] >> 2), axis(w[6] >> 4))
        else {
            return Err(bad("known axis codes"));
        };
        let drive_mode = match mode_word {
            0 => DriveMode::Coast,
            1 => DriveMode::Brake,
            _ => return Err(bad("a known drive mode code")),
        };
        let n = w[31] as usize;
        if n == 0 || n > MAX_OBS {
            return Err(bad("between 1 and 16 observation features"));
        }
        let mut features = [Feature::Pitch; MAX_OBS];
        let mut i = 0;
        while i < n {
            features[i] = match Feature::from_code(w[32 + i]) {
                Some(x) => x,
                None => return Err(bad("known observation feature codes")),
            };
            i += 1;
        }
        Ok(Self {
            sensing: SensingConfig {
                accel_range,
                gyro_range,
                dlpf,
                axes: AxisMap {
                    axle,
                    forward,
                    up,
                    sign: f(w[7]),
                },
                alpha: f(w[8]),
                dt: f(w[1]),
                zeroing_samples: w[9] as u16,
                zeroing_max_restarts: (w[9] >> 16) as u16,
                zeroing_max_spread: w[10] as u16 as i16,
            },
            decision_ticks: w[2],
            observation: Observation {
                features,
                len: n as u8,
            },
            actuation: Actuation::unchecked(
                f(w[11]),
                drive_mode,
                band_steps as f32 / Actuation::REVERSAL_BAND_STEPS,
            ),
            estimator: SpeedEstimatorConfig {
                full_speed: f(w[13]),
                wheel_radius: f(w[14]),
                time_constant: f(w[15]),
            },
            gains: BalanceGains {
                pitch: PidGains {
                    kp: f(w[16]),
                    ki: f(w[17]),
                    kd: f(w[18]),
                },
                speed: f(w[19]),
                position: f(w[20]),
                max_lean: f(w[21]),
            },
            nominal_battery_v: f(w[22]),
            safety: SafetyConfig {
                cutoff_deg: f(w[23]),
                rearm_deg: f(w[24]),
                rearm_ticks: w[25],
                stale_ticks: w[26],
                max_tick_gap_us: w[27],
                command_timeout_ticks: w[28],
                undervoltage_v: f(w[29]),
                rearm_v: f(w[30]),
            },
        })
    }
}

/// What a board wired for `wired` says about a policy trained for `trained`: `None` when they
/// agree, otherwise the message its build fails with (drive mode is wiring: brake puts PWM on
/// IN1–IN4, coast on ENA/ENB).
pub const fn wiring_mismatch(wired: DriveMode, trained: DriveMode) -> Option<&'static str> {
    match (wired, trained) {
        (DriveMode::Brake, DriveMode::Coast) => Some(
            "the embedded policy was trained for drive mode `coast` (PWM on ENA/ENB), but this board is wired for `brake` (PWM on IN1-IN4): rewire and change the board's WIRING, or export a policy trained with sim.drive_mode = \"brake\"",
        ),
        (DriveMode::Coast, DriveMode::Brake) => Some(
            "the embedded policy was trained for drive mode `brake` (PWM on IN1-IN4), but this board is wired for `coast` (PWM on ENA/ENB): rewire and change the board's WIRING, or export a policy trained with sim.drive_mode = \"coast\"",
        ),
        _ => None,
    }
}

/// Fails the build (in a `const`) when the board's wiring and the policy's drive mode differ.
///
/// ```compile_fail
/// use epersist_firmware::DriveMode;
/// const _: () = epersist_firmware::loop_config::check_wiring(DriveMode::Brake, DriveMode::Coast);
/// ```
///
/// ```
/// use epersist_firmware::DriveMode;
/// const _: () = epersist_firmware::loop_config::check_wiring(DriveMode::Coast, DriveMode::Coast);
/// ```
pub const fn check_wiring(wired: DriveMode, trained: DriveMode) {
    if let Some(why) = wiring_mismatch(wired, trained) {
        panic!("{}", why);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::defaults::SHIPPED_GAINS;

    /// A complete, valid configuration for the core's own tests.
    pub(crate) fn config(history: usize) -> LoopConfig {
        LoopConfig {
            sensing: SensingConfig {
                zeroing_samples: 10,
                ..SensingConfig::default()
            },
            decision_ticks: 2,
            observation: Observation::standard(history),
            actuation: Actuation::default(),
            estimator: SpeedEstimatorConfig {
                full_speed: 20.0,
                wheel_radius: 0.025,
                time_constant: 0.05,
            },
            gains: SHIPPED_GAINS,
            nominal_battery_v: 7.4,
            safety: SafetyConfig::default(),
        }
    }

    #[test]
    fn every_setting_survives_the_encoding() {
        let mut c = config(3);
        c.sensing.dlpf = Dlpf::Hz20;
        c.sensing.axes = AxisMap {
            axle: Axis::Y,
            forward: Axis::Z,
            up: Axis::X,
            sign: -1.0,
        };
        c.sensing.zeroing_max_spread = 77;
        c.sensing.zeroing_max_restarts = 9;
        c.actuation = Actuation::new(0.13, DriveMode::Coast).unwrap();
        c.observation = Observation::new(&[
            Feature::SpeedCommand,
            Feature::Pitch,
            Feature::PastAction(1),
            Feature::PitchRate,
            Feature::PastAction(0),
            Feature::EstimatedSpeed,
            Feature::PositionError,
        ])
        .unwrap();
        c.safety.rearm_ticks = 123;
        assert_eq!(LoopConfig::decode(&c.encode()), Ok(c));
    }

    #[test]
    fn a_reversal_band_is_version_2_and_a_loop_without_one_stays_version_1() {
        let plain = config(2);
        let v1 = plain.encode();
        assert_eq!(v1[0], LOOP_MAGIC);
        let mut banded = plain;
        banded.actuation = plain.actuation.with_reversal_band(0.2).unwrap();
        let v2 = banded.encode();
        assert_eq!(v2[0], LOOP_MAGIC_V2);
        // Only the magic and the drive-mode word differ.
        for i in 0..LOOP_WORDS {
            assert_eq!(v1[i] != v2[i], i == 0 || i == 12, "word {i}");
        }
        assert_eq!(LoopConfig::decode(&v2), Ok(banded));
        assert_eq!(LoopConfig::decode(&v1), Ok(plain));
        assert_eq!(
            LoopConfig::decode(&v1).unwrap().actuation.reversal_band(),
            0.0
        );
        // Version 1 has no band bits: a version 1 word carrying them is refused.
        let mut forged = v2;
        forged[0] = LOOP_MAGIC;
        assert_eq!(
            LoopConfig::decode(&forged).unwrap_err().field,
            "loop.encoding"
        );
    }

    #[test]
    fn foreign_words_are_refused_with_the_reason() {
        let mut w = config(2).encode();
        w[0] ^= 1;
        assert_eq!(LoopConfig::decode(&w).unwrap_err().field, "loop.encoding");
        let mut w = config(2).encode();
        w[32] = 99;
        assert!(LoopConfig::decode(&w).is_err());
    }

    #[test]
    fn observation_layouts_with_gaps_or_repeats_are_refused() {
        use Feature::*;
        assert!(Observation::new(&[Pitch, PastAction(1)]).is_err());
        assert!(Observation::new(&[Pitch, Pitch]).is_err());
        assert!(Observation::new(&[]).is_err());
        assert_eq!(
            Observation::new(&[Pitch, PitchRate, PastAction(0)])
                .unwrap()
                .history(),
            1
        );
        assert_eq!(
            Observation::standard(2).features(),
            &[Pitch, PitchRate, PastAction(0), PastAction(1)]
        );
    }

    #[test]
    fn a_wiring_mismatch_names_both_modes() {
        let m = wiring_mismatch(DriveMode::Brake, DriveMode::Coast).unwrap();
        assert!(m.contains("trained for drive mode `coast`") && m.contains("wired for `brake`"));
        let m = wiring_mismatch(DriveMode::Coast, DriveMode::Brake).unwrap();
        assert!(m.contains("trained for drive mode `brake`") && m.contains("wired for `coast`"));
        assert_eq!(wiring_mismatch(DriveMode::Brake, DriveMode::Brake), None);
    }

    #[test]
    fn validation_names_the_bad_part() {
        let mut c = config(2);
        c.decision_ticks = 0;
        assert_eq!(c.validate().unwrap_err().field, "loop.decision_ticks");
        let mut c = config(2);
        c.sensing.alpha = f32::NAN;
        assert!(c.validate().is_err());
        let mut c = config(2);
        c.gains.pitch.kp = -1e30;
        assert_eq!(c.validate().unwrap_err().field, "loop.gains.pitch.kp");
        let mut c = config(2);
        c.nominal_battery_v = 0.0;
        assert_eq!(c.validate().unwrap_err().field, "loop.nominal_battery_v");
        assert_eq!(config(2).validate(), Ok(()));
    }
}
