//! MPU6050 driver over any embedded-hal 1.0 `I2c`: identity check, reset, ranges and low-pass
//! filter, the Table 2 offsets written to the offset registers, and burst reads of raw samples.
//! Every bus error comes back inside [`Mpu6050Error`]; nothing panics; [`Mpu6050::release`]
//! gives the bus back.

use embedded_hal::delay::DelayNs;
use embedded_hal::i2c::I2c;

pub use crate::imu::Dlpf;
use crate::imu::{AccelRange, GyroRange, OffsetRegisters, RawSample};

/// The default 7-bit address (AD0 low).
pub const ADDRESS: u8 = 0x68;

/// Register map (MPU-6000/6050 register map and descriptions, rev. 4.2; offset registers from
/// InvenSense's application note, as i2cdevlib uses them).
pub mod reg {
    /// Accelerometer X offset, high byte (Y at 0x08, Z at 0x0A); bit 0 of each low byte is
    /// reserved (temperature compensation) and must be preserved.
    pub const XA_OFFS_H: u8 = 0x06;
    /// Gyro X offset, high byte (Y at 0x15, Z at 0x17).
    pub const XG_OFFS_USRH: u8 = 0x13;
    /// Sample rate divider.
    pub const SMPLRT_DIV: u8 = 0x19;
    /// DLPF configuration.
    pub const CONFIG: u8 = 0x1A;
    /// Gyro full-scale range.
    pub const GYRO_CONFIG: u8 = 0x1B;
    /// Accelerometer full-scale range.
    pub const ACCEL_CONFIG: u8 = 0x1C;
    /// First of the 14 data bytes: accel X/Y/Z, temperature, gyro X/Y/Z, big-endian.
    pub const ACCEL_XOUT_H: u8 = 0x3B;
    /// Power management 1: reset, sleep, clock source.
    pub const PWR_MGMT_1: u8 = 0x6B;
    /// Identity, 0x68 on an MPU6050.
    pub const WHO_AM_I: u8 = 0x75;
}

/// How the chip is set up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mpu6050Config {
    /// Accelerometer range.
    pub accel_range: AccelRange,
    /// Gyro range.
    pub gyro_range: GyroRange,
    /// Low-pass filter.
    pub dlpf: Dlpf,
    /// Sample rate = 1 kHz / (1 + divider) with the DLPF on.
    pub sample_rate_divider: u8,
    /// Offsets written to the offset registers (default: the paper's Table 2).
    pub offsets: OffsetRegisters,
}

impl Mpu6050Config {
    /// The chip set up as `sensing` expects it: its ranges and low-pass filter, one sample per
    /// control tick (`sensing.dt`, from 1 kHz with the DLPF on), and the Table 2 offsets (this
    /// chip's calibration, not part of the loop contract).
    pub fn for_sensing(sensing: &crate::sensing::SensingConfig) -> Self {
        let per_tick = libm::roundf(sensing.dt * 1000.0).clamp(1.0, 256.0);
        Self {
            accel_range: sensing.accel_range,
            gyro_range: sensing.gyro_range,
            dlpf: sensing.dlpf,
            sample_rate_divider: (per_tick - 1.0) as u8,
            offsets: OffsetRegisters::PAPER,
        }
    }
}

impl Default for Mpu6050Config {
    fn default() -> Self {
        Self {
            accel_range: AccelRange::G2,
            gyro_range: GyroRange::Dps250,
            dlpf: Dlpf::Hz42,
            // 1 kHz / 5 = 200 Hz, the control rate.
            sample_rate_divider: 4,
            offsets: OffsetRegisters::PAPER,
        }
    }
}

/// What went wrong talking to the chip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mpu6050Error<E> {
    /// The bus reported an error.
    Bus(E),
    /// `WHO_AM_I` returned something other than 0x68.
    WrongDevice(u8),
}

impl<E> From<E> for Mpu6050Error<E> {
    fn from(e: E) -> Self {
        Self::Bus(e)
    }
}

impl<E: core::fmt::Debug> core::fmt::Display for Mpu6050Error<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Bus(e) => write!(f, "MPU6050 bus error: {e:?}"),
            Self::WrongDevice(id) => write!(f, "MPU6050 WHO_AM_I is {id:#04x}, expected 0x68"),
        }
    }
}

/// The driver; owns the bus until [`Mpu6050::release`].
#[derive(Debug)]
pub struct Mpu6050<I> {
    i2c: I,
    address: u8,
}

impl<I: I2c> Mpu6050<I> {
    /// A driver for the chip at `address` (nothing is sent yet).
    pub fn new(i2c: I, address: u8) -> Self {
        Self { i2c, address }
    }

    /// Gives the bus back.
    pub fn release(self) -> I {
        self.i2c
    }

    fn write(&mut self, reg: u8, value: u8) -> Result<(), Mpu6050Error<I::Error>> {
        Ok(self.i2c.write(self.address, &[reg, value])?)
    }

    fn read(&mut self, reg: u8, buf: &mut [u8]) -> Result<(), Mpu6050Error<I::Error>> {
        Ok(self.i2c.write_read(self.address, &[reg], buf)?)
    }

    /// Checks the identity, resets the chip, wakes it on the gyro PLL clock, sets rate, filter
    /// and ranges, and writes the offsets.
    pub fn init(
        &mut self,
        config: &Mpu6050Config,
        delay: &mut impl DelayNs,
    ) -> Result<(), Mpu6050Error<I::Error>> {
        let mut id = [0u8];
        self.read(reg::WHO_AM_I, &mut id)?;
        if id[0] != 0x68 {
            return Err(Mpu6050Error::WrongDevice(id[0]));
        }
        self.write(reg::PWR_MGMT_1, 0x80)?;
        // The datasheet's reset time; registers read back as defaults afterwards.
        delay.delay_ms(100);
        self.write(reg::PWR_MGMT_1, 0x01)?;
        self.write(reg::SMPLRT_DIV, config.sample_rate_divider)?;
        self.write(reg::CONFIG, config.dlpf as u8)?;
        self.write(reg::GYRO_CONFIG, config.gyro_range.fs_sel() << 3)?;
        self.write(reg::ACCEL_CONFIG, config.accel_range.afs_sel() << 3)?;
        self.write_offsets(&config.offsets)
    }

    /// Writes the offset registers: the accel offsets keep bit 0 of each low byte as the chip
    /// has it (reserved), the gyro offsets are written whole.
    pub fn write_offsets(&mut self, o: &OffsetRegisters) -> Result<(), Mpu6050Error<I::Error>> {
        let mut current = [0u8; 6];
        self.read(reg::XA_OFFS_H, &mut current)?;
        let mut frame = [0u8; 7];
        frame[0] = reg::XA_OFFS_H;
        for (k, v) in o.accel.iter().enumerate() {
            let [hi, lo] = v.to_be_bytes();
            frame[1 + 2 * k] = hi;
            frame[2 + 2 * k] = (lo & !1) | (current[2 * k + 1] & 1);
        }
        self.i2c.write(self.address, &frame)?;
        let mut frame = [0u8; 7];
        frame[0] = reg::XG_OFFS_USRH;
        for (k, v) in o.gyro.iter().enumerate() {
            let [hi, lo] = v.to_be_bytes();
            frame[1 + 2 * k] = hi;
            frame[2 + 2 * k] = lo;
        }
        Ok(self.i2c.write(self.address, &frame)?)
    }

    /// One burst read of the 14 data bytes: accel and gyro counts (temperature skipped).
    pub fn read_raw(&mut self) -> Result<RawSample, Mpu6050Error<I::Error>> {
        let mut b = [0u8; 14];
        self.read(reg::ACCEL_XOUT_H, &mut b)?;
        let word = |i: usize| i16::from_be_bytes([b[i], b[i + 1]]);
        Ok(RawSample {
            accel: [word(0), word(2), word(4)],
            gyro: [word(8), word(10), word(12)],
        })
    }
}

/// The data registers' bytes for `raw` (temperature 0), as the chip would return them: for
/// register-level simulation and tests.
pub fn data_bytes(raw: &RawSample) -> [u8; 14] {
    let mut b = [0u8; 14];
    for (k, v) in raw.accel.iter().enumerate() {
        b[2 * k..2 * k + 2].copy_from_slice(&v.to_be_bytes());
    }
    for (k, v) in raw.gyro.iter().enumerate() {
        b[8 + 2 * k..10 + 2 * k].copy_from_slice(&v.to_be_bytes());
    }
    b
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::vec;

    use super::*;
    use embedded_hal::i2c::ErrorKind;
    use embedded_hal_mock::eh1::delay::NoopDelay;
    use embedded_hal_mock::eh1::i2c::{Mock, Transaction as T};

    const A: u8 = ADDRESS;

    #[test]
    fn init_writes_the_register_map_and_the_table_2_offsets_preserving_bit_0() {
        // The chip's current accel offset low bytes have bit 0 set on Y only.
        let current = vec![0x12, 0x00, 0x34, 0x01, 0x56, 0x00];
        let script = [
            T::write_read(A, vec![reg::WHO_AM_I], vec![0x68]),
            T::write(A, vec![reg::PWR_MGMT_1, 0x80]),
            T::write(A, vec![reg::PWR_MGMT_1, 0x01]),
            T::write(A, vec![reg::SMPLRT_DIV, 4]),
            T::write(A, vec![reg::CONFIG, 3]),
            T::write(A, vec![reg::GYRO_CONFIG, 0]),
            T::write(A, vec![reg::ACCEL_CONFIG, 0]),
            T::write_read(A, vec![reg::XA_OFFS_H], current),
            // Table 2 accel: −1780 = 0xF90C, 750 = 0x02EE (bit 0 kept set: 0xEF), 2700 = 0x0A8C.
            T::write(A, vec![0x06, 0xF9, 0x0C, 0x02, 0xEF, 0x0A, 0x8C]),
            // Table 2 gyro: 180 = 0x00B4, 76 = 0x004C, 61 = 0x003D.
            T::write(A, vec![0x13, 0x00, 0xB4, 0x00, 0x4C, 0x00, 0x3D]),
        ];
        let mut i2c = Mock::new(&script);
        let mut mpu = Mpu6050::new(i2c.clone(), A);
        mpu.init(&Mpu6050Config::default(), &mut NoopDelay).unwrap();
        i2c.done();
    }

    #[test]
    fn a_wrong_device_is_refused_and_bus_errors_come_back() {
        let script = [T::write_read(A, vec![reg::WHO_AM_I], vec![0x70])];
        let mut i2c = Mock::new(&script);
        let mut mpu = Mpu6050::new(i2c.clone(), A);
        assert_eq!(
            mpu.init(&Mpu6050Config::default(), &mut NoopDelay),
            Err(Mpu6050Error::WrongDevice(0x70))
        );
        i2c.done();
        let script =
            [T::write_read(A, vec![reg::ACCEL_XOUT_H], vec![0; 14]).with_error(ErrorKind::Other)];
        let mut i2c = Mock::new(&script);
        let mut mpu = Mpu6050::new(i2c.clone(), A);
        assert_eq!(mpu.read_raw(), Err(Mpu6050Error::Bus(ErrorKind::Other)));
        i2c.done();
    }

    #[test]
    fn burst_reads_decode_big_endian_and_skip_temperature() {
        let raw = RawSample {
            accel: [-2, 16384, -16384],
            gyro: [131, -1, 32767],
        };
        let mut bytes = data_bytes(&raw);
        // Temperature bytes are ignored.
        bytes[6] = 0xAB;
        bytes[7] = 0xCD;
        let script = [T::write_read(A, vec![reg::ACCEL_XOUT_H], bytes.to_vec())];
        let mut i2c = Mock::new(&script);
        let mut mpu = Mpu6050::new(i2c.clone(), A);
        assert_eq!(mpu.read_raw().unwrap(), raw);
        // The bus comes back, and it is the same mock (its script is complete).
        let mut back = mpu.release();
        back.done();
        let _ = &mut i2c;
    }
}
