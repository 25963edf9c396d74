//! The simulated robot on a pseudo-terminal: the firmware's whole `Robot` on the rapier robot
//! ([`crate::sim_robot::SimRobot`]) reading the link from one end of a pty pair and writing its
//! replies, telemetry and log frames back, while `epersist capture` opens the other end by its
//! path like the robot's USB serial device.
//!
//! The simulated robot is held still (by hand, as one holds a real one up) until its firmware
//! arms, then let go. It powers up when the host first writes, and it waits for the host to read
//! rather than dropping frames: its time is simulated, so it runs as fast as the host takes the
//! frames.

use std::io::{ErrorKind, Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use epersist_env::RobotEnvConfig;
use epersist_firmware::app::MAX_REPLY;
use epersist_firmware::protocol::{Link, Reply};
use epersist_firmware::{Mode, PolicyFn};
use serialport::{SerialPort, TTYPort};

use crate::sim_robot::SimRobot;

/// The simulated board runs no policy (`capture` balances with the PID cascade).
struct NoPolicy;

impl PolicyFn for NoPolicy {
    fn act(&mut self, _: &[f32]) -> Option<f32> {
        None
    }
}

/// A running simulated robot behind a pty; dropping it stops the robot.
pub struct SimPort {
    path: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<anyhow::Result<()>>>,
}

impl SimPort {
    /// Starts the robot of `cfg` (episode `seed`: its IMU unit's biases) behind a new pty pair.
    pub fn spawn(cfg: &RobotEnvConfig, seed: u64) -> anyhow::Result<Self> {
        let (mut master, slave) = TTYPort::pair().context("opening a pseudo-terminal pair")?;
        let path = slave
            .name()
            .context("the pseudo-terminal has no device path")?;
        master
            .set_timeout(Duration::ZERO)
            .context("setting the pty's timeout")?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let cfg = cfg.clone();
        // The robot is built on its thread (the simulated bus is not `Send`); a configuration it
        // refuses comes back here as the caller's error.
        let (built_tx, built_rx) = std::sync::mpsc::channel();
        // The pair's own slave handle stays open until the host has opened the device path, so
        // the master never sees the pty hung up in between.
        let thread = std::thread::Builder::new()
            .name("sim-robot".into())
            .spawn(move || {
                let sim = match SimRobot::new(&cfg, seed, 0.0, NoPolicy, Mode::Pid, |_| {}) {
                    Ok(s) => {
                        let _ = built_tx.send(Ok(()));
                        s
                    }
                    Err(e) => {
                        let _ = built_tx.send(Err(format!("{e:#}")));
                        return Ok(());
                    }
                };
                run(sim, master, slave, &flag)
            })
            .context("starting the simulated robot")?;
        match built_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => bail!("the simulated robot: {e}"),
            Err(_) => bail!("the simulated robot failed to start"),
        }
        Ok(Self {
            path,
            stop,
            thread: Some(thread),
        })
    }

    /// The device path to open, like `/dev/ttyACM0`.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Stops the robot; its error, if it failed.
    pub fn finish(mut self) -> anyhow::Result<()> {
        self.stop.store(true, Ordering::Relaxed);
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            Some(Err(_)) => bail!("the simulated robot panicked"),
            None => Ok(()),
        }
    }
}

impl Drop for SimPort {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn run(
    mut sim: SimRobot<NoPolicy>,
    mut port: TTYPort,
    slave: TTYPort,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let mut slave = Some(slave);
    let mut buf = [0u8; 512];
    let mut out: Vec<u8> = Vec::new();
    let mut powered = false;
    let mut released = false;
    while !stop.load(Ordering::Relaxed) {
        let input = match port.read(&mut buf) {
            Ok(n) => &buf[..n],
            Err(e) if matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock) => &[][..],
            // EIO: no slave open (the host has not opened the device yet, or closed it).
            Err(_) => &[][..],
        };
        if !input.is_empty() {
            powered = true;
            // The host holds its own handle now.
            slave.take();
        }
        if !powered {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        sim.robot_mut().receive(input, Link::Wired, |reply| {
            out.extend_from_slice(reply.as_bytes());
            out.push(b'\n');
        });
        let report = if released { sim.step() } else { sim.hold() };
        released |= report.decision.just_armed;
        let mut line = Reply::<MAX_REPLY>::default();
        if let Some(t) = sim.robot_mut().telemetry_due() {
            let _ = t.write(&mut line);
            out.extend_from_slice(line.as_bytes());
            out.push(b'\n');
        }
        if let Some(f) = sim.robot().log_due() {
            line.clear();
            let _ = f.write(&mut line);
            out.extend_from_slice(line.as_bytes());
            out.push(b'\n');
        }
        if !write_all(&mut port, &out, stop)? {
            return Ok(());
        }
        out.clear();
    }
    Ok(())
}

/// Writes `bytes`, waiting while the host does not read; `false` if the host went away (no
/// read for 10 s, or stop was asked).
fn write_all(port: &mut TTYPort, mut bytes: &[u8], stop: &AtomicBool) -> anyhow::Result<bool> {
    let since = Instant::now();
    while !bytes.is_empty() {
        if stop.load(Ordering::Relaxed) || since.elapsed() > Duration::from_secs(10) {
            return Ok(false);
        }
        match port.write(bytes) {
            Ok(n) => bytes = &bytes[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::TimedOut | ErrorKind::WouldBlock | ErrorKind::Interrupted
                ) =>
            {
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(_) => return Ok(false),
        }
    }
    Ok(true)
}

/// Opens `path` as the capture opens a robot's USB serial device (its baud rate is ignored by a
/// USB CDC device and a pty alike).
pub fn open(path: &str, baud: u32) -> anyhow::Result<Box<dyn SerialPort>> {
    serialport::new(path, baud)
        .timeout(Duration::from_millis(20))
        .open()
        .with_context(|| format!("opening {path}"))
}
