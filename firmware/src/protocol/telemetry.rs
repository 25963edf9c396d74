//! The telemetry frame (`T …`).

use core::fmt::{self, Write};

use crate::control::Mode;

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
