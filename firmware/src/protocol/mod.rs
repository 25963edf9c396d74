//! The command link: a versioned, transport-agnostic line protocol for a phone over a BLE UART
//! service (Nordic UART Service) or a serial port.
//!
//! One command per line, ASCII, words separated by spaces. A line ends at `\n`, at `\r`, or at
//! `\r\n` (one terminator), so LF, CR-only and CRLF terminals all work; the terminator does not
//! count towards [`MAX_LINE`]; an empty line (two terminators in a row, e.g. `\r\r\n`) is
//! ignored. Every other line gets exactly one reply line, `OK …` or `ERR <code> <reason>`.
//! Malformed, over-long or out-of-range input gets an error reply and changes nothing. Numbers
//! are 0 or at least [`limits::MIN_MAGNITUDE`] in magnitude, and the canonical form writes each in
//! its shorter exact form (`0.25`, `1e-5`), so a reply never outgrows the line it answers. The guide's
//! protocol reference (docs/src/reference/protocol.md) is the specification; [`Command::write`] produces the canonical form.

mod command;
mod error;
mod line_buffer;
mod link;
mod log_frame;
mod reply;
mod telemetry;
#[cfg(test)]
mod tests;

pub mod limits;

pub use command::{Command, parse};
pub use error::{ProtoError, code};
pub use line_buffer::{LineBuffer, LineEvent};
pub use link::{Channel, Link};
pub use log_frame::{LogFrame, LogFrameError};
pub use reply::Reply;
pub use telemetry::{Telemetry, TelemetryRate};

/// Protocol version, reported by `VER` and in every `OK VER` reply. Version 2: CR, LF and CRLF
/// terminators, empty lines ignored, tiny numbers refused, overflowing numbers out of range
/// (`ERR 7`), `PITCH` refused beyond the cascade's lean limit, `SPEED` up to 0.15 m/s and
/// followed by the policy too (`MODE RL`); `LOG` (a frame every tick for system identification)
/// and `EXCITE` (a seeded PRBS on the cascade's output), refused in the wrong state with `ERR 9`.
/// Version 3: telemetry per link — `TELEM <hz>` sets the rate of the link it came on only (the
/// board's USB and BLE each their own, a new BLE connection starting with none; each of the
/// web server's clients its own), so no link can silence another's stream.
pub const VERSION: u32 = 3;
/// Longest accepted line, bytes (without the newline).
pub const MAX_LINE: usize = 64;

/// Replies, telemetry and log frames are at most this long.
pub const MAX_REPLY: usize = 112;
