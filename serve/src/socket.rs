//! The server's TCP connections: how much the kernel may queue for a client, on plain and TLS
//! listeners alike.

/// The kernel's send buffer per connection: a client that stops reading fills it in 64 KiB, so
/// the server's sends to it block and time out instead of the kernel queueing megabytes.
pub const SEND_BUFFER: usize = 64 * 1024;

/// Limits `tcp`'s send buffer to [`SEND_BUFFER`] (best effort).
pub fn limit_send_buffer(tcp: &tokio::net::TcpStream) {
    let _ = socket2::SockRef::from(tcp).set_send_buffer_size(SEND_BUFFER);
}
