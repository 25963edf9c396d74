//! `epersist sysid`: fit the simulated robot to a captured log and write it as a robot file.

use std::path::PathBuf;

use anyhow::{Context, bail};

use epersist_config::train::{EnvName, resolve_text};
use epersist_sysid::fit::{self, Fit, Param};
use epersist_sysid::model::{HORIZON, Model};
use epersist_sysid::{self as sysid, NOT_FITTED};

/// Arguments of `epersist sysid`.
#[derive(Debug, Clone, clap::Args)]
pub struct SysidArgs {
    /// The log (`epersist capture --out`).
    pub log: PathBuf,
    /// What a scale and a ruler gave: a file with a `[sim.robot]` section (masses, wheel
    /// diameter, spacing, CoM height if you balanced the body on an edge); keys left out keep
    /// the defaults, which then stand as measured.
    #[arg(long, value_name = "FILE")]
    pub measured: Option<PathBuf>,
    /// What to fit, comma-separated (default: all): com_height, motor_stall_torque,
    /// motor_no_load_speed, motor_dead_zone, pitch_offset, latency.
    #[arg(long, value_name = "KEY,…")]
    pub fit: Option<String>,
    /// Largest latency tried, control ticks.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(0..=epersist_sysid::model::MAX_LATENCY as i64))]
    pub max_latency: u32,
    /// Where to write the fitted robot (`[sim]`, `[sim.robot]`, `[sim.imu]`); an existing file
    /// is not overwritten.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

/// What `sysid` found and wrote.
#[derive(Debug, Clone)]
pub struct SysidReport {
    /// The fit.
    pub fit: Fit,
    /// The model it started from.
    pub start: Model,
}

/// Runs `epersist sysid`.
pub fn sysid(args: &SysidArgs) -> anyhow::Result<SysidReport> {
    super::check_new_file(&args.out, COMMAND, WHAT)?;
    let (params, fit_latency) = sysid::parse_fit_list(args.fit.as_deref())?;
    // The measured file is read once: its keys are also what the written file marks as measured.
    let measured = match &args.measured {
        Some(p) => Some((
            epersist_checkpoint::atomic::read_text(p)
                .with_context(|| format!("reading {}", p.display()))?,
            p.display().to_string(),
        )),
        None => None,
    };
    let cfg = resolve_text(
        measured
            .as_ref()
            .map(|(text, name)| (text.as_str(), name.as_str())),
        &[],
        Some(EnvName::Twsbr),
        EnvName::Twsbr,
    )?;
    // It resolved, so it parses.
    let measured_sim = measured
        .as_ref()
        .and_then(|(text, _)| text.parse::<toml::Table>().ok())
        .and_then(|t| t.get("sim").cloned());
    let measured_keys: Vec<String> = measured_sim
        .as_ref()
        .and_then(|s| s.get("robot"))
        .and_then(|r| r.as_table())
        .map(|r| r.keys().cloned().collect())
        .unwrap_or_default();
    if let Some((_, name)) = &measured
        && measured_sim
            .as_ref()
            .is_some_and(|s| s.get("dead_zone_compensation").is_some())
    {
        println!(
            "note: {name}'s dead_zone_compensation is not carried over: the file written compensates the dead zone it writes"
        );
    }
    let origin = args.log.display().to_string();
    let (log, predictor) = sysid::prepare(&args.log, &cfg.sim)?;
    super::ensure_out_dir(&args.out, COMMAND)?;
    let start = Model {
        params: cfg.sim.robot.clone(),
        latency: cfg.sim.latency_ticks,
        pitch_offset: 0.0,
    };
    let latencies = if fit_latency {
        0..=args.max_latency
    } else {
        start.latency..=start.latency
    };
    println!(
        "sysid: {origin}: {:.1} s at {} Hz, {} frames lost, {} segments of {HORIZON} ticks",
        log.seconds(),
        log.tick_hz,
        log.lost_frames(),
        predictor.segments()
    );
    let t0 = std::time::Instant::now();
    let fit = fit::fit(&predictor, &start, &params, latencies)?;
    println!(
        "  {} fitted, {} held out (the log's last 20 %); {} model runs in {:.1} s",
        fit.segments.0,
        fit.segments.1,
        fit.evaluations,
        t0.elapsed().as_secs_f64()
    );
    print_report(&fit, fit_latency);
    // A log that determines nothing it was asked to fit has no robot to write.
    if !fit.estimates.is_empty() && fit.estimates.iter().all(|e| !e.identified) {
        anyhow::bail!(
            "{origin} determines none of the fitted parameters (every σ above its limit): nothing written; capture again with the excitation on and the IMU working"
        );
    }
    let text = sysid::robot_toml(
        &fit.model,
        &cfg.sim.imu,
        &fit,
        &origin,
        args.measured
            .as_ref()
            .map(|p| (p.to_str().unwrap_or("--measured"), measured_keys.as_slice())),
    )?;
    // The file must load as a configuration, giving exactly the fitted robot, before it is
    // written.
    let check = resolve_text(
        Some((&text, "the fitted robot")),
        &[],
        Some(EnvName::Twsbr),
        EnvName::Twsbr,
    )?;
    if check.sim.robot != fit.model.params
        || check.sim.latency_ticks != fit.model.latency
        || check.sim.dead_zone_compensation != fit.model.params.motor_dead_zone
    {
        bail!(
            "the robot file written does not read back as the fitted robot (a bug: please report it)"
        );
    }
    // `ensure_out_dir` made its directory before the fit.
    epersist_checkpoint::atomic::write_new_atomic(&args.out, text.as_bytes())
        .map_err(|e| super::no_clobber_error(&args.out, e, COMMAND, WHAT))?;
    println!("wrote {}", args.out.display());
    Ok(SysidReport { fit, start })
}

fn print_report(fit: &Fit, fit_latency: bool) {
    if fit_latency {
        let mut costs = fit.latency_costs.clone();
        costs.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (best, c0) = costs[0];
        let next = costs.get(1).map_or(f64::INFINITY, |c| c.1);
        println!(
            "  latency: {best} ticks (fit cost {c0:.3e}; the next best, {} ticks, costs {:.1}×)",
            costs.get(1).map_or(0, |c| c.0),
            next / c0
        );
    } else {
        println!(
            "  latency: {} ticks (given, not fitted; fit cost {:.3e})",
            fit.model.latency,
            fit.latency_costs.first().map_or(f64::NAN, |c| c.1)
        );
    }
    for e in fit.estimates.iter().filter(|e| e.identified) {
        println!(
            "  {:<20} {:>9.4} {:<5} (start {:.4}) ± {:.4}{}",
            e.param.key(),
            e.value,
            e.param.unit(),
            e.start,
            e.sigma,
            if e.param == Param::PitchOffset {
                String::new()
            } else {
                format!(
                    " ({:.1} %: {:.1} % statistical, {:.0} % the model's own)",
                    100.0 * e.sigma / e.value.abs(),
                    100.0 * e.sigma_stat / e.value.abs(),
                    100.0 * e.param.model_error()
                )
            }
        );
    }
    let unidentified: Vec<_> = fit.estimates.iter().filter(|e| !e.identified).collect();
    if !unidentified.is_empty() {
        println!("  not identified by this log (left at their start values):");
        for e in unidentified {
            println!(
                "    {:<18} σ {:.3} {} of {:.4}: the log does not determine it",
                e.param.key(),
                e.sigma,
                e.param.unit(),
                e.value
            );
        }
    }
    println!("  not fitted:");
    for (what, why) in NOT_FITTED {
        println!("    {what}: {why}");
    }
    println!(
        "  held-out rate prediction error (RMS over {} segments): {:.4} rad/s before, {:.4} rad/s after",
        fit.segments.1, fit.held_out_before, fit.held_out_after
    );
}

/// How the no-overwrite refusal names this command and its output.
const COMMAND: &str = "sysid";
const WHAT: &str = "robot file";
