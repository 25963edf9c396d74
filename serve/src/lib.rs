//! The live simulator and web remote: the firmware's whole robot (drivers over the simulated
//! I2C bus and PWM, safety, the command link, the policy or the PID cascade) on the rapier
//! robot, served with the web app over WebSockets that carry the robot's own line protocol.
//!
//! What it guarantees to the user at the keyboard (the guide's "What is guaranteed" (docs/src/reference/guarantees.md) lists them with
//! their tests): only the page it served, or an origin named with `--allow-origin`, can open
//! its WebSockets; only a client with the control key it printed can drive; anyone connected
//! can `STOP`, and a `STOP` is never held behind other clients' traffic; each client's
//! telemetry runs at its own rate; connections are capped and timed out.

pub mod access;
pub mod connections;
pub mod policy;
pub mod server;
pub mod sim;
pub mod socket;
pub mod tls;

use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::thread::JoinHandle;

use tokio::sync::watch;

pub use access::{ControlKey, OriginPolicy};
pub use connections::Limits;
pub use server::{AppState, router, serve, serve_tls, web_files};
pub use sim::{SimCommand, SimState, ToSim};

/// Messages (connections, departures, simulator commands) the simulation may have queued
/// before the server refuses more; link lines travel in each client's own queue instead.
pub const INBOX: usize = 4096;

/// How the server admits clients.
#[derive(Debug, Clone)]
pub struct Options {
    /// The key that lets a link client drive.
    pub key: ControlKey,
    /// The pages that may open the WebSockets.
    pub origins: OriginPolicy,
    /// The connection cap and timeouts.
    pub limits: Limits,
}

impl Default for Options {
    /// A fresh random key, the server's own pages only, the default limits.
    fn default() -> Self {
        Self {
            key: ControlKey::random(),
            origins: OriginPolicy::default(),
            limits: Limits::default(),
        }
    }
}

/// A running simulation: the handlers' state and the thread.
pub struct Running {
    /// What the HTTP handlers share.
    pub state: AppState,
    /// The simulation thread (ends when every sender to it is gone).
    pub thread: JoinHandle<anyhow::Result<()>>,
}

/// Starts the simulation of `setup` on episode seed `seed` in its own thread, admitting
/// clients by `options`.
pub fn start(setup: policy::Setup, seed: u64, options: Options) -> anyhow::Result<Running> {
    options.limits.validate()?;
    let (to_sim, inbox) = std::sync::mpsc::sync_channel(INBOX);
    let (state_tx, state_rx) = watch::channel(SimState::default());
    let clock = Arc::new(AtomicU64::new(0));
    let ticks = clock.clone();
    let (ready_tx, ready) = std::sync::mpsc::channel::<Result<(), String>>();
    // The simulated board holds `Rc`s: it is built and lives on this one thread, which says
    // whether it could be built before the server starts.
    let thread = std::thread::Builder::new()
        .name("simulation".into())
        .spawn(move || match sim::build(setup, seed) {
            Ok(rig) => {
                let _ = ready_tx.send(Ok(()));
                sim::run(rig, seed, inbox, ticks, state_tx)
            }
            Err(e) => {
                let _ = ready_tx.send(Err(format!("{e:#}")));
                Err(e)
            }
        })?;
    match ready.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => anyhow::bail!("{e}"),
        Err(_) => anyhow::bail!("the simulation thread ended before it started"),
    }
    Ok(Running {
        state: AppState::new(to_sim, state_rx, clock, options),
        thread,
    })
}
