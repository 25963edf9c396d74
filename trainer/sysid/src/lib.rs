//! System identification: fit the simulated robot to a log of a real one (`epersist capture`),
//! so the policy is trained and the PID tuned on the robot the user has.
//!
//! From pitch, rate and duty alone, masses and heights enter only in combinations, so what a
//! scale and a ruler give (masses, wheel diameter and spacing) are inputs (`--measured`), and the
//! fit moves what the data identifies: the CoM height given the masses, the motor's stall torque
//! and no-load speed, the dead zone, the latency and the pitch offset. [`NOT_FITTED`] names the
//! rest and why. [`capture`] is the host side of recording such a log.

pub mod capture;
pub mod fit;
pub mod log;
pub mod model;

use anyhow::bail;

use self::fit::{Estimate, Fit, Param};
use self::log::CaptureLog;
use self::model::{FALLEN_DEG, Model, Predictor};

/// What a log of pitch, rate and duty cannot determine, and why (printed with every fit).
pub const NOT_FITTED: [(&str, &str); 7] = [
    (
        "body_mass, pendulum_mass, wheel_mass, wheel_diameter, wheel_spacing",
        "measured inputs (weigh and measure them; --measured): from the dynamics they enter only in combinations",
    ),
    (
        "gear_friction",
        "trades off against motor_no_load_speed: both slow the wheels in proportion to their speed",
    ),
    (
        "accelerometer bias vs floor slope",
        "indistinguishable: both are the one pitch offset",
    ),
    (
        "gyro residual",
        "removed by the firmware's start-up zeroing",
    ),
    ("friction", "the wheels do not slip while balancing"),
    (
        "rotor_inertia, body_width, body_depth, body_height",
        "second-order effects on pitch; left as given",
    ),
    (
        "sim.imu noise densities",
        "left as given: the fit predicts the motion the IMU reads, not its noise",
    ),
];

/// Least balancing a fit needs, s.
pub const MIN_SECONDS: f64 = 10.0;
/// Least share of ticks with the excitation on.
pub const MIN_EXCITED: f64 = 0.25;

/// The log's CSV line of row `i`.
/// The largest pitch rate a log may hold, °/s: the MPU6050's widest full-scale range
/// (`GyroRange::Dps2000`, datasheet table 6.1).
pub const MAX_RATE_DPS: f32 = 2000.0;

fn line_of(i: usize) -> usize {
    i + 3
}

/// The part of `log` a fit can use: up to the first fallen row (a fall before 10 s of balancing
/// is refused, naming its line); refuses a log too short, without excitation, or with too many
/// lost frames, naming the reason.
pub fn usable(log: &CaptureLog, origin: &str) -> anyhow::Result<CaptureLog> {
    if log.rows.is_empty() {
        bail!("{origin} has no frames");
    }
    // A rate the MPU6050 cannot measure (its widest range is ±2000 °/s) is corruption; one such
    // spike would wreck the pitch reconstructed from the rates and leave no usable segment.
    let most = MAX_RATE_DPS;
    if let Some(i) = log.rows.iter().position(|r| r.frame.rate_dps.abs() > most) {
        bail!(
            "{origin}:{}: rate_dps {} is beyond the gyro's widest range (±{most} °/s): the log is corrupt there; capture again, or cut the log before that line",
            line_of(i),
            log.rows[i].frame.rate_dps
        );
    }
    // A frozen or disconnected IMU repeats one sample: nothing in it responds to anything.
    if log.rows.len() > 1
        && log
            .rows
            .iter()
            .all(|r| r.frame.raw == log.rows[0].frame.raw)
    {
        bail!(
            "{origin}: the IMU reads the same sample in every row (a frozen or disconnected sensor): nothing can be fitted from it; check the MPU6050's wiring and capture again"
        );
    }
    let mut out = log.clone();
    if let Some(i) = log
        .rows
        .iter()
        .position(|r| r.frame.pitch_deg.abs() >= FALLEN_DEG)
    {
        out.rows.truncate(i);
        let up = out.seconds();
        if up < MIN_SECONDS {
            bail!(
                "{origin}:{}: the robot fell (pitch {:.1}°) after {up:.1} s of balancing; a fit needs at least {MIN_SECONDS} s: capture a run in which it stays up",
                line_of(i),
                log.rows[i].frame.pitch_deg
            );
        }
    }
    let s = out.seconds();
    if s < MIN_SECONDS {
        bail!("{origin}: {s:.1} s of log; a fit needs at least {MIN_SECONDS} s");
    }
    let lost = out.lost_frames() as f64 / (out.rows.len() as f64 + out.lost_frames() as f64);
    if lost > 0.2 {
        bail!(
            "{origin}: {:.0} % of the frames were lost on the link; capture again (a shorter cable, no hub)",
            lost * 100.0
        );
    }
    let excited = out
        .rows
        .iter()
        .filter(|r| r.frame.excitation != 0.0)
        .count() as f64
        / out.rows.len() as f64;
    if excited < MIN_EXCITED {
        bail!(
            "{origin}: the excitation was on for {:.0} % of the log (at least {:.0} % needed): a robot only balancing keeps its motors near one operating point, so the motor parameters, dead zone and latency cannot be identified from it; capture with excitation (`epersist capture`, which sends EXCITE)",
            excited * 100.0,
            MIN_EXCITED * 100.0
        );
    }
    Ok(out)
}

/// The capture at `path`, checked to be of the loop rate of the robot `cfg` describes and cut to
/// what a fit can use ([`usable`]), and its [`Predictor`] on that robot: what `sysid` and
/// `eval --replay` start from.
pub fn prepare(
    path: &std::path::Path,
    cfg: &epersist_robot::RobotEnvConfig,
) -> anyhow::Result<(CaptureLog, Predictor)> {
    let contract = epersist_robot::loop_config(cfg, epersist_firmware::defaults::SHIPPED_GAINS)
        .map_err(|e| anyhow::anyhow!("the loop contract: {e}"))?;
    let origin = path.display().to_string();
    let log = CaptureLog::load(path)?;
    if log.tick_hz != contract.tick_hz() {
        bail!(
            "{origin} was captured at {} Hz, the simulated robot's loop runs at {} Hz",
            log.tick_hz,
            contract.tick_hz()
        );
    }
    let log = usable(&log, &origin)?;
    let predictor = Predictor::new(&log, &contract, cfg.robot.battery_voltage);
    Ok((log, predictor))
}

/// A `--fit` list: parameter keys and `latency`, comma-separated; `None` = everything.
pub fn parse_fit_list(list: Option<&str>) -> anyhow::Result<(Vec<Param>, bool)> {
    let Some(list) = list else {
        return Ok((Param::ALL.to_vec(), true));
    };
    let (mut params, mut latency) = (Vec::new(), false);
    for k in list.split(',').map(str::trim).filter(|k| !k.is_empty()) {
        if k == "latency" {
            latency = true;
        } else if let Some(p) = Param::from_key(k) {
            if !params.contains(&p) {
                params.push(p);
            }
        } else {
            let known: Vec<&str> = Param::ALL.iter().map(|p| p.key()).collect();
            bail!(
                "--fit: `{k}` is not a fitted parameter (known: {}, latency)",
                known.join(", ")
            );
        }
    }
    if params.is_empty() && !latency {
        bail!("--fit names nothing to fit");
    }
    Ok((params, latency))
}

/// `v` as written in a robot file: floats in their shortest `f32` form (the parameters are
/// `f32`; their `f64` widening prints noise digits).
fn toml_value(v: &toml::Value) -> String {
    match v {
        toml::Value::Float(f) => {
            let s = format!("{}", *f as f32);
            if s.contains(['.', 'e', 'E', 'i', 'n']) {
                s
            } else {
                format!("{s}.0")
            }
        }
        other => other.to_string(),
    }
}

/// The shipped robot file, the template of what `sysid` writes.
const ROBOT_TEMPLATE: &str = include_str!("../../../configs/robot.toml");

/// The `[sim]` / `[sim.robot]` / `[sim.imu]` file for `model` and `imu` (in the shipped file's
/// shape, each value's comment saying where it came from), with the loop's dead-zone
/// compensation set to the robot's dead zone.
pub fn robot_toml(
    model: &Model,
    imu: &epersist_robot::imu::ImuParams,
    fit: &Fit,
    log_name: &str,
    measured: Option<(&str, &[String])>,
) -> anyhow::Result<String> {
    let robot: toml::Table = toml::Table::try_from(&model.params)?;
    let imu_t: toml::Table = toml::Table::try_from(imu)?;
    let fitted = |key: &str| -> Option<&Estimate> {
        fit.estimates.iter().find(|e| {
            e.identified
                && match e.param {
                    Param::ComHeight => key == "body_com_height" || key == "pendulum_height",
                    p => p.key() == key,
                }
        })
    };
    let mut out = format!(
        "# The robot fitted by `epersist sysid` to {log_name}{}.\n# Use it with `epersist train --config`, `eval --config` and `tune-pid --config`.\n",
        measured.map_or(String::new(), |(m, _)| format!(
            ", measured values from {m}"
        ))
    );
    let lat_note = if fit.latency_costs.len() > 1 {
        "fitted"
    } else {
        "given"
    };
    out.push_str(&format!(
        "\n[sim]\nlatency_ticks = {}  # control ticks from command to motor ({lat_note})\n",
        model.latency
    ));
    // The firmware lifts every non-zero command over the dead zone it was built for; built for
    // the defaults' 0.2 on a robot whose motors need 0.3, its small commands do not turn the
    // wheels and the command-driven speed estimator runs away from them.
    out.push_str(&format!(
        "# The firmware's dead-zone compensation, a loop value: `train`, `tune-pid` and `capture --sim`\n# build the loop with it; `eval --config` simulates the robot and leaves the loop to the\n# controllers.\ndead_zone_compensation = {}  # duty, motor_dead_zone below\n",
        toml_value(&toml::Value::Float(f64::from(model.params.motor_dead_zone)))
    ));
    if let Some(e) = fit
        .estimates
        .iter()
        .find(|e| e.param == Param::PitchOffset && e.identified)
    {
        out.push_str(&format!(
            "# Pitch offset (logged − true): {:.3}° ± {:.3}°, the IMU's bias or mounting (or a sloped\n# floor). Not a simulator value: training draws such a bias per episode\n# (sim.imu.accel_residual_std). On this robot `PITCH {:.2}` makes the cascade hold true upright.\n",
            e.value, e.sigma, e.value
        ));
    }
    let mut section = "";
    for line in ROBOT_TEMPLATE.lines() {
        let t = line.trim();
        if t.starts_with('#') && section.is_empty() {
            continue;
        }
        if t.starts_with('[') {
            section = t;
            if !out.ends_with("\n\n") {
                out.push('\n');
            }
            out.push_str(line);
            out.push('\n');
            continue;
        }
        let Some((key, rest)) = t.split_once('=') else {
            out.push_str(line);
            out.push('\n');
            continue;
        };
        let key = key.trim();
        let table = if section == "[sim.imu]" {
            &imu_t
        } else {
            &robot
        };
        let Some(v) = table.get(key) else {
            bail!("the robot template's key `{key}` is not a parameter");
        };
        let comment = rest.split_once('#').map_or("", |(_, c)| c.trim());
        let note = match fitted(key) {
            Some(e) => format!(
                "fitted: {} ± {:.1} %",
                match e.param {
                    Param::ComHeight => "CoM heights scaled together".to_string(),
                    _ => "this value".to_string(),
                },
                100.0 * e.sigma / e.value.abs().max(1e-12)
            ),
            None => match measured {
                Some((file, keys)) if section == "[sim.robot]" && keys.iter().any(|k| k == key) => {
                    format!("measured ({file})")
                }
                _ => comment.to_string(),
            },
        };
        out.push_str(&format!("{key} = {}  # {note}\n", toml_value(v)));
    }
    Ok(out)
}
