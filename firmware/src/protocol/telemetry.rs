//! The telemetry frame (`T …`).

use core::fmt::{self, Write};

use crate::control::Mode;
use crate::path_run::PathState;
use crate::pose::Pose;

/// One telemetry frame: `T <ms> <pitch °> <rate °/s> <left duty> <right duty> <PID|RL>
/// <state> <battery V or -> <x m> <y m> <heading °> <idle|running|done> <along m>`, duties
/// signed in [−1, 1], the estimated pose as [`Pose::reported`], then the path's state and how
/// far along it the follower is.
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
    /// The loop's dead-reckoned pose (reported: bounded, heading wrapped).
    pub pose: Pose,
    /// Whether a path runs.
    pub path: PathState,
    /// Arc length reached along the path, m.
    pub along: f32,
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
            Some(v) => write!(w, " {v:.2}")?,
            None => w.write_str(" -")?,
        }
        let p = self.pose.reported();
        write!(
            w,
            " {:.3} {:.3} {:.1} {} {:.2}",
            p.x,
            p.y,
            p.heading.to_degrees(),
            self.path.name(),
            self.along
        )
    }
}

/// How often one link's telemetry stream sends a frame (`TELEM <hz>`). Each link has its own —
/// the board's USB and BLE, each of the web server's clients — so `TELEM` on one never changes
/// another's stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TelemetryRate {
    hz: u16,
    every: u32,
    countdown: u32,
}

impl TelemetryRate {
    /// No periodic frames (what every link starts with).
    pub const OFF: Self = Self {
        hz: 0,
        every: 0,
        countdown: 0,
    };

    /// `hz` frames a second (0: none) on a loop of `tick_hz` ticks a second, at most one a
    /// tick; the first is due at the next tick.
    pub fn set(&mut self, hz: u16, tick_hz: u32) {
        self.hz = hz;
        self.every = if hz == 0 {
            0
        } else {
            (tick_hz / u32::from(hz)).max(1)
        };
        self.countdown = 0;
    }

    /// The rate as asked for, frames a second.
    pub fn hz(&self) -> u16 {
        self.hz
    }

    /// Whether a frame is due this tick (call once per tick).
    pub fn due(&mut self) -> bool {
        if self.every == 0 {
            return false;
        }
        if self.countdown == 0 {
            self.countdown = self.every - 1;
            true
        } else {
            self.countdown -= 1;
            false
        }
    }
}
