//! The live simulator and web remote: the firmware's whole robot (drivers over the simulated
//! I2C bus and PWM, safety, the command link, the policy or the PID cascade) on the rapier
//! robot, served with the web app over WebSockets that carry the robot's own line protocol.

pub mod policy;
pub mod server;
pub mod sim;
pub mod socket;
pub mod tls;

use std::thread::JoinHandle;

use tokio::sync::{broadcast, watch};

pub use server::{AppState, router, serve, serve_tls, web_files};
pub use sim::{SimCommand, SimState, ToSim};

/// Messages the simulation may have queued before the server refuses more (bounded memory).
pub const INBOX: usize = 4096;
/// Telemetry lines buffered for the slowest reader before it misses frames.
pub const TELEMETRY_BUFFER: usize = 64;

/// A running simulation: the handlers' state and the thread.
pub struct Running {
    /// What the HTTP handlers share.
    pub state: AppState,
    /// The simulation thread (ends when every sender to it is gone).
    pub thread: JoinHandle<anyhow::Result<()>>,
}

/// Starts the simulation of `setup` on episode seed `seed` in its own thread.
pub fn start(setup: policy::Setup, seed: u64) -> anyhow::Result<Running> {
    let (to_sim, inbox) = std::sync::mpsc::sync_channel(INBOX);
    let (telemetry, _) = broadcast::channel(TELEMETRY_BUFFER);
    let (state_tx, state_rx) = watch::channel(SimState::default());
    let t = telemetry.clone();
    let (ready_tx, ready) = std::sync::mpsc::channel::<Result<(), String>>();
    // The simulated board holds `Rc`s: it is built and lives on this one thread, which says
    // whether it could be built before the server starts.
    let thread = std::thread::Builder::new()
        .name("simulation".into())
        .spawn(move || match sim::build(setup, seed) {
            Ok(rig) => {
                let _ = ready_tx.send(Ok(()));
                sim::run(rig, seed, inbox, t, state_tx)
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
        state: AppState::new(to_sim, telemetry, state_rx),
        thread,
    })
}
