//! The simulated robot on a pseudo-terminal: the firmware's whole `Robot` on the rapier robot
//! ([`epersist_sim_board::SimRobot`]) reading the link from one end of a pty pair and writing its
//! replies, telemetry and log frames back, while `epersist capture` opens the other end by its
//! path like the robot's USB serial device.
//!
//! The simulated robot is held still (by hand, as one holds a real one up) until its firmware
//! arms, then let go. It powers up when the host first writes, runs on the wall clock times a
//! speed-up (1: as a real board), and waits for the host to read rather than dropping frames.
//! The host's keep-alive must arrive within one second of robot time (the link's dead-man
//! timeout), and a pty cannot tell the simulation how far the host is behind (it moves written
//! bytes to the reader's queue asynchronously: an unpaced simulation ran 250 ticks ahead of what
//! the queue's count showed). So the simulated clock stops when the host has sent nothing for
//! `HOST_QUIET_TICKS`, as a loaded machine's descheduled host does; a real board's clock does
//! not, which is what the dead-man timeout is for (tested on the register-level rig).

use std::io::{ErrorKind, Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use epersist_firmware::app::MAX_REPLY;
use epersist_firmware::protocol::{Channel, Link, Reply};
use epersist_firmware::{Mode, PolicyFn};
use epersist_robot::RobotEnvConfig;
use epersist_robot::rapier_plant::PhysicsSettings;
use serialport::{SerialPort, TTYPort};

use epersist_sim_board::SimRobot;

/// Ticks without a byte from the host after which the simulated clock stops (half the shipped
/// link timeout of 200 ticks: the capture's keep-alive comes four times per timeout).
const HOST_QUIET_TICKS: u32 = 100;

/// Fastest speed-up of the simulated robot over real time: one second of robot time, the link's
/// dead-man timeout, is then 50 ms of the host's.
pub const MAX_SPEED: f64 = 20.0;
/// Slowest: a tick of 5 ms then takes half a second of the host's, and a 300 s capture (the
/// longest) under nine hours; slower has no use and ends in durations no clock holds.
pub const MIN_SPEED: f64 = 0.01;

/// The simulated board runs no policy (`capture` balances with the PID cascade).
struct NoPolicy;

impl PolicyFn for NoPolicy {
    fn act(&mut self, _: &[f32]) -> Option<f32> {
        None
    }
}

/// Failures the simulated robot can be made to show, so that what a capture does when a real
/// robot or link shows them is tested (none by default).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimFaults {
    /// After this many ticks the link drops every byte the host sends (the robot keeps talking,
    /// and its dead-man timeout ends the excitation one second later).
    pub deaf_after_ticks: Option<u64>,
    /// After this many ticks the robot restarts (a watchdog or brown-out reset with the USB link
    /// kept up): a fresh firmware, its log off, disarmed, answering commands.
    pub restart_after_ticks: Option<u64>,
}

/// A running simulated robot behind a pty; dropping it stops the robot.
pub struct SimPort {
    path: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<anyhow::Result<()>>>,
}

impl SimPort {
    /// Starts the robot of `cfg` (episode `seed`: its IMU unit's biases) behind a new pty pair,
    /// `speed` times faster than real time (at most [`MAX_SPEED`]).
    pub fn spawn(cfg: &RobotEnvConfig, seed: u64, speed: f64) -> anyhow::Result<Self> {
        Self::spawn_with_faults(cfg, seed, speed, SimFaults::default())
    }

    /// [`SimPort::spawn`] with `faults`.
    pub fn spawn_with_faults(
        cfg: &RobotEnvConfig,
        seed: u64,
        speed: f64,
        faults: SimFaults,
    ) -> anyhow::Result<Self> {
        if !(MIN_SPEED..=MAX_SPEED).contains(&speed) {
            bail!(
                "--sim-speed {speed:?}: the simulated robot's speed-up must be in [{MIN_SPEED}, {MAX_SPEED}] (1: as fast as a real board)"
            );
        }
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
        // The pair's own slave handle stays open (never read), so the master never sees the pty
        // hung up before the host opens the device path.
        let thread = std::thread::Builder::new()
            .name("sim-robot".into())
            .spawn(move || {
                let sim = match build(&cfg, seed) {
                    Ok(s) => {
                        let _ = built_tx.send(Ok(()));
                        s
                    }
                    Err(e) => {
                        let _ = built_tx.send(Err(format!("{e:#}")));
                        return Ok(());
                    }
                };
                run(sim, master, slave, speed, &flag, faults, || {
                    build(&cfg, seed)
                })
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

/// The simulated robot of `cfg` (IMU unit `seed`) on the simulator's reference physics.
///
/// The robot behind the pty stands in for a real one, so it runs the reference physics whatever
/// `cfg.physics` says, not the 5 ms step training uses: a fit of logs from the 5 ms physics
/// learns its discretisation too (on a robot whose dead zone the firmware over-compensates,
/// 0.14 under 0.2, the no-load speed came out 11 % high from it, 4.7 % from the reference, both
/// fitted with 60 ms segments).
fn build(cfg: &RobotEnvConfig, seed: u64) -> anyhow::Result<SimRobot<NoPolicy>> {
    // Held still, a noise-free IMU reads the very same sample every tick, which the firmware
    // takes for a frozen sensor (its stale-sample trip): the robot would never arm.
    if !cfg.imu.noise {
        bail!(
            "capture --sim needs sim.imu.noise = true: held still, a noise-free IMU repeats one sample, which the firmware's stale-sample check takes for a frozen sensor, so the robot never arms"
        );
    }
    let cfg = RobotEnvConfig {
        physics: PhysicsSettings::REFERENCE,
        ..cfg.clone()
    };
    SimRobot::new(&cfg, seed, 0.0, NoPolicy, Mode::Pid, |_| {})
}

fn run(
    mut sim: SimRobot<NoPolicy>,
    mut port: TTYPort,
    _slave: TTYPort,
    speed: f64,
    stop: &AtomicBool,
    faults: SimFaults,
    rebuild: impl Fn() -> anyhow::Result<SimRobot<NoPolicy>>,
) -> anyhow::Result<()> {
    let mut input: Vec<u8> = Vec::new();
    let mut out: Vec<u8> = Vec::new();
    let mut released = false;
    // Powered up by the host's first bytes.
    while input.is_empty() {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        read_into(&mut port, &mut input);
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut start = Instant::now();
    let tick_s = f64::from(sim.tick_us()) * 1e-6 / speed;
    let mut ticks = 0u64;
    let mut quiet = 0u32;
    while !stop.load(Ordering::Relaxed) {
        // A host that has gone quiet for half the link timeout (descheduled on a loaded
        // machine, or done) stops the simulated clock until it sends again; the clock then
        // starts from now rather than racing to catch up.
        if quiet >= HOST_QUIET_TICKS {
            while input.is_empty() {
                if stop.load(Ordering::Relaxed) {
                    return Ok(());
                }
                read_into(&mut port, &mut input);
                std::thread::sleep(Duration::from_micros(200));
            }
            start = Instant::now() - Duration::from_secs_f64(ticks as f64 * tick_s);
        }
        let due = start + Duration::from_secs_f64(ticks as f64 * tick_s);
        while Instant::now() < due {
            // However slow the clock, a stop ends the wait for the next tick.
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            read_into(&mut port, &mut input);
            std::thread::sleep(Duration::from_micros(100));
        }
        ticks += 1;
        read_into(&mut port, &mut input);
        quiet = if input.is_empty() { quiet + 1 } else { 0 };
        if faults.deaf_after_ticks.is_some_and(|t| ticks > t) {
            input.clear();
        }
        if faults.restart_after_ticks == Some(ticks) {
            sim = rebuild()?;
            released = false;
        }
        sim.robot_mut().receive(&input, Link::Wired, |reply| {
            out.extend_from_slice(reply.as_bytes());
            out.push(b'\n');
        });
        input.clear();
        let report = if released { sim.step() } else { sim.hold() };
        released |= report.decision.just_armed;
        let mut line = Reply::<MAX_REPLY>::default();
        if let Some(t) = sim.robot_mut().telemetry_due(Channel::Wired) {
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

/// Appends what the host has sent, without waiting.
fn read_into(port: &mut TTYPort, input: &mut Vec<u8>) {
    let mut buf = [0u8; 512];
    // TimedOut: nothing sent; EIO: no slave open (the host has not opened the device yet, or
    // closed it): nothing to read either way.
    if let Ok(n) = port.read(&mut buf) {
        input.extend_from_slice(&buf[..n]);
    }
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
    // A serial port is a character device: a file, a directory or `/dev/null` gets the reason
    // in words, not the terminal layer's "Not a typewriter".
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let meta = std::fs::metadata(path).with_context(|| format!("--port {path}"))?;
        if !meta.file_type().is_char_device() {
            bail!(
                "--port {path} is not a serial device (a file or a directory): give the robot's port, e.g. /dev/ttyACM0, or use --sim"
            );
        }
    }
    serialport::new(path, baud)
        .timeout(Duration::from_millis(20))
        .open()
        .map_err(|e| {
            // ENOTTY: a character device that is no terminal.
            let why = if e.to_string().contains("typewriter") {
                "it is a device but no terminal (a serial port is one; /dev/null is not)"
                    .to_string()
            } else {
                e.to_string()
            };
            anyhow::anyhow!("--port {path}: cannot open it as a serial port: {why}")
        })
}
