//! The line protocol end to end: commands round-trip through their canonical form, lines are
//! framed and refused as specified, frames are written and read back.

extern crate std;
use core::fmt::Write;
use std::string::String;

use super::*;
use crate::control::Mode;
use crate::imu::RawSample;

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
        Command::Waypoint([1.0, -0.25]),
        Command::Waypoint([0.0, 100.0]),
        Command::PathStart,
        Command::PathClear,
        Command::PathStatus,
    ];
    for c in all {
        assert_eq!(parse(text(&c).as_bytes()), Ok(c), "{}", text(&c));
    }
    // Case and surrounding spaces do not matter.
    assert_eq!(parse(b"  mode rl "), Ok(Command::Mode(Mode::Policy)));
}

#[test]
fn malformed_waypoints_and_path_commands_are_refused_with_their_reason() {
    assert_eq!(parse(b"WP 1"), Err(ProtoError::ArgCount));
    assert_eq!(parse(b"WP 1 2 3"), Err(ProtoError::ArgCount));
    assert_eq!(parse(b"WP x 2"), Err(ProtoError::BadArgument(1)));
    assert_eq!(parse(b"WP 1 nan"), Err(ProtoError::BadArgument(2)));
    assert_eq!(parse(b"WP 1 inf"), Err(ProtoError::BadArgument(2)));
    assert_eq!(parse(b"WP 100.5 0"), Err(ProtoError::OutOfRange(1)));
    assert_eq!(parse(b"WP 0 -1e39"), Err(ProtoError::OutOfRange(2)));
    assert_eq!(parse(b"PATH"), Err(ProtoError::ArgCount));
    assert_eq!(parse(b"PATH GO"), Err(ProtoError::BadArgument(1)));
    assert_eq!(parse(b"PATH? now"), Err(ProtoError::ArgCount));
    // Moving along a path needs a paired radio link; clearing one, like STOP, does not.
    assert!(Command::Waypoint([0.0, 0.0]).moves_or_configures());
    assert!(Command::PathStart.moves_or_configures());
    assert!(!Command::PathClear.moves_or_configures());
    assert!(!Command::PathStatus.moves_or_configures());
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
fn tiny_numbers_are_refused_and_canonical_forms_stay_short() {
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
fn cr_lf_and_crlf_each_end_a_line_and_empty_lines_are_ignored() {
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
fn numbers_too_large_for_their_type_are_out_of_range() {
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

#[test]
fn the_longest_telemetry_frame_fits_a_reply_and_carries_the_pose_and_the_path() {
    let worst = Telemetry {
        time_ms: u32::MAX,
        pitch_deg: -180.0,
        rate_dps: -2000.0,
        duty_left: -1.0,
        duty_right: -1.0,
        mode: Mode::Pid,
        state: "NOZERO",
        battery_v: Some(12.34),
        // Dead reckoning has no bound of its own: the report clamps it.
        pose: crate::pose::Pose {
            x: -1e30,
            y: -1e30,
            heading: -3.0,
        },
        path: crate::path_run::PathState::Running,
        along: 9_051.0,
    };
    let mut s = String::new();
    worst.write(&mut s).unwrap();
    assert!(s.len() <= MAX_REPLY, "{} bytes: {s}", s.len());
    assert!(
        s.ends_with(" PID NOZERO 12.34 -9999.000 -9999.000 -171.9 running 9051.00"),
        "{s}"
    );
}
