//! The command link: a versioned, transport-agnostic line protocol for a phone over a BLE UART
//! service (Nordic UART Service) or a serial port.
//!
//! One command per line, ASCII, words separated by spaces. A line ends at `\n`, at `\r`, or at
//! `\r\n` (one terminator), so LF, CR-only and CRLF terminals all work; the terminator does not
//! count towards [`MAX_LINE`]; an empty line (two terminators in a row, e.g. `\r\r\n`) is
//! ignored. Every other line gets exactly one reply line, `OK …` or `ERR <code> <reason>`.
//! Malformed, over-long or out-of-range input gets an error reply and changes nothing. Numbers
//! are 0 or at least [`limits::MIN_MAGNITUDE`] in magnitude, and the canonical form writes each in
//! its shorter exact form (`0.25`, `1e-5`), so a reply never outgrows the line it answers. The README's
//! "Command link" section is the specification; [`Command::write`] produces the canonical form.

use core::fmt::{self, Write};

use crate::control::Mode;
use crate::imu::RawSample;

/// Protocol version, reported by `VER` and in every `OK VER` reply. Version 2: CR, LF and CRLF
/// terminators, empty lines ignored, tiny numbers refused, overflowing numbers out of range
/// (`ERR 7`), `PITCH` refused beyond the cascade's lean limit, `SPEED` up to 0.15 m/s and
/// followed by the policy too (`MODE RL`); `LOG` (a frame every tick for system identification)
/// and `EXCITE` (a seeded PRBS on the cascade's output), refused in the wrong state with `ERR 9`.
pub const VERSION: u32 = 2;
/// Longest accepted line, bytes (without the newline).
pub const MAX_LINE: usize = 64;

/// Limits of the settable values.
pub mod limits {
    /// Pitch offset, degrees.
    pub const PITCH_DEG: f32 = 10.0;
    /// Speed setpoint, m/s, in both modes (the policy observes it; training draws commands
    /// within it): the encoderless speed estimate is an open-loop motor model, and in simulation
    /// 0.2 m/s already drove the motors into saturation and the robot over.
    pub const SPEED: f32 = 0.15;
    /// Turn: differential output added to one wheel and taken from the other.
    pub const TURN: f32 = 0.3;
    /// Pitch-loop gains (kp, ki, kd) at most this.
    pub const GAIN: f32 = 1000.0;
    /// Outer-loop gains (speed, position) at most this.
    pub const OUTER_GAIN: f32 = 10.0;
    /// Telemetry rate, Hz (0 = off).
    pub const TELEMETRY_HZ: u16 = 50;
    /// Largest excitation amplitude, in controller output (duty) units: enough to cross the
    /// motors' dead zone, small enough that the cascade (which has the rest) keeps the robot up.
    pub const EXCITE_AMPLITUDE: f32 = 0.3;
    /// Longest excitation, s.
    pub const EXCITE_SECONDS: f32 = 300.0;
    /// Smallest magnitude of a non-zero number: smaller ones are refused as out of range (they
    /// do nothing a 0 would not, and their decimal form is long).
    pub const MIN_MAGNITUDE: f32 = 1e-6;
}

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
    /// `TURN <u>`: differential output, positive turns right.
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
    /// `LOG 1` / `LOG 0`: a [`LogFrame`] every control tick on the wired link, or none.
    Log(bool),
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

/// Why a line was refused; the code is stable across versions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProtoError {
    /// Longer than [`MAX_LINE`].
    TooLong,
    /// Not printable ASCII.
    NotText,
    /// Nothing but spaces.
    Empty,
    /// The first word is no command.
    UnknownCommand,
    /// Too few or too many arguments.
    ArgCount,
    /// Argument `n` (1-based) is not a number / not a valid word.
    BadArgument(u8),
    /// Argument `n` (1-based) is outside its range.
    OutOfRange(u8),
    /// A command that moves the motors or changes gains came over a radio link that is not
    /// paired with the passkey (LE Secure Connections); nothing changed.
    NotAuthenticated,
}

/// The numeric codes of `ERR <code> …`, stable across versions (the README's table lists them).
pub mod code {
    /// The line is longer than [`super::MAX_LINE`].
    pub const TOO_LONG: u8 = 1;
    /// The line is not printable ASCII.
    pub const NOT_TEXT: u8 = 2;
    /// The line is empty.
    pub const EMPTY: u8 = 3;
    /// The first word is no command.
    pub const UNKNOWN_COMMAND: u8 = 4;
    /// Too few or too many arguments.
    pub const ARG_COUNT: u8 = 5;
    /// An argument is not a valid number or word.
    pub const BAD_ARGUMENT: u8 = 6;
    /// An argument, or the setting it makes, is outside what the robot accepts.
    pub const OUT_OF_RANGE: u8 = 7;
    /// The command needs an authenticated (paired) link.
    pub const NOT_AUTHENTICATED: u8 = 8;
    /// The command is valid but the robot's state does not allow it now (e.g. `EXCITE` with the
    /// motors off); the robot writes the reason. Nothing changed.
    pub const NOT_READY: u8 = 9;
}

impl ProtoError {
    /// The numeric code in `ERR <code> …`.
    pub fn code(self) -> u8 {
        match self {
            Self::TooLong => code::TOO_LONG,
            Self::NotText => code::NOT_TEXT,
            Self::Empty => code::EMPTY,
            Self::UnknownCommand => code::UNKNOWN_COMMAND,
            Self::ArgCount => code::ARG_COUNT,
            Self::BadArgument(_) => code::BAD_ARGUMENT,
            Self::OutOfRange(_) => code::OUT_OF_RANGE,
            Self::NotAuthenticated => code::NOT_AUTHENTICATED,
        }
    }

    /// Writes this error's reply line, `ERR <code> <reason>`.
    pub fn write_reply(self, w: &mut impl fmt::Write) -> fmt::Result {
        write!(w, "ERR {} {self}", self.code())
    }
}

impl fmt::Display for ProtoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooLong => write!(f, "line longer than {MAX_LINE} bytes"),
            Self::NotText => write!(f, "not printable ASCII"),
            Self::Empty => write!(f, "empty line"),
            Self::UnknownCommand => write!(f, "unknown command"),
            Self::ArgCount => write!(f, "wrong number of arguments"),
            Self::BadArgument(n) => write!(f, "argument {n} is not valid"),
            Self::OutOfRange(n) => write!(f, "argument {n} is out of range"),
            Self::NotAuthenticated => write!(f, "pair with the robot's passkey first"),
        }
    }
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

/// Where a line came from, which decides what it may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Link {
    /// A wired link (USB serial): whoever holds the cable holds the robot; every command.
    Wired,
    /// A radio link (BLE): commands that move the motors or change gains need `paired`, an
    /// LE Secure Connections pairing with the build's passkey; `STOP` and the read-only commands
    /// always work.
    Radio {
        /// The connection is encrypted and authenticated (MITM-protected pairing).
        paired: bool,
    },
}

impl Link {
    /// Whether `cmd` may run over this link.
    pub fn allows(self, cmd: &Command) -> bool {
        match self {
            Self::Wired | Self::Radio { paired: true } => true,
            Self::Radio { paired: false } => !cmd.moves_or_configures(),
        }
    }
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

/// What a line buffer produced for one byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineEvent<'a> {
    /// Nothing yet.
    Pending,
    /// A complete, non-empty line (without its terminator).
    Line(&'a [u8]),
    /// A line was too long; it was discarded up to its newline.
    Overflow,
}

/// Collects bytes from the transport into lines, in a fixed buffer.
#[derive(Debug, Clone)]
pub struct LineBuffer<const N: usize> {
    buf: [u8; N],
    len: usize,
    overflow: bool,
    after_cr: bool,
}

impl<const N: usize> Default for LineBuffer<N> {
    fn default() -> Self {
        Self {
            buf: [0; N],
            len: 0,
            overflow: false,
            after_cr: false,
        }
    }
}

impl<const N: usize> LineBuffer<N> {
    /// Feeds one byte: `\n`, `\r` and `\r\n` end a line; an empty line is ignored.
    pub fn push(&mut self, byte: u8) -> LineEvent<'_> {
        let after_cr = core::mem::replace(&mut self.after_cr, byte == b'\r');
        match byte {
            // The LF of a CRLF: the CR already ended the line.
            b'\n' if after_cr => LineEvent::Pending,
            b'\n' | b'\r' => {
                let was_overflow = core::mem::take(&mut self.overflow);
                let len = core::mem::take(&mut self.len);
                if was_overflow {
                    return LineEvent::Overflow;
                }
                if len == 0 {
                    return LineEvent::Pending;
                }
                LineEvent::Line(&self.buf[..len])
            }
            _ if self.overflow => LineEvent::Pending,
            _ if self.len == N => {
                self.overflow = true;
                self.len = 0;
                LineEvent::Pending
            }
            b => {
                self.buf[self.len] = b;
                self.len += 1;
                LineEvent::Pending
            }
        }
    }
}

/// A reply being written into a fixed buffer; output past its end is dropped, never panics.
#[derive(Debug, Clone)]
pub struct Reply<const N: usize> {
    buf: [u8; N],
    len: usize,
}

impl<const N: usize> Default for Reply<N> {
    fn default() -> Self {
        Self {
            buf: [0; N],
            len: 0,
        }
    }
}

impl<const N: usize> Reply<N> {
    /// The bytes written so far.
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }

    /// The text written so far.
    pub fn as_str(&self) -> &str {
        // Only `write_str` fills the buffer, and it cuts at character boundaries.
        core::str::from_utf8(self.as_bytes()).unwrap_or("")
    }

    /// Empties the buffer.
    pub fn clear(&mut self) {
        self.len = 0;
    }
}

impl<const N: usize> Write for Reply<N> {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let room = N - self.len;
        let mut take = s.len().min(room);
        while !s.is_char_boundary(take) {
            take -= 1;
        }
        self.buf[self.len..self.len + take].copy_from_slice(&s.as_bytes()[..take]);
        self.len += take;
        if take < s.len() {
            Err(fmt::Error)
        } else {
            Ok(())
        }
    }
}

/// One telemetry frame: `T <ms> <pitch °> <rate °/s> <left duty> <right duty> <PID|RL>
/// <state> <battery V or ->`, duties signed in [−1, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Telemetry {
    /// Milliseconds since boot.
    pub time_ms: u32,
    /// Filtered pitch, degrees.
    pub pitch_deg: f32,
    /// Pitch rate, degrees/s.
    pub rate_dps: f32,
    /// Left motor duty, signed.
    pub duty_left: f32,
    /// Right motor duty, signed.
    pub duty_right: f32,
    /// Active controller.
    pub mode: Mode,
    /// Safety state name.
    pub state: &'static str,
    /// Battery voltage, if measured.
    pub battery_v: Option<f32>,
}

impl Telemetry {
    /// Writes the frame (no newline).
    pub fn write(&self, w: &mut impl Write) -> fmt::Result {
        write!(
            w,
            "T {} {:.2} {:.1} {:.3} {:.3} {} {}",
            self.time_ms,
            self.pitch_deg,
            self.rate_dps,
            self.duty_left,
            self.duty_right,
            match self.mode {
                Mode::Pid => "PID",
                Mode::Policy => "RL",
            },
            self.state
        )?;
        match self.battery_v {
            Some(v) => write!(w, " {v:.2}"),
            None => w.write_str(" -"),
        }
    }
}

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

#[cfg(test)]
mod tests {
    extern crate std;
    use std::string::String;

    use super::*;

    fn text(c: &Command) -> String {
        let mut s = String::new();
        c.write(&mut s).unwrap();
        s
    }

    #[test]
    fn every_command_round_trips() {
        let all = [
            Command::Ping,
            Command::Version,
            Command::Pitch(-2.5),
            Command::Speed(0.075),
            Command::Turn(-0.3),
            Command::Mode(Mode::Pid),
            Command::Mode(Mode::Policy),
            Command::GetGains,
            Command::SetGains([4.1, 0.06, 0.22, 0.94, 0.0002]),
            Command::Start,
            Command::Stop,
            Command::Telemetry(20),
            Command::TelemetryOnce,
            Command::Log(true),
            Command::Log(false),
            Command::Excite {
                amplitude: 0.15,
                seconds: 60.0,
                seed: 4_000_000_000,
            },
            Command::Excite {
                amplitude: 0.0,
                seconds: 0.0,
                seed: 0,
            },
        ];
        for c in all {
            assert_eq!(parse(text(&c).as_bytes()), Ok(c), "{}", text(&c));
        }
        // Case and surrounding spaces do not matter.
        assert_eq!(parse(b"  mode rl "), Ok(Command::Mode(Mode::Policy)));
    }

    #[test]
    fn malformed_lines_are_refused_with_their_reason() {
        assert_eq!(parse(b""), Err(ProtoError::Empty));
        assert_eq!(parse(b"FLY"), Err(ProtoError::UnknownCommand));
        assert_eq!(parse(b"PITCH"), Err(ProtoError::ArgCount));
        assert_eq!(parse(b"PITCH 1 2"), Err(ProtoError::ArgCount));
        assert_eq!(parse(b"PITCH abc"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"PITCH NaN"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"PITCH inf"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"PITCH 11"), Err(ProtoError::OutOfRange(1)));
        assert_eq!(parse(b"SPEED -0.2"), Err(ProtoError::OutOfRange(1)));
        assert_eq!(parse(b"SPEED -0.15"), Ok(Command::Speed(-0.15)));
        assert_eq!(parse(b"GAINS 1 2 3 4 -1"), Err(ProtoError::OutOfRange(5)));
        assert_eq!(parse(b"TELEM 51"), Err(ProtoError::OutOfRange(1)));
        assert_eq!(parse(b"TELEM -1"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"MODE LQR"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"PI\xffNG"), Err(ProtoError::NotText));
        assert_eq!(parse(&[b'A'; 65]), Err(ProtoError::TooLong));
        assert_eq!(parse(b"LOG 2"), Err(ProtoError::OutOfRange(1)));
        assert_eq!(parse(b"LOG on"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"EXCITE 0.31 10 1"), Err(ProtoError::OutOfRange(1)));
        assert_eq!(parse(b"EXCITE -0.1 10 1"), Err(ProtoError::OutOfRange(1)));
        assert_eq!(parse(b"EXCITE 0.1 301 1"), Err(ProtoError::OutOfRange(2)));
        assert_eq!(parse(b"EXCITE 0.1 -1 1"), Err(ProtoError::OutOfRange(2)));
        assert_eq!(
            parse(b"EXCITE 0.1 10 4294967296"),
            Err(ProtoError::OutOfRange(3))
        );
        assert_eq!(parse(b"EXCITE 0.1 10 -1"), Err(ProtoError::BadArgument(3)));
        assert_eq!(parse(b"EXCITE 0.1 10"), Err(ProtoError::ArgCount));
        assert_eq!(parse(b"EXCITE 0.1 nan 1"), Err(ProtoError::BadArgument(2)));
    }

    #[test]
    fn log_frames_round_trip_fit_a_reply_and_refuse_garbage() {
        let worst = LogFrame {
            tick: u32::MAX,
            raw: RawSample {
                accel: [i16::MIN; 3],
                gyro: [i16::MIN; 3],
            },
            pitch_deg: -180.0,
            rate_dps: -2000.0,
            duty_left: -1.0,
            duty_right: -1.0,
            excitation: -0.3,
            battery_v: Some(12.34),
        };
        let mut s = String::new();
        worst.write(&mut s).unwrap();
        assert!(s.len() <= 102, "{} bytes: {s}", s.len());
        assert_eq!(LogFrame::parse(&s), Ok(worst));
        let none = LogFrame {
            battery_v: None,
            ..worst
        };
        let mut s = String::new();
        none.write(&mut s).unwrap();
        assert_eq!(LogFrame::parse(&s), Ok(none));
        assert_eq!(LogFrame::parse("T 1 2"), Err(LogFrameError::NotAFrame));
        assert_eq!(
            LogFrame::parse("L 1 2 3"),
            Err(LogFrameError::FieldCount(3))
        );
        let bad = s.replacen("-32768", "40000", 1);
        assert_eq!(LogFrame::parse(&bad), Err(LogFrameError::BadField(2)));
        let nan = s.replacen("-180.000", "NaN", 1);
        assert_eq!(LogFrame::parse(&nan), Err(LogFrameError::BadField(8)));
    }

    #[test]
    fn the_line_buffer_splits_lines_and_discards_overlong_ones() {
        let mut b = LineBuffer::<8>::default();
        let mut lines = std::vec::Vec::new();
        for &c in b"PING\r\n0123456789ABC\nVER\n" {
            match b.push(c) {
                LineEvent::Line(l) => lines.push(std::format!("L:{}", String::from_utf8_lossy(l))),
                LineEvent::Overflow => lines.push("overflow".into()),
                LineEvent::Pending => {}
            }
        }
        assert_eq!(lines, ["L:PING", "overflow", "L:VER"]);
    }

    #[test]
    fn replies_truncate_instead_of_panicking() {
        let mut r = Reply::<4>::default();
        assert!(write!(r, "OK PONG").is_err());
        assert_eq!(r.as_str(), "OK P");
        let mut r = Reply::<2>::default();
        let _ = r.write_str("é!");
        assert_eq!(r.as_str(), "é");
    }

    fn lines(bytes: &[u8]) -> std::vec::Vec<String> {
        let mut b = LineBuffer::<MAX_LINE>::default();
        let mut out = std::vec::Vec::new();
        for &c in bytes {
            match b.push(c) {
                LineEvent::Line(l) => out.push(String::from(core::str::from_utf8(l).unwrap())),
                LineEvent::Overflow => out.push(String::from("<overflow>")),
                LineEvent::Pending => {}
            }
        }
        out
    }

    #[test]
    fn item_14_tiny_numbers_are_refused_and_canonical_forms_stay_short() {
        assert_eq!(
            parse(b"GAINS 1e-45 1e-45 0 0 0"),
            Err(ProtoError::OutOfRange(1))
        );
        assert_eq!(parse(b"SPEED 1e-7"), Err(ProtoError::OutOfRange(1)));
        let c = parse(b"GAINS 1e-6 2e-6 3.5e-6 1e-5 0.00002").unwrap();
        let t = text(&c);
        assert!(t.len() <= MAX_LINE, "{t}");
        assert_eq!(parse(t.as_bytes()), Ok(c));
        assert_eq!(text(&Command::Speed(0.05)), "SPEED 0.05");
    }

    #[test]
    fn item_16_cr_lf_and_crlf_each_end_a_line_and_empty_lines_are_ignored() {
        assert_eq!(lines(b"PING\r\r\n"), ["PING"]);
        assert_eq!(lines(b"PING\n\rVER\n"), ["PING", "VER"]);
        assert_eq!(lines(b"STOP\r"), ["STOP"]);
        assert_eq!(lines(b"A\r\nB\nC\rD\r\n"), ["A", "B", "C", "D"]);
        let full = [b'A'; MAX_LINE];
        let mut crlf = full.to_vec();
        crlf.extend_from_slice(b"\r\n");
        let mut lf = full.to_vec();
        lf.push(b'\n');
        assert_eq!(lines(&crlf), lines(&lf));
        assert_eq!(lines(&crlf)[0].len(), MAX_LINE);
        let mut long = [b'A'; MAX_LINE + 1].to_vec();
        long.extend_from_slice(b"\r\nPING\r\n");
        assert_eq!(lines(&long), ["<overflow>", "PING"]);
    }

    #[test]
    fn item_17_numbers_too_large_for_their_type_are_out_of_range() {
        assert_eq!(parse(b"SPEED 1e39"), Err(ProtoError::OutOfRange(1)));
        assert_eq!(parse(b"TELEM 65536"), Err(ProtoError::OutOfRange(1)));
        assert_eq!(
            parse(b"TELEM 99999999999999999999999"),
            Err(ProtoError::OutOfRange(1))
        );
        assert_eq!(parse(b"SPEED inf"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"SPEED NaN"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"TELEM -1"), Err(ProtoError::BadArgument(1)));
        assert_eq!(parse(b"TELEM ten"), Err(ProtoError::BadArgument(1)));
    }
}
