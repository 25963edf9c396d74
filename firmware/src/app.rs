//! The whole robot: MPU6050 → control loop → safety → L298N, and the command link. The board
//! glue only owns the peripherals, calls [`Robot::tick`] at the control rate with the time and
//! the battery voltage, and passes link bytes to [`Robot::receive`].

use core::fmt::Write;

use embedded_hal::i2c::I2c;

use crate::actuation::MotorCommand;
use crate::balance::BalanceGains;
use crate::control::{ControlLoop, Mode, PolicyFn, Tick};
use crate::excitation::Excitation;
use crate::imu::RawSample;
use crate::l298n::{Bridge, L298n};
use crate::mpu6050::Mpu6050;
use crate::path::{Path, PathError};
use crate::path_run::{PathRun, PathState};
use crate::pid::PidGains;
use crate::protocol::{
    self, Channel, Command, LineBuffer, LineEvent, Link, LogFrame, MAX_LINE, ProtoError, Reply,
    Telemetry, TelemetryRate,
};
use crate::safety::{Safety, SafetyDecision, SafetyInput, SafetyState, Trip};
use crate::sensing::Attitude;

pub use crate::protocol::MAX_REPLY;

/// What one tick did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickReport {
    /// The supervisor's state after the tick.
    pub state: SafetyState,
    /// The safety decision.
    pub decision: SafetyDecision,
    /// Left motor command sent.
    pub left: MotorCommand,
    /// Right motor command sent.
    pub right: MotorCommand,
    /// The attitude, once calibrated and when the IMU answered.
    pub attitude: Option<Attitude>,
    /// The motor driver refused the command (the motors were then switched off if possible).
    pub motor_error: bool,
}

/// The robot's firmware state.
#[derive(Debug)]
pub struct Robot<I, L, R, P: PolicyFn> {
    imu: Mpu6050<I>,
    motors: L298n<L, R>,
    control: ControlLoop<P>,
    safety: Safety,
    /// Each channel's telemetry rate (USB and BLE each their own: protocol version 3).
    telemetry: [TelemetryRate; 2],
    command_seen: bool,
    last_raw: Option<RawSample>,
    last_tick_us: Option<u32>,
    time_ms: u32,
    battery_v: Option<f32>,
    last: (MotorCommand, MotorCommand),
    attitude: Option<Attitude>,
    lines: LineBuffer<MAX_LINE>,
    log: bool,
    ticks: u32,
    /// The link that started the running excitation: only its commands keep it alive.
    excitation_link: Option<Link>,
    /// Ticks without a command from that link (counted as the supervisor counts its link's).
    excitation_quiet: u32,
    /// That link sent a command since the last tick.
    excitation_heard: bool,
    /// The waypoints `WP` sent, and the path `PATH START` runs.
    path: PathRun,
}

impl<I, L, R, P> Robot<I, L, R, P>
where
    I: I2c,
    L: Bridge,
    R: Bridge<Error = L::Error>,
    P: PolicyFn,
{
    /// Assembles the robot from an initialised IMU, the bridge and the control loop; the safety
    /// limits, tick rate and battery compensation come from the loop's [`LoopConfig`].
    ///
    /// [`LoopConfig`]: crate::LoopConfig
    pub fn new(imu: Mpu6050<I>, motors: L298n<L, R>, control: ControlLoop<P>) -> Self {
        Self {
            imu,
            motors,
            safety: Safety::new(control.config().safety),
            control,
            telemetry: [TelemetryRate::OFF; 2],
            command_seen: false,
            last_raw: None,
            last_tick_us: None,
            time_ms: 0,
            battery_v: None,
            last: (MotorCommand::OFF, MotorCommand::OFF),
            attitude: None,
            lines: LineBuffer::default(),
            log: false,
            ticks: 0,
            excitation_link: None,
            excitation_quiet: 0,
            excitation_heard: false,
            path: PathRun::default(),
        }
    }

    /// The waypoints sent with `WP`.
    pub fn path(&self) -> &Path {
        self.path.path()
    }

    /// Whether a path is being followed.
    pub fn following(&self) -> bool {
        self.path.state() == PathState::Running
    }

    /// The control loop (mode, gains, estimator).
    pub fn control(&self) -> &ControlLoop<P> {
        &self.control
    }

    /// The supervisor's state.
    pub fn safety_state(&self) -> SafetyState {
        self.safety.state()
    }

    /// The drivers back, e.g. to put the chip to sleep.
    pub fn release(self) -> (Mpu6050<I>, L298n<L, R>) {
        (self.imu, self.motors)
    }

    /// One control tick at `now_us` (a free-running microsecond clock) with the battery voltage
    /// if one is wired.
    pub fn tick(&mut self, now_us: u32, battery_v: Option<f32>) -> TickReport {
        let gap = self.last_tick_us.map_or(0, |t| now_us.wrapping_sub(t));
        self.last_tick_us = Some(now_us);
        self.ticks = self.ticks.wrapping_add(1);
        self.time_ms = now_us / 1000;
        self.battery_v = battery_v;
        let (imu_ok, same, attitude, zeroing_failed) = match self.imu.read_raw() {
            Ok(raw) => {
                let same = self.last_raw == Some(raw);
                self.last_raw = Some(raw);
                match self.control.tick(&raw, battery_v) {
                    Tick::Drive { attitude, .. } => (true, same, Some(attitude), false),
                    Tick::Calibrating => (true, same, None, false),
                    Tick::ZeroingFailed => (true, same, None, true),
                }
            }
            Err(_) => (false, false, None, false),
        };
        self.attitude = attitude;
        let decision = self.safety.update(&SafetyInput {
            imu_ok,
            same_sample: same,
            pitch_deg: attitude.map(|a| a.pitch.to_degrees()),
            zeroing_failed,
            tick_gap_us: gap,
            battery_v,
            command_seen: core::mem::take(&mut self.command_seen),
        });
        if decision.link_timeout {
            self.control.balance_mut().set_speed_setpoint(0.0);
            self.control.set_yaw_rate(0.0);
        }
        // A running path is a standing command: it stops with the motors and, like `SPEED`, when
        // the link goes silent (the dead-man); `PATH START` begins it again from where the
        // robot then stands.
        if !decision.motors || decision.link_timeout {
            self.path.stop(&mut self.control);
        } else {
            self.path.tick(&mut self.control);
        }
        // An excitation runs only while the motors do and the link that started it is not
        // silent (a command from that link — USB or BLE — within the command timeout: the other
        // link's commands do not keep it alive): a cut, a trip or the timeout ends it. The
        // decision already taken this tick keeps its part of the excitation until the next
        // decision (at most `decision_ticks` ticks; a cut switches the motors off at once).
        self.excitation_quiet = if core::mem::take(&mut self.excitation_heard) {
            0
        } else {
            self.excitation_quiet.saturating_add(1)
        };
        let owner_silent =
            self.excitation_quiet >= self.control.config().safety.command_timeout_ticks;
        if !decision.motors || decision.link_timeout || owner_silent {
            self.control.stop_excitation();
        }
        if !self.control.excitation().is_active() {
            self.excitation_link = None;
        }
        if decision.just_armed {
            self.control.reset_controllers();
        }
        let (left, right) = if decision.motors {
            self.control.commands(battery_v)
        } else {
            (MotorCommand::OFF, MotorCommand::OFF)
        };
        let motor_error = self.motors.drive(left, right).is_err();
        if motor_error {
            let _ = self.motors.off();
        }
        self.last = (left, right);
        TickReport {
            state: self.safety.state(),
            decision,
            left,
            right,
            attitude,
            motor_error,
        }
    }

    /// A telemetry frame now.
    pub fn telemetry(&self) -> Telemetry {
        let a = self.attitude.unwrap_or_default();
        Telemetry {
            time_ms: self.time_ms,
            pitch_deg: a.pitch.to_degrees(),
            rate_dps: a.pitch_rate.to_degrees(),
            duty_left: self.last.0.signed_duty(),
            duty_right: self.last.1.signed_duty(),
            mode: self.control.mode(),
            state: self.safety.state().name(),
            battery_v: self.battery_v,
            pose: self.control.pose(),
            path: self.path.state(),
            along: self.path.along(),
        }
    }

    /// `channel`'s periodic telemetry frame, if one is due this tick (call once per tick for
    /// each channel the board has).
    pub fn telemetry_due(&mut self, channel: Channel) -> Option<Telemetry> {
        self.telemetry[channel.index()]
            .due()
            .then(|| self.telemetry())
    }

    /// `channel`'s link closed (a BLE client left): its stream stops, and the next client on
    /// it starts with none until it asks with `TELEM`.
    pub fn link_closed(&mut self, channel: Channel) {
        self.telemetry[channel.index()] = TelemetryRate::OFF;
    }

    /// This tick's log frame, while `LOG 1` (call once per tick, after [`Self::tick`]).
    pub fn log_due(&self) -> Option<LogFrame> {
        if !self.log {
            return None;
        }
        let a = self.attitude.unwrap_or_default();
        Some(LogFrame {
            tick: self.ticks,
            raw: self.last_raw.unwrap_or_default(),
            pitch_deg: a.pitch.to_degrees(),
            rate_dps: a.pitch_rate.to_degrees(),
            duty_left: self.last.0.signed_duty(),
            duty_right: self.last.1.signed_duty(),
            excitation: self.control.excitation().value(),
            battery_v: self.battery_v,
        })
    }

    /// Feeds bytes from a link; `send` gets each reply line (without newline).
    pub fn receive(&mut self, bytes: &[u8], link: Link, mut send: impl FnMut(&str)) {
        for &b in bytes {
            let mut reply = Reply::<MAX_REPLY>::default();
            match self.lines.push(b) {
                LineEvent::Pending => continue,
                LineEvent::Overflow => {
                    let _ = protocol::ProtoError::TooLong.write_reply(&mut reply);
                }
                LineEvent::Line(line) => {
                    // Copy out: handling needs `self` mutably.
                    let mut buf = [0u8; MAX_LINE];
                    let n = line.len().min(MAX_LINE);
                    buf[..n].copy_from_slice(&line[..n]);
                    self.handle_line(&buf[..n], link, &mut reply);
                }
            }
            send(reply.as_str());
        }
    }

    /// Handles one line from `link`, writing exactly one reply line into `reply`; a refused
    /// line changes nothing. `TELEM` sets the rate of the link's own channel.
    pub fn handle_line(&mut self, line: &[u8], link: Link, reply: &mut impl Write) {
        let i = link.channel().index();
        let mut rate = self.telemetry[i];
        self.handle_line_with(line, link, &mut rate, reply);
        self.telemetry[i] = rate;
    }

    /// [`Self::handle_line`] for a host with telemetry streams of its own (the web server, one
    /// per client): `TELEM` sets `telemetry`, the rate of the stream the line's sender reads,
    /// and the caller sends [`Self::telemetry`] frames when [`TelemetryRate::due`] says.
    pub fn handle_line_with(
        &mut self,
        line: &[u8],
        link: Link,
        telemetry: &mut TelemetryRate,
        reply: &mut impl Write,
    ) {
        let cmd = match protocol::parse(line) {
            Ok(c) if !link.allows(&c) => {
                let _ = ProtoError::NotAuthenticated.write_reply(reply);
                return;
            }
            Ok(c) => c,
            Err(e) => {
                let _ = e.write_reply(reply);
                return;
            }
        };
        let b = self.control.balance().gains();
        let result = match cmd {
            Command::Ping => write!(reply, "OK PONG"),
            Command::Version => write!(
                reply,
                "OK VER {} epersist-firmware {}",
                protocol::VERSION,
                env!("CARGO_PKG_VERSION")
            ),
            Command::Pitch(deg) => {
                // The cascade leans at most `max_lean`: a trim beyond it would be clamped, so it
                // is refused rather than misreported.
                let max = b.max_lean.to_degrees();
                if deg.abs() > max {
                    let _ = write!(
                        reply,
                        "ERR {} argument 1 is out of range (the cascade leans at most {max:.1} degrees)",
                        protocol::code::OUT_OF_RANGE
                    );
                    return;
                }
                self.control
                    .balance_mut()
                    .set_pitch_offset(deg.to_radians());
                ok(reply, &cmd)
            }
            // Driving by hand ends a running path: the user takes over.
            Command::Speed(v) => {
                self.path.stop(&mut self.control);
                self.control.balance_mut().set_speed_setpoint(v);
                ok(reply, &cmd)
            }
            Command::Turn(t) => {
                self.path.stop(&mut self.control);
                self.control.set_yaw_rate(t);
                ok(reply, &cmd)
            }
            Command::Mode(m) => {
                self.control.set_mode(m);
                write!(
                    reply,
                    "OK MODE {}",
                    if m == Mode::Pid { "PID" } else { "RL" }
                )
            }
            Command::GetGains => ok(
                reply,
                &Command::SetGains([b.pitch.kp, b.pitch.ki, b.pitch.kd, b.speed, b.position]),
            ),
            Command::SetGains(g) => {
                let gains = BalanceGains {
                    pitch: PidGains {
                        kp: g[0],
                        ki: g[1],
                        kd: g[2],
                    },
                    speed: g[3],
                    position: g[4],
                    max_lean: b.max_lean,
                };
                match self.control.balance_mut().set_gains(gains) {
                    Ok(()) => ok(reply, &cmd),
                    Err(e) => {
                        // The gains parsed but the cascade refuses them: out of range.
                        let _ = write!(reply, "ERR {} {e}", protocol::code::OUT_OF_RANGE);
                        return;
                    }
                }
            }
            Command::Start => {
                self.safety.set_stopped(false);
                // After zeroing gave up, START is the user saying the robot is still now.
                if self.safety.state() == SafetyState::Off(Trip::ZeroingFailed) {
                    self.control.recalibrate();
                }
                write!(reply, "OK START")
            }
            Command::Stop => {
                self.safety.set_stopped(true);
                self.control.stop_excitation();
                write!(reply, "OK STOP")
            }
            Command::Telemetry(hz) => {
                telemetry.set(hz, self.control.config().tick_hz());
                write!(reply, "OK TELEM {hz}")
            }
            Command::TelemetryOnce => self.telemetry().write(reply),
            Command::Log(on) => {
                // A frame every tick is more than a radio link's notifications carry.
                if on && link != Link::Wired {
                    let _ = write!(
                        reply,
                        "ERR {} the log runs on the wired link (USB serial)",
                        protocol::code::NOT_READY
                    );
                    return;
                }
                self.log = on;
                ok(reply, &cmd)
            }
            Command::Waypoint(p) => match self.path.path_mut().push(p) {
                Ok(()) => ok(reply, &cmd),
                Err(PathError::Full) => {
                    let _ = write!(
                        reply,
                        "ERR {} the path holds {} waypoints (PATH CLEAR first)",
                        protocol::code::NOT_READY,
                        crate::path::MAX_WAYPOINTS
                    );
                    return;
                }
                Err(PathError::NonFinite | PathError::OutOfRange) => {
                    let _ = ProtoError::OutOfRange(1).write_reply(reply);
                    return;
                }
            },
            Command::PathStart => {
                if self.path.path().is_empty() {
                    let _ = write!(
                        reply,
                        "ERR {} no waypoints (send WP x y first)",
                        protocol::code::NOT_READY
                    );
                    return;
                }
                if self.safety.state() != SafetyState::Armed {
                    let _ = write!(
                        reply,
                        "ERR {} a path needs the motors running (START, robot upright)",
                        protocol::code::NOT_READY
                    );
                    return;
                }
                self.path.start(&mut self.control);
                ok(reply, &cmd)
            }
            Command::PathClear => {
                self.path.clear(&mut self.control);
                ok(reply, &cmd)
            }
            Command::PathStatus => {
                let pose = self.control.pose().reported();
                write!(
                    reply,
                    "OK PATH {} {} {:.3} {:.3} {:.3} {:.3} {:.1}",
                    self.path.state().name(),
                    self.path.path().len(),
                    self.path.along(),
                    self.path.path().length(),
                    pose.x,
                    pose.y,
                    pose.heading.to_degrees()
                )
            }
            Command::Excite {
                amplitude,
                seconds,
                seed,
            } => {
                if amplitude == 0.0 || seconds == 0.0 {
                    self.control.stop_excitation();
                    ok(reply, &cmd)
                } else if self.safety.state() != SafetyState::Armed {
                    let _ = write!(
                        reply,
                        "ERR {} excitation needs the motors running (START, robot upright)",
                        protocol::code::NOT_READY
                    );
                    return;
                } else {
                    let decisions = libm::roundf(seconds / self.control.config().decision_dt());
                    let e = Excitation::prbs(amplitude, (decisions as u32).max(1), seed);
                    match self.control.excite(e) {
                        Ok(()) => {
                            self.excitation_link = Some(link);
                            ok(reply, &cmd)
                        }
                        Err(_) => {
                            let _ = write!(
                                reply,
                                "ERR {} excitation runs on the PID cascade (MODE PID first)",
                                protocol::code::NOT_READY
                            );
                            return;
                        }
                    }
                }
            }
        };
        let _ = result;
        self.command_seen = true;
        if self.excitation_link == Some(link) {
            self.excitation_heard = true;
        }
    }
}

/// `OK <canonical command>`: the reply echoes what was applied, in the form that parses back.
fn ok(reply: &mut impl Write, cmd: &Command) -> core::fmt::Result {
    reply.write_str("OK ")?;
    cmd.write(reply)
}
