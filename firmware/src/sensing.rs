//! The sensing pipeline: raw sample → SI → gyro zeroing → complementary filter → pitch.
//!
//! The chip runs this every control tick, and the simulator runs the very same code on its
//! simulated raw counts, so training sees what the robot computes.

use crate::axes::AxisMap;
use crate::error::ConfigError;
use crate::filter::ComplementaryFilter;
use crate::gyro_zero::{GyroZeroing, ZeroingStatus};
use crate::imu::{AccelRange, Dlpf, GyroRange, ImuScale, RawSample};

/// Everything the sensing pipeline is configured by.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct SensingConfig {
    /// Accelerometer full-scale range (default ±2 g).
    pub accel_range: AccelRange,
    /// Gyroscope full-scale range (default ±250 °/s).
    pub gyro_range: GyroRange,
    /// The chip's digital low-pass filter (default `DLPF_CFG` 3: 44 Hz accel, 42 Hz gyro); the
    /// driver programs it and the simulator's IMU model filters with it.
    pub dlpf: Dlpf,
    /// How the chip is mounted (default: the paper's eq. 5, X along the axle).
    pub axes: AxisMap,
    /// Complementary filter gyro weight α (default [`ComplementaryFilter::DEFAULT_ALPHA`]).
    pub alpha: f32,
    /// Control period in seconds (default 0.005, i.e. 200 Hz).
    pub dt: f32,
    /// Samples averaged by start-up gyro zeroing (default [`GyroZeroing::DEFAULT_SAMPLES`]).
    pub zeroing_samples: u16,
    /// Motion limit during zeroing in raw counts (default [`GyroZeroing::DEFAULT_MAX_SPREAD`]).
    pub zeroing_max_spread: i16,
    /// Restarts before zeroing gives up (default [`GyroZeroing::DEFAULT_MAX_RESTARTS`]).
    pub zeroing_max_restarts: u16,
}

impl Default for SensingConfig {
    fn default() -> Self {
        Self {
            accel_range: AccelRange::default(),
            gyro_range: GyroRange::default(),
            dlpf: Dlpf::Hz42,
            axes: AxisMap::default(),
            alpha: ComplementaryFilter::DEFAULT_ALPHA,
            dt: 0.005,
            zeroing_samples: GyroZeroing::DEFAULT_SAMPLES,
            zeroing_max_spread: GyroZeroing::DEFAULT_MAX_SPREAD,
            zeroing_max_restarts: GyroZeroing::DEFAULT_MAX_RESTARTS,
        }
    }
}

/// The robot's attitude as the firmware estimates it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Attitude {
    /// Filtered pitch, rad (positive: top towards the forward axis).
    pub pitch: f32,
    /// Zeroed gyro pitch rate, rad/s.
    pub pitch_rate: f32,
    /// The accelerometer-only pitch, rad (before fusion; for telemetry and diagnostics).
    pub accel_pitch: f32,
    /// Zeroed gyro yaw rate, rad/s, counterclockwise seen from above ([`crate::AxisMap::yaw_rate`]).
    pub yaw_rate: f32,
}

/// What one sensing update produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensingOutput {
    /// Still zeroing the gyro: hold the robot still, motors off.
    Calibrating,
    /// Zeroing gave up: the gyro is too noisy for the motion limit, or the robot never held
    /// still. Motors off until [`Sensing::recalibrate`].
    ZeroingFailed,
    /// Zeroed and filtering.
    Attitude(Attitude),
}

/// The sensing pipeline's state: zeroing first, then filtering every sample.
#[derive(Debug, Clone)]
pub struct Sensing {
    config: SensingConfig,
    scale: ImuScale,
    zeroing: GyroZeroing,
    gyro_bias: Option<[f32; 3]>,
    filter: ComplementaryFilter,
}

impl Sensing {
    /// A pipeline that starts by zeroing the gyro; refuses an unusable configuration.
    pub fn new(config: SensingConfig) -> Result<Self, ConfigError> {
        if !config.axes.is_valid() {
            return Err(ConfigError::new(
                "sensing.axes",
                "three distinct axes and a sign of +1 or -1",
            ));
        }
        if config.zeroing_samples == 0 {
            return Err(ConfigError::new("sensing.zeroing_samples", "at least 1"));
        }
        if !(config.dt.is_finite() && config.dt > 0.0 && config.dt <= 0.1) {
            return Err(ConfigError::new(
                "sensing.dt",
                "a tick period in (0, 0.1] s",
            ));
        }
        if config.zeroing_max_spread < 0 {
            return Err(ConfigError::new("sensing.zeroing_max_spread", "at least 0"));
        }
        Ok(Self {
            scale: ImuScale::new(config.accel_range, config.gyro_range),
            zeroing: GyroZeroing::new(
                config.zeroing_samples,
                config.zeroing_max_spread,
                config.zeroing_max_restarts,
            ),
            gyro_bias: None,
            filter: ComplementaryFilter::new(config.alpha, config.dt)?,
            config,
        })
    }

    /// The configuration this pipeline runs with.
    pub fn config(&self) -> &SensingConfig {
        &self.config
    }

    /// The scale factors in use.
    pub fn scale(&self) -> &ImuScale {
        &self.scale
    }

    /// The gyro bias found by zeroing, raw counts X, Y, Z; `None` while calibrating.
    pub fn gyro_bias(&self) -> Option<[f32; 3]> {
        self.gyro_bias
    }

    /// True once zeroing finished.
    pub fn is_calibrated(&self) -> bool {
        self.gyro_bias.is_some()
    }

    /// Starts over: zero the gyro again and forget the filter's estimate.
    pub fn recalibrate(&mut self) {
        self.zeroing.restart();
        self.gyro_bias = None;
        self.filter.reset();
    }

    /// Uses a known gyro bias (raw counts) instead of zeroing, and forgets the filter estimate.
    pub fn set_gyro_bias(&mut self, bias: [f32; 3]) {
        self.gyro_bias = Some(bias);
        self.filter.reset();
    }

    /// Processes one raw sample.
    #[inline]
    pub fn update(&mut self, raw: &RawSample) -> SensingOutput {
        let Some(bias) = self.gyro_bias else {
            return match self.zeroing.push(raw.gyro) {
                ZeroingStatus::Done(b) => {
                    self.gyro_bias = Some(b);
                    SensingOutput::Calibrating
                }
                ZeroingStatus::Failed => SensingOutput::ZeroingFailed,
                ZeroingStatus::InProgress | ZeroingStatus::Restarted => SensingOutput::Calibrating,
            };
        };
        let mut si = self.scale.to_si(raw);
        for (g, (raw_g, b)) in si.gyro.iter_mut().zip(raw.gyro.iter().zip(bias)) {
            *g = self.scale.gyro_counts_to_si(f32::from(*raw_g) - b);
        }
        let pitch_rate = self.config.axes.pitch_rate(&si.gyro);
        let accel_pitch = self.config.axes.accel_pitch(&si);
        let pitch = self.filter.update(pitch_rate, accel_pitch);
        SensingOutput::Attitude(Attitude {
            pitch,
            pitch_rate,
            accel_pitch,
            yaw_rate: self.config.axes.yaw_rate(&si.gyro),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::deg_to_rad;

    /// Raw counts of a still chip tilted by `pitch` about X at ±2 g, with a gyro bias.
    fn still_sample(pitch: f32, gyro_bias: i16) -> RawSample {
        let g = 16384.0;
        RawSample {
            accel: [
                0,
                (g * libm::sinf(pitch)) as i16,
                (g * libm::cosf(pitch)) as i16,
            ],
            gyro: [gyro_bias, -gyro_bias, 0],
        }
    }

    #[test]
    fn calibrates_then_reports_the_held_tilt_without_bias() {
        let cfg = SensingConfig {
            zeroing_samples: 50,
            ..SensingConfig::default()
        };
        let mut s = Sensing::new(cfg).unwrap();
        for _ in 0..49 {
            assert_eq!(s.update(&still_sample(0.0, 40)), SensingOutput::Calibrating);
        }
        assert_eq!(s.update(&still_sample(0.0, 40)), SensingOutput::Calibrating);
        assert!(s.is_calibrated());
        let tilt = deg_to_rad(8.0);
        let mut last = Attitude::default();
        for _ in 0..600 {
            match s.update(&still_sample(tilt, 40)) {
                SensingOutput::Attitude(a) => last = a,
                other => panic!("calibrated pipeline reported {other:?}"),
            }
        }
        assert!(
            last.pitch_rate.abs() < 1e-6,
            "bias left in rate: {}",
            last.pitch_rate
        );
        assert!((last.pitch - tilt).abs() < deg_to_rad(1.0));
    }

    #[test]
    fn refuses_a_degenerate_axis_map() {
        let mut cfg = SensingConfig::default();
        cfg.axes.up = cfg.axes.forward;
        assert_eq!(Sensing::new(cfg).unwrap_err().field, "sensing.axes");
    }
}
