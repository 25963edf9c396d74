//! What the server tests share: a server on a free loopback port.
// Each test crate that includes this module uses a different part of it.
#![allow(dead_code)]

use std::net::SocketAddr;

/// Taken by each test for its whole run: the tests measure rates and pacing, which 2 cores
/// shared with a flood or 20 clients would distort.
pub static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A server with the embedded policy on a free loopback port, in this runtime.
pub async fn server() -> SocketAddr {
    let setup = epersist_serve::policy::setup(None, &[]).unwrap();
    let running = epersist_serve::start(setup, 0).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(epersist_serve::serve(listener, running.state));
    addr
}
