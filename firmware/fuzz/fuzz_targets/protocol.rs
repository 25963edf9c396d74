//! Arbitrary bytes on the command link: the line buffer and parser must never panic, lines stay
//! bounded, every refused line leaves the parse result an error, and every accepted command's
//! canonical form fits a line and parses back to itself; the host's log-frame reader never
//! panics either. `protocol.dict` (the commands, number forms and terminators) lets libFuzzer
//! reach the number parser: `cargo fuzz run protocol -- -dict=protocol.dict`.
#![no_main]

use epersist_firmware::protocol::{self, LineBuffer, LineEvent, MAX_LINE, Reply};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut lines = LineBuffer::<MAX_LINE>::default();
    for &b in data {
        if let LineEvent::Line(line) = lines.push(b) {
            assert!(line.len() <= MAX_LINE);
            if let Ok(cmd) = protocol::parse(line) {
                let mut text = Reply::<128>::default();
                cmd.write(&mut text).expect("canonical form fits");
                assert!(text.as_bytes().len() <= MAX_LINE, "{}", text.as_str());
                assert_eq!(protocol::parse(text.as_bytes()), Ok(cmd));
            }
        }
    }
    // The parser on the raw input too, whatever its length.
    let _ = protocol::parse(data);
    // The host's reader of log frames (`LOG 1`) takes whatever the cable delivers.
    if let Ok(text) = core::str::from_utf8(data) {
        let _ = protocol::LogFrame::parse(text);
    }
});
