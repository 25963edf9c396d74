//! MPU6050 raw counts → SI units, and what the paper's Table 2 offsets mean.
//!
//! The Table 2 offsets are values written into the chip's offset registers (the i2cdevlib
//! convention): they act inside the chip, before the data registers are read, so the
//! conversion here does not subtract them again. What is left after them is a small residual
//! bias, which start-up gyro zeroing ([`crate::GyroZeroing`]) removes for the gyro.

use crate::units::{STANDARD_GRAVITY, deg_to_rad};

/// Accelerometer full-scale range (register `ACCEL_CONFIG`, bits `AFS_SEL`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum AccelRange {
    /// ±2 g, 16384 LSB/g (the power-on default).
    #[default]
    G2,
    /// ±4 g, 8192 LSB/g.
    G4,
    /// ±8 g, 4096 LSB/g.
    G8,
    /// ±16 g, 2048 LSB/g.
    G16,
}

impl AccelRange {
    /// Raw counts per g (MPU-6000/6050 datasheet, table 6.2).
    pub const fn lsb_per_g(self) -> f32 {
        match self {
            Self::G2 => 16384.0,
            Self::G4 => 8192.0,
            Self::G8 => 4096.0,
            Self::G16 => 2048.0,
        }
    }

    /// The `AFS_SEL` field value written to `ACCEL_CONFIG` bits 4:3.
    pub const fn afs_sel(self) -> u8 {
        match self {
            Self::G2 => 0,
            Self::G4 => 1,
            Self::G8 => 2,
            Self::G16 => 3,
        }
    }
}

/// Gyroscope full-scale range (register `GYRO_CONFIG`, bits `FS_SEL`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum GyroRange {
    /// ±250 °/s, 131 LSB/(°/s) (the power-on default).
    #[default]
    Dps250,
    /// ±500 °/s, 65.5 LSB/(°/s).
    Dps500,
    /// ±1000 °/s, 32.8 LSB/(°/s).
    Dps1000,
    /// ±2000 °/s, 16.4 LSB/(°/s).
    Dps2000,
}

impl GyroRange {
    /// Raw counts per degree per second (MPU-6000/6050 datasheet, table 6.1).
    pub const fn lsb_per_dps(self) -> f32 {
        match self {
            Self::Dps250 => 131.0,
            Self::Dps500 => 65.5,
            Self::Dps1000 => 32.8,
            Self::Dps2000 => 16.4,
        }
    }

    /// The `FS_SEL` field value written to `GYRO_CONFIG` bits 4:3.
    pub const fn fs_sel(self) -> u8 {
        match self {
            Self::Dps250 => 0,
            Self::Dps500 => 1,
            Self::Dps1000 => 2,
            Self::Dps2000 => 3,
        }
    }
}

/// One burst read of the data registers: raw accelerometer and gyroscope counts, axes X, Y, Z.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RawSample {
    /// `ACCEL_XOUT..ACCEL_ZOUT`, signed counts.
    pub accel: [i16; 3],
    /// `GYRO_XOUT..GYRO_ZOUT`, signed counts.
    pub gyro: [i16; 3],
}

/// One sample in SI units, in the chip's own axes.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuSample {
    /// Specific force, m/s² (reads +1 g up when the chip lies still and level).
    pub accel: [f32; 3],
    /// Angular rate, rad/s.
    pub gyro: [f32; 3],
}

/// The scale factors of a configured MPU6050: raw counts → SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuScale {
    accel_range: AccelRange,
    gyro_range: GyroRange,
    accel_si_per_lsb: f32,
    gyro_si_per_lsb: f32,
}

impl Default for ImuScale {
    fn default() -> Self {
        Self::new(AccelRange::default(), GyroRange::default())
    }
}

impl ImuScale {
    /// Scale factors for the given full-scale ranges.
    pub fn new(accel_range: AccelRange, gyro_range: GyroRange) -> Self {
        Self {
            accel_range,
            gyro_range,
            accel_si_per_lsb: STANDARD_GRAVITY / accel_range.lsb_per_g(),
            gyro_si_per_lsb: deg_to_rad(1.0) / gyro_range.lsb_per_dps(),
        }
    }

    /// The accelerometer range these factors were made for.
    pub fn accel_range(&self) -> AccelRange {
        self.accel_range
    }

    /// The gyroscope range these factors were made for.
    pub fn gyro_range(&self) -> GyroRange {
        self.gyro_range
    }

    /// m/s² per raw accelerometer count.
    pub fn accel_si_per_lsb(&self) -> f32 {
        self.accel_si_per_lsb
    }

    /// rad/s per raw gyroscope count.
    pub fn gyro_si_per_lsb(&self) -> f32 {
        self.gyro_si_per_lsb
    }

    /// Converts one raw sample to SI units; the offset registers already acted inside the chip.
    pub fn to_si(&self, raw: &RawSample) -> ImuSample {
        ImuSample {
            accel: raw.accel.map(|c| f32::from(c) * self.accel_si_per_lsb),
            gyro: raw.gyro.map(|c| f32::from(c) * self.gyro_si_per_lsb),
        }
    }

    /// Converts a gyro reading in raw counts (possibly fractional, e.g. a zeroed one) to rad/s.
    pub fn gyro_counts_to_si(&self, counts: f32) -> f32 {
        counts * self.gyro_si_per_lsb
    }
}

/// Raw accelerometer counts at ±2 g moved by one offset-register LSB (i2cdevlib: the accel
/// offset registers work at ±16 g, 2048 LSB/g, so one offset LSB is 16384/2048 = 8 raw LSB).
pub const ACCEL_RAW_LSB_PER_OFFSET_LSB_AT_2G: f32 = 8.0;

/// Raw gyro counts at ±250 °/s moved by one offset-register LSB (i2cdevlib: the gyro offset
/// registers work at ±1000 °/s, so one offset LSB is 4 raw LSB at ±250 °/s).
pub const GYRO_RAW_LSB_PER_OFFSET_LSB_AT_250DPS: f32 = 4.0;

/// Values for the MPU6050's offset registers (`XA_OFFS..ZA_OFFS`, `XG_OFFS..ZG_OFFS`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OffsetRegisters {
    /// Accelerometer offsets X, Y, Z (±16 g units; bit 0 is reserved and preserved on write).
    pub accel: [i16; 3],
    /// Gyroscope offsets X, Y, Z (±1000 °/s units).
    pub gyro: [i16; 3],
}

impl OffsetRegisters {
    /// The paper's calibrated offsets, Table 2: accel X −1780, Y 750, Z 2700; gyro X 180, Y 76, Z 61.
    pub const PAPER: Self = Self {
        accel: [-1780, 750, 2700],
        gyro: [180, 76, 61],
    };

    /// How far the accel offset registers move the raw data registers at `range`, in raw counts.
    pub fn accel_shift_counts(&self, range: AccelRange) -> [f32; 3] {
        let per =
            ACCEL_RAW_LSB_PER_OFFSET_LSB_AT_2G * range.lsb_per_g() / AccelRange::G2.lsb_per_g();
        self.accel.map(|o| f32::from(o) * per)
    }

    /// How far the gyro offset registers move the raw data registers at `range`, in raw counts.
    pub fn gyro_shift_counts(&self, range: GyroRange) -> [f32; 3] {
        let per = GYRO_RAW_LSB_PER_OFFSET_LSB_AT_250DPS * range.lsb_per_dps()
            / GyroRange::Dps250.lsb_per_dps();
        self.gyro.map(|o| f32::from(o) * per)
    }
}

/// Digital low-pass filter setting (`CONFIG.DLPF_CFG`), gyro bandwidth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum Dlpf {
    /// 260 Hz accel / 256 Hz gyro (filter off).
    Hz260 = 0,
    /// 184/188 Hz.
    Hz188 = 1,
    /// 94/98 Hz.
    Hz98 = 2,
    /// 44/42 Hz (the simulator's default).
    Hz42 = 3,
    /// 21/20 Hz.
    Hz20 = 4,
    /// 10 Hz.
    Hz10 = 5,
    /// 5 Hz.
    Hz5 = 6,
}

impl Dlpf {
    /// Every setting, in `DLPF_CFG` order (the index is the register value).
    pub const ALL: [Self; 7] = [
        Self::Hz260,
        Self::Hz188,
        Self::Hz98,
        Self::Hz42,
        Self::Hz20,
        Self::Hz10,
        Self::Hz5,
    ];

    /// Accelerometer bandwidth, Hz (register map rev. 4.2, `CONFIG` table).
    pub const fn accel_hz(self) -> f32 {
        match self {
            Self::Hz260 => 260.0,
            Self::Hz188 => 184.0,
            Self::Hz98 => 94.0,
            Self::Hz42 => 44.0,
            Self::Hz20 => 21.0,
            Self::Hz10 => 10.0,
            Self::Hz5 => 5.0,
        }
    }

    /// Gyroscope bandwidth, Hz (same table).
    pub const fn gyro_hz(self) -> f32 {
        match self {
            Self::Hz260 => 256.0,
            Self::Hz188 => 188.0,
            Self::Hz98 => 98.0,
            Self::Hz42 => 42.0,
            Self::Hz20 => 20.0,
            Self::Hz10 => 10.0,
            Self::Hz5 => 5.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_register_values_convert_to_si() {
        let s = ImuScale::default();
        let si = s.to_si(&RawSample {
            accel: [16384, -8192, 0],
            gyro: [131, -262, 0],
        });
        assert!((si.accel[0] - STANDARD_GRAVITY).abs() < 1e-5);
        assert!((si.accel[1] + STANDARD_GRAVITY / 2.0).abs() < 1e-5);
        assert_eq!(si.accel[2], 0.0);
        assert!((si.gyro[0] - deg_to_rad(1.0)).abs() < 1e-7);
        assert!((si.gyro[1] + deg_to_rad(2.0)).abs() < 1e-7);
    }

    #[test]
    fn other_ranges_scale_as_the_datasheet_says() {
        let s = ImuScale::new(AccelRange::G8, GyroRange::Dps2000);
        let si = s.to_si(&RawSample {
            accel: [0, 0, 4096],
            gyro: [0, 0, 164],
        });
        assert!((si.accel[2] - STANDARD_GRAVITY).abs() < 1e-5);
        assert!((si.gyro[2] - deg_to_rad(10.0)).abs() < 1e-6);
        assert_eq!(AccelRange::G8.afs_sel(), 2);
        assert_eq!(GyroRange::Dps2000.fs_sel(), 3);
    }

    #[test]
    fn level_chip_at_rest_reads_one_g_on_the_vertical_axis() {
        // A level chip whose offsets cancel its bias reads +16384 counts on Z at ±2 g.
        let si = ImuScale::default().to_si(&RawSample {
            accel: [3, -5, 16384 + 7],
            gyro: [0; 3],
        });
        let g = si.accel[2] / STANDARD_GRAVITY;
        assert!((g - 1.0).abs() < 1e-3, "vertical axis read {g} g");
        assert!(si.accel[0].abs() < 0.01 && si.accel[1].abs() < 0.01);
    }

    #[test]
    fn paper_offsets_shift_the_data_registers_as_i2cdevlib_documents() {
        let p = OffsetRegisters::PAPER;
        assert_eq!(
            p.accel_shift_counts(AccelRange::G2),
            [-14240.0, 6000.0, 21600.0]
        );
        assert_eq!(
            p.accel_shift_counts(AccelRange::G16),
            [-1780.0, 750.0, 2700.0]
        );
        assert_eq!(
            p.gyro_shift_counts(GyroRange::Dps250),
            [720.0, 304.0, 244.0]
        );
    }
}
