//! The simulation thread: the simulated board ticked on its own clock, paced to wall time, with
//! the link lines of every client fed to the firmware from each client's own queue — the
//! driver's first, every `STOP` next, the others in turn — so no client can delay another's
//! lines, and telemetry sent to each client at its own rate.
//!
//! The firmware's clock is the tick count (as the register-level SIL test feeds `Robot::tick`),
//! so a stall of the host slows the simulation down (it is counted and reported) but can never
//! look like a late tick to the firmware's watchdog.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use epersist_firmware::Mode;
use epersist_firmware::app::MAX_REPLY;
use epersist_firmware::protocol::{Link, ProtoError, Reply, TelemetryRate};
use epersist_sim_board::SimRobot;
use serde::{Deserialize, Serialize};
use tokio::sync::{Semaphore, mpsc, watch};

use crate::policy::{ServePolicy, Setup};

/// Ticks more than this late count as a stall: the clock is re-based instead of catching up.
const STALL: Duration = Duration::from_millis(50);

/// A link client's number, given by the server in connection order (the lowest connected the
/// longest).
pub type ClientId = u64;

/// One line a link client sent, as its connection queued it.
#[derive(Debug)]
pub struct QueuedLine {
    /// The line without its terminator; `None` for one longer than the protocol allows (its
    /// buffer discarded it).
    pub line: Option<Vec<u8>>,
    /// The simulation's tick count when the server read it (what its delay is counted from).
    pub arrived: u64,
    /// It is a `STOP`, served ahead of other clients' traffic.
    pub stop: bool,
}

/// A link client's own queue of lines to the robot: its connection pushes, the simulation
/// takes, so no client's lines can fill another's path. Its length is bounded by the client's
/// credit ([`LINE_CREDIT`]).
#[derive(Debug, Default)]
pub struct LineQueue {
    lines: Mutex<VecDeque<QueuedLine>>,
    stops: AtomicUsize,
}

impl LineQueue {
    /// Queues `line` (the connection holds a credit permit for it).
    pub fn push(&self, line: QueuedLine) {
        if line.stop {
            self.stops.fetch_add(1, Ordering::AcqRel);
        }
        self.lock().push_back(line);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<QueuedLine>> {
        // A panic while holding it cannot leave the queue inconsistent: take it as it is.
        self.lines.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Takes up to `n` lines from the front.
    fn take(&self, n: usize) -> Vec<QueuedLine> {
        let mut q = self.lock();
        let n = n.min(q.len());
        let taken: Vec<QueuedLine> = q.drain(..n).collect();
        let stops = taken.iter().filter(|l| l.stop).count();
        if stops > 0 {
            self.stops.fetch_sub(stops, Ordering::AcqRel);
        }
        taken
    }

    /// Takes the lines up to and including its last `STOP` (none if it has none).
    fn take_through_stops(&self) -> Vec<QueuedLine> {
        if self.stops.load(Ordering::Acquire) == 0 {
            return Vec::new();
        }
        let n = self
            .lock()
            .iter()
            .rposition(|l| l.stop)
            .map_or(0, |i| i + 1);
        self.take(n)
    }
}

/// Messages to the simulation thread (lines travel in each client's [`LineQueue`]).
#[derive(Debug)]
pub enum ToSim {
    /// A link client connected.
    Connect(Box<NewClient>),
    /// A link client left.
    Disconnect {
        /// The client.
        id: ClientId,
    },
    /// A simulator-only command (never reaches the firmware's parser) from the `/sim` socket
    /// tied to link client `from` (`None`: tied to none, so without any rights).
    Sim {
        /// The link client the socket belongs to.
        from: Option<ClientId>,
        /// The command.
        cmd: SimCommand,
    },
    /// The `/sim` socket tied to link client `from` closed: a pause it made ends.
    SimClosed {
        /// The link client the socket belonged to.
        from: Option<ClientId>,
    },
}

/// What the simulation needs of a new link client.
#[derive(Debug)]
pub struct NewClient {
    /// The client.
    pub id: ClientId,
    /// It presented the server's control key, so it may drive.
    pub keyed: bool,
    /// Its lines to the robot.
    pub lines: Arc<LineQueue>,
    /// Where its replies go (bounded: a client that stops reading is dropped).
    pub replies: mpsc::Sender<String>,
    /// Where its telemetry frames go, at its own `TELEM` rate (lossy: a slow reader misses
    /// frames, never replies).
    pub telemetry: mpsc::Sender<Arc<str>>,
    /// One permit per line the client may have waiting or answered but unsent; its link task
    /// returns it when the reply is sent, and the simulation closes it when it drops the client.
    pub credit: Arc<Semaphore>,
    /// Set while it drives, for its connection (which throttles only the others).
    pub driving: Arc<AtomicBool>,
}

/// Simulator-only commands, from the `/sim` channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "lowercase", deny_unknown_fields)]
pub enum SimCommand {
    /// An impulse along the heading, N·s (positive: forward), within ±1. The driver's only.
    Push {
        /// The impulse.
        impulse: f32,
    },
    /// Stand the robot up again where it is and hold it until the firmware arms. The driver's
    /// only.
    Reset,
    /// Freeze the simulation (the firmware's clock stops too) until `resume`, or until the
    /// socket that paused it closes or its client stops driving. The driver's only.
    Pause,
    /// Continue. The driver's only.
    Resume,
    /// The socket's link client drives from now on: only one that presented the control key.
    Take,
}

impl SimCommand {
    /// Whether only the driver may give it (every command but `take`).
    pub fn needs_driver(&self) -> bool {
        !matches!(self, Self::Take)
    }
}

/// What the simulator channel shows: the true state (for drawing) and the server's own.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SimState {
    /// Simulated seconds.
    pub t: f64,
    /// True pitch, degrees.
    pub pitch_deg: f32,
    /// True distance travelled along the heading, metres.
    pub position_m: f32,
    /// True forward speed, m/s.
    pub speed_mps: f32,
    /// True heading, degrees, counterclockwise from the heading at reset.
    pub heading_deg: f32,
    /// True ground position, m: x along the heading at reset, y to its left (the web app draws
    /// it over a path in the frame the robot had at `PATH START`).
    pub x_m: f32,
    /// See `x_m`.
    pub y_m: f32,
    /// The firmware's supervisor state (`RUN`, `TILT`, …).
    pub state: String,
    /// The driving link client (each `/sim` socket is told only whether it is its own).
    #[serde(skip)]
    pub driver: Option<ClientId>,
    /// Someone drives.
    pub has_driver: bool,
    /// Link clients connected.
    pub clients: usize,
    /// The simulation is paused.
    pub paused: bool,
    /// Times the host fell behind by more than 50 ms and the clock was re-based.
    pub stalls: u64,
    /// Wall seconds the simulation lost to those stalls.
    pub lost_s: f64,
    /// The largest lateness of a tick against wall time, ms (pacing jitter).
    pub max_late_ms: f64,
    /// The most ticks any of the driver's lines waited between the server reading it and the
    /// firmware handling it.
    pub max_driver_delay_ticks: u64,
    /// The most ticks any client's `STOP` waited so.
    pub max_stop_delay_ticks: u64,
}

struct Client {
    keyed: bool,
    lines: Arc<LineQueue>,
    replies: mpsc::Sender<String>,
    telemetry: mpsc::Sender<Arc<str>>,
    credit: Arc<Semaphore>,
    driving: Arc<AtomicBool>,
    rate: TelemetryRate,
}

/// The simulation thread's state.
struct Sim {
    rig: SimRobot<ServePolicy>,
    setup_seed: u64,
    clients: BTreeMap<ClientId, Client>,
    driver: Option<ClientId>,
    /// The link client whose `/sim` socket paused the simulation.
    paused_by: Option<ClientId>,
    /// Where the round-robin over the other clients' lines goes on from.
    cursor: ClientId,
    clock: Arc<AtomicU64>,
    state: watch::Sender<SimState>,
    stats: SimState,
    holding: u32,
    ticks: u64,
}

/// Ticks the firmware is held still after a reset, at most (it arms after 0.5 s upright).
const HOLD_TICKS: u32 = 400;

/// Messages drained before each tick at most, so a flood cannot stop the clock.
const DRAIN: usize = 1024;
/// Lines of clients other than the driver handled per tick at most (beyond the driver's and
/// every client's `STOP`s, which are always served), so lines cannot stop the clock either.
pub const LINES_PER_TICK: usize = 256;
/// Lines of one such client per round of the round-robin.
const LINES_PER_ROUND: usize = 4;
/// Lines one client may have waiting in its queue or answered but unsent.
pub const LINE_CREDIT: usize = 64;
/// Telemetry frames queued per client before it misses frames.
pub const TELEMETRY_QUEUE: usize = 16;

/// The simulated board for `setup` on seed `seed`, refused when the firmware's contract does
/// not run at the simulation's rate or observes something else (a policy embedded with
/// `EPERSIST_POLICY` from another training configuration).
pub fn build(setup: Setup, seed: u64) -> anyhow::Result<SimRobot<ServePolicy>> {
    let contract = setup.contract;
    let rig = SimRobot::new(&setup.sim, seed, 0.0, setup.policy, Mode::Pid, |c| {
        *c = contract
    })?;
    let sim = rig.env().loop_config();
    if sim.sensing.dt != contract.sensing.dt
        || sim.decision_ticks != contract.decision_ticks
        || sim.observation != contract.observation
    {
        anyhow::bail!(
            "the policy's loop contract (tick {} s, decisions every {} ticks, {} observations) differs from the simulation's (tick {} s, every {} ticks, {} observations): pass the checkpoint it came from with --policy",
            contract.sensing.dt,
            contract.decision_ticks,
            contract.observation.len(),
            sim.sensing.dt,
            sim.decision_ticks,
            sim.observation.len()
        );
    }
    Ok(rig)
}

/// Runs the simulation of `rig` until every sender is gone: the tick count to `clock` (what the
/// server stamps lines with), the state to `state`.
pub fn run(
    rig: SimRobot<ServePolicy>,
    seed: u64,
    inbox: Receiver<ToSim>,
    clock: Arc<AtomicU64>,
    state: watch::Sender<SimState>,
) -> anyhow::Result<()> {
    let dt = Duration::from_micros(u64::from(rig.tick_us()));
    let mut sim = Sim {
        rig,
        setup_seed: seed,
        clients: BTreeMap::new(),
        driver: None,
        paused_by: None,
        cursor: 0,
        clock,
        state,
        stats: SimState::default(),
        holding: HOLD_TICKS,
        ticks: 0,
    };
    let mut deadline = Instant::now();
    let mut rounds = 0u64;
    let mut last_report: Option<Instant> = None;
    loop {
        // The messages that arrived (at most DRAIN), then one tick, then sleep to the next
        // deadline.
        for _ in 0..DRAIN {
            match inbox.try_recv() {
                Ok(m) => sim.handle(m),
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => return Ok(()),
            }
        }
        sim.serve_lines();
        if !sim.stats.paused {
            sim.tick();
        }
        // The drawing state at about 50 Hz, paused or not.
        rounds += 1;
        if rounds.is_multiple_of(4) {
            sim.publish();
        }
        deadline += dt;
        let now = Instant::now();
        if now > deadline {
            let late = now - deadline;
            sim.stats.max_late_ms = sim.stats.max_late_ms.max(late.as_secs_f64() * 1e3);
            if late > STALL {
                sim.stats.stalls += 1;
                sim.stats.lost_s += late.as_secs_f64();
                deadline = now;
                // Said on the server's console too, at most once a second.
                if last_report.is_none_or(|t: Instant| now - t > Duration::from_secs(1)) {
                    eprintln!(
                        "simulation: the host fell {:.0} ms behind; the simulation slowed down instead ({} stalls, {:.2} s lost so far)",
                        late.as_secs_f64() * 1e3,
                        sim.stats.stalls,
                        sim.stats.lost_s
                    );
                    last_report = Some(now);
                }
            }
        } else {
            match inbox.recv_timeout(deadline - now) {
                Ok(m) => sim.handle(m),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return Ok(()),
            }
            // A message may have cut the sleep short; wait out the rest.
            let now = Instant::now();
            if now < deadline {
                std::thread::sleep(deadline - now);
            }
        }
    }
}

impl Sim {
    fn handle(&mut self, m: ToSim) {
        match m {
            ToSim::Connect(c) => {
                let NewClient {
                    id,
                    keyed,
                    lines,
                    replies,
                    telemetry,
                    credit,
                    driving,
                } = *c;
                self.clients.insert(
                    id,
                    Client {
                        keyed,
                        lines,
                        replies,
                        telemetry,
                        credit,
                        driving,
                        rate: TelemetryRate::OFF,
                    },
                );
                if keyed && self.driver.is_none() {
                    self.set_driver(Some(id));
                }
            }
            ToSim::Disconnect { id } => self.drop_client(id),
            ToSim::Sim { from, cmd } => self.sim_command(from, cmd),
            ToSim::SimClosed { from } => {
                if from.is_some() && self.paused_by == from {
                    self.resume();
                }
            }
        }
    }

    /// Hands the robot to `id` (or to nobody), telling both connections.
    fn set_driver(&mut self, id: Option<ClientId>) {
        if self.driver == id {
            return;
        }
        if let Some(c) = self.driver.and_then(|d| self.clients.get(&d)) {
            c.driving.store(false, Ordering::Release);
        }
        // A pause is the driver's: it ends when another drives.
        if self.paused_by.is_some() && self.paused_by == self.driver {
            self.resume();
        }
        self.driver = id;
        if let Some(c) = id.and_then(|d| self.clients.get(&d)) {
            c.driving.store(true, Ordering::Release);
        }
    }

    fn resume(&mut self) {
        self.stats.paused = false;
        self.paused_by = None;
    }

    /// Serves the clients' lines: the driver's all, then every queued `STOP` (with the lines
    /// its client sent before it, so its replies keep their order), then the others round-robin
    /// within [`LINES_PER_TICK`].
    fn serve_lines(&mut self) {
        if let Some(d) = self.driver
            && let Some(q) = self.clients.get(&d).map(|c| c.lines.clone())
        {
            for l in q.take(LINE_CREDIT) {
                self.handle_line(d, l);
            }
        }
        let others: Vec<(ClientId, Arc<LineQueue>)> = self
            .clients
            .iter()
            .filter(|(id, _)| Some(**id) != self.driver)
            .map(|(id, c)| (*id, c.lines.clone()))
            .collect();
        for (id, q) in &others {
            for l in q.take_through_stops() {
                self.handle_line(*id, l);
            }
        }
        if others.is_empty() {
            return;
        }
        // Round-robin from the client after the one served last.
        let start = others
            .iter()
            .position(|(id, _)| *id > self.cursor)
            .unwrap_or(0);
        let mut budget = LINES_PER_TICK;
        let mut idle_round = false;
        while budget > 0 && !idle_round {
            idle_round = true;
            for k in 0..others.len() {
                let (id, q) = &others[(start + k) % others.len()];
                let taken = q.take(LINES_PER_ROUND.min(budget));
                if taken.is_empty() {
                    continue;
                }
                idle_round = false;
                budget -= taken.len();
                self.cursor = *id;
                for l in taken {
                    self.handle_line(*id, l);
                }
                if budget == 0 {
                    break;
                }
            }
        }
    }

    fn handle_line(&mut self, id: ClientId, l: QueuedLine) {
        let delay = self.ticks.saturating_sub(l.arrived);
        if Some(id) == self.driver {
            self.stats.max_driver_delay_ticks = self.stats.max_driver_delay_ticks.max(delay);
        }
        if l.stop {
            self.stats.max_stop_delay_ticks = self.stats.max_stop_delay_ticks.max(delay);
        }
        // The driver has the robot as over a cable; the others as over an unpaired radio:
        // they may STOP and read, not move or configure (the firmware's rule).
        let link = if self.driver == Some(id) {
            Link::Wired
        } else {
            Link::Radio { paired: false }
        };
        let Some(c) = self.clients.get_mut(&id) else {
            return;
        };
        let mut reply = Reply::<MAX_REPLY>::default();
        match l.line {
            Some(line) => {
                self.rig
                    .robot_mut()
                    .handle_line_with(&line, link, &mut c.rate, &mut reply);
            }
            None => {
                let _ = ProtoError::TooLong.write_reply(&mut reply);
            }
        }
        self.reply(id, reply.as_str());
    }

    fn drop_client(&mut self, id: ClientId) {
        if self.paused_by == Some(id) {
            self.resume();
        }
        if self.driver == Some(id) {
            // The longest-connected client left that holds the key drives.
            let next = self
                .clients
                .iter()
                .find(|(k, c)| **k != id && c.keyed)
                .map(|(k, _)| *k);
            self.set_driver(next);
        }
        if let Some(c) = self.clients.remove(&id) {
            // Its link task stops waiting for credit and closes the connection.
            c.credit.close();
        }
    }

    /// Queues a reply line; a client whose queue is full stopped reading and is dropped (the
    /// server's memory stays bounded).
    fn reply(&mut self, id: ClientId, line: &str) {
        let Some(c) = self.clients.get(&id) else {
            return;
        };
        // The link task returns the line's credit once the reply is sent, so a client within
        // its credit always finds room here.
        if c.replies.try_send(format!("{line}\n")).is_err() {
            self.drop_client(id);
        }
    }

    fn sim_command(&mut self, from: Option<ClientId>, cmd: SimCommand) {
        // The server refused these already; checked again here, where the driver is known
        // for certain.
        let Some(from) = from.filter(|f| self.clients.contains_key(f)) else {
            return;
        };
        if cmd.needs_driver() && self.driver != Some(from) {
            return;
        }
        match cmd {
            SimCommand::Push { impulse } => {
                if impulse.is_finite() {
                    let _ = self.rig.env_mut().push(impulse.clamp(-1.0, 1.0));
                }
            }
            SimCommand::Reset => {
                self.setup_seed = self.setup_seed.wrapping_add(1);
                let mut obs = vec![0.0; self.rig.env().loop_config().observation.len()];
                let _ = self
                    .rig
                    .env_mut()
                    .reset_with_pitch(Some(self.setup_seed), 0.0, &mut obs);
                self.holding = HOLD_TICKS;
            }
            SimCommand::Pause => {
                self.stats.paused = true;
                self.paused_by = Some(from);
            }
            SimCommand::Resume => self.resume(),
            SimCommand::Take => {
                if self.clients.get(&from).is_some_and(|c| c.keyed) {
                    self.set_driver(Some(from));
                }
            }
        }
    }

    fn tick(&mut self) {
        if self.holding > 0 {
            // Held still by hand until the firmware arms (or it gives up holding).
            self.holding -= 1;
            if self.rig.hold().decision.just_armed {
                self.holding = 0;
            }
        } else {
            self.rig.step();
        }
        self.ticks += 1;
        self.clock.store(self.ticks, Ordering::Release);
        // Each client's own stream at its own rate (protocol version 3); the frame is made
        // once for all that are due.
        let mut frame: Option<Arc<str>> = None;
        for c in self.clients.values_mut() {
            if !c.rate.due() {
                continue;
            }
            let f = frame.get_or_insert_with(|| {
                let mut line = Reply::<MAX_REPLY>::default();
                let _ = self.rig.robot().telemetry().write(&mut line);
                Arc::from(format!("{}\n", line.as_str()))
            });
            // Lossy by design: a lagging receiver misses frames, never replies.
            let _ = c.telemetry.try_send(f.clone());
        }
    }

    fn publish(&mut self) {
        let truth = self.rig.env().truth();
        self.stats.t = self.ticks as f64 * f64::from(self.rig.tick_us()) * 1e-6;
        self.stats.pitch_deg = truth.pitch.to_degrees();
        self.stats.position_m = truth.position;
        self.stats.speed_mps = truth.speed;
        self.stats.heading_deg = truth.yaw.to_degrees();
        [self.stats.x_m, self.stats.y_m] = truth.world_xy;
        self.stats.state = self.rig.robot().safety_state().name().to_string();
        self.stats.driver = self.driver;
        self.stats.has_driver = self.driver.is_some();
        self.stats.clients = self.clients.len();
        self.state.send_replace(self.stats.clone());
    }
}
