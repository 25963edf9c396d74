//! The commands of the line protocol: parsing a line into a [`Command`] and writing one in its
//! canonical form.

use core::fmt::{self, Write};

use super::error::ProtoError;
use super::reply::Reply;
use super::{MAX_LINE, limits};
use crate::control::Mode;

/// A parsed command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// `PING` → `OK PONG`.
    Ping,
    /// `VER` → `OK VER 1 epersist-firmware <version>`.
    Version,
    /// `PITCH <deg>`: pitch setpoint trim (the paper's app sends a pitch setpoint).
    Pitch(f32),
    /// `SPEED <m/s>`: forward speed setpoint.
    Speed(f32),
    /// `TURN <rad/s>`: the yaw rate to hold, counterclockwise (left) positive.
    Turn(f32),
    /// `MODE PID` or `MODE RL`.
    Mode(Mode),
    /// `GAINS?`: read the PID cascade's gains.
    GetGains,
    /// `GAINS <kp> <ki> <kd> <speed> <position>`: set them.
    SetGains([f32; 5]),
    /// `START`: allow the motors (they arm once calibrated and upright).
    Start,
    /// `STOP`: motors off until `START`.
    Stop,
    /// `TELEM <hz>`: periodic telemetry (0 stops it).
    Telemetry(u16),
    /// `TELEM?`: one telemetry frame now.
    TelemetryOnce,
    /// `LOG 1` / `LOG 0`: a [`LogFrame`](super::LogFrame) every control tick on the wired link, or none.
    Log(bool),
    /// `WP <x> <y>`: append a waypoint (m, in the frame of the pose at `PATH START`: x ahead,
    /// y to the left) to the path.
    Waypoint([f32; 2]),
    /// `PATH START`: follow the path from here, the robot's place and heading taken as the
    /// waypoints' origin.
    PathStart,
    /// `PATH CLEAR`: stop following and forget the waypoints (allowed on any link, as `STOP`).
    PathClear,
    /// `PATH?`: the path's state, waypoints, progress and the estimated pose.
    PathStatus,
    /// `EXCITE <amplitude> <seconds> <seed>`: a PRBS of that amplitude added to the PID
    /// cascade's output for that long (amplitude or seconds 0: end a running one).
    Excite {
        /// Amplitude, output units, at most [`limits::EXCITE_AMPLITUDE`].
        amplitude: f32,
        /// Duration, s, at most [`limits::EXCITE_SECONDS`].
        seconds: f32,
        /// Seed of the sequence.
        seed: u32,
    },
}

fn number(word: &str, index: u8, limit: f32) -> Result<f32, ProtoError> {
    let v: f32 = word.parse().map_err(|_| ProtoError::BadArgument(index))?;
    if !v.is_finite() {
        // `inf` and `NaN` are not numbers here; a finite literal too large for f32 (`1e39`) is
        // a number out of range.
        let has = |needle: &str| {
            word.as_bytes()
                .windows(needle.len())
                .any(|w| w.eq_ignore_ascii_case(needle.as_bytes()))
        };
        return Err(if has("inf") || has("nan") {
            ProtoError::BadArgument(index)
        } else {
            ProtoError::OutOfRange(index)
        });
    }
    if v.abs() > limit || (v != 0.0 && v.abs() < limits::MIN_MAGNITUDE) {
        return Err(ProtoError::OutOfRange(index));
    }
    Ok(v)
}

/// A run of decimal digits at most `max`; one above it (or beyond u64) is out of range.
fn unsigned(word: &str, index: u8, max: u64) -> Result<u64, ProtoError> {
    if word.is_empty() || !word.bytes().all(|b| b.is_ascii_digit()) {
        return Err(ProtoError::BadArgument(index));
    }
    match word.parse::<u64>() {
        Ok(v) if v <= max => Ok(v),
        _ => Err(ProtoError::OutOfRange(index)),
    }
}

/// Writes `v` in the shorter of its two exact forms (`0.00002` or `2e-5`).
fn write_number(w: &mut impl Write, v: f32) -> fmt::Result {
    let mut plain = Reply::<48>::default();
    let mut exp = Reply::<48>::default();
    let _ = write!(plain, "{v}");
    let _ = write!(exp, "{v:e}");
    let shorter = if exp.as_str().len() < plain.as_str().len() {
        exp
    } else {
        plain
    };
    w.write_str(shorter.as_str())
}

fn gain(word: &str, index: u8, limit: f32) -> Result<f32, ProtoError> {
    let v = number(word, index, f32::MAX)?;
    if !(0.0..=limit).contains(&v) {
        return Err(ProtoError::OutOfRange(index));
    }
    Ok(v)
}

/// Parses one line (without its newline).
pub fn parse(line: &[u8]) -> Result<Command, ProtoError> {
    if line.len() > MAX_LINE {
        return Err(ProtoError::TooLong);
    }
    if !line.iter().all(|b| (0x20..0x7f).contains(b) || *b == b'\t') {
        return Err(ProtoError::NotText);
    }
    // Printable ASCII is valid UTF-8.
    let text = core::str::from_utf8(line).map_err(|_| ProtoError::NotText)?;
    let mut words = text.split_ascii_whitespace();
    let Some(head) = words.next() else {
        return Err(ProtoError::Empty);
    };
    let mut args = [""; 6];
    let mut n = 0;
    for w in words {
        if n == args.len() {
            return Err(ProtoError::ArgCount);
        }
        args[n] = w;
        n += 1;
    }
    let args = &args[..n];
    let want = |k: usize| {
        if n == k {
            Ok(())
        } else {
            Err(ProtoError::ArgCount)
        }
    };
    let upper = |s: &str, t: &str| s.eq_ignore_ascii_case(t);
    Ok(match head {
        h if upper(h, "PING") => want(0).map(|_| Command::Ping)?,
        h if upper(h, "VER") => want(0).map(|_| Command::Version)?,
        h if upper(h, "PITCH") => {
            want(1)?;
            Command::Pitch(number(args[0], 1, limits::PITCH_DEG)?)
        }
        h if upper(h, "SPEED") => {
            want(1)?;
            Command::Speed(number(args[0], 1, limits::SPEED)?)
        }
        h if upper(h, "TURN") => {
            want(1)?;
            Command::Turn(number(args[0], 1, limits::TURN)?)
        }
        h if upper(h, "MODE") => {
            want(1)?;
            match args[0] {
                a if upper(a, "PID") => Command::Mode(Mode::Pid),
                a if upper(a, "RL") => Command::Mode(Mode::Policy),
                _ => return Err(ProtoError::BadArgument(1)),
            }
        }
        h if upper(h, "GAINS?") => want(0).map(|_| Command::GetGains)?,
        h if upper(h, "GAINS") => {
            want(5)?;
            let mut g = [0.0; 5];
            for (k, (v, a)) in g.iter_mut().zip(args).enumerate() {
                let limit = if k < 3 {
                    limits::GAIN
                } else {
                    limits::OUTER_GAIN
                };
                *v = gain(a, k as u8 + 1, limit)?;
            }
            Command::SetGains(g)
        }
        h if upper(h, "START") => want(0).map(|_| Command::Start)?,
        h if upper(h, "STOP") => want(0).map(|_| Command::Stop)?,
        h if upper(h, "TELEM?") => want(0).map(|_| Command::TelemetryOnce)?,
        h if upper(h, "TELEM") => {
            want(1)?;
            let hz = unsigned(args[0], 1, u64::from(limits::TELEMETRY_HZ))?;
            Command::Telemetry(hz as u16)
        }
        h if upper(h, "LOG") => {
            want(1)?;
            Command::Log(unsigned(args[0], 1, 1)? == 1)
        }
        h if upper(h, "WP") => {
            want(2)?;
            Command::Waypoint([
                number(args[0], 1, limits::WAYPOINT)?,
                number(args[1], 2, limits::WAYPOINT)?,
            ])
        }
        h if upper(h, "PATH?") => want(0).map(|_| Command::PathStatus)?,
        h if upper(h, "PATH") => {
            want(1)?;
            match args[0] {
                a if upper(a, "START") => Command::PathStart,
                a if upper(a, "CLEAR") => Command::PathClear,
                _ => return Err(ProtoError::BadArgument(1)),
            }
        }
        h if upper(h, "EXCITE") => {
            want(3)?;
            let amplitude = number(args[0], 1, limits::EXCITE_AMPLITUDE)?;
            let seconds = number(args[1], 2, limits::EXCITE_SECONDS)?;
            if amplitude < 0.0 {
                return Err(ProtoError::OutOfRange(1));
            }
            if seconds < 0.0 {
                return Err(ProtoError::OutOfRange(2));
            }
            let seed = unsigned(args[2], 3, u64::from(u32::MAX))? as u32;
            Command::Excite {
                amplitude,
                seconds,
                seed,
            }
        }
        _ => return Err(ProtoError::UnknownCommand),
    })
}

impl Command {
    /// Commands that can move the motors or change how the robot balances: on a radio link they
    /// need pairing. `STOP` is not one of them: stopping is always allowed.
    pub fn moves_or_configures(&self) -> bool {
        matches!(
            self,
            Self::Pitch(_)
                | Self::Speed(_)
                | Self::Turn(_)
                | Self::Mode(_)
                | Self::SetGains(_)
                | Self::Start
                | Self::Waypoint(_)
                | Self::PathStart
                | Self::Excite { .. }
        )
    }

    /// The canonical line for this command (no newline); `parse` of it gives it back.
    pub fn write(&self, w: &mut impl Write) -> fmt::Result {
        match self {
            Self::Ping => w.write_str("PING"),
            Self::Version => w.write_str("VER"),
            Self::Pitch(v) => {
                w.write_str("PITCH ")?;
                write_number(w, *v)
            }
            Self::Speed(v) => {
                w.write_str("SPEED ")?;
                write_number(w, *v)
            }
            Self::Turn(v) => {
                w.write_str("TURN ")?;
                write_number(w, *v)
            }
            Self::Mode(Mode::Pid) => w.write_str("MODE PID"),
            Self::Mode(Mode::Policy) => w.write_str("MODE RL"),
            Self::GetGains => w.write_str("GAINS?"),
            Self::SetGains(g) => {
                w.write_str("GAINS")?;
                for v in g {
                    w.write_char(' ')?;
                    write_number(w, *v)?;
                }
                Ok(())
            }
            Self::Start => w.write_str("START"),
            Self::Stop => w.write_str("STOP"),
            Self::Telemetry(hz) => write!(w, "TELEM {hz}"),
            Self::TelemetryOnce => w.write_str("TELEM?"),
            Self::Log(on) => write!(w, "LOG {}", u8::from(*on)),
            Self::Waypoint([x, y]) => {
                w.write_str("WP ")?;
                write_number(w, *x)?;
                w.write_char(' ')?;
                write_number(w, *y)
            }
            Self::PathStart => w.write_str("PATH START"),
            Self::PathClear => w.write_str("PATH CLEAR"),
            Self::PathStatus => w.write_str("PATH?"),
            Self::Excite {
                amplitude,
                seconds,
                seed,
            } => {
                w.write_str("EXCITE ")?;
                write_number(w, *amplitude)?;
                w.write_char(' ')?;
                write_number(w, *seconds)?;
                write!(w, " {seed}")
            }
        }
    }
}
