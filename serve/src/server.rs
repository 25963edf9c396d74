//! The HTTP side: the embedded web app, the link WebSocket (the robot's line protocol, byte for
//! byte) and the simulator WebSocket (push, reset, pause, take control; the true state). Every
//! upgrade is checked against the [`OriginPolicy`]; a link client drives only with the control
//! key; each `/sim` socket acts with the rights of the link client it is tied to (by the session
//! the server gives it, never one a client chooses).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use epersist_firmware::protocol::{self, Command, LineBuffer, LineEvent, MAX_LINE};
use futures_util::{SinkExt, StreamExt};
use serde::{Deserialize, Serialize};
use tokio::sync::{Semaphore, mpsc, watch};
use tokio::time::Instant;

use crate::access::{ControlKey, OriginPolicy};
use crate::connections::Limits;
use crate::sim::{
    ClientId, LINE_CREDIT, LineQueue, NewClient, QueuedLine, SimCommand, SimState, TELEMETRY_QUEUE,
    ToSim,
};

/// Largest WebSocket message a client may send: a few lines' worth (a line is at most 64 bytes).
pub const MAX_MESSAGE: usize = 4096;
/// Reply lines queued per client: as many as it has credit for, so a client within its credit
/// always finds room, and the queue fills only for one whose replies are not being sent.
pub const REPLY_QUEUE: usize = LINE_CREDIT;
/// The least time between two simulator commands of one client.
const SIM_COMMAND_GAP: Duration = Duration::from_millis(10);
/// A send to a client that takes longer than this closes it (it stopped reading).
const SEND_TIMEOUT: Duration = Duration::from_secs(2);
/// Lines a second a client that does not drive may send on average (a page sends a few a
/// second; the driver's joystick 20), and as many at once.
pub const LINE_RATE: u32 = 200;
/// A client held back by [`LINE_RATE`] for this long without a break is flooding: it is closed.
pub const FLOOD_LIMIT: Duration = Duration::from_secs(3);

/// A `/sim` socket's session: the server's name for it, which its page gives its `/link`, so
/// the two are tied.
#[derive(Debug, Default)]
struct Session {
    link: Mutex<Option<SessionLink>>,
}

/// The link client a session is tied to.
#[derive(Debug, Clone)]
struct SessionLink {
    id: ClientId,
    keyed: bool,
    driving: Arc<AtomicBool>,
}

impl Session {
    fn link(&self) -> Option<SessionLink> {
        self.link.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// What every request handler shares.
#[derive(Clone)]
pub struct AppState {
    to_sim: SyncSender<ToSim>,
    state: watch::Receiver<SimState>,
    clock: Arc<AtomicU64>,
    next_id: Arc<AtomicU64>,
    key: ControlKey,
    origins: OriginPolicy,
    limits: Limits,
    sessions: Arc<Mutex<HashMap<String, Arc<Session>>>>,
}

impl AppState {
    /// The handlers' view of a running simulation.
    pub fn new(
        to_sim: SyncSender<ToSim>,
        state: watch::Receiver<SimState>,
        clock: Arc<AtomicU64>,
        options: crate::Options,
    ) -> Self {
        Self {
            to_sim,
            state,
            clock,
            next_id: Arc::new(AtomicU64::new(1)),
            key: options.key,
            origins: options.origins,
            limits: options.limits,
            sessions: Arc::default(),
        }
    }

    /// The control key: the address printed at start carries it.
    pub fn key(&self) -> &ControlKey {
        &self.key
    }

    /// The connection limits the server runs with.
    pub fn limits(&self) -> Limits {
        self.limits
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

    fn sessions(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<Session>>> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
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

/// The link's limits as the web app reads them (`limits.json`), from the firmware's table;
/// `simulator` when served by this server, so the page connects to it on load.
pub fn limits_json_for(simulator: bool) -> String {
    use epersist_firmware::protocol::limits;
    // The f32's shortest decimal form (0.15, not 0.15000000596046448).
    let short = |v: f32| v.to_string().parse::<f64>().unwrap_or(f64::from(v));
    serde_json::json!({
        "speed": short(limits::SPEED),
        "turn": short(limits::TURN),
        "waypoints": epersist_firmware::path::MAX_WAYPOINTS,
        "waypoint": short(limits::WAYPOINT),
        "telemetry_hz": limits::TELEMETRY_HZ,
        "max_line": MAX_LINE,
        "protocol": epersist_firmware::protocol::VERSION,
        "simulator": simulator,
    })
    .to_string()
}

/// `limits.json` as `epersist-serve web` writes it for a static host (no simulator there).
pub fn limits_json() -> String {
    limits_json_for(false)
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
    let limits = limits_json_for(true);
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

/// Serves the routes on `listener` within the state's limits until the process ends.
pub async fn serve(listener: tokio::net::TcpListener, state: AppState) -> std::io::Result<()> {
    let limits = state.limits;
    crate::connections::serve(listener, router(state), None, limits).await
}

/// Serves the routes over TLS with `config` on `listener` until the process ends.
pub async fn serve_tls(
    listener: tokio::net::TcpListener,
    config: tokio_rustls::rustls::ServerConfig,
    state: AppState,
) -> std::io::Result<()> {
    let limits = state.limits;
    crate::connections::serve(listener, router(state), Some(config), limits).await
}

#[derive(Debug, Deserialize)]
struct LinkQuery {
    /// The control key, from the address the server printed.
    key: Option<String>,
    /// The session the server gave this page's `/sim` socket.
    session: Option<String>,
}

/// Refuses an upgrade from a page the policy does not allow.
fn refuse(why: &str) -> Response {
    (StatusCode::FORBIDDEN, format!("refused: {why}\n")).into_response()
}

async fn link(
    ws: WebSocketUpgrade,
    headers: HeaderMap,
    Query(q): Query<LinkQuery>,
    State(s): State<AppState>,
) -> Response {
    if let Err(why) = s.origins.check(&headers) {
        return refuse(why);
    }
    let keyed = q.key.as_deref().is_some_and(|k| s.key.matches(k));
    if q.key.is_some() && !keyed {
        return refuse(
            "that is not this server's control key (it is printed when the server starts)",
        );
    }
    let session = match q.session {
        None => None,
        Some(name) => match s.sessions().get(&name) {
            Some(session) if session.link().is_none() => Some(session.clone()),
            Some(_) => return refuse("that session has its link already"),
            None => return refuse("no such session (open /sim first)"),
        },
    };
    ws.max_message_size(MAX_MESSAGE)
        .max_frame_size(MAX_MESSAGE)
        .on_upgrade(move |socket| link_client(socket, keyed, session, s))
}

/// Sends one text frame, closing a client that does not take it in time.
async fn send_text<S>(tx: &mut S, text: String) -> bool
where
    S: futures_util::Sink<Message> + Unpin,
{
    send(tx, Message::Text(text.into())).await
}

async fn send<S>(tx: &mut S, m: Message) -> bool
where
    S: futures_util::Sink<Message> + Unpin,
{
    matches!(
        tokio::time::timeout(SEND_TIMEOUT, tx.send(m)).await,
        Ok(Ok(()))
    )
}

/// [`LINE_RATE`] for one client: a bucket of tokens refilled at that rate.
struct RateLimit {
    tokens: f64,
    last: Instant,
    /// Since when every line has had to wait (None: the last one did not).
    held_since: Option<Instant>,
}

impl RateLimit {
    fn new() -> Self {
        Self {
            tokens: f64::from(LINE_RATE),
            last: Instant::now(),
            held_since: None,
        }
    }

    /// Waits for a token; false once the client has been held back for [`FLOOD_LIMIT`].
    async fn admit(&mut self) -> bool {
        let now = Instant::now();
        let rate = f64::from(LINE_RATE);
        self.tokens = (self.tokens + (now - self.last).as_secs_f64() * rate).min(rate);
        self.last = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            self.held_since = None;
            return true;
        }
        let since = *self.held_since.get_or_insert(now);
        if now - since > FLOOD_LIMIT {
            return false;
        }
        let wait = Duration::from_secs_f64((1.0 - self.tokens) / rate);
        tokio::time::sleep(wait).await;
        self.tokens = 0.0;
        self.last = Instant::now();
        true
    }
}

/// One link client: its own line buffer (the firmware's) and queue of lines to the robot, the
/// robot's replies and its own telemetry back as text frames, one line each with its newline.
/// Reading and writing run side by side, so a client may send many lines at once and still get
/// every reply; one that stops reading is closed when a send times out, one that floods (and
/// does not drive) is held to [`LINE_RATE`] and then closed.
async fn link_client(socket: WebSocket, keyed: bool, session: Option<Arc<Session>>, s: AppState) {
    let id = s.next_id.fetch_add(1, Ordering::Relaxed);
    let (replies_tx, mut replies) = mpsc::channel::<String>(REPLY_QUEUE);
    let (telemetry_tx, mut telemetry) = mpsc::channel::<Arc<str>>(TELEMETRY_QUEUE);
    let credit = Arc::new(Semaphore::new(LINE_CREDIT));
    let lines = Arc::new(LineQueue::default());
    let driving = Arc::new(AtomicBool::new(false));
    if let Some(session) = &session {
        *session.link.lock().unwrap_or_else(|p| p.into_inner()) = Some(SessionLink {
            id,
            keyed,
            driving: driving.clone(),
        });
    }
    let (mut tx, mut rx) = socket.split();
    s.post_surely(ToSim::Connect(Box::new(NewClient {
        id,
        keyed,
        lines: lines.clone(),
        replies: replies_tx,
        telemetry: telemetry_tx,
        credit: credit.clone(),
        driving: driving.clone(),
    })))
    .await;
    let mut pings = tokio::time::interval(s.limits.ping_interval());
    pings.reset();
    let writer = async {
        loop {
            let (m, is_reply) = tokio::select! {
                biased;
                r = replies.recv() => match r {
                    Some(line) => (Message::Text(line.into()), true),
                    // The simulation dropped this client (it stopped reading its replies).
                    None => return Some(close(1008, "replies were not read")),
                },
                t = telemetry.recv() => match t {
                    Some(line) => (Message::Text(line.as_ref().into()), false),
                    None => return None,
                },
                _ = pings.tick() => (Message::Ping(Default::default()), false),
            };
            if !send(&mut tx, m).await {
                return None;
            }
            if is_reply {
                // The line it answers may now be followed by another.
                credit.add_permits(1);
            }
        }
    };
    let reader = async {
        let mut buffer = LineBuffer::<MAX_LINE>::default();
        let mut rate = RateLimit::new();
        loop {
            match rx.next().await {
                Some(Ok(Message::Text(t))) => {
                    for &b in t.as_bytes() {
                        let line = match buffer.push(b) {
                            LineEvent::Pending => continue,
                            LineEvent::Line(l) => Some(l.to_vec()),
                            LineEvent::Overflow => None,
                        };
                        let stop = line
                            .as_deref()
                            .is_some_and(|l| protocol::parse(l) == Ok(Command::Stop));
                        // A STOP is never held back; the driver only by its credit.
                        if !stop && !driving.load(Ordering::Acquire) && !rate.admit().await {
                            return Some(close(1008, "more lines than 200 a second for 3 s"));
                        }
                        // Backpressure: a client sending faster than the robot answers waits
                        // here (and its socket fills); its queue never outgrows its credit.
                        match credit.acquire().await {
                            Ok(p) => p.forget(),
                            Err(_) => return Some(close(1008, "replies were not read")),
                        }
                        lines.push(QueuedLine {
                            line,
                            arrived: s.clock.load(Ordering::Acquire),
                            stop,
                        });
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
    if let Some(session) = &session {
        // Its page may connect its link again with the same session.
        *session.link.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }
    s.post_surely(ToSim::Disconnect { id }).await;
}

fn close(code: u16, reason: &'static str) -> Message {
    Message::Close(Some(CloseFrame {
        code,
        reason: reason.into(),
    }))
}

async fn sim(ws: WebSocketUpgrade, headers: HeaderMap, State(s): State<AppState>) -> Response {
    if let Err(why) = s.origins.check(&headers) {
        return refuse(why);
    }
    ws.max_message_size(MAX_MESSAGE)
        .max_frame_size(MAX_MESSAGE)
        .on_upgrade(move |socket| sim_client(socket, s))
}

/// The state as one `/sim` socket sees it: whether its own link client drives.
#[derive(Serialize)]
struct SimView<'a> {
    #[serde(flatten)]
    state: &'a SimState,
    driving: bool,
}

/// One simulator-channel client: first its session (`{"session": …}`, for its page's `/link`),
/// then JSON commands in ([`SimCommand`], with its link client's rights) and the state out at
/// the simulation's drawing rate; a malformed or refused command gets `{"error": …}`.
async fn sim_client(socket: WebSocket, s: AppState) {
    let (mut tx, mut rx) = socket.split();
    let name = ControlKey::random().expose().to_string();
    let session = Arc::new(Session::default());
    s.sessions().insert(name.clone(), session.clone());
    let hello = serde_json::json!({ "session": name }).to_string();
    let mut state = s.state.clone();
    let mut pings = tokio::time::interval(s.limits.ping_interval());
    pings.reset();
    if send_text(&mut tx, hello).await {
        loop {
            tokio::select! {
                msg = rx.next() => match msg {
                    Some(Ok(Message::Text(t))) => {
                        let link = session.link();
                        let reply = match serde_json::from_str::<SimCommand>(&t) {
                            Ok(c) => match &link {
                                None => Some("this socket has no link client yet: connect /link with its session".to_string()),
                                Some(l) if c.needs_driver() && !l.driving.load(Ordering::Acquire) => {
                                    Some("only the driver may do that".to_string())
                                }
                                Some(l) if !c.needs_driver() && !l.keyed => {
                                    Some("taking control needs the control key (open the address the server printed)".to_string())
                                }
                                Some(l) => (!s.post(ToSim::Sim { from: Some(l.id), cmd: c }))
                                    .then(|| "the simulator is busy".to_string()),
                            },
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
                    let driving = session
                        .link()
                        .is_some_and(|l| l.driving.load(Ordering::Acquire));
                    let j = serde_json::to_string(&SimView { state: &state.borrow_and_update(), driving })
                        .unwrap_or_default();
                    if !send_text(&mut tx, j).await { break }
                }
                _ = pings.tick() => {
                    if !send(&mut tx, Message::Ping(Default::default())).await { break }
                }
            }
        }
    }
    s.sessions().remove(&name);
    let from = session.link().map(|l| l.id);
    s.post_surely(ToSim::SimClosed { from }).await;
}
