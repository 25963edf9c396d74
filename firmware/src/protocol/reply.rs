//! A reply written into a fixed buffer, never panicking.

use core::fmt::{self, Write};

/// A reply being written into a fixed buffer; output past its end is dropped, never panics.
#[derive(Debug, Clone)]
pub struct Reply<const N: usize> {
    buf: [u8; N],
    len: usize,
}

impl<const N: usize> Default for Reply<N> {
    fn default() -> Self {
        Self {
            buf: [0; N],
            len: 0,
        }
    }
}

impl<const N: usize> Reply<N> {
    /// The bytes written so far.
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }

    /// The text written so far.
    pub fn as_str(&self) -> &str {
        // Only `write_str` fills the buffer, and it cuts at character boundaries.
        core::str::from_utf8(self.as_bytes()).unwrap_or("")
    }

    /// Empties the buffer.
    pub fn clear(&mut self) {
        self.len = 0;
    }
}

impl<const N: usize> Write for Reply<N> {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let room = N - self.len;
        let mut take = s.len().min(room);
        while !s.is_char_boundary(take) {
            take -= 1;
        }
        self.buf[self.len..self.len + take].copy_from_slice(&s.as_bytes()[..take]);
        self.len += take;
        if take < s.len() {
            Err(fmt::Error)
        } else {
            Ok(())
        }
    }
}
