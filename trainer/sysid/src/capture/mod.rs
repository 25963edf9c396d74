//! `epersist capture`'s host side: over a serial port, put the robot in the logging mode, excite
//! it while its PID cascade balances, and record every frame with the host's timestamp.
//!
//! The port is any [`serialport::SerialPort`]: the robot's USB serial device, or the pseudo-
//! terminal [`sim_port`] puts the simulated robot on, so a capture without a board runs exactly
//! this code against exactly the firmware's protocol.

pub mod sim_port;

use std::collections::VecDeque;
use std::io::ErrorKind;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use epersist_firmware::protocol::{self, LogFrame};
use serialport::SerialPort;

use crate::log::{CaptureLog, LogRow};
use crate::model::FALLEN_DEG;

/// What to record.
#[derive(Debug, Clone, PartialEq)]
pub struct CapturePlan {
    /// Seconds of robot time to record (with the excitation on throughout).
    pub seconds: f64,
    /// Excitation amplitude, controller output units.
    pub amplitude: f32,
    /// Excitation seed.
    pub seed: u32,
    /// The robot's control rate, Hz (its loop contract's).
    pub tick_hz: u32,
    /// How long to wait for the robot to arm (stood upright, held still), s.
    pub arm_timeout_s: f64,
    /// The robot's link timeout, ticks (its loop contract's `safety.command_timeout_ticks`): the
    /// keep-alive goes four times as often.
    pub link_timeout_ticks: u32,
}

/// What a capture recorded and how the link behaved.
#[derive(Debug, Clone)]
pub struct Captured {
    /// The frames.
    pub log: CaptureLog,
    /// Lines that were neither a frame, a reply nor telemetry, or frames that did not parse.
    pub garbled: u64,
    /// The tick at which the robot fell, if it did.
    pub fell_at: Option<u32>,
}

/// Longest line kept from the robot (twice the longest it writes); longer ones are garbled.
const MAX_LINE: usize = 2 * epersist_firmware::app::MAX_REPLY;
/// The keep-alive also goes this often by the host's clock, whatever the robot's (a tenth of the
/// robot's 1 s link timeout at the simulated robot's top speed-up of 20×, a fortieth at 1×).
const KEEPALIVE_HOST: Duration = Duration::from_millis(25);
/// Silence after which the robot counts as gone.
const SILENCE: Duration = Duration::from_secs(3);

struct Session<'a> {
    port: &'a mut dyn SerialPort,
    pending: Vec<u8>,
    replies: VecDeque<String>,
    rows: Vec<LogRow>,
    recording: bool,
    garbled: u64,
    start: Instant,
    last_byte: Instant,
    last_tick: Option<u32>,
    /// When the last log frame came, or the recording started (checked by `pump` while
    /// recording).
    last_frame: Instant,
    /// A frame's tick went backwards while recording (the robot restarted): (before, after).
    restarted: Option<(u32, u32)>,
}

/// Reply lines kept while none is awaited: a command waits for one, a few may be late.
const MAX_REPLIES: usize = 64;

/// Queues a reply line, dropping the oldest beyond [`MAX_REPLIES`] (true when one was dropped):
/// a device that answers what nobody asked (a stream of `OK` lines among its frames) cannot
/// fill the host's memory.
fn keep_reply(replies: &mut VecDeque<String>, line: &str) -> bool {
    let dropped = replies.len() >= MAX_REPLIES;
    if dropped {
        replies.pop_front();
    }
    replies.push_back(line.to_string());
    dropped
}

impl<'a> Session<'a> {
    fn new(port: &'a mut dyn SerialPort) -> Self {
        let now = Instant::now();
        Self {
            port,
            pending: Vec::new(),
            replies: VecDeque::new(),
            rows: Vec::new(),
            recording: false,
            garbled: 0,
            start: now,
            last_byte: now,
            last_tick: None,
            last_frame: now,
            restarted: None,
        }
    }

    /// Reads what the port has (waiting at most its timeout) and files each complete line.
    fn pump(&mut self) -> anyhow::Result<()> {
        let mut buf = [0u8; 4096];
        match self.port.read(&mut buf) {
            Ok(0) => {}
            Ok(n) => {
                self.last_byte = Instant::now();
                let host_s = self.start.elapsed().as_secs_f64();
                for &b in &buf[..n] {
                    if b == b'\n' {
                        let line = std::mem::take(&mut self.pending);
                        self.file(&line, host_s);
                    } else if self.pending.len() <= MAX_LINE {
                        self.pending.push(b);
                    }
                }
            }
            Err(e) if e.kind() == ErrorKind::TimedOut || e.kind() == ErrorKind::WouldBlock => {}
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(e).context("reading from the robot"),
        }
        let last = || {
            self.last_tick
                .map_or(String::new(), |t| format!(" (last frame: tick {t})"))
        };
        if self.last_byte.elapsed() > SILENCE {
            bail!(
                "the robot sent nothing for {} s{}",
                SILENCE.as_secs(),
                last()
            );
        }
        // A robot that still answers but sends no frames while recording (restarted with the
        // link up, or its log turned off by another client) would otherwise be waited for ever.
        if self.recording && self.last_frame.elapsed() > SILENCE {
            bail!(
                "the robot sent no log frame for {} s{} although it answers: it restarted, or its log was turned off; capture again",
                SILENCE.as_secs(),
                last()
            );
        }
        Ok(())
    }

    fn file(&mut self, line: &[u8], host_s: f64) {
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        let Ok(text) = std::str::from_utf8(line) else {
            self.garbled += 1;
            return;
        };
        if line.len() > MAX_LINE {
            self.garbled += 1;
        } else if text.starts_with("L ") {
            match LogFrame::parse(text) {
                Ok(frame) => {
                    self.last_tick = Some(frame.tick);
                    self.last_frame = Instant::now();
                    if self.recording {
                        match self.rows.last() {
                            Some(r) if frame.tick <= r.frame.tick => {
                                self.restarted.get_or_insert((r.frame.tick, frame.tick));
                            }
                            _ => self.rows.push(LogRow { host_s, frame }),
                        }
                    }
                }
                Err(_) => self.garbled += 1,
            }
        } else if text.starts_with("OK") || text.starts_with("ERR") {
            // Replies nobody awaits (the keep-alive's) are dropped when too many: not garbled.
            keep_reply(&mut self.replies, text);
        } else if !text.starts_with("T ") {
            self.garbled += 1;
        }
    }

    fn send(&mut self, line: &str) -> anyhow::Result<()> {
        self.port
            .write_all(format!("{line}\n").as_bytes())
            .with_context(|| format!("sending `{line}` to the robot"))
    }

    /// Sends `line` and waits for its reply.
    fn command(&mut self, line: &str) -> anyhow::Result<String> {
        self.replies.clear();
        self.send(line)?;
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            if let Some(r) = self.replies.pop_front() {
                return Ok(r);
            }
            self.pump()?;
        }
        bail!(
            "no reply to `{line}` within 2 s: is this the robot's port, running epersist firmware?"
        )
    }

    fn expect_ok(&mut self, line: &str) -> anyhow::Result<()> {
        let r = self.command(line)?;
        if !r.starts_with("OK") {
            bail!("the robot refused `{line}`: {r}");
        }
        Ok(())
    }
}

/// Runs a capture on `port`: checks the protocol version, `MODE PID`, `LOG 1`, `START`, waits
/// for the robot to arm, `EXCITE`, records `plan.seconds` of frames (a `PING` keeps the link's
/// dead-man timeout from ending the excitation), then
/// `EXCITE 0 0 0` and `LOG 0`. The robot is left balancing. `progress` gets the seconds recorded.
///
/// The keep-alive goes four times per link timeout of robot time, and every 25 ms of the host's
/// (the robot ends the excitation when the timeout passes without a command). A log in which the
/// excitation ended early anyway (the host fell behind), or the robot restarted, is an error.
pub fn capture(
    port: &mut dyn SerialPort,
    plan: &CapturePlan,
    mut progress: impl FnMut(&str),
) -> anyhow::Result<Captured> {
    if !(plan.seconds > 0.0 && plan.seconds <= f64::from(protocol::limits::EXCITE_SECONDS)) {
        bail!(
            "--seconds {} is not in (0, {}]: the excitation lasts at most that long",
            plan.seconds,
            protocol::limits::EXCITE_SECONDS
        );
    }
    // What this records must be readable by `sysid` and `eval --replay` afterwards.
    let most = CaptureLog::max_bytes(plan.seconds, plan.tick_hz);
    if most > crate::log::MAX_LOG {
        bail!(
            "--seconds {} at the robot's {} Hz could write {most} bytes, more than the {} a capture may be: record fewer seconds",
            plan.seconds,
            plan.tick_hz,
            crate::log::MAX_LOG
        );
    }
    if !(plan.amplitude > 0.0 && plan.amplitude <= protocol::limits::EXCITE_AMPLITUDE) {
        bail!(
            "--amplitude {} is not in (0, {}]",
            plan.amplitude,
            protocol::limits::EXCITE_AMPLITUDE
        );
    }
    let mut s = Session::new(port);
    let ver = s.command("VER")?;
    let version = ver
        .strip_prefix("OK VER ")
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse::<u32>().ok())
        .with_context(|| format!("`VER` answered `{ver}`: not epersist firmware"))?;
    if version != protocol::VERSION {
        bail!(
            "the robot speaks protocol version {version}, this epersist version {}: flash the firmware built from this checkout",
            protocol::VERSION
        );
    }
    s.expect_ok("MODE PID")?;
    s.expect_ok("LOG 1")?;
    s.expect_ok("START")?;
    let excite = format!(
        "EXCITE {} {} {}",
        plan.amplitude,
        // The robot's excitation outlasts the recording a little, so every recorded tick has it.
        (plan.seconds + 0.5).min(f64::from(protocol::limits::EXCITE_SECONDS)),
        plan.seed
    );
    let armed_by = Instant::now() + Duration::from_secs_f64(plan.arm_timeout_s);
    let mut told = false;
    loop {
        let r = s.command(&excite)?;
        if r.starts_with("OK") {
            break;
        }
        if !r.starts_with(&format!("ERR {}", protocol::code::NOT_READY)) {
            bail!("the robot refused `{excite}`: {r}");
        }
        if Instant::now() > armed_by {
            bail!(
                "the robot did not arm within {} s ({r}): stand it upright, hold it still until the motors engage",
                plan.arm_timeout_s
            );
        }
        if !told {
            progress("waiting for the robot to arm: stand it upright and hold it still");
            told = true;
        }
        let wait = Instant::now() + Duration::from_millis(200);
        while Instant::now() < wait {
            s.pump()?;
        }
    }
    s.recording = true;
    s.last_frame = Instant::now();
    let want = (plan.seconds * f64::from(plan.tick_hz)).round() as u64;
    let keepalive = u64::from(plan.link_timeout_ticks / 4).max(1);
    let mut next_ping = keepalive;
    let mut last_ping = Instant::now();
    let mut next_report = u64::from(plan.tick_hz) * 5;
    let mut fell_at = None;
    loop {
        s.pump()?;
        if let Some((before, after)) = s.restarted {
            bail!(
                "the robot's tick went from {before} to {after}: it restarted during the capture; capture again"
            );
        }
        if last_ping.elapsed() >= KEEPALIVE_HOST {
            last_ping = Instant::now();
            s.send("PING")?;
        }
        let (Some(first), Some(last)) = (s.rows.first(), s.rows.last()) else {
            continue;
        };
        let (first_tick, last_tick) = (first.frame.tick, last.frame.tick);
        if fell_at.is_none() && last.frame.pitch_deg.abs() >= FALLEN_DEG {
            fell_at = Some(last_tick);
            progress(&format!(
                "the robot fell at tick {last_tick}: the log up to then is usable"
            ));
        }
        let done = u64::from(last_tick - first_tick);
        if done >= want {
            break;
        }
        if fell_at.is_none() && last.frame.excitation == 0.0 {
            bail!(
                "the robot ended the excitation at tick {last_tick}, {:.1} s into the capture (it tripped, or the keep-alive came too late: a slow host or link)",
                done as f64 / f64::from(plan.tick_hz)
            );
        }
        if done >= next_ping {
            next_ping += keepalive;
            s.send("PING")?;
        }
        if done >= next_report {
            next_report += u64::from(plan.tick_hz) * 5;
            progress(&format!(
                "{:.0} s of {:.0}",
                done as f64 / f64::from(plan.tick_hz),
                plan.seconds
            ));
        }
    }
    s.recording = false;
    // A read can bring a few frames past the end: the log is exactly `plan.seconds` long.
    let first_tick = s.rows[0].frame.tick;
    s.rows
        .retain(|r| u64::from(r.frame.tick - first_tick) <= want);
    s.expect_ok("EXCITE 0 0 0")?;
    s.expect_ok("LOG 0")?;
    let first = s.rows[0].host_s;
    let rows = s
        .rows
        .iter()
        .map(|r| LogRow {
            host_s: r.host_s - first,
            frame: r.frame,
        })
        .collect();
    Ok(Captured {
        log: CaptureLog {
            tick_hz: plan.tick_hz,
            rows,
        },
        garbled: s.garbled,
        fell_at,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replies_nobody_asked_for_are_bounded() {
        let mut q = VecDeque::new();
        let dropped = (0..100_000)
            .filter(|k| keep_reply(&mut q, &format!("OK PONG {k}")))
            .count();
        assert_eq!(q.len(), MAX_REPLIES);
        assert_eq!(dropped, 100_000 - MAX_REPLIES);
        assert_eq!(q.back().unwrap(), "OK PONG 99999");
    }
}
