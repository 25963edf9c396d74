//! The connection limits: a connection that sends nothing, one that sends its headers a byte at
//! a time, and one past the cap are all closed by the server, and a page loads again once they
//! are gone; a live WebSocket outlasts the idle timeout (it answers the server's pings).

mod common;

use std::time::{Duration, Instant};

use common::{reply, send, server_with};
use futures_util::StreamExt;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

fn options() -> epersist_serve::Options {
    epersist_serve::Options {
        limits: epersist_serve::Limits {
            max_connections: 8,
            header_timeout: Duration::from_millis(600),
            idle_timeout: Duration::from_millis(900),
            handshake_timeout: Duration::from_millis(600),
        },
        ..Default::default()
    }
}

/// Seconds until the server closes `tcp` (reads return end of stream), at most `limit`.
async fn closed_after(tcp: &mut TcpStream, limit: Duration) -> Option<f64> {
    let start = Instant::now();
    let mut buf = [0u8; 1024];
    loop {
        let left = limit.saturating_sub(start.elapsed());
        match tokio::time::timeout(left, tcp.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0) | Err(_)) => return Some(start.elapsed().as_secs_f64()),
            Ok(Ok(_)) => {}
        }
    }
}

/// Whether the page loads.
async fn page_loads(addr: std::net::SocketAddr) -> bool {
    let Ok(mut tcp) = TcpStream::connect(addr).await else {
        return false;
    };
    let req = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n";
    if tcp.write_all(req).await.is_err() {
        return false;
    }
    let mut page = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(2), tcp.read_to_end(&mut page)).await;
    page.starts_with(b"HTTP/1.1 200")
}

#[tokio::test]
async fn silent_slow_and_surplus_connections_are_closed_and_the_page_loads_after() {
    let _serial = common::SERIAL.lock().await;
    let s = server_with(options()).await;
    // Silent: closed by the header (or idle) timeout.
    let mut silent = TcpStream::connect(s.addr).await.unwrap();
    let t = closed_after(&mut silent, Duration::from_secs(5)).await;
    println!("a silent connection was closed after {t:?} s");
    assert!(
        t.is_some_and(|t| t < 2.0),
        "a silent connection was held: {t:?}"
    );
    // Slowloris: a header a byte every 100 ms, never finished.
    let mut slow = TcpStream::connect(s.addr).await.unwrap();
    let start = Instant::now();
    let request =
        b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa";
    let mut cut = None;
    for b in request {
        if slow.write_all(&[*b]).await.is_err() {
            cut = Some(start.elapsed());
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        let mut buf = [0u8; 256];
        if let Ok(Ok(0) | Err(_)) =
            tokio::time::timeout(Duration::from_millis(1), slow.read(&mut buf)).await
        {
            cut = Some(start.elapsed());
            break;
        }
    }
    println!("a slowloris was cut after {cut:?}");
    assert!(
        cut.is_some_and(|c| c < Duration::from_secs(2)),
        "a slowloris was held for {:?}",
        start.elapsed()
    );
    // The cap: 8 open connections; a ninth is closed at once.
    let mut held = Vec::new();
    for _ in 0..8 {
        held.push(TcpStream::connect(s.addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut surplus = TcpStream::connect(s.addr).await.unwrap();
    let t = closed_after(&mut surplus, Duration::from_millis(400)).await;
    assert!(t.is_some(), "a connection past the cap was kept");
    assert!(
        !page_loads(s.addr).await,
        "the cap let a ninth connection in"
    );
    // Once the held ones are gone (closed here, or timed out by the server), a page loads.
    drop(held);
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(
        page_loads(s.addr).await,
        "the page did not load after the cap freed"
    );
}

#[tokio::test]
async fn a_live_websocket_outlasts_the_idle_timeout() {
    let _serial = common::SERIAL.lock().await;
    let s = server_with(options()).await;
    let mut ws = s.watcher().await;
    // Four idle timeouts without a line from the client: its pongs to the server's pings
    // (answered while it reads) keep it.
    let until = Instant::now() + Duration::from_millis(3600);
    loop {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        match tokio::time::timeout(left, ws.next()).await {
            Err(_) => break,
            Ok(Some(Ok(_))) => {}
            other => panic!("the server closed a live client: {other:?}"),
        }
    }
    send(&mut ws, "PING\n").await;
    assert_eq!(reply(&mut ws).await, "OK PONG\n");
}
