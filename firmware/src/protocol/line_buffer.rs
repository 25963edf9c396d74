//! Bytes from the transport into lines, in a fixed buffer.

/// What a line buffer produced for one byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineEvent<'a> {
    /// Nothing yet.
    Pending,
    /// A complete, non-empty line (without its terminator).
    Line(&'a [u8]),
    /// A line was too long; it was discarded up to its newline.
    Overflow,
}

/// Collects bytes from the transport into lines, in a fixed buffer.
#[derive(Debug, Clone)]
pub struct LineBuffer<const N: usize> {
    buf: [u8; N],
    len: usize,
    overflow: bool,
    after_cr: bool,
}

impl<const N: usize> Default for LineBuffer<N> {
    fn default() -> Self {
        Self {
            buf: [0; N],
            len: 0,
            overflow: false,
            after_cr: false,
        }
    }
}

impl<const N: usize> LineBuffer<N> {
    /// Feeds one byte: `\n`, `\r` and `\r\n` end a line; an empty line is ignored.
    pub fn push(&mut self, byte: u8) -> LineEvent<'_> {
        let after_cr = core::mem::replace(&mut self.after_cr, byte == b'\r');
        match byte {
            // The LF of a CRLF: the CR already ended the line.
            b'\n' if after_cr => LineEvent::Pending,
            b'\n' | b'\r' => {
                let was_overflow = core::mem::take(&mut self.overflow);
                let len = core::mem::take(&mut self.len);
                if was_overflow {
                    return LineEvent::Overflow;
                }
                if len == 0 {
                    return LineEvent::Pending;
                }
                LineEvent::Line(&self.buf[..len])
            }
            _ if self.overflow => LineEvent::Pending,
            _ if self.len == N => {
                self.overflow = true;
                self.len = 0;
                LineEvent::Pending
            }
            b => {
                self.buf[self.len] = b;
                self.len += 1;
                LineEvent::Pending
            }
        }
    }
}
