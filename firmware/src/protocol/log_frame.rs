//! The system-identification log frame (`L …`), written on the chip and read back on the host.

use core::fmt::{self, Write};

use crate::imu::RawSample;

/// One log frame, every control tick while `LOG 1`: what a system-identification fit needs.
/// `L <tick> <ax> <ay> <az> <gx> <gy> <gz> <pitch °> <rate °/s> <left duty> <right duty>
/// <excitation> <battery V or ->`: the tick counter since boot (gaps are lost frames), the raw
/// MPU6050 counts, the filtered pitch and zeroed rate, both signed duties as sent to the bridge,
/// the excitation in them, the battery.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogFrame {
    /// Control ticks since boot (wraps).
    pub tick: u32,
    /// The raw sample this tick read.
    pub raw: RawSample,
    /// Filtered pitch, degrees.
    pub pitch_deg: f32,
    /// Zeroed pitch rate, degrees/s.
    pub rate_dps: f32,
    /// Left duty sent, signed.
    pub duty_left: f32,
    /// Right duty sent, signed.
    pub duty_right: f32,
    /// The excitation added to the controller output this tick.
    pub excitation: f32,
    /// Battery voltage, if measured.
    pub battery_v: Option<f32>,
}

/// Why a line is not a [`LogFrame`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogFrameError {
    /// It does not start with `L `.
    NotAFrame,
    /// It has the wrong number of fields.
    FieldCount(usize),
    /// Field `n` (1-based, after the `L`) is not a valid value.
    BadField(u8),
}

impl fmt::Display for LogFrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotAFrame => write!(f, "not a log frame (no leading `L`)"),
            Self::FieldCount(n) => write!(f, "{n} fields, a log frame has {}", LogFrame::FIELDS),
            Self::BadField(n) => write!(f, "field {n} is not valid"),
        }
    }
}

impl LogFrame {
    /// Fields after the `L`.
    pub const FIELDS: usize = 13;

    /// Writes the frame (no newline); at most 102 bytes.
    pub fn write(&self, w: &mut impl Write) -> fmt::Result {
        let [ax, ay, az] = self.raw.accel;
        let [gx, gy, gz] = self.raw.gyro;
        write!(
            w,
            "L {} {ax} {ay} {az} {gx} {gy} {gz} {:.3} {:.2} {:.4} {:.4} {:.4}",
            self.tick,
            self.pitch_deg,
            self.rate_dps,
            self.duty_left,
            self.duty_right,
            self.excitation
        )?;
        match self.battery_v {
            Some(v) => write!(w, " {v:.2}"),
            None => w.write_str(" -"),
        }
    }

    /// Parses a frame written by [`Self::write`] (without its newline).
    pub fn parse(line: &str) -> Result<Self, LogFrameError> {
        let mut words = line.split_ascii_whitespace();
        if words.next() != Some("L") {
            return Err(LogFrameError::NotAFrame);
        }
        let mut f = [""; Self::FIELDS];
        let mut n = 0;
        for w in words {
            if n < Self::FIELDS {
                f[n] = w;
            }
            n += 1;
        }
        if n != Self::FIELDS {
            return Err(LogFrameError::FieldCount(n));
        }
        let int = |k: usize| {
            f[k].parse::<i16>()
                .map_err(|_| LogFrameError::BadField(k as u8 + 1))
        };
        let real = |k: usize| match f[k].parse::<f32>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(LogFrameError::BadField(k as u8 + 1)),
        };
        Ok(Self {
            tick: f[0].parse().map_err(|_| LogFrameError::BadField(1))?,
            raw: RawSample {
                accel: [int(1)?, int(2)?, int(3)?],
                gyro: [int(4)?, int(5)?, int(6)?],
            },
            pitch_deg: real(7)?,
            rate_dps: real(8)?,
            duty_left: real(9)?,
            duty_right: real(10)?,
            excitation: real(11)?,
            battery_v: if f[12] == "-" { None } else { Some(real(12)?) },
        })
    }
}
