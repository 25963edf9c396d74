//! Arbitrary bytes on the command link: the line buffer and parser must never panic, lines stay
//! bounded, every refused line leaves the parse result an error, and every accepted command's
//! canonical form fits a line and parses back to itself; the host's log-frame reader never
//! panics either; and (protocol version 3) a `TELEM` applies to the stream of the link it came
//! on only, whatever the lines; the waypoints `WP` lines give stay within the path's bounds and
//! count, and the follower asks for finite speeds and yaw rates on them from anywhere.
//! `protocol.dict` (the commands, number forms and terminators) lets libFuzzer
//! reach the number parser: `cargo fuzz run protocol -- -dict=protocol.dict`.
#![no_main]

use epersist_firmware::path::{Follower, FollowerConfig, Guidance, MAX_WAYPOINTS, Path};
use epersist_firmware::protocol::{
    self, Channel, Command, LineBuffer, LineEvent, MAX_LINE, Reply, TelemetryRate,
};
use epersist_firmware::{Pose, protocol::limits};
use libfuzzer_sys::fuzz_target;

/// The loop's tick rate the rates are set against (the shipped 200 Hz).
const TICK_HZ: u32 = 200;

fuzz_target!(|data: &[u8]| {
    let mut lines = LineBuffer::<MAX_LINE>::default();
    // The lines arrive alternately on the two links, each with its own stream.
    let mut rates = [TelemetryRate::OFF; 2];
    let mut asked = [0u16; 2];
    let mut n = 0usize;
    let mut path = Path::new();
    for &b in data {
        if let LineEvent::Line(line) = lines.push(b) {
            assert!(line.len() <= MAX_LINE);
            let channel = Channel::ALL[n % 2];
            n += 1;
            if let Ok(Command::Telemetry(hz)) = protocol::parse(line) {
                let other = rates[1 - channel.index()];
                rates[channel.index()].set(hz, TICK_HZ);
                asked[channel.index()] = hz;
                assert_eq!(
                    rates[1 - channel.index()],
                    other,
                    "TELEM changed the other link"
                );
            }
            if let Ok(Command::Waypoint(p)) = protocol::parse(line) {
                let before = path.len();
                let repeat = path.points().last() == Some(&p);
                let pushed = path.push(p).is_ok();
                assert_eq!(
                    pushed,
                    before < MAX_WAYPOINTS || repeat,
                    "a valid waypoint is refused only when full (a repeat adds nothing)"
                );
                let added = usize::from(pushed && !repeat);
                assert_eq!(path.len(), before + added);
                assert!(
                    p.iter()
                        .all(|v| v.is_finite() && v.abs() <= limits::WAYPOINT)
                );
            }
            if let Ok(cmd) = protocol::parse(line) {
                let mut text = Reply::<128>::default();
                cmd.write(&mut text).expect("canonical form fits");
                assert!(text.as_bytes().len() <= MAX_LINE, "{}", text.as_str());
                assert_eq!(protocol::parse(text.as_bytes()), Ok(cmd));
            }
        }
    }
    // Over one second each stream sends the frames it asked for (at most one a tick).
    for (rate, hz) in rates.iter_mut().zip(asked) {
        let frames = (0..TICK_HZ).filter(|_| rate.due()).count() as u32;
        let every = if hz == 0 {
            0
        } else {
            (TICK_HZ / u32::from(hz)).max(1)
        };
        let expected = if every == 0 {
            0
        } else {
            TICK_HZ.div_ceil(every)
        };
        assert_eq!(frames, expected, "{hz} Hz");
        assert_eq!(rate.hz(), hz);
    }
    // The follower on those waypoints, from poses the input gives: finite asks, never a panic.
    let mut follower = Follower::new(FollowerConfig::default());
    for c in data.chunks_exact(3).take(64) {
        let pose = Pose {
            x: (f32::from(c[0]) - 128.0) * 0.1,
            y: (f32::from(c[1]) - 128.0) * 0.1,
            heading: f32::from(c[2]) * 0.05,
        };
        if let Guidance::Drive { speed, yaw_rate } = follower.guide(&path, pose) {
            assert!(
                speed.is_finite() && yaw_rate.is_finite(),
                "{speed} {yaw_rate}"
            );
        }
    }
    // The parser on the raw input too, whatever its length.
    let _ = protocol::parse(data);
    // The host's reader of log frames (`LOG 1`) takes whatever the cable delivers.
    if let Ok(text) = core::str::from_utf8(data) {
        let _ = protocol::LogFrame::parse(text);
    }
});
