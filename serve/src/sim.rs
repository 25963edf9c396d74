//! The simulation thread: the simulated board ticked on its own clock, paced to wall time, with
//! the link lines of every client fed to the firmware in arrival order.
//!
//! The firmware's clock is the tick count (as the register-level SIL test feeds `Robot::tick`),
//! so a stall of the host slows the simulation down (it is counted and reported) but can never
//! look like a late tick to the firmware's watchdog.

use std::collections::BTreeMap;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use epersist_firmware::Mode;
use epersist_firmware::app::MAX_REPLY;
use epersist_firmware::protocol::{Link, ProtoError, Reply};
use epersist_sim_board::SimRobot;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use tokio::sync::{Semaphore, broadcast, mpsc, watch};

use crate::policy::{ServePolicy, Setup};

/// Ticks more than this late count as a stall: the clock is re-based instead of catching up.
const STALL: Duration = Duration::from_millis(50);

/// A link client's number, given by the server in connection order (the lowest connected the
/// longest).
pub type ClientId = u64;

/// Messages to the simulation thread.
#[derive(Debug)]
pub enum ToSim {
    /// A link client connected; its reply lines go to `replies`.
    Connect {
        /// The client.
        id: ClientId,
        /// The token its page chose, if any.
        token: Option<String>,
        /// Where its replies go (bounded: a client that stops reading is dropped).
        replies: mpsc::Sender<String>,
        /// One permit per line the client may have waiting or answered but unsent; its link
        /// task returns it when the reply is sent, and the simulation closes it when it drops
        /// the client.
        credit: Arc<Semaphore>,
    },
    /// A link client left.
    Disconnect {
        /// The client.
        id: ClientId,
    },
    /// A complete line from a client's own line buffer.
    Line {
        /// The client.
        id: ClientId,
        /// The line, without its terminator.
        line: Vec<u8>,
    },
    /// A client's line was longer than the protocol allows (its buffer discarded it).
    TooLong {
        /// The client.
        id: ClientId,
    },
    /// A simulator-only command (never reaches the firmware's parser).
    Sim(SimCommand),
}

/// Simulator-only commands, from the `/sim` channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "lowercase", deny_unknown_fields)]
pub enum SimCommand {
    /// An impulse along the heading, N·s (positive: forward), within ±1.
    Push {
        /// The impulse.
        impulse: f32,
    },
    /// Stand the robot up again where it is and hold it until the firmware arms.
    Reset,
    /// Freeze the simulation (the firmware's clock stops too).
    Pause,
    /// Continue.
    Resume,
    /// The link client whose page chose `token` drives from now on.
    Take {
        /// The token.
        token: String,
    },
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
    /// True heading, degrees.
    pub heading_deg: f32,
    /// The firmware's supervisor state (`RUN`, `TILT`, …).
    pub state: String,
    /// The token of the driving client, if it gave one.
    pub driver: Option<String>,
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
}

struct Client {
    token: Option<String>,
    replies: mpsc::Sender<String>,
    credit: Arc<Semaphore>,
}

/// The simulation thread's state.
struct Sim {
    rig: SimRobot<ServePolicy>,
    setup_seed: u64,
    clients: BTreeMap<ClientId, Client>,
    driver: Option<ClientId>,
    telemetry: broadcast::Sender<String>,
    state: watch::Sender<SimState>,
    stats: SimState,
    holding: u32,
    ticks: u64,
}

/// Ticks the firmware is held still after a reset, at most (it arms after 0.5 s upright).
const HOLD_TICKS: u32 = 400;

/// Messages drained before each tick at most, so a flood cannot stop the clock.
const DRAIN: usize = 1024;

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

/// Runs the simulation of `rig` until every sender is gone: telemetry lines to `telemetry`, the
/// state to `state`.
pub fn run(
    rig: SimRobot<ServePolicy>,
    seed: u64,
    inbox: Receiver<ToSim>,
    telemetry: broadcast::Sender<String>,
    state: watch::Sender<SimState>,
) -> anyhow::Result<()> {
    let dt = Duration::from_micros(u64::from(rig.tick_us()));
    let mut sim = Sim {
        rig,
        setup_seed: seed,
        clients: BTreeMap::new(),
        driver: None,
        telemetry,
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
            ToSim::Connect {
                id,
                token,
                replies,
                credit,
            } => {
                self.clients.insert(
                    id,
                    Client {
                        token,
                        replies,
                        credit,
                    },
                );
                if self.driver.is_none() {
                    self.driver = Some(id);
                }
            }
            ToSim::Disconnect { id } => self.drop_client(id),
            ToSim::Line { id, line } => {
                // The driver has the robot as over a cable; the others as over an unpaired
                // radio: they may STOP and read, not move or configure (the firmware's rule).
                let link = if self.driver == Some(id) {
                    Link::Wired
                } else {
                    Link::Radio { paired: false }
                };
                let mut reply = Reply::<MAX_REPLY>::default();
                if self.clients.contains_key(&id) {
                    self.rig.robot_mut().handle_line(&line, link, &mut reply);
                }
                self.reply(id, reply.as_str());
            }
            ToSim::TooLong { id } => {
                let mut reply = Reply::<MAX_REPLY>::default();
                let _ = ProtoError::TooLong.write_reply(&mut reply);
                self.reply(id, reply.as_str());
            }
            ToSim::Sim(cmd) => self.sim_command(cmd),
        }
    }

    fn drop_client(&mut self, id: ClientId) {
        if let Some(c) = self.clients.remove(&id) {
            // Its link task stops waiting for credit and closes the connection.
            c.credit.close();
        }
        if self.driver == Some(id) {
            // The longest-connected client that is left drives.
            self.driver = self.clients.keys().next().copied();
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

    fn sim_command(&mut self, cmd: SimCommand) {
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
            SimCommand::Pause => self.stats.paused = true,
            SimCommand::Resume => self.stats.paused = false,
            SimCommand::Take { token } => {
                if let Some((&id, _)) = self
                    .clients
                    .iter()
                    .find(|(_, c)| c.token.as_deref() == Some(token.as_str()))
                {
                    self.driver = Some(id);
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
        if let Some(t) = self.rig.robot_mut().telemetry_due() {
            let mut line = Reply::<MAX_REPLY>::default();
            let _ = t.write(&mut line);
            // Lossy by design: a lagging receiver misses frames, never replies.
            let _ = self.telemetry.send(format!("{}\n", line.as_str()));
        }
    }

    fn publish(&mut self) {
        let truth = self.rig.env().truth();
        self.stats.t = self.ticks as f64 * f64::from(self.rig.tick_us()) * 1e-6;
        self.stats.pitch_deg = truth.pitch.to_degrees();
        self.stats.position_m = truth.position;
        self.stats.speed_mps = truth.speed;
        self.stats.heading_deg = truth.yaw.to_degrees();
        self.stats.state = self.rig.robot().safety_state().name().to_string();
        self.stats.driver = self
            .driver
            .and_then(|d| self.clients.get(&d))
            .and_then(|c| c.token.clone());
        self.stats.clients = self.clients.len();
        self.state.send_replace(self.stats.clone());
    }
}
