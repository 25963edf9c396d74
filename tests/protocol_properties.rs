//! Properties of the firmware's command link over generated input: every valid command's
//! canonical text parses back to it, and arbitrary bytes never panic the line reader or the
//! parser. (Here rather than in the firmware crate: its dev-dependencies would otherwise also be
//! resolved for its host-side build, which the policy crate's build script uses, and change the
//! features other host crates are built with — see `tests/shared_build.rs`.)

use epersist_firmware::Mode;
use epersist_firmware::protocol::{Command, LineBuffer, LineEvent, MAX_LINE, limits, parse};
use proptest::prelude::*;

fn text(c: &Command) -> String {
    let mut s = String::new();
    c.write(&mut s).unwrap();
    s
}

fn command() -> impl Strategy<Value = Command> {
    let f = |l: f32| -l..=l;
    prop_oneof![
        Just(Command::Ping),
        Just(Command::Version),
        f(limits::PITCH_DEG).prop_map(Command::Pitch),
        f(limits::SPEED).prop_map(Command::Speed),
        f(limits::TURN).prop_map(Command::Turn),
        Just(Command::Mode(Mode::Pid)),
        Just(Command::Mode(Mode::Policy)),
        Just(Command::GetGains),
        (
            0.0..=limits::GAIN,
            0.0..=limits::GAIN,
            0.0..=limits::GAIN,
            0.0..=limits::OUTER_GAIN,
            0.0..=limits::OUTER_GAIN
        )
            .prop_map(|(a, b, c, d, e)| Command::SetGains([a, b, c, d, e])),
        Just(Command::Start),
        Just(Command::Stop),
        (0..=limits::TELEMETRY_HZ).prop_map(Command::Telemetry),
        Just(Command::TelemetryOnce),
    ]
}

proptest! {
    #[test]
    fn any_valid_command_round_trips(c in command()) {
        prop_assert_eq!(parse(text(&c).as_bytes()), Ok(c));
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_lines_stay_bounded(
        bytes in proptest::collection::vec(any::<u8>(), 0..400)
    ) {
        let mut b = LineBuffer::<MAX_LINE>::default();
        for c in bytes {
            if let LineEvent::Line(l) = b.push(c) {
                prop_assert!(l.len() <= MAX_LINE);
                let _ = parse(l);
            }
        }
    }
}
