//! Why a line was refused, and the stable numeric codes of `ERR <code> …`.

use core::fmt;

use super::MAX_LINE;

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

/// The numeric codes of `ERR <code> …`, stable across versions (the guide's protocol reference lists them).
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
