//! `epersist-serve` over real sockets: the link WebSocket speaks the robot's protocol, bad
//! input is refused without harming the server, one client drives and any may stop, and a
//! client that does not read cannot hold the server's memory.

mod common;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use common::server;
use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream, connect_async};

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

async fn link(addr: SocketAddr, token: &str) -> Ws {
    connect_async(format!("ws://{addr}/link?token={token}"))
        .await
        .unwrap()
        .0
}

async fn send(ws: &mut Ws, text: &str) {
    ws.send(Message::Text(text.into())).await.unwrap();
}

/// The next reply line (telemetry frames `T …` skipped), within 2 s.
async fn reply(ws: &mut Ws) -> String {
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) if !t.starts_with("T ") => return t.to_string(),
            Ok(Some(Ok(Message::Text(_)))) => {}
            other => panic!("no reply: {other:?}"),
        }
    }
}

async fn ping_works(addr: SocketAddr) {
    let mut ws = link(addr, "probe").await;
    send(&mut ws, "PING\n").await;
    assert_eq!(reply(&mut ws).await, "OK PONG\n");
}

#[tokio::test]
async fn ping_gets_pong_byte_for_byte_and_lines_may_span_frames() {
    let _serial = common::SERIAL.lock().await;
    let addr = server().await;
    let mut ws = link(addr, "a").await;
    send(&mut ws, "PING\n").await;
    assert_eq!(reply(&mut ws).await, "OK PONG\n");
    // One line in three frames, then two lines in one, CR and CRLF terminated.
    send(&mut ws, "PI").await;
    send(&mut ws, "N").await;
    send(&mut ws, "G\rVER\r\n").await;
    assert_eq!(reply(&mut ws).await, "OK PONG\n");
    assert!(reply(&mut ws).await.starts_with("OK VER "));
    // 500 lines in one message, every one answered in order.
    send(&mut ws, &"PING\n".repeat(500)).await;
    for _ in 0..500 {
        assert_eq!(reply(&mut ws).await, "OK PONG\n");
    }
    // One-shot telemetry replies count as replies: 200 of them do not use up the credit.
    send(&mut ws, &"TELEM?\n".repeat(200)).await;
    send(&mut ws, "PING\n").await;
    assert_eq!(reply(&mut ws).await, "OK PONG\n");
}

/// Telemetry frames in `window`, with their duties.
async fn telemetry(ws: &mut Ws, window: Duration) -> Vec<(f32, f32)> {
    let end = Instant::now() + window;
    let mut frames = Vec::new();
    while let Ok(Some(Ok(m))) =
        tokio::time::timeout(end.saturating_duration_since(Instant::now()), ws.next()).await
    {
        if let Message::Text(t) = m
            && let Some(rest) = t.strip_prefix("T ")
        {
            let f: Vec<&str> = rest.split_whitespace().collect();
            frames.push((f[3].parse().unwrap(), f[4].parse().unwrap()));
        }
    }
    frames
}

#[tokio::test]
async fn telemetry_at_50_hz_arrives_and_stop_zeroes_both_duties() {
    let _serial = common::SERIAL.lock().await;
    let addr = server().await;
    let mut ws = link(addr, "a").await;
    // Let the firmware zero its gyro and arm (held upright by the simulator).
    tokio::time::sleep(Duration::from_millis(1500)).await;
    send(&mut ws, "TELEM 50\n").await;
    assert_eq!(reply(&mut ws).await, "OK TELEM 50\n");
    let frames = telemetry(&mut ws, Duration::from_secs(2)).await;
    println!("{} telemetry frames in 2 s", frames.len());
    assert!(frames.len() >= 90, "{} frames in 2 s", frames.len());
    assert!(
        frames.iter().any(|(l, r)| *l != 0.0 || *r != 0.0),
        "the robot never drove: {frames:?}"
    );
    send(&mut ws, "STOP\n").await;
    assert_eq!(reply(&mut ws).await, "OK STOP\n");
    let after = telemetry(&mut ws, Duration::from_millis(300)).await;
    assert!(!after.is_empty());
    assert!(after.iter().all(|d| *d == (0.0, 0.0)), "{after:?}");
}

#[tokio::test]
async fn bad_frames_are_refused_and_the_server_keeps_serving() {
    let _serial = common::SERIAL.lock().await;
    let addr = server().await;
    // A line over 64 bytes: the robot's own error, and the link goes on.
    let mut ws = link(addr, "a").await;
    send(&mut ws, &format!("{}\nPING\n", "A".repeat(100))).await;
    assert!(reply(&mut ws).await.starts_with("ERR 1 "));
    assert_eq!(reply(&mut ws).await, "OK PONG\n");
    // A binary frame: closed with 1003.
    ws.send(Message::Binary(vec![b'P', b'I', b'N', b'G', b'\n'].into()))
        .await
        .unwrap();
    let closed = loop {
        match ws.next().await {
            Some(Ok(Message::Close(f))) => break f,
            Some(Ok(_)) => {}
            other => panic!("{other:?}"),
        }
    };
    assert_eq!(u16::from(closed.unwrap().code), 1003);
    ping_works(addr).await;
    // A 1 MB message: the connection is closed (message too big).
    let mut ws = link(addr, "b").await;
    let _ = ws.send(Message::Text("A".repeat(1 << 20).into())).await;
    let ended = tokio::time::timeout(Duration::from_secs(2), async {
        loop {
            match ws.next().await {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            }
        }
    })
    .await;
    assert!(ended.is_ok(), "a 1 MB message did not end the connection");
    ping_works(addr).await;
    // Invalid UTF-8 in a text frame, sent by hand: the connection ends, the server serves on.
    let mut raw = TcpStream::connect(addr).await.unwrap();
    raw.write_all(
        b"GET /link HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
          Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
    )
    .await
    .unwrap();
    let mut buf = [0u8; 1024];
    let n = raw.read(&mut buf).await.unwrap();
    assert!(buf[..n].starts_with(b"HTTP/1.1 101"), "{:?}", &buf[..n]);
    // FIN + text, masked, 3 bytes: 0xff 0xfe '\n' XOR a zero mask.
    raw.write_all(&[0x81, 0x83, 0, 0, 0, 0, 0xff, 0xfe, b'\n'])
        .await
        .unwrap();
    let ended = tokio::time::timeout(Duration::from_secs(2), async {
        loop {
            match raw.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) if buf[..n].contains(&0x88) => break,
                Ok(_) => {}
            }
        }
    })
    .await;
    assert!(ended.is_ok(), "invalid UTF-8 did not end the connection");
    ping_works(addr).await;
}

#[tokio::test]
async fn twenty_clients_one_drives_any_may_stop_and_control_is_taken_on_the_sim_channel() {
    let _serial = common::SERIAL.lock().await;
    let addr = server().await;
    let mut clients = Vec::new();
    for k in 0..20 {
        clients.push(link(addr, &format!("c{k}")).await);
    }
    // The longest-connected client drives; the others watch.
    send(&mut clients[0], "SPEED 0.05\n").await;
    assert_eq!(reply(&mut clients[0]).await, "OK SPEED 0.05\n");
    for c in clients.iter_mut().skip(1) {
        send(c, "SPEED 0.05\n").await;
        assert!(reply(c).await.starts_with("ERR 8 "));
        send(c, "PING\n").await;
        assert_eq!(reply(c).await, "OK PONG\n");
    }
    send(&mut clients[7], "STOP\n").await;
    assert_eq!(reply(&mut clients[7]).await, "OK STOP\n");
    // Client 5 takes control on the simulator channel.
    let (mut sim, _) = connect_async(format!("ws://{addr}/sim")).await.unwrap();
    sim.send(Message::Text(r#"{"cmd":"take","token":"c5"}"#.into()))
        .await
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        if let Some(Ok(Message::Text(t))) = sim.next().await {
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            if v["driver"] == "c5" {
                assert_eq!(v["clients"], 20);
                break;
            }
        }
        assert!(Instant::now() < deadline, "control was not taken");
    }
    send(&mut clients[5], "SPEED 0.05\n").await;
    assert_eq!(reply(&mut clients[5]).await, "OK SPEED 0.05\n");
    send(&mut clients[0], "SPEED 0.05\n").await;
    assert!(reply(&mut clients[0]).await.starts_with("ERR 8 "));
    // A malformed simulator command gets an error, not a crash.
    sim.send(Message::Text(r#"{"cmd":"fly"}"#.into()))
        .await
        .unwrap();
    loop {
        if let Some(Ok(Message::Text(t))) = sim.next().await
            && t.contains("error")
        {
            break;
        }
    }
    // When the driver leaves, the longest-connected client left drives.
    drop(clients.remove(5));
    tokio::time::sleep(Duration::from_millis(200)).await;
    send(&mut clients[0], "SPEED 0.05\n").await;
    assert_eq!(reply(&mut clients[0]).await, "OK SPEED 0.05\n");
}

#[tokio::test]
async fn a_client_that_never_reads_is_dropped_and_the_others_are_served() {
    let _serial = common::SERIAL.lock().await;
    let addr = server().await;
    let (mut sim, _) = connect_async(format!("ws://{addr}/sim")).await.unwrap();
    // A client with a small receive buffer that sends 100,000 PINGs and reads nothing: its
    // replies fill the socket, the server's send times out, and it is dropped; the server holds
    // at most its bounded queues for it meanwhile.
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    let stream = sock.connect(addr).await.unwrap();
    let (mut slow, _) =
        tokio_tungstenite::client_async(format!("ws://{addr}/link?token=slow"), stream)
            .await
            .unwrap();
    let connected = Instant::now() + Duration::from_secs(5);
    while sim_state(&mut sim).await["clients"] != 1 {
        assert!(
            Instant::now() < connected,
            "the slow client never showed up"
        );
    }
    let batch = "PING\n".repeat(800);
    for _ in 0..125 {
        let sent = tokio::time::timeout(
            Duration::from_secs(1),
            slow.send(Message::Text(batch.clone().into())),
        )
        .await;
        if !matches!(sent, Ok(Ok(()))) {
            break;
        }
    }
    // Others are served meanwhile.
    ping_works(addr).await;
    let started = Instant::now();
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let s = sim_state(&mut sim).await;
        if s["clients"] == 0 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the server kept a client that never reads: {s}"
        );
    }
    println!(
        "dropped {:.1} s after the flood",
        started.elapsed().as_secs_f64()
    );
    ping_works(addr).await;
}

/// The next state frame of the simulator channel.
async fn sim_state(sim: &mut Ws) -> serde_json::Value {
    match tokio::time::timeout(Duration::from_secs(2), sim.next()).await {
        Ok(Some(Ok(Message::Text(t)))) => serde_json::from_str(&t).unwrap(),
        other => panic!("{other:?}"),
    }
}

#[tokio::test]
async fn the_simulator_channel_pushes_resets_pauses_and_reports_pacing() {
    let _serial = common::SERIAL.lock().await;
    let addr = server().await;
    let (mut sim, _) = connect_async(format!("ws://{addr}/sim")).await.unwrap();
    // Every state frame of 2 s of wall time.
    let first = sim_state(&mut sim).await;
    let start = Instant::now();
    let mut last = first.clone();
    while start.elapsed() < Duration::from_secs(2) {
        last = sim_state(&mut sim).await;
    }
    let simulated = last["t"].as_f64().unwrap() - first["t"].as_f64().unwrap();
    println!(
        "{:.3} s of wall time: {simulated:.3} s simulated; stalls {}, max lateness {} ms",
        start.elapsed().as_secs_f64(),
        last["stalls"],
        last["max_late_ms"]
    );
    assert!(
        (1.8..2.3).contains(&simulated),
        "{simulated} s simulated in 2 s"
    );
    sim.send(Message::Text(r#"{"cmd":"pause"}"#.into()))
        .await
        .unwrap();
    // Frames stop coming while paused; the last says so.
    // The state goes on arriving while paused, says so, and its clock stands still.
    let mut paused = Vec::new();
    let until = Instant::now() + Duration::from_millis(400);
    while Instant::now() < until {
        let s = sim_state(&mut sim).await;
        if s["paused"] == true {
            paused.push(s["t"].as_f64().unwrap());
        }
    }
    assert!(paused.len() > 5, "no paused state frames: {paused:?}");
    assert_eq!(paused.first(), paused.last(), "the clock ran while paused");
    sim.send(Message::Text(r#"{"cmd":"push","impulse":0.3}"#.into()))
        .await
        .unwrap();
    sim.send(Message::Text(r#"{"cmd":"resume"}"#.into()))
        .await
        .unwrap();
    // The push shows in the true pitch within half a second.
    let mut moved = false;
    for _ in 0..25 {
        let s = sim_state(&mut sim).await;
        if s["pitch_deg"].as_f64().unwrap().abs() > 1.0 {
            moved = true;
            break;
        }
    }
    assert!(moved, "a push did not move the robot");
    sim.send(Message::Text(r#"{"cmd":"reset"}"#.into()))
        .await
        .unwrap();
}

#[test]
fn an_exported_source_runs_and_a_foreign_file_is_refused() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let exported = root.join("firmware/policy/reference.q15.rs");
    let setup = epersist_serve::policy::setup(Some(&exported), &[]).unwrap();
    assert!(setup.description.ends_with("reference.q15.rs"));
    epersist_serve::start(setup, 0).unwrap();
    let e = epersist_serve::policy::setup(Some(&root.join("serve/src/lib.rs")), &[]).err();
    assert!(
        format!("{e:?}").contains("not a file written by `epersist export`"),
        "{e:?}"
    );
    let e = epersist_serve::policy::setup(None, &["sim.imu.noise=false".into()]).err();
    assert!(format!("{e:?}").contains("never arm"), "{e:?}");
    let e = epersist_serve::policy::setup(Some(&root.join("no/such.safetensors")), &[]).err();
    assert!(format!("{e:?}").contains("no/such.safetensors"), "{e:?}");
}
