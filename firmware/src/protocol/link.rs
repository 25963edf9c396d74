//! Where a line came from, and what a line from there may do.

use super::command::Command;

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

/// A link's kind as its telemetry stream sees it: on the board, USB and BLE each have their own
/// rate, whatever a BLE connection's pairing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// The wired link (USB serial).
    Wired,
    /// The radio link (BLE).
    Radio,
}

impl Channel {
    /// Both channels, in index order.
    pub const ALL: [Self; 2] = [Self::Wired, Self::Radio];

    /// The channel's index into per-channel state.
    pub const fn index(self) -> usize {
        match self {
            Self::Wired => 0,
            Self::Radio => 1,
        }
    }
}

impl Link {
    /// The telemetry channel this link's lines belong to.
    pub fn channel(self) -> Channel {
        match self {
            Self::Wired => Channel::Wired,
            Self::Radio { .. } => Channel::Radio,
        }
    }
}
