//! The simulated MPU6050: true motion → the raw int16 counts its data registers would hold.

use epersist_firmware::SensingConfig;
use epersist_firmware::imu::{ImuScale, RawSample};
use epersist_firmware::units::{STANDARD_GRAVITY, deg_to_rad};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Sensor imperfections. Defaults: MPU-6000/6050 datasheet figures where it gives them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImuParams {
    /// Gyro rate-noise density, °/s/√Hz (datasheet: 0.005).
    pub gyro_noise_density: f32,
    /// Accelerometer noise density, g/√Hz (datasheet: 400 µg/√Hz).
    pub accel_noise_density: f32,
    /// Standard deviation of the gyro bias left after the Table 2 offset registers, °/s per
    /// axis (assumption: 0.3; start-up zeroing removes it).
    pub gyro_residual_std: f32,
    /// Standard deviation of the accelerometer bias left after the offset registers, g per axis
    /// (assumption: 0.01, i.e. 10 mg).
    pub accel_residual_std: f32,
    /// Gyro bias random walk, °/s/√s (assumption: 0.01; what zeroing cannot remove).
    pub gyro_bias_walk: f32,
    /// Noise on/off (off gives the exact quantised reading; tests use it).
    pub noise: bool,
}

impl Default for ImuParams {
    fn default() -> Self {
        Self {
            gyro_noise_density: 0.005,
            accel_noise_density: 400e-6,
            gyro_residual_std: 0.3,
            accel_residual_std: 0.01,
            gyro_bias_walk: 0.01,
            noise: true,
        }
    }
}

/// One simulated MPU6050 unit: its residual biases, filter state and scale.
#[derive(Debug, Clone)]
pub struct ImuModel {
    params: ImuParams,
    scale: ImuScale,
    /// The accelerometer's and the gyro's low-pass blend per sample ([`dlpf_blend`]).
    blend: (f32, f32),
    /// White-noise standard deviations per sample at the filters' bandwidths: gyro rad/s,
    /// accelerometer m/s².
    noise_std: (f32, f32),
    /// The gyro bias' random-walk step per sample, rad/s.
    walk_std: f32,
    gyro_bias: [f32; 3],
    accel_bias: [f32; 3],
    lp_accel: [f32; 3],
    lp_gyro: [f32; 3],
    primed: bool,
}

fn normal(rng: &mut impl Rng) -> f32 {
    StandardNormal.sample(rng)
}

impl ImuModel {
    /// A unit set up as the firmware's `sensing` programs the chip (ranges, low-pass filter,
    /// one sample per tick); biases zero until [`ImuModel::draw_unit`].
    pub fn new(params: ImuParams, sensing: &SensingConfig) -> Self {
        let (dt, accel_hz, gyro_hz) = (sensing.dt, sensing.dlpf.accel_hz(), sensing.dlpf.gyro_hz());
        Self {
            blend: (dlpf_blend(accel_hz, dt), dlpf_blend(gyro_hz, dt)),
            noise_std: (
                deg_to_rad(params.gyro_noise_density) * gyro_hz.sqrt(),
                params.accel_noise_density * STANDARD_GRAVITY * accel_hz.sqrt(),
            ),
            walk_std: deg_to_rad(params.gyro_bias_walk) * dt.sqrt(),
            params,
            scale: ImuScale::new(sensing.accel_range, sensing.gyro_range),
            gyro_bias: [0.0; 3],
            accel_bias: [0.0; 3],
            lp_accel: [0.0; 3],
            lp_gyro: [0.0; 3],
            primed: false,
        }
    }

    /// The sensor parameters.
    pub fn params(&self) -> &ImuParams {
        &self.params
    }

    /// Draws this unit's residual biases (what is left after the offset registers) and forgets
    /// the filter state. With noise off the residuals are zero.
    pub fn draw_unit(&mut self, rng: &mut impl Rng) {
        let (g, a) = if self.params.noise {
            (
                deg_to_rad(self.params.gyro_residual_std),
                self.params.accel_residual_std * STANDARD_GRAVITY,
            )
        } else {
            (0.0, 0.0)
        };
        self.gyro_bias = std::array::from_fn(|_| g * normal(rng));
        self.accel_bias = std::array::from_fn(|_| a * normal(rng));
        self.primed = false;
    }

    /// The current gyro bias, rad/s.
    pub fn gyro_bias(&self) -> [f32; 3] {
        self.gyro_bias
    }

    /// The accelerometer's residual bias, m/s².
    pub fn accel_bias(&self) -> [f32; 3] {
        self.accel_bias
    }

    /// One sample: true specific force (m/s²) and angular rate (rad/s), both in the chip's axes,
    /// through the low-pass filter, biases, noise, quantisation and saturation.
    pub fn sample(
        &mut self,
        specific_force: [f32; 3],
        rate: [f32; 3],
        rng: &mut impl Rng,
    ) -> RawSample {
        let (beta_a, beta_g) = self.blend;
        if !self.primed {
            self.lp_accel = specific_force;
            self.lp_gyro = rate;
            self.primed = true;
        }
        for i in 0..3 {
            self.lp_accel[i] += beta_a * (specific_force[i] - self.lp_accel[i]);
            self.lp_gyro[i] += beta_g * (rate[i] - self.lp_gyro[i]);
        }
        let noise = self.params.noise;
        let (gs, as_) = self.noise_std;
        if noise {
            let walk = self.walk_std;
            for b in &mut self.gyro_bias {
                *b += walk * normal(rng);
            }
        }
        let mut raw = RawSample::default();
        for i in 0..3 {
            let a =
                self.lp_accel[i] + self.accel_bias[i] + if noise { as_ * normal(rng) } else { 0.0 };
            let g =
                self.lp_gyro[i] + self.gyro_bias[i] + if noise { gs * normal(rng) } else { 0.0 };
            raw.accel[i] = quantise(a / self.scale.accel_si_per_lsb());
            raw.gyro[i] = quantise(g / self.scale.gyro_si_per_lsb());
        }
        raw
    }
}

/// The chip's DLPF as the model runs it, a first-order low-pass at `hz` sampled every `dt` s:
/// each sample moves the output this fraction of the way to the input.
pub fn dlpf_blend(hz: f32, dt: f32) -> f32 {
    1.0 - (-std::f32::consts::TAU * hz * dt).exp()
}

/// Rounds to the nearest count (halves away from zero, as `f32::round`) and saturates to the
/// int16 register range.
///
/// Without SSE4.1, `f32::round` is a libm call, and six of them a sample were ≈ 1 % of a robot
/// step. The bounds are whole numbers, so clamping before rounding gives the same count, and
/// within them the integer part and the remainder are exact.
fn quantise(counts: f32) -> i16 {
    let c = counts.clamp(f32::from(i16::MIN), f32::from(i16::MAX));
    // Toward zero; NaN gives 0, as `NaN as i16` does.
    let whole = c as i32;
    let rest = c - whole as f32;
    (whole + i32::from(rest >= 0.5) - i32::from(rest <= -0.5)) as i16
}

#[cfg(test)]
mod tests {
    use super::*;
    use epersist_env::rng::rng_from_seed;

    #[test]
    fn saturates_instead_of_wrapping() {
        let mut imu = ImuModel::new(
            ImuParams {
                noise: false,
                ..ImuParams::default()
            },
            &SensingConfig::default(),
        );
        let mut rng = rng_from_seed(0);
        let raw = imu.sample(
            [0.0, 0.0, 10.0 * STANDARD_GRAVITY],
            [0.0, 0.0, -20.0],
            &mut rng,
        );
        assert_eq!(raw.accel[2], i16::MAX);
        assert_eq!(raw.gyro[2], i16::MIN);
    }

    /// What `quantise` must equal: `f32::round`, then the register's saturation.
    fn by_libm(counts: f32) -> i16 {
        counts
            .round()
            .clamp(f32::from(i16::MIN), f32::from(i16::MAX)) as i16
    }

    #[test]
    fn quantise_rounds_and_saturates_as_f32_round_does() {
        let mut cases = vec![
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            0.0,
            -0.0,
            f32::MIN_POSITIVE,
            1e-40,
            0.49999997,
            -0.49999997,
            4e9,
            -4e9,
        ];
        // Every half count and whole count across the register and past it, with the floats
        // on either side.
        for k in -70_000..=70_000 {
            for x in [k as f32, k as f32 + 0.5] {
                cases.extend([x.next_down(), x, x.next_up()]);
            }
        }
        let mut rng = rng_from_seed(3);
        cases.extend((0..200_000).map(|_| f32::from_bits(rng.next_u32())));
        for x in cases {
            assert_eq!(quantise(x), by_libm(x), "{x:e} ({:#010x})", x.to_bits());
        }
    }
}
