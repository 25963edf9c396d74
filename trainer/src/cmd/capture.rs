//! `epersist capture`: record the robot (or the simulated one) for `sysid`.

use std::path::PathBuf;

use anyhow::bail;

use epersist_config::train::{EnvName, resolve};
use epersist_sysid::capture::sim_port::{self, SimPort};
use epersist_sysid::capture::{CapturePlan, Captured, capture};

/// Arguments of `epersist capture`.
#[derive(Debug, Clone, clap::Args)]
#[command(group = clap::ArgGroup::new("source").required(true).args(["port", "sim"]))]
pub struct CaptureArgs {
    /// The robot's USB serial device, e.g. /dev/ttyACM0.
    #[arg(long, value_name = "DEVICE")]
    pub port: Option<String>,
    /// Record the simulated robot instead, through a pseudo-terminal and the same code (on the
    /// simulator's 1 ms reference physics, whatever a configuration's `sim.physics` says).
    #[arg(long)]
    pub sim: bool,
    /// The simulated robot's parameters: `sim.robot.KEY=VALUE`, `sim.imu.KEY=VALUE` or
    /// `sim.latency_ticks=N` (with `--sim`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// A robot file for the simulated robot (with `--sim`), e.g. one `sysid` wrote.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// How many times faster than real time the simulated robot runs (with `--sim`; at most
    /// `sim_port::MAX_SPEED`).
    #[arg(long, default_value_t = 10.0)]
    pub sim_speed: f64,
    /// Seed of the simulated robot's IMU unit (its biases; with `--sim`).
    #[arg(long, default_value_t = 1)]
    pub sim_seed: u64,
    /// Seconds to record, excitation on.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// Excitation amplitude (controller output, at most 0.3).
    #[arg(long, default_value_t = 0.15)]
    pub amplitude: f32,
    /// Excitation seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u32,
    /// Serial baud rate (a USB CDC device ignores it).
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// Where to write the log (CSV); an existing file is not overwritten.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

/// Runs `epersist capture`.
pub fn run(args: &CaptureArgs) -> anyhow::Result<Captured> {
    super::check_new_file(&args.out, COMMAND, WHAT)?;
    // A recording cannot be repeated for free: a directory it cannot be written to is found
    // before the robot moves.
    super::ensure_out_dir(&args.out, COMMAND)?;
    if !args.sim && (!args.sets.is_empty() || args.config.is_some()) {
        bail!("--set and --config describe the simulated robot: use them with --sim");
    }
    for s in &args.sets {
        let key = s.split_once('=').map_or(s.as_str(), |(k, _)| k.trim());
        if !epersist_config::train::is_robot_key(key) {
            bail!("--set {s}: capture --sim takes sim.robot.*, sim.imu.* and sim.latency_ticks");
        }
    }
    let mut cfg = resolve(
        args.config.as_deref(),
        &args.sets,
        Some(EnvName::Twsbr),
        EnvName::Twsbr,
    )?;
    // The simulated robot is exactly the configured one: no per-episode draws.
    cfg.sim.randomize.enabled = false;
    let contract =
        epersist_robot::loop_config(&cfg.sim, epersist_firmware::defaults::SHIPPED_GAINS)
            .map_err(|e| anyhow::anyhow!("the loop contract: {e}"))?;
    let plan = CapturePlan {
        seconds: args.seconds,
        amplitude: args.amplitude,
        seed: args.seed,
        tick_hz: contract.tick_hz(),
        arm_timeout_s: 30.0,
        link_timeout_ticks: contract.safety.command_timeout_ticks,
    };
    let sim = if args.sim {
        Some(SimPort::spawn(&cfg.sim, args.sim_seed, args.sim_speed)?)
    } else {
        None
    };
    let path = match (&sim, &args.port) {
        (Some(s), _) => s.path().to_string(),
        (None, Some(p)) => p.clone(),
        (None, None) => bail!("--port or --sim"),
    };
    println!(
        "capture: {} on {path}: {} s, excitation ±{} (seed {})",
        if args.sim {
            "the simulated robot"
        } else {
            "the robot"
        },
        args.seconds,
        args.amplitude,
        args.seed
    );
    let simulated = sim.is_some();
    let mut port = sim_port::open(&path, args.baud)?;
    let captured = capture(port.as_mut(), &plan, |m| println!("  {m}"))?;
    drop(port);
    if let Some(s) = sim {
        s.finish()?;
    }
    let log = &captured.log;
    // The tick rate written is the loop contract's; a real robot's frames tell its own.
    if !simulated
        && let (Some(a), Some(b)) = (log.rows.first(), log.rows.last())
        && b.host_s - a.host_s > 1.0
    {
        let rate = f64::from(b.frame.tick - a.frame.tick) / (b.host_s - a.host_s);
        if (rate / f64::from(plan.tick_hz) - 1.0).abs() > 0.1 {
            bail!(
                "the robot ticked at {rate:.0} Hz by the host's clock, the loop contract says {} Hz: its firmware was built with another contract (nothing written)",
                plan.tick_hz
            );
        }
    }
    println!(
        "  {} frames over {:.1} s of robot time, {} lost (tick gaps), {} garbled lines",
        log.rows.len(),
        log.seconds(),
        log.lost_frames(),
        captured.garbled
    );
    let csv = log.to_csv();
    match epersist_checkpoint::atomic::write_new_atomic(&args.out, csv.as_bytes()) {
        Ok(()) => {}
        // A file appeared at --out while recording: the recording is kept beside it.
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            let kept = (1..100)
                .map(|k| std::path::PathBuf::from(format!("{}.{k}", args.out.display())))
                .find(|p| epersist_checkpoint::atomic::write_new_atomic(p, csv.as_bytes()).is_ok());
            return Err(match kept {
                Some(p) => anyhow::anyhow!(
                    "{} appeared while capturing and is left as it is; the log was written to {} instead",
                    args.out.display(),
                    p.display()
                ),
                None => super::exists_error(&args.out, COMMAND, WHAT),
            });
        }
        Err(e) => return Err(super::no_clobber_error(&args.out, e, COMMAND, WHAT)),
    }
    println!("wrote {}", args.out.display());
    Ok(captured)
}

/// How the no-overwrite refusal names this command and its output.
const COMMAND: &str = "capture";
const WHAT: &str = "log";
