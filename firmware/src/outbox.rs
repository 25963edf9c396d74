//! Lines waiting to go out on a link, so the control tick never waits for a host.
//!
//! A transport's write can block (esp-hal's USB serial `write` waits for the host to read; with
//! no host attached it waits for ever and the watchdog resets the chip). The tick therefore only
//! queues whole lines, each with its `\n`, and the board drains the queue with non-blocking
//! writes as far as the transport takes bytes. A line that does not fit is dropped whole —
//! telemetry is worth less than a tick — and counted, so a truncated or unframed line never goes
//! out. [`Framed`] cuts a line for a notification transport (BLE) with a payload limit.

/// A byte queue of whole lines with room for `N` bytes.
#[derive(Debug, Clone)]
pub struct Outbox<const N: usize> {
    buf: [u8; N],
    head: usize,
    len: usize,
    dropped: u32,
}

impl<const N: usize> Default for Outbox<N> {
    fn default() -> Self {
        Self {
            buf: [0; N],
            head: 0,
            len: 0,
            dropped: 0,
        }
    }
}

impl<const N: usize> Outbox<N> {
    /// Queues `line` and its `\n`, or nothing if they do not fit (then counts a drop).
    pub fn push_line(&mut self, line: &str) -> bool {
        let bytes = line.as_bytes();
        if bytes.len() + 1 > N - self.len {
            self.dropped = self.dropped.wrapping_add(1);
            return false;
        }
        for &b in bytes.iter().chain(b"\n") {
            self.buf[(self.head + self.len) % N] = b;
            self.len += 1;
        }
        true
    }

    /// Hands queued bytes to `write` in order until it refuses one (returns `false`: the
    /// transport is full) or the queue is empty; returns how many went out.
    pub fn drain(&mut self, mut write: impl FnMut(u8) -> bool) -> usize {
        let mut sent = 0;
        while self.len > 0 && write(self.buf[self.head]) {
            self.head = (self.head + 1) % N;
            self.len -= 1;
            sent += 1;
        }
        sent
    }

    /// Bytes waiting.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Nothing waiting.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Lines dropped because the queue was full.
    pub fn dropped(&self) -> u32 {
        self.dropped
    }

    /// Forgets everything queued (e.g. when a client disconnects).
    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
    }
}

/// Longest line a [`Framed`] holds, without its `\n`.
pub const MAX_FRAMED: usize = 127;

/// A line with its `\n`, ready to be cut into notification payloads: what a BLE notification of
/// `ATT_MTU − 3` bytes carries. A client reassembles lines by concatenating notifications and
/// splitting at `\n`.
#[derive(Debug, Clone)]
pub struct Framed {
    buf: [u8; MAX_FRAMED + 1],
    len: usize,
}

impl Framed {
    /// `line` with its terminator, or `None` if it is longer than [`MAX_FRAMED`].
    pub fn new(line: &[u8]) -> Option<Self> {
        if line.len() > MAX_FRAMED {
            return None;
        }
        let mut buf = [0; MAX_FRAMED + 1];
        buf[..line.len()].copy_from_slice(line);
        buf[line.len()] = b'\n';
        Some(Self {
            buf,
            len: line.len() + 1,
        })
    }

    /// The line and its `\n` in order, in pieces of at most `max` bytes (at least 1).
    pub fn chunks(&self, max: usize) -> core::slice::Chunks<'_, u8> {
        self.buf[..self.len].chunks(max.max(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    extern crate std;
    use std::vec::Vec;

    #[test]
    fn a_full_queue_drops_whole_lines_and_never_waits() {
        let mut o = Outbox::<16>::default();
        assert!(o.push_line("T 1 2 3"));
        assert!(!o.push_line("T 4 5 6 7 8 9"), "no room: dropped, not split");
        assert_eq!(o.dropped(), 1);
        // A host that takes three bytes, then none: the rest waits, nothing blocks.
        let mut got = Vec::new();
        let mut budget = 3;
        o.drain(|b| {
            if budget == 0 {
                return false;
            }
            budget -= 1;
            got.push(b);
            true
        });
        assert_eq!(got, b"T 1");
        o.drain(|b| {
            got.push(b);
            true
        });
        assert_eq!(got, b"T 1 2 3\n");
        assert!(o.is_empty());
        // Wrapping around the end of the buffer keeps the order.
        for _ in 0..5 {
            assert!(o.push_line("abcdef"));
            let mut out = Vec::new();
            o.drain(|b| {
                out.push(b);
                true
            });
            assert_eq!(out, b"abcdef\n");
        }
    }

    #[test]
    fn lines_are_chunked_to_the_payload_with_their_newline() {
        let line = b"T 1234 0.51 -3.20 0.250 0.250 PID RUN 7.40";
        for max in [1, 5, 20, 43, 44, 100] {
            let f = Framed::new(line).unwrap();
            let pieces: Vec<&[u8]> = f.chunks(max).collect();
            assert!(
                pieces.iter().all(|p| !p.is_empty() && p.len() <= max),
                "{max}"
            );
            let joined: Vec<u8> = pieces.concat();
            let mut want = line.to_vec();
            want.push(b'\n');
            assert_eq!(joined, want, "{max}");
        }
        let empty = Framed::new(b"").unwrap();
        assert_eq!(empty.chunks(20).collect::<Vec<_>>(), [b"\n".as_slice()]);
        assert!(Framed::new(&[b'x'; MAX_FRAMED + 1]).is_none());
    }
}
