//! `epersist-serve` over real sockets: the link WebSocket speaks the robot's protocol, bad
//! input is refused without harming the server, one key holder drives and any client may stop,
//! and a client that does not read cannot hold the server's memory.

mod common;

use std::time::{Duration, Instant};

use common::{Server, Ws, reply, send, server, sim_error, sim_send, sim_state};
use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;

async fn ping_works(s: &Server) {
    let mut ws = s.watcher().await;
    send(&mut ws, "PING\n").await;
    assert_eq!(reply(&mut ws).await, "OK PONG\n");
}

#[tokio::test]
async fn ping_gets_pong_byte_for_byte_and_lines_may_span_frames() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    let mut ws = s.keyed().await;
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
    let s = server().await;
    let mut ws = s.keyed().await;
    // Let the firmware zero its gyro and arm (held upright by the simulator).
    tokio::time::sleep(Duration::from_millis(1500)).await;
    send(&mut ws, "TELEM 50\n").await;
    assert_eq!(reply(&mut ws).await, "OK TELEM 50\n");
    // Standing still, the loop's reversal band may rest both motors for seconds: a speed makes
    // it drive.
    send(&mut ws, "SPEED 0.05\n").await;
    assert_eq!(reply(&mut ws).await, "OK SPEED 0.05\n");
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
    let s = server().await;
    let addr = s.addr;
    // A line over 64 bytes: the robot's own error, and the link goes on.
    let mut ws = s.keyed().await;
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
    ping_works(&s).await;
    // A 1 MB message: the connection is closed (message too big).
    let mut ws = s.watcher().await;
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
    ping_works(&s).await;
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
    ping_works(&s).await;
}

#[tokio::test]
async fn twenty_clients_one_drives_any_may_stop_and_only_a_key_holder_takes_control() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    // Two pages with the key and eighteen without: the first with the key drives.
    let (mut sim0, mut driver) = s.page().await;
    let (mut sim1, mut second) = s.page().await;
    let mut watchers = Vec::new();
    for _ in 0..18 {
        watchers.push(s.watcher().await);
    }
    send(&mut driver, "SPEED 0.05\n").await;
    assert_eq!(reply(&mut driver).await, "OK SPEED 0.05\n");
    for c in watchers.iter_mut().chain([&mut second]) {
        send(c, "SPEED 0.05\n").await;
        assert!(reply(c).await.starts_with("ERR 8 "));
        send(c, "PING\n").await;
        assert_eq!(reply(c).await, "OK PONG\n");
    }
    send(&mut watchers[7], "STOP\n").await;
    assert_eq!(reply(&mut watchers[7]).await, "OK STOP\n");
    // Each socket is told whether its own link drives; no key or token is broadcast.
    let v = sim_state(&mut sim0).await;
    assert_eq!(
        (v["driving"].clone(), v["clients"].clone()),
        (true.into(), 20.into())
    );
    assert!(!v.to_string().contains(&s.key), "{v}");
    assert_eq!(sim_state(&mut sim1).await["driving"], false);
    // The second key holder takes control on its own simulator socket.
    sim_send(&mut sim1, r#"{"cmd":"take"}"#).await;
    let deadline = Instant::now() + Duration::from_secs(2);
    while sim_state(&mut sim1).await["driving"] != true {
        assert!(Instant::now() < deadline, "control was not taken");
    }
    send(&mut second, "SPEED 0.05\n").await;
    assert_eq!(reply(&mut second).await, "OK SPEED 0.05\n");
    send(&mut driver, "SPEED 0.05\n").await;
    assert!(reply(&mut driver).await.starts_with("ERR 8 "));
    // A malformed simulator command gets an error, not a crash.
    sim_send(&mut sim1, r#"{"cmd":"fly"}"#).await;
    assert!(sim_error(&mut sim1).await.contains("fly"));
    // When the driver leaves, the longest-connected key holder left drives, never a watcher.
    drop(second);
    drop(sim1);
    tokio::time::sleep(Duration::from_millis(300)).await;
    send(&mut driver, "SPEED 0.05\n").await;
    assert_eq!(reply(&mut driver).await, "OK SPEED 0.05\n");
    drop(driver);
    tokio::time::sleep(Duration::from_millis(300)).await;
    send(&mut watchers[0], "SPEED 0.05\n").await;
    assert!(reply(&mut watchers[0]).await.starts_with("ERR 8 "));
    let deadline = Instant::now() + Duration::from_secs(2);
    while sim_state(&mut sim0).await["has_driver"] != false {
        assert!(Instant::now() < deadline, "a watcher was made the driver");
    }
}

#[tokio::test]
async fn a_client_that_never_reads_is_dropped_and_the_others_are_served() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    let addr = s.addr;
    let (mut sim, _) = s.sim().await;
    // A client with a small receive buffer that sends 100,000 PINGs and reads nothing: its
    // replies fill the socket, the server's send times out, and it is dropped; the server holds
    // at most its bounded queues for it meanwhile.
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    let stream = sock.connect(addr).await.unwrap();
    let (mut slow, _) = tokio_tungstenite::client_async(format!("ws://{addr}/link"), stream)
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
    ping_works(&s).await;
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
    ping_works(&s).await;
}

#[tokio::test]
async fn the_simulator_channel_pushes_resets_pauses_and_reports_pacing() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    // The page's own simulator socket, tied to the driving link.
    let (mut sim, _link) = s.page().await;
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
    sim_send(&mut sim, r#"{"cmd":"pause"}"#).await;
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
    sim_send(&mut sim, r#"{"cmd":"push","impulse":0.3}"#).await;
    sim_send(&mut sim, r#"{"cmd":"resume"}"#).await;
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
    sim_send(&mut sim, r#"{"cmd":"reset"}"#).await;
}

#[test]
fn an_exported_source_runs_and_a_foreign_file_is_refused() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let exported = root.join("firmware/policy/reference.q15.rs");
    let setup = epersist_serve::policy::setup(Some(&exported), &[]).unwrap();
    assert!(setup.description.ends_with("reference.q15.rs"));
    epersist_serve::start(setup, 0, epersist_serve::Options::default()).unwrap();
    let e = epersist_serve::policy::setup(Some(&root.join("serve/src/lib.rs")), &[]).err();
    assert!(
        format!("{e:?}").contains("not a file written by `epersist export`"),
        "{e:?}"
    );
    let e = epersist_serve::policy::setup(None, &["sim.imu.noise=false".into()]).err();
    assert!(format!("{e:?}").contains("never arm"), "{e:?}");
    let e = epersist_serve::policy::setup(Some(&root.join("no/such.safetensors")), &[]).err();
    let e = format!("{:#}", e.unwrap());
    assert!(e.contains("no/such.safetensors"), "{e}");
    assert_eq!(e.matches("No such file").count(), 1, "the cause twice: {e}");
}

#[test]
fn a_policy_that_is_a_fifo_a_device_or_huge_is_refused_before_it_is_read() {
    let dir = std::env::temp_dir().join(format!("epersist-serve-policy-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let fifo = dir.join("fifo.rs");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    let zero = dir.join("zero.rs");
    std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
    // Sparse: 1.5 GB that take no disk.
    let huge = dir.join("huge.rs");
    std::fs::File::create(&huge)
        .unwrap()
        .set_len(1_500_000_000)
        .unwrap();
    for p in [&fifo, &zero, &huge] {
        let t = std::time::Instant::now();
        let e = format!(
            "{:#}",
            epersist_serve::policy::setup(Some(p), &[]).err().unwrap()
        );
        assert!(
            e.contains("not a regular file") || e.contains("more than"),
            "{}: {e}",
            p.display()
        );
        assert!(t.elapsed() < std::time::Duration::from_secs(1), "{e}");
    }
    // A checkpoint with one flipped bit in its tensors fails its integrity check here too.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut bytes = std::fs::read(root.join("firmware/policy/reference.safetensors")).unwrap();
    let last = bytes.len() - 7;
    bytes[last] ^= 0x04;
    let flipped = dir.join("flipped.safetensors");
    std::fs::write(&flipped, &bytes).unwrap();
    let e = format!(
        "{:#}",
        epersist_serve::policy::setup(Some(&flipped), &[])
            .err()
            .unwrap()
    );
    assert!(
        e.contains("flipped.safetensors") && e.contains("integrity"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_checkpoint_whose_fixed_point_policy_fails_the_export_gate_does_not_run() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let reference = root.join("firmware/policy/reference.safetensors");
    // The reference passes the gate and runs.
    epersist_serve::policy::setup(Some(&reference), &[]).unwrap();
    // One actor weight of 1e30: a valid file (saved with its integrity hash) whose q15 policy
    // saturates where the float one does not.
    let mut ck = epersist_checkpoint::Checkpoint::load(&reference).unwrap();
    ck.tensors.get_mut("actor.0.weight").unwrap().data[0] = 1e30;
    let dir = std::env::temp_dir().join(format!("epersist-serve-gate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let huge = dir.join("huge.safetensors");
    ck.save(&huge).unwrap();
    let e = format!(
        "{:#}",
        epersist_serve::policy::setup(Some(&huge), &[])
            .err()
            .unwrap()
    );
    assert!(
        e.contains("huge.safetensors") && e.contains("export gate") && e.contains("1 %"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
