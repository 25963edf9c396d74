//! `epersist eval`: controllers on the same fresh, seeded, randomised episodes, with the paper's
//! comparison metrics, a table, CSV and the Fig. 6 plots.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, bail};
use serde::Serialize;

use crate::plot::{self, Panel, Series, Style};
use epersist_config::train::{EnvName, TrainConfig};
use epersist_control::controllers::{ControlConfig, ControllerFactory, ControllerSpec, factory};
use epersist_evaluation::envs::{Scenario, SimEnv, WithEnv, with_env_loop};
use epersist_evaluation::episode_table::{self, EpisodeTable};
use epersist_evaluation::episodes::{
    EpisodeResult, EpisodeSpec, EvalSummary, Keep, run_controlled,
};
use epersist_evaluation::metrics::{EpisodeMetrics, MetricsSummary, SETTLING_BAND_DEG, Trace};
use epersist_evaluation::paths::PathSummary;

/// Evaluation seeds start here (plus `seed·10000`), disjoint from training seeds (`seed + i`) and
/// from the seeds that selected the `best` checkpoint ([`epersist_config::train::EVAL_SEED_OFFSET`]).
pub const FRESH_SEED_OFFSET: u64 = 2_000_000;

/// Arguments of `epersist eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// `pid` (shipped cascade), `pid:paper` (the paper's gains), `lqr`, or a checkpoint file;
    /// repeatable, all run on the same episodes.
    #[arg(long = "controller", required_unless_present = "replay")]
    pub controllers: Vec<String>,
    /// Episodes per controller.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub episodes: u32,
    /// Seed of the episode set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// How episodes start and what disturbs them (default: the environment's own resets, which
    /// for the robot are the training distribution, ±10°).
    #[arg(long, value_enum)]
    pub scenario: Option<Scenario>,
    /// Environment when no checkpoint names one (default twsbr).
    #[arg(long, value_enum)]
    pub env: Option<EnvName>,
    /// Control file with PID gains and LQR weights (default: the shipped ones). Without a
    /// checkpoint among the controllers, one written by `tune-pid` runs them on the loop it
    /// records (`[tuned_on]`: the dead-zone compensation and speed estimator tuned on).
    #[arg(long, value_name = "FILE")]
    pub control: Option<PathBuf>,
    /// Episode length in seconds (robot envs; default: the training config's).
    #[arg(long)]
    pub duration: Option<f32>,
    /// Simulate another robot than the controllers were made for: `sim.robot.KEY=VALUE`,
    /// `sim.imu.KEY=VALUE` or `sim.latency_ticks=N` (repeatable), over the first checkpoint's
    /// robot (or `--config`'s). The firmware loop (the PID's speed estimator included) stays
    /// the controllers' (the first checkpoint's, a tuned `--control` file's, else the defaults'),
    /// the LQR design that of the nominal robot.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Every episode on the one nominal robot (with `--set`'s changes): no randomisation of its
    /// parameters or latency; the IMU's noise stays, as a real sensor's does.
    #[arg(long)]
    pub nominal: bool,
    /// Replay a captured log (`epersist capture`) on the simulated robot (defaults, or
    /// `--config`/`--set`) instead: each 120 ms segment predicted from its measured start, the
    /// predicted and logged pitch overlaid in `--plot DIR` (default runs/replay) as
    /// replay.png/svg.
    #[arg(long, value_name = "LOG", conflicts_with = "controllers")]
    pub replay: Option<PathBuf>,
    /// Plot the replay from this second of the log on (a long log's segments are dense).
    #[arg(long, value_name = "SECONDS")]
    pub from: Option<f64>,
    /// Plot the replay up to this second of the log.
    #[arg(long, value_name = "SECONDS")]
    pub to: Option<f64>,
    /// Simulate the robot of a robot file (`configs/robot.toml`'s shape, e.g. what `sysid`
    /// wrote): the robot its values make, the keys it leaves out at their defaults (as `train
    /// --config` reads it), whichever controllers run on it (its loop's dead-zone compensation
    /// is the controllers' business: noted if theirs differs; the episodes' randomisation
    /// around it stays the first checkpoint's training setting); `--set`s after it win.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Also write the per-controller metrics as CSV.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Also write every episode's measures as CSV, one row per controller and episode: what
    /// `epersist compare` tests differences on.
    #[arg(long, value_name = "FILE")]
    pub episodes_csv: Option<PathBuf>,
    /// Write the paper's Fig. 6 (pitch and position over time, controllers overlaid) as PNG and
    /// SVG into DIR, with the traces as CSV; on `square` and `eight` also `path.png`/`.svg`, the
    /// top view of the path and each controller's true and estimated trajectory.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Which episode (index into the set) the plot shows.
    #[arg(long, default_value_t = 0)]
    pub plot_episode: u32,
    /// Print one JSON object on the last line.
    #[arg(long)]
    pub json: bool,
}

impl EvalArgs {
    /// The command line's defaults for `controllers` (for library users and tests).
    pub fn new(controllers: &[&str]) -> Self {
        Self {
            controllers: controllers.iter().map(|s| s.to_string()).collect(),
            episodes: 50,
            seed: 0,
            scenario: None,
            env: None,
            control: None,
            duration: None,
            sets: Vec::new(),
            nominal: false,
            config: None,
            replay: None,
            from: None,
            to: None,
            csv: None,
            episodes_csv: None,
            plot: None,
            plot_episode: 0,
            json: false,
        }
    }
}

/// One controller's results.
#[derive(Debug, Clone, Serialize)]
pub struct ControllerReport {
    /// The controller as given on the command line.
    pub name: String,
    /// Fraction of episodes upright to the end.
    pub success_rate: f64,
    /// Mean episode return.
    pub mean_return: f64,
    /// Largest possible episode return.
    pub max_return: Option<f64>,
    /// `mean_return / max_return`.
    pub normalized_score: Option<f64>,
    /// Mean distance from the start at the episode end, m.
    pub drift_m: f64,
    /// Largest distance from the start at an episode end, m.
    pub max_drift_m: f64,
    /// Mean episode length in steps.
    pub mean_len: f64,
    /// Settling, overshoot, oscillation, distance, effort, smoothness (see `metrics`).
    #[serde(flatten)]
    pub metrics: MetricsSummary,
    /// How the path was followed (the path scenarios only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<PathSummary>,
}

/// The whole evaluation, as printed with `--json`.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Episodes per controller.
    pub episodes: u32,
    /// The seed of the episode set.
    pub seed: u64,
    /// The environment.
    pub env: EnvName,
    /// The scenario (None: the environment's own resets).
    pub scenario: Option<Scenario>,
    /// |pitch| band that counts as settled, degrees.
    pub settling_band_deg: f64,
    /// Per controller.
    pub controllers: Vec<ControllerReport>,
}

/// Episodes of every controller on one environment.
struct Episodes<'a> {
    factories: &'a [ControllerFactory],
    spec: EpisodeSpec<'a>,
}

impl WithEnv for Episodes<'_> {
    type Output = (Vec<Vec<EpisodeResult>>, Option<f64>);
    fn run<E: SimEnv, F: Fn() -> E + Sync>(self, make: F) -> anyhow::Result<Self::Output> {
        let max = make().max_episode_return().map(f64::from);
        let mut all = Vec::new();
        for f in self.factories {
            all.push(run_controlled(&make, f, self.spec)?);
        }
        Ok((all, max))
    }
}

/// The environment and configuration the controllers run on: the first checkpoint's, else the
/// defaults of `--env`. Every controller of one evaluation runs on that configuration's loop
/// contract (without a checkpoint, a PID's tuned control file may bring its own), so
/// checkpoints made for different contracts (e.g. one trained on a fitted robot, whose speed
/// estimator is that robot's) are refused: each must be evaluated on its own.
fn environment(
    args: &EvalArgs,
    specs: &[ControllerSpec],
) -> anyhow::Result<(EnvName, TrainConfig)> {
    let contract = |cfg: &TrainConfig| {
        cfg.env
            .is_robot()
            .then(|| {
                epersist_robot::loop_config(&cfg.sim, epersist_firmware::defaults::SHIPPED_GAINS)
                    .ok()
            })
            .flatten()
    };
    let mut first: Option<(String, usize, TrainConfig)> = None;
    for spec in specs {
        let ControllerSpec::Checkpoint {
            path,
            checkpoint: ck,
        } = spec
        else {
            continue;
        };
        let cfg = TrainConfig::of_checkpoint(ck, path)?;
        let key = (ck.meta.env.name.clone(), ck.meta.env.obs_dim);
        match &first {
            None => first = Some((key.0, key.1, cfg)),
            Some((name, dim, _)) if (name, dim) != (&key.0, &key.1) => bail!(
                "{} was trained on `{}` ({} observations) but the first checkpoint on `{name}` ({dim}); compare controllers of one environment",
                path.display(),
                key.0,
                key.1,
            ),
            Some((_, _, first_cfg)) if contract(first_cfg) != contract(&cfg) => bail!(
                "{} was made for another loop contract than the first checkpoint (another robot's speed estimator, dead-zone compensation or timing): every controller of one evaluation runs on the first's, so evaluate it in a call of its own (with the same --config to compare on one robot)",
                path.display()
            ),
            Some(_) => {}
        }
    }
    match first {
        Some((_, _, cfg)) => {
            if let Some(e) = args.env
                && e != cfg.env
            {
                bail!(
                    "--env {} but the checkpoints were trained on {}",
                    e.as_str(),
                    cfg.env.as_str()
                );
            }
            Ok((cfg.env, cfg))
        }
        None => {
            let env = args.env.unwrap_or(EnvName::Twsbr);
            Ok((env, TrainConfig::defaults_for(env)))
        }
    }
}

/// The simulated robot's changes (the `--config` robot file's values, then the `--set`s), with
/// the loop compensation the file names; the file is read once.
fn robot_changes(args: &EvalArgs) -> anyhow::Result<epersist_config::train::RobotFile> {
    let mut changes = match &args.config {
        Some(p) => epersist_config::train::robot_file(p)?,
        None => epersist_config::train::RobotFile {
            sets: Vec::new(),
            dead_zone_compensation: None,
        },
    };
    changes.sets.extend(args.sets.iter().cloned());
    Ok(changes)
}

/// A value error about a key that `--config`'s file set (and no `--set` after it), named with
/// the file: the key alone does not say which of the two to mend.
fn blame_robot_file(
    e: epersist_config::train::ConfigError,
    args: &EvalArgs,
    sets: &[String],
) -> anyhow::Error {
    let key_of = |s: &String| s.split('=').next().unwrap_or_default().trim().to_string();
    let from_file = &sets[..sets.len().saturating_sub(args.sets.len())];
    match (&args.config, e.key()) {
        (Some(path), Some(k))
            if from_file.iter().any(|s| key_of(s) == k)
                && !args.sets.iter().any(|s| key_of(s) == k) =>
        {
            anyhow::anyhow!("{}: {e}", path.display())
        }
        _ => e.into(),
    }
}

/// A note when `--config`'s robot file names a loop (the dead-zone compensation `sysid` writes
/// for it) other than the one the controllers run on, which compensates `running`: the
/// controllers bring their loop (a checkpoint's, a tuned control file's, else the defaults').
fn loop_note(args: &EvalArgs, named: Option<f32>, running: f32) -> Option<String> {
    let path = args.config.as_ref()?;
    named.filter(|&c| c != running).map(|c| {
        format!(
            "note: {} names a loop compensating a dead zone of {c} (`sysid` writes the dead zone it fits there); the controllers evaluated run on their own loop, which compensates {running}. A checkpoint trained on that file, listed first, or (without a checkpoint) a PID's control file tuned on it (tune-pid --config) brings its loop.",
            path.display(),
        )
    })
}

/// What `eval --replay` found.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// RMS of predicted − reconstructed pitch over every predicted tick, degrees.
    pub rms_deg: f64,
    /// The same over the plotted window (`--from`/`--to`), degrees.
    pub window_rms_deg: f64,
    /// Segments replayed.
    pub segments: usize,
    /// The plot files.
    pub files: Vec<PathBuf>,
}

/// `eval --replay`: the log's pitch against the simulated robot's prediction of it.
pub fn replay(args: &EvalArgs, log_path: &std::path::Path) -> anyhow::Result<ReplayReport> {
    let dir = args
        .plot
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs/replay"));
    // A foreign `replay.png` there is refused before the replay runs.
    plot::check_replaceable(&dir, &["replay.png".into(), "replay.svg".into()])?;
    // What evaluates controllers means nothing to a replay: refused rather than ignored.
    for (given, flag) in [
        (!args.controllers.is_empty(), "--controller"),
        (args.control.is_some(), "--control"),
        (args.scenario.is_some(), "--scenario"),
        (args.duration.is_some(), "--duration"),
        (args.csv.is_some(), "--csv"),
        (args.episodes_csv.is_some(), "--episodes-csv"),
        (args.json, "--json"),
        (args.nominal, "--nominal"),
    ] {
        if given {
            bail!(
                "{flag} evaluates controllers; --replay replays a log on the simulated robot and takes --config, --set, --plot, --from and --to"
            );
        }
    }
    let sets = robot_changes(args)?.sets;
    let cfg = epersist_config::train::apply_sets(
        &TrainConfig::defaults_for(EnvName::Twsbr),
        &sets,
        &epersist_config::train::ROBOT_KEYS,
    )
    .map_err(|e| blame_robot_file(e, args, &sets))?;
    let origin = log_path.display().to_string();
    let (_, predictor) = epersist_sysid::prepare(log_path, &cfg.sim)?;
    let model = epersist_sysid::model::Model {
        params: cfg.sim.robot.clone(),
        latency: cfg.sim.latency_ticks,
        pitch_offset: 0.0,
    };
    let points = predictor
        .replay(&model)
        .context("the simulated robot's parameters are not a robot")?;
    let end = points.iter().flatten().map(|p| p.0).fold(0.0, f64::max);
    let (from, to) = (args.from.unwrap_or(0.0), args.to.unwrap_or(end));
    if !(from.is_finite() && to.is_finite() && from >= 0.0 && from < to && from < end) {
        // `--to` left out is the log's end, printed as the log's length is.
        let to = args
            .to
            .map_or(format!("(the end, {end:.1})"), |t| t.to_string());
        bail!(
            "--from {from} --to {to} is not a window of the log's {end:.1} s (0 ≤ from < to, from before the end)"
        );
    }
    let (mut logged, mut predicted) = (Vec::new(), Vec::new());
    let (mut sq, mut n, mut window_sq, mut window_n) = (0.0, 0usize, 0.0, 0usize);
    for p in points.iter().flatten() {
        let e2 = (p.2 - p.1).powi(2);
        sq += e2;
        n += 1;
        if (from..=to).contains(&p.0) {
            logged.push((p.0, p.1));
            predicted.push((p.0, p.2));
            window_sq += e2;
            window_n += 1;
        }
    }
    if window_n == 0 {
        bail!("--from {from} --to {to} holds no predicted tick of the log: widen the window");
    }
    let rms_deg = (sq / n.max(1) as f64).sqrt();
    let window_rms_deg = (window_sq / window_n.max(1) as f64).sqrt();
    let panel = Panel {
        title: format!(
            "{origin}: pitch and the simulated robot's {:.0} ms predictions",
            epersist_sysid::model::HORIZON as f64 * f64::from(cfg.sim.control_dt) * 1e3
        ),
        x_label: "time (s)".into(),
        y_label: "pitch (°)".into(),
        series: vec![
            Series {
                label: "reconstructed from the log".into(),
                points: logged,
                style: Style::Line,
            },
            Series {
                label: format!("simulated (RMS error {window_rms_deg:.3}°)"),
                points: predicted,
                style: Style::Line,
            },
        ],
    };
    let [png, svg] = plot::write(&dir, "replay", &[panel])?;
    let window = if args.from.is_some() || args.to.is_some() {
        format!(" ({window_rms_deg:.3}° from {from} s to {to} s, plotted)")
    } else {
        String::new()
    };
    println!(
        "replay: {} segments of {origin}, predicted − reconstructed pitch RMS {rms_deg:.3}°{window}; wrote {} and {}",
        predictor.segments(),
        png.display(),
        svg.display()
    );
    Ok(ReplayReport {
        rms_deg,
        window_rms_deg,
        segments: predictor.segments(),
        files: vec![png, svg],
    })
}

/// Runs the evaluation and prints the table (and the JSON line with `--json`).
pub fn eval(args: &EvalArgs) -> anyhow::Result<EvalReport> {
    if args.from.is_some() || args.to.is_some() {
        bail!(
            "--from and --to window the plot of a --replay; evaluating controllers has no window"
        );
    }
    let specs = args
        .controllers
        .iter()
        .map(|s| ControllerSpec::parse(s))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let control = match &args.control {
        Some(p) => ControlConfig::load(p)?,
        None => ControlConfig::default(),
    };
    let outputs = [("--csv", &args.csv), ("--episodes-csv", &args.episodes_csv)];
    for spec in &specs {
        for (flag, out) in outputs {
            if let ControllerSpec::Checkpoint { path, .. } = spec
                && let Some(out) = out
                && crate::cmd::export::same_file(out, path)
            {
                bail!(
                    "{flag} {} is the checkpoint being evaluated: it would be overwritten",
                    out.display()
                );
            }
        }
    }
    if let (Some(a), Some(b)) = (&args.csv, &args.episodes_csv)
        && same_target(a, b)
    {
        bail!(
            "--csv and --episodes-csv are both {}: one would overwrite the other",
            a.display()
        );
    }
    if let Some(dir) = &args.plot {
        // A foreign file of those names is refused before the episodes run.
        plot::check_replaceable(dir, &plot_files(args.scenario))?;
        for (flag, out) in outputs {
            for name in plot_files(args.scenario) {
                if let Some(out) = out
                    && same_target(out, &dir.join(&name))
                {
                    bail!(
                        "{flag} {} is one of --plot's files ({name}): one would overwrite the other",
                        out.display()
                    );
                }
            }
        }
    }
    if let Some(out) = &args.csv {
        check_csv_replaceable(out)?;
        crate::cmd::ensure_out_dir(out, "eval --csv")?;
    }
    if let Some(out) = &args.episodes_csv {
        check_table_replaceable(out)?;
        crate::cmd::ensure_out_dir(out, TABLE_COMMAND)?;
    }
    if args.episodes_csv.is_some() {
        let names: Vec<String> = specs.iter().map(|s| s.name()).collect();
        episode_table::check_names(names.iter().map(String::as_str)).context("--episodes-csv")?;
    }
    let (env, mut cfg) = environment(args, &specs)?;
    if args.nominal {
        if !env.is_robot() {
            bail!("--nominal is the robot environments' (twsbr, wheeled) nominal robot");
        }
        cfg.sim.randomize.enabled = false;
    }
    if let Some(d) = args.duration {
        cfg.sim.episode_seconds = d;
    }
    if let Some(sc) = args.scenario {
        cfg.sim.episode_seconds =
            scenario_seconds(sc, cfg.sim.episode_seconds, args.duration.is_some())?;
    }
    if let Some(why) = args
        .scenario
        .and_then(|sc| sc.ends_too_soon(cfg.sim.episode_seconds))
    {
        bail!("{why}: give a longer --duration");
    }
    cfg.validate().context("--duration")?;
    if args.plot_episode >= args.episodes {
        bail!(
            "--plot-episode {} is not one of the {} episodes",
            args.plot_episode,
            args.episodes
        );
    }
    let is_robot = env.is_robot();
    // The simulated robot may differ from the nominal one the controllers and the loop were
    // made for.
    let changes = robot_changes(args)?;
    let sets = &changes.sets;
    let (actual, contract) = if sets.is_empty() && args.config.is_none() {
        (cfg.sim.clone(), None)
    } else {
        if !is_robot {
            bail!("--config and --set change the simulated robot: they need a robot environment");
        }
        // A robot file means one robot whichever controllers run on it: the keys it leaves
        // out keep their defaults, as `train --config` reads it, not the values of the robot
        // the first checkpoint was trained on (a fit's, say); `--set`s alone change that one.
        // How episodes draw around it (randomisation, physics, start and fall limits) stays
        // the first checkpoint's training setting, as without a robot file.
        let mut base = cfg.clone();
        if args.config.is_some() {
            let defaults = TrainConfig::defaults_for(env).sim;
            base.sim.robot = defaults.robot;
            base.sim.imu = defaults.imu;
            base.sim.latency_ticks = defaults.latency_ticks;
        }
        let changed =
            epersist_config::train::apply_sets(&base, sets, &epersist_config::train::ROBOT_KEYS)
                .map_err(|e| blame_robot_file(e, args, sets))?;
        let nominal = epersist_robot::loop_config(&cfg.sim, control.pid.gains())?;
        (changed.sim, Some(nominal))
    };
    // Without a checkpoint to bring its loop, a control file's PID runs on the loop its gains
    // were tuned on: what `tune-pid --config` made them for.
    let has_pid = specs.iter().any(|s| matches!(s, ControllerSpec::Pid));
    let tuned_loop = control.tuned_on.filter(|_| {
        is_robot
            && has_pid
            && !specs
                .iter()
                .any(|s| matches!(s, ControllerSpec::Checkpoint { .. }))
    });
    let contract = match (tuned_loop, &args.control) {
        (Some(t), Some(path)) => {
            for other in specs.iter().filter(|s| !matches!(s, ControllerSpec::Pid)) {
                println!(
                    "note: `{}` runs on the loop {}'s PID gains were tuned on (its [tuned_on]), every controller of one evaluation on one loop",
                    other.name(),
                    path.display()
                );
            }
            Some(
                t.loop_config(&cfg.sim, control.pid.gains())
                    .with_context(|| format!("control file {}", path.display()))?,
            )
        }
        _ => contract,
    };
    let here = tuned_loop.unwrap_or_else(|| epersist_control::controllers::TunedLoop::of(&cfg.sim));
    if is_robot
        && let Some(note) = loop_note(
            args,
            changes.dead_zone_compensation,
            here.dead_zone_compensation,
        )
    {
        println!("{note}");
    }
    if is_robot
        && let (Some(path), Some(tuned)) = (&args.control, control.tuned_on)
        && tuned != here
        && has_pid
    {
        println!(
            "note: {}'s PID gains were tuned on a loop compensating a dead zone of {} with an estimator of {} rad/s full speed and a {} s time constant; they run here on one compensating {} with {} rad/s and {} s (listed first, a checkpoint trained on the same robot brings its loop)",
            path.display(),
            tuned.dead_zone_compensation,
            tuned.estimator.full_speed,
            tuned.estimator.time_constant,
            here.dead_zone_compensation,
            here.estimator.full_speed,
            here.estimator.time_constant
        );
    }
    let robot = is_robot.then_some(&cfg.sim);
    let factories = specs
        .iter()
        .map(|s| factory(s, &control, robot).with_context(|| format!("controller `{}`", s.name())))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let seeds: Vec<u64> = (0..u64::from(args.episodes))
        .map(|i| FRESH_SEED_OFFSET + args.seed * 10_000 + i)
        .collect();
    let spec = EpisodeSpec {
        seeds: &seeds,
        scenario: args.scenario,
        keep: match args.plot {
            Some(_) => Keep::One(args.plot_episode as usize),
            None => Keep::None,
        },
    };
    let (results, max_return) = with_env_loop(
        env,
        &actual,
        contract,
        Episodes {
            factories: &factories,
            spec,
        },
    )?;
    let reports: Vec<ControllerReport> = specs
        .iter()
        .zip(&results)
        .map(|(spec, r)| {
            let s = EvalSummary::of(r);
            let m: Vec<EpisodeMetrics> = r.iter().map(|e| e.metrics).collect();
            ControllerReport {
                name: spec.name(),
                success_rate: s.success_rate,
                mean_return: s.mean_return,
                max_return,
                normalized_score: max_return.map(|m| s.mean_return / m),
                drift_m: s.mean_drift_m,
                max_drift_m: s.max_drift_m,
                mean_len: s.mean_len,
                metrics: MetricsSummary::of(&m),
                path: PathSummary::of(&r.iter().filter_map(|e| e.path).collect::<Vec<_>>()),
            }
        })
        .collect();
    let report = EvalReport {
        episodes: args.episodes,
        seed: args.seed,
        env,
        scenario: args.scenario,
        settling_band_deg: SETTLING_BAND_DEG,
        controllers: reports,
    };
    print_table(&report);
    if let Some(note) = fall_note(&report) {
        println!("{note}");
    }
    if let Some(path) = &args.csv {
        write_csv(path, &report)?;
        println!("metrics CSV: {}", path.display());
    }
    if let Some(path) = &args.episodes_csv {
        let table = episode_table::EpisodeTable {
            scenario: episode_table::scenario_name(args.scenario),
            controllers: specs
                .iter()
                .zip(&results)
                .map(|(spec, r)| episode_table::ControllerEpisodes {
                    name: spec.name(),
                    episodes: r
                        .iter()
                        .map(|e| epersist_evaluation::episodes::EpisodeResult {
                            trace: None,
                            ..e.clone()
                        })
                        .collect(),
                })
                .collect(),
        };
        write_table(path, &table)?;
        println!("episodes CSV: {}", path.display());
    }
    if let Some(dir) = &args.plot {
        let traces: Vec<(String, Trace)> = specs
            .iter()
            .zip(&results)
            .filter_map(|(s, r)| {
                r.iter()
                    .find_map(|e| e.trace.clone())
                    .map(|t| (s.name(), t))
            })
            .collect();
        let files = plot_fig6(dir, &traces, args.scenario)?;
        println!("Fig. 6: {}", files.join(", "));
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(report)
}

fn opt(v: Option<f64>, prec: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.prec$}"))
}

/// A note when a controller fell in some episodes: what its per-episode means then cover.
pub fn fall_note(r: &EvalReport) -> Option<String> {
    let fell: Vec<String> = r
        .controllers
        .iter()
        .filter(|c| c.success_rate < 1.0)
        .map(|c| {
            let fell = (f64::from(r.episodes) * (1.0 - c.success_rate)).round();
            format!("{} in {fell} of {} episodes", c.name, r.episodes)
        })
        .collect();
    (!fell.is_empty()).then(|| {
        format!(
            "note: fell: {}. An episode's overshoot, oscillations, drift, effort, |Δu|, |Δduty|, reversals, speed error and path measures end with its fall, and settling, distance and RMS are over the settled episodes: those means cover shorter spans for a controller that falls than for one that stays up",
            fell.join("; ")
        )
    })
}

/// The episode length scenario `sc` runs with: `seconds`, raised to the scenario's own length
/// ([`Scenario::min_seconds`]) unless it was asked for (`--duration`, `given`), which is then
/// refused if shorter (`eval` and `tune-pid` alike).
pub fn scenario_seconds(sc: Scenario, seconds: f32, given: bool) -> anyhow::Result<f32> {
    match sc.min_seconds() {
        Some(min) if seconds < min => {
            if given {
                bail!(
                    "--scenario {} lasts {min} s: --duration must be at least that",
                    sc.name()
                );
            }
            Ok(min)
        }
        _ => Ok(seconds),
    }
}

fn print_table(r: &EvalReport) {
    // Checkpoint paths run long: the name column grows to the longest so the columns line up.
    let w = r
        .controllers
        .iter()
        .map(|c| c.name.chars().count())
        .max()
        .unwrap_or(0)
        .max(30);
    println!(
        "{:<w$} {:>8} {:>8} {:>8} {:>8} {:>6} {:>8} {:>8} {:>7} {:>7} {:>7} {:>6} {:>7} {:>7} {:>7} {:>9}",
        "controller",
        "success",
        "settled",
        "settle s",
        "overshoot°",
        "osc",
        "dist m",
        "drift m",
        "effort",
        "|Δu|",
        "|Δduty|",
        "rev/s",
        "|Δd|st",
        "rms °",
        "v err",
        "return"
    );
    for c in &r.controllers {
        let m = &c.metrics;
        println!(
            "{:<w$} {:>7.1}% {:>7.1}% {:>8} {:>10.2} {:>6.1} {:>8} {:>8.3} {:>7.3} {:>7.4} {:>7.4} {:>6.2} {:>7.4} {:>7} {:>7} {:>9.2}",
            c.name,
            100.0 * c.success_rate,
            100.0 * m.settled_rate,
            opt(m.settling_time_s, 2),
            m.overshoot_deg,
            m.oscillations,
            opt(m.distance_m, 3),
            c.drift_m,
            m.effort,
            m.smoothness,
            m.duty_smoothness,
            m.reversals_per_s,
            m.steady_duty_smoothness,
            opt(m.rms_pitch_deg, 3),
            opt(m.speed_rms_error_mps, 4),
            c.mean_return
        );
    }
    if r.controllers.iter().all(|c| c.path.is_none()) {
        return;
    }
    println!(
        "\n{:<w$} {:>9} {:>8} {:>11} {:>11} {:>11} {:>9} {:>9}",
        "path (m, s)",
        "completed",
        "time s",
        "track RMS",
        "track max",
        "follower",
        "final",
        "est drift"
    );
    for c in &r.controllers {
        if let Some(p) = &c.path {
            println!(
                "{:<w$} {:>8.1}% {:>8} {:>11.3} {:>11.3} {:>11.3} {:>9.3} {:>9.3}",
                c.name,
                100.0 * p.completed_rate,
                opt(p.time_s, 1),
                p.cross_track_rms_m,
                p.cross_track_max_m,
                p.follower_rms_m,
                p.final_error_m,
                p.estimate_drift_m
            );
        }
    }
}

/// The first line of `eval --csv`'s table.
const CSV_HEADER: &str = "controller,success_rate,settled_rate,settling_time_s,max_settling_time_s,overshoot_deg,oscillations,distance_m,drift_m,max_drift_m,effort,smoothness,duty_smoothness,rms_pitch_deg,speed_rms_error_mps,mean_return,normalized_score,path_completed_rate,path_time_s,cross_track_rms_m,cross_track_max_m,follower_rms_m,final_error_m,estimate_drift_m,reversals_per_s,steady_duty_smoothness";

/// Whether a first line is this table's header, or an earlier version's: every version began
/// with these two columns, and later ones only added columns.
fn is_csv(first_line: &str) -> bool {
    first_line.starts_with("controller,success_rate,")
}

/// Refuses a `--csv` that holds anything but an earlier metrics table.
fn check_csv_replaceable(path: &std::path::Path) -> anyhow::Result<()> {
    crate::cmd::check_replaceable(path, "eval --csv", "metrics table", is_csv).map(drop)
}

fn write_csv(path: &std::path::Path, r: &EvalReport) -> anyhow::Result<()> {
    let mut s = format!("{CSV_HEADER}\n");
    let o = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    for c in &r.controllers {
        let m = &c.metrics;
        let p = c.path.as_ref();
        let path = [
            p.map(|p| p.completed_rate),
            p.and_then(|p| p.time_s),
            p.map(|p| p.cross_track_rms_m),
            p.map(|p| p.cross_track_max_m),
            p.map(|p| p.follower_rms_m),
            p.map(|p| p.final_error_m),
            p.map(|p| p.estimate_drift_m),
        ]
        .map(o)
        .join(",");
        s += &format!(
            "\"{}\",{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{path},{},{}\n",
            c.name.replace('"', "\"\""),
            c.success_rate,
            m.settled_rate,
            o(m.settling_time_s),
            o(m.max_settling_time_s),
            m.overshoot_deg,
            m.oscillations,
            o(m.distance_m),
            c.drift_m,
            c.max_drift_m,
            m.effort,
            m.smoothness,
            m.duty_smoothness,
            o(m.rms_pitch_deg),
            o(m.speed_rms_error_mps),
            c.mean_return,
            o(c.normalized_score),
            m.reversals_per_s,
            m.steady_duty_smoothness
        );
    }
    crate::cmd::write_own_output(path, s.as_bytes(), "eval --csv", "metrics table", is_csv)
}

/// Whether two output paths name one file, existing or not: the same file, or the same name in
/// the same (canonical) directory.
fn same_target(a: &std::path::Path, b: &std::path::Path) -> bool {
    if crate::cmd::export::same_file(a, b) {
        return true;
    }
    let place = |p: &std::path::Path| {
        let dir = match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => std::path::Path::new("."),
        };
        Some((std::fs::canonicalize(dir).ok()?, p.file_name()?.to_owned()))
    };
    a == b || matches!((place(a), place(b)), (Some(x), Some(y)) if x == y)
}

/// The name of the files `--plot DIR` writes into `DIR`, before their extensions.
const PLOT_STEM: &str = "fig6";
const TOP_VIEW_STEM: &str = "path";

/// The files `--plot DIR` writes into `DIR`: Fig. 6 and its traces, and on a path scenario
/// the top view of the path and the trajectories.
fn plot_files(scenario: Option<Scenario>) -> Vec<String> {
    let mut files: Vec<String> = ["png", "svg", "csv"]
        .iter()
        .map(|ext| format!("{PLOT_STEM}.{ext}"))
        .collect();
    if scenario.is_some_and(Scenario::is_path) {
        files.extend(["png", "svg"].map(|ext| format!("{TOP_VIEW_STEM}.{ext}")));
    }
    files
}

/// The top view of a path scenario: the path, and each controller's true and dead-reckoned
/// trajectory in the path's frame.
fn top_view(path: &epersist_firmware::Path, traces: &[(String, Trace)], what: &str) -> Panel {
    let mut series = vec![Series {
        label: "path".into(),
        points: path
            .points()
            .iter()
            .map(|p| (f64::from(p[0]), f64::from(p[1])))
            .collect(),
        style: Style::Line,
    }];
    for (name, t) in traces {
        let xy = |x: &[f64], y: &[f64]| x.iter().copied().zip(y.iter().copied()).collect();
        series.push(Series {
            label: name.clone(),
            points: xy(&t.x_m, &t.y_m),
            style: Style::Line,
        });
        series.push(Series {
            label: format!("{name}, its estimate"),
            points: xy(&t.est_x_m, &t.est_y_m),
            style: Style::Line,
        });
    }
    Panel {
        title: format!("Top view ({what}): true and estimated"),
        x_label: "x, ahead at the start (m)".into(),
        y_label: "y, left (m)".into(),
        series,
    }
}

/// Writes [`plot_files`] into `dir`.
fn plot_fig6(
    dir: &std::path::Path,
    traces: &[(String, Trace)],
    scenario: Option<Scenario>,
) -> anyhow::Result<Vec<String>> {
    let series = |f: &dyn Fn(&Trace) -> &Vec<f64>| -> Vec<Series> {
        traces
            .iter()
            .map(|(name, t)| Series {
                label: name.clone(),
                points: t.t.iter().copied().zip(f(t).iter().copied()).collect(),
                style: Style::Line,
            })
            .collect()
    };
    let what = scenario.map_or("default start", Scenario::name);
    let panels = [
        Panel {
            title: format!("Pitch over time ({what})"),
            x_label: "time (s)".into(),
            y_label: "pitch (deg)".into(),
            series: series(&|t| &t.pitch_deg),
        },
        Panel {
            title: "Position over time".into(),
            x_label: "time (s)".into(),
            y_label: "position (m)".into(),
            series: series(&|t| &t.position_m),
        },
    ];
    let [png, svg] = plot::write(dir, PLOT_STEM, &panels)?;
    let mut written = vec![png, svg];
    if let Some(path) = scenario.and_then(Scenario::path) {
        let [png, svg] = plot::write_top_view(dir, TOP_VIEW_STEM, &top_view(&path, traces, what))?;
        written.extend([png, svg]);
    }
    let csv_name = format!("{PLOT_STEM}.csv");
    plot::check_replaceable(dir, std::slice::from_ref(&csv_name))?;
    plot::record(dir, std::slice::from_ref(&csv_name))?;
    let csv = dir.join(csv_name);
    let mut f = Vec::new();
    // Each motor's duty beside the output: the reversals are counted on the left one, which
    // the turn mixed in can reverse while u does not.
    writeln!(
        f,
        "controller,t_s,pitch_deg,position_m,u,duty_left,duty_right"
    )?;
    for (name, t) in traces {
        for i in 0..t.t.len() {
            writeln!(
                f,
                "\"{}\",{},{},{},{},{},{}",
                name.replace('"', "\"\""),
                t.t[i],
                t.pitch_deg[i],
                t.position_m[i],
                t.u[i],
                t.duty[i],
                t.duty_right[i]
            )?;
        }
    }
    epersist_checkpoint::atomic::write_atomic(&csv, &f)
        .with_context(|| format!("writing {}", csv.display()))?;
    written.push(csv);
    Ok(written.iter().map(|p| p.display().to_string()).collect())
}

/// `--episodes-csv`'s output, as its refusals name it.
const TABLE_COMMAND: &str = "eval --episodes-csv";
const TABLE_WHAT: &str = "per-episode table";

/// Refuses an `--episodes-csv` path that holds anything but an earlier table (a checkpoint, a
/// summary), before the episodes run.
fn check_table_replaceable(path: &std::path::Path) -> anyhow::Result<()> {
    crate::outputs::check_replaceable(path, TABLE_COMMAND, TABLE_WHAT, episode_table::is_table)
        .map(drop)
}

/// Writes the table to `path` atomically (creating its directory), replacing only an earlier
/// table ([`check_table_replaceable`]).
fn write_table(path: &std::path::Path, table: &EpisodeTable) -> anyhow::Result<()> {
    episode_table::check_names(table.controllers.iter().map(|c| c.name.as_str()))?;
    let csv = episode_table::to_csv(table);
    crate::outputs::write_own_output(
        path,
        csv.as_bytes(),
        TABLE_COMMAND,
        TABLE_WHAT,
        episode_table::is_table,
    )
}
