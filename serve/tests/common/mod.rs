//! What the server tests share: a server on a free loopback port, and its clients.
// Each test crate that includes this module uses a different part of it.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream, connect_async};

/// A client WebSocket.
pub type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

/// Taken by each test for its whole run: the tests measure rates and pacing, which 2 cores
/// shared with a flood or 20 clients would distort.
pub static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A running server: where it listens and its control key.
pub struct Server {
    /// The address.
    pub addr: SocketAddr,
    /// The control key it made.
    pub key: String,
}

/// A server with the embedded policy and the default options on a free loopback port, in this
/// runtime.
pub async fn server() -> Server {
    server_with(epersist_serve::Options::default()).await
}

/// [`server`] with `options`.
pub async fn server_with(options: epersist_serve::Options) -> Server {
    let setup = epersist_serve::policy::setup(None, &[]).unwrap();
    let running = epersist_serve::start(setup, 0, options).unwrap();
    let key = running.state.key().expose().to_string();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(epersist_serve::serve(listener, running.state));
    Server { addr, key }
}

impl Server {
    /// A link client with `query` (`key=…`, `session=…`).
    pub async fn link(&self, query: &str) -> Ws {
        connect_async(format!("ws://{}/link?{query}", self.addr))
            .await
            .unwrap()
            .0
    }

    /// A link client with the control key: the first one drives.
    pub async fn keyed(&self) -> Ws {
        self.link(&format!("key={}", self.key)).await
    }

    /// A link client without the key: it watches and may STOP.
    pub async fn watcher(&self) -> Ws {
        self.link("").await
    }

    /// A `/sim` socket and the session the server gave it.
    pub async fn sim(&self) -> (Ws, String) {
        let (mut sim, _) = connect_async(format!("ws://{}/sim", self.addr))
            .await
            .unwrap();
        let first = sim_frame(&mut sim).await;
        let session = first["session"]
            .as_str()
            .expect("a session first")
            .to_string();
        (sim, session)
    }

    /// A page as the server's own serves it: a `/sim` socket and its link, with the key.
    pub async fn page(&self) -> (Ws, Ws) {
        let (sim, session) = self.sim().await;
        let link = self
            .link(&format!("session={session}&key={}", self.key))
            .await;
        (sim, link)
    }
}

/// Sends one text frame.
pub async fn send(ws: &mut Ws, text: &str) {
    ws.send(Message::Text(text.into())).await.unwrap();
}

/// The next reply line (telemetry frames `T …` skipped), within 2 s.
pub async fn reply(ws: &mut Ws) -> String {
    reply_within(ws, Duration::from_secs(2)).await
}

/// The next reply line within `limit`.
pub async fn reply_within(ws: &mut Ws, limit: Duration) -> String {
    let deadline = Instant::now() + limit;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) if !t.starts_with("T ") => return t.to_string(),
            Ok(Some(Ok(Message::Text(_) | Message::Ping(_) | Message::Pong(_)))) => {}
            other => panic!("no reply: {other:?}"),
        }
    }
}

/// The next JSON frame of a simulator socket.
pub async fn sim_frame(sim: &mut Ws) -> serde_json::Value {
    loop {
        match tokio::time::timeout(Duration::from_secs(2), sim.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => return serde_json::from_str(&t).unwrap(),
            Ok(Some(Ok(Message::Ping(_) | Message::Pong(_)))) => {}
            other => panic!("{other:?}"),
        }
    }
}

/// The next state frame of a simulator socket (errors skipped).
pub async fn sim_state(sim: &mut Ws) -> serde_json::Value {
    loop {
        let v = sim_frame(sim).await;
        if v.get("t").is_some() {
            return v;
        }
    }
}

/// The next error a simulator socket reports, within 2 s.
pub async fn sim_error(sim: &mut Ws) -> String {
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        assert!(Instant::now() < deadline, "no error reported");
        if let Some(e) = sim_frame(sim).await.get("error") {
            return e.as_str().unwrap().to_string();
        }
    }
}

/// Sends a simulator command.
pub async fn sim_send(sim: &mut Ws, json: &str) {
    sim.send(Message::Text(json.into())).await.unwrap();
}
