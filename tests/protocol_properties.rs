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

/// Values the link accepts: 0, or at least the minimum magnitude.
fn accepted(v: f32) -> f32 {
    if v.abs() < limits::MIN_MAGNITUDE {
        0.0
    } else {
        v
    }
}

fn command() -> impl Strategy<Value = Command> {
    let f = |l: f32| (-l..=l).prop_map(accepted);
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
            .prop_map(|(a, b, c, d, e)| Command::SetGains([a, b, c, d, e].map(accepted))),
        Just(Command::Start),
        Just(Command::Stop),
        (0..=limits::TELEMETRY_HZ).prop_map(Command::Telemetry),
        Just(Command::TelemetryOnce),
        (f(limits::WAYPOINT), f(limits::WAYPOINT)).prop_map(|(x, y)| Command::Waypoint([x, y])),
        Just(Command::PathStart),
        Just(Command::PathClear),
        Just(Command::PathStatus),
    ]
}

proptest! {
    #[test]
    fn any_valid_command_round_trips(c in command()) {
        prop_assert_eq!(parse(text(&c).as_bytes()), Ok(c));
    }

    /// Lines a user could type (any number forms, within a line): whatever is accepted has a
    /// canonical form that fits a line and parses back to it, and the robot's `OK` reply fits
    /// its reply buffer.
    #[test]
    fn every_accepted_line_has_a_canonical_form_that_fits_and_parses_back(
        head in prop_oneof![
            Just("PITCH"), Just("SPEED"), Just("TURN"), Just("GAINS"), Just("TELEM"),
            Just("LOG"), Just("EXCITE"), Just("WP")
        ],
        args in proptest::collection::vec(
            "[-+]?([0-9]{1,6}|[0-9]{0,4}[.][0-9]{1,7})([eE][-+]?[0-9]{1,2})?",
            1..=5
        )
    ) {
        let line = format!("{head} {}", args.join(" "));
        prop_assume!(line.len() <= MAX_LINE);
        if let Ok(c) = parse(line.as_bytes()) {
            let t = text(&c);
            prop_assert!(t.len() <= MAX_LINE, "{line} -> {t}");
            prop_assert_eq!(parse(t.as_bytes()), Ok(c), "{} -> {}", line, t);
            prop_assert!(3 + t.len() <= epersist_firmware::app::MAX_REPLY);
        }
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
