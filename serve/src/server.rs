//! The HTTP side: the embedded web app, the link WebSocket (the robot's line protocol, byte for
//! byte) and the simulator WebSocket (push, reset, pause, take control; the true state).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::SyncSender;
use std::time::Duration;

use axum::Router;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use epersist_firmware::protocol::{LineBuffer, LineEvent, MAX_LINE};
use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use tokio::sync::{Semaphore, broadcast, mpsc, watch};

use crate::sim::{SimCommand, SimState, ToSim};

/// Largest WebSocket message a client may send: a few lines' worth (a line is at most 64 bytes).
pub const MAX_MESSAGE: usize = 4096;
/// Reply lines queued per client: as many as it has credit for, so a client within its credit
/// always finds room, and the queue fills only for one whose replies are not being sent.
pub const REPLY_QUEUE: usize = LINE_CREDIT;
/// The least time between two simulator commands of one client.
const SIM_COMMAND_GAP: Duration = Duration::from_millis(10);
/// Longest client token (`/link?token=`) kept; longer ones are cut.
const MAX_TOKEN: usize = 64;
/// Lines one client may have waiting in the simulation's queue.
pub const LINE_CREDIT: usize = 64;
/// A send to a client that takes longer than this closes it (it stopped reading).
const SEND_TIMEOUT: Duration = Duration::from_secs(2);

/// What every request handler shares.
#[derive(Clone)]
pub struct AppState {
    to_sim: SyncSender<ToSim>,
    telemetry: broadcast::Sender<String>,
    state: watch::Receiver<SimState>,
    next_id: Arc<AtomicU64>,
}

impl AppState {
    /// The handlers' view of a running simulation.
    pub fn new(
        to_sim: SyncSender<ToSim>,
        telemetry: broadcast::Sender<String>,
        state: watch::Receiver<SimState>,
    ) -> Self {
        Self {
            to_sim,
            telemetry,
            state,
            next_id: Arc::new(AtomicU64::new(1)),
        }
    }

    /// Sends `m` to the simulation without blocking the server; false when its queue is full.
    fn post(&self, m: ToSim) -> bool {
        self.to_sim.try_send(m).is_ok()
    }

    /// Sends `m`, waiting for room off the async threads (for messages that must arrive).
    async fn post_surely(&self, m: ToSim) {
        let tx = self.to_sim.clone();
        let _ = tokio::task::spawn_blocking(move || tx.send(m)).await;
    }
}

/// The web app's files, embedded so the server works offline.
const FILES: &[(&str, &str, &str)] = &[
    (
        "/",
        "text/html; charset=utf-8",
        include_str!("../web/index.html"),
    ),
    (
        "/app.js",
        "text/javascript; charset=utf-8",
        include_str!("../web/app.js"),
    ),
    (
        "/uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        include_str!("../web/uPlot.iife.min.js"),
    ),
    (
        "/uPlot.min.css",
        "text/css; charset=utf-8",
        include_str!("../web/uPlot.min.css"),
    ),
    (
        "/LICENSE-uPlot",
        "text/plain; charset=utf-8",
        include_str!("../web/LICENSE-uPlot"),
    ),
];

/// The link's limits as the web app reads them (`limits.json`), from the firmware's table.
pub fn limits_json() -> String {
    use epersist_firmware::protocol::limits;
    // The f32's shortest decimal form (0.15, not 0.15000000596046448).
    let short = |v: f32| v.to_string().parse::<f64>().unwrap_or(f64::from(v));
    serde_json::json!({
        "speed": short(limits::SPEED),
        "turn": short(limits::TURN),
        "telemetry_hz": limits::TELEMETRY_HZ,
        "max_line": MAX_LINE,
        "protocol": epersist_firmware::protocol::VERSION,
    })
    .to_string()
}

/// The web app's files as (file name, content): what `epersist-serve web --out DIR` writes.
pub fn web_files() -> Vec<(&'static str, String)> {
    let mut files: Vec<(&'static str, String)> = FILES
        .iter()
        .map(|(p, _, body)| {
            (
                if *p == "/" { "index.html" } else { &p[1..] },
                body.to_string(),
            )
        })
        .collect();
    files.push(("limits.json", limits_json()));
    files
}

/// The routes.
pub fn router(state: AppState) -> Router {
    let limits = limits_json();
    let mut r = Router::new()
        .route("/link", get(link))
        .route("/sim", get(sim))
        .route(
            "/limits.json",
            get(move || async move {
                ([(header::CONTENT_TYPE, "application/json")], limits).into_response()
            }),
        );
    for (path, mime, body) in FILES {
        r = r.route(
            path,
            get(move || async move { ([(header::CONTENT_TYPE, *mime)], *body).into_response() }),
        );
    }
    r.with_state(state)
}

/// Serves the routes on `listener` until the process ends.
pub async fn serve(listener: tokio::net::TcpListener, state: AppState) -> std::io::Result<()> {
    use axum::serve::ListenerExt;
    let listener = listener.tap_io(|tcp| crate::socket::limit_send_buffer(tcp));
    axum::serve(listener, router(state).into_make_service()).await
}

/// Serves the routes over TLS on `listener` until the process ends.
pub async fn serve_tls(listener: crate::tls::TlsListener, state: AppState) -> std::io::Result<()> {
    axum::serve(listener, router(state).into_make_service()).await
}

#[derive(Debug, Deserialize)]
struct ClientQuery {
    token: Option<String>,
}

async fn link(
    ws: WebSocketUpgrade,
    Query(q): Query<ClientQuery>,
    State(s): State<AppState>,
) -> Response {
    ws.max_message_size(MAX_MESSAGE)
        .max_frame_size(MAX_MESSAGE)
        .on_upgrade(move |socket| {
            let token = q.token.map(|t| t.chars().take(MAX_TOKEN).collect());
            link_client(socket, token, s)
        })
}

/// Sends one text frame, closing a client that does not take it in time.
async fn send_text<S>(tx: &mut S, text: String) -> bool
where
    S: futures_util::Sink<Message> + Unpin,
{
    matches!(
        tokio::time::timeout(SEND_TIMEOUT, tx.send(Message::Text(text.into()))).await,
        Ok(Ok(()))
    )
}

/// One link client: its own line buffer (the firmware's), its lines to the robot in order, the
/// robot's replies and telemetry back as text frames, one line each with its newline. Reading
/// and writing run side by side, so a client may send many lines at once and still get every
/// reply; one that stops reading is closed when a send times out.
async fn link_client(socket: WebSocket, token: Option<String>, s: AppState) {
    let id = s.next_id.fetch_add(1, Ordering::Relaxed);
    let (replies_tx, mut replies) = mpsc::channel::<String>(REPLY_QUEUE);
    let credit = Arc::new(Semaphore::new(LINE_CREDIT));
    let (mut tx, mut rx) = socket.split();
    s.post_surely(ToSim::Connect {
        id,
        token,
        replies: replies_tx,
        credit: credit.clone(),
    })
    .await;
    let mut telemetry = s.telemetry.subscribe();
    let writer = async {
        loop {
            let (line, is_reply) = tokio::select! {
                biased;
                r = replies.recv() => match r {
                    Some(line) => (line, true),
                    // The simulation dropped this client (it stopped reading its replies).
                    None => return Some(close(1008, "replies were not read")),
                },
                t = telemetry.recv() => match t {
                    Ok(line) => (line, false),
                    // A slow reader misses telemetry frames, never replies.
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => return None,
                },
            };
            if !send_text(&mut tx, line).await {
                return None;
            }
            if is_reply {
                // The line it answers may now be followed by another.
                credit.add_permits(1);
            }
        }
    };
    let reader = async {
        let mut lines = LineBuffer::<MAX_LINE>::default();
        loop {
            match rx.next().await {
                Some(Ok(Message::Text(t))) => {
                    for &b in t.as_bytes() {
                        let m = match lines.push(b) {
                            LineEvent::Pending => continue,
                            LineEvent::Line(l) => ToSim::Line {
                                id,
                                line: l.to_vec(),
                            },
                            LineEvent::Overflow => ToSim::TooLong { id },
                        };
                        // Backpressure: a client sending faster than the robot answers waits
                        // here (and its socket fills) instead of filling the shared queue.
                        match credit.acquire().await {
                            Ok(p) => p.forget(),
                            Err(_) => return Some(close(1008, "replies were not read")),
                        }
                        if !s.post(m) {
                            return Some(close(1013, "the simulator is busy"));
                        }
                    }
                }
                // The link is text lines, as on the board's serial port and BLE UART.
                Some(Ok(Message::Binary(_))) => {
                    return Some(close(1003, "the link takes text frames (protocol lines)"));
                }
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                // Closed, or a protocol error (invalid UTF-8, a message over MAX_MESSAGE).
                Some(Ok(Message::Close(_)) | Err(_)) | None => return None,
            }
        }
    };
    let ending = tokio::select! {
        e = writer => e,
        e = reader => e,
    };
    if let Some(frame) = ending {
        let _ = tokio::time::timeout(SEND_TIMEOUT, tx.send(frame)).await;
    }
    s.post_surely(ToSim::Disconnect { id }).await;
}

fn close(code: u16, reason: &'static str) -> Message {
    Message::Close(Some(CloseFrame {
        code,
        reason: reason.into(),
    }))
}

async fn sim(ws: WebSocketUpgrade, State(s): State<AppState>) -> Response {
    ws.max_message_size(MAX_MESSAGE)
        .max_frame_size(MAX_MESSAGE)
        .on_upgrade(move |socket| sim_client(socket, s))
}

/// One simulator-channel client: JSON commands in ([`SimCommand`]), the state out at the
/// simulation's drawing rate; a malformed command gets `{"error": …}`.
async fn sim_client(socket: WebSocket, s: AppState) {
    let (mut tx, mut rx) = socket.split();
    let mut state = s.state.clone();
    loop {
        tokio::select! {
            msg = rx.next() => match msg {
                Some(Ok(Message::Text(t))) => {
                    let reply = match serde_json::from_str::<SimCommand>(&t) {
                        Ok(c) => (!s.post(ToSim::Sim(c))).then(|| "the simulator is busy".to_string()),
                        Err(e) => Some(e.to_string()),
                    };
                    if let Some(e) = reply {
                        let j = serde_json::json!({ "error": e }).to_string();
                        if !send_text(&mut tx, j).await { break }
                    }
                    // At most 100 simulator commands a second per client: pushes and resets
                    // are for people, and a flood must not crowd out the link.
                    tokio::time::sleep(SIM_COMMAND_GAP).await;
                }
                Some(Ok(Message::Binary(_))) => {
                    let frame = close(1003, "the simulator channel takes JSON text");
                    let _ = tokio::time::timeout(SEND_TIMEOUT, tx.send(frame)).await;
                    break;
                }
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                Some(Ok(Message::Close(_)) | Err(_)) | None => break,
            },
            c = state.changed() => {
                if c.is_err() { break }
                let j = serde_json::to_string(&*state.borrow_and_update()).unwrap_or_default();
                if !send_text(&mut tx, j).await { break }
            }
        }
    }
}
