//! Who may connect and who may drive, tried as an attacker would: a page of another origin is
//! refused before the upgrade, a token a client makes up takes nothing, a `/sim` socket without
//! the driver's rights can neither pause, push, reset nor take over, a pause ends with its
//! client, and a watcher's `TELEM 0` leaves the driver's stream at its rate.

mod common;

use std::time::{Duration, Instant};

use common::{Ws, reply, send, server, sim_error, sim_send, sim_state};
use futures_util::StreamExt;
use tokio_tungstenite::connect_async;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// The HTTP status of an upgrade of `path` carrying `origin` (101: upgraded).
async fn upgrade_status(addr: std::net::SocketAddr, path: &str, origin: &str) -> u16 {
    let mut req = format!("ws://{addr}{path}").into_client_request().unwrap();
    req.headers_mut().insert("Origin", origin.parse().unwrap());
    match connect_async(req).await {
        Ok((_, resp)) => resp.status().as_u16(),
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => resp.status().as_u16(),
        Err(e) => panic!("{e}"),
    }
}

#[tokio::test]
async fn a_page_of_another_origin_cannot_open_the_sockets() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    let own = format!("http://{}", s.addr);
    for path in ["/link", "/sim"] {
        assert_eq!(
            upgrade_status(s.addr, path, "http://evil.example").await,
            403
        );
        assert_eq!(
            upgrade_status(
                s.addr,
                path,
                &format!("http://127.0.0.1:{}", s.addr.port() + 1)
            )
            .await,
            403
        );
        assert_eq!(upgrade_status(s.addr, path, &own).await, 101);
    }
    // Named with --allow-origin, another origin may.
    let allowed = common::server_with(epersist_serve::Options {
        origins: epersist_serve::OriginPolicy::new(&["https://robot.example".into()]).unwrap(),
        ..Default::default()
    })
    .await;
    assert_eq!(
        upgrade_status(allowed.addr, "/link", "https://robot.example").await,
        101
    );
    assert_eq!(
        upgrade_status(allowed.addr, "/link", "http://evil.example").await,
        403
    );
}

#[tokio::test]
async fn a_token_a_client_chooses_takes_nothing_and_a_wrong_key_is_refused() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    // What took control before: the client names its own token and takes with it.
    let (mut sim, session) = s.sim().await;
    let mut evil = s.link(&format!("session={session}&token=evil")).await;
    sim_send(&mut sim, r#"{"cmd":"take","token":"evil"}"#).await;
    let e = sim_error(&mut sim).await;
    assert!(
        e.contains("control key") || e.contains("unknown field"),
        "{e}"
    );
    sim_send(&mut sim, r#"{"cmd":"take"}"#).await;
    assert!(sim_error(&mut sim).await.contains("control key"));
    for line in ["GAINS 0 0 0 0 0", "START", "SPEED 0.1"] {
        send(&mut evil, &format!("{line}\n")).await;
        assert!(reply(&mut evil).await.starts_with("ERR 8 "), "{line}");
    }
    assert_eq!(sim_state(&mut sim).await["driving"], false);
    // A key that is not the server's is refused at the upgrade.
    let wrong = format!("ws://{}/link?key=0123456789abcdef0123456789abcdef", s.addr);
    match connect_async(wrong).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 403),
        other => panic!("a wrong key was accepted: {:?}", other.map(|_| ())),
    }
    // A session the server never gave is refused too.
    let made_up = format!("ws://{}/link?session=mine", s.addr);
    assert!(connect_async(made_up).await.is_err());
}

#[tokio::test]
async fn a_sim_socket_without_the_drivers_rights_cannot_pause_push_reset_or_take() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    let (mut own, _driver) = s.page().await;
    // A socket tied to no link, and one tied to a watcher.
    let (mut loose, _) = s.sim().await;
    let (mut watching, session) = s.sim().await;
    let _watcher = s.link(&format!("session={session}")).await;
    for sim in [&mut loose, &mut watching] {
        for cmd in [
            r#"{"cmd":"pause"}"#,
            r#"{"cmd":"push","impulse":1.0}"#,
            r#"{"cmd":"reset"}"#,
            r#"{"cmd":"take"}"#,
        ] {
            sim_send(sim, cmd).await;
            let e = sim_error(sim).await;
            assert!(
                e.contains("driver") || e.contains("control key") || e.contains("no link"),
                "{cmd}: {e}"
            );
        }
    }
    let v = sim_state(&mut own).await;
    assert_eq!(
        (v["paused"].clone(), v["driving"].clone()),
        (false.into(), true.into())
    );
    // The driver's own socket pauses; the pause ends when that socket leaves.
    sim_send(&mut own, r#"{"cmd":"pause"}"#).await;
    let deadline = Instant::now() + Duration::from_secs(2);
    while sim_state(&mut watching).await["paused"] != true {
        assert!(Instant::now() < deadline, "the driver could not pause");
    }
    drop(own);
    let deadline = Instant::now() + Duration::from_secs(2);
    while sim_state(&mut watching).await["paused"] != false {
        assert!(Instant::now() < deadline, "the pause outlived its client");
    }
}

/// Telemetry frames `ws` receives in `window`.
async fn frames(ws: &mut Ws, window: Duration) -> usize {
    let end = Instant::now() + window;
    let mut n = 0;
    while let Ok(Some(Ok(m))) =
        tokio::time::timeout(end.saturating_duration_since(Instant::now()), ws.next()).await
    {
        if matches!(&m, Message::Text(t) if t.starts_with("T ")) {
            n += 1;
        }
    }
    n
}

#[tokio::test]
async fn a_watchers_telem_0_leaves_the_drivers_stream_at_its_rate() {
    let _serial = common::SERIAL.lock().await;
    let s = server().await;
    let mut driver = s.keyed().await;
    let mut watcher = s.watcher().await;
    send(&mut driver, "TELEM 50\n").await;
    assert_eq!(reply(&mut driver).await, "OK TELEM 50\n");
    send(&mut watcher, "TELEM 10\n").await;
    assert_eq!(reply(&mut watcher).await, "OK TELEM 10\n");
    let (d, w) = tokio::join!(
        frames(&mut driver, Duration::from_secs(1)),
        frames(&mut watcher, Duration::from_secs(1))
    );
    println!("in 1 s: the driver {d} frames at 50 Hz, the watcher {w} at 10 Hz");
    assert!((45..=55).contains(&d), "driver: {d} frames in 1 s");
    assert!((8..=12).contains(&w), "watcher: {w} frames in 1 s");
    send(&mut watcher, "TELEM 0\n").await;
    assert_eq!(reply(&mut watcher).await, "OK TELEM 0\n");
    let (d, w) = tokio::join!(
        frames(&mut driver, Duration::from_secs(1)),
        frames(&mut watcher, Duration::from_secs(1))
    );
    println!("after the watcher's TELEM 0: the driver {d}, the watcher {w}");
    assert!(
        (45..=55).contains(&d),
        "the driver's stream changed: {d} frames in 1 s"
    );
    assert_eq!(w, 0);
}
