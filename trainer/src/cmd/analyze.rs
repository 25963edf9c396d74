//! `epersist analyze`: the paper's model analysis (eq. 1–4), the same for our wheeled model, and
//! the closed loops of the shipped controllers: poles, transfer functions, step and impulse
//! responses.
//!
//! Polynomials are coefficient vectors in descending powers of s (MATLAB's convention). Closed
//! loops are continuous-time approximations of the 100 Hz discrete controllers (their poles are
//! far below the 50 Hz Nyquist frequency); the LQR's design poles are the exact discrete ones
//! mapped by s = ln(z)/T.

use std::path::PathBuf;

use anyhow::Context;

use epersist_robot::RobotParams;
use epersist_robot::wheeled::linearize;
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use crate::plot::{self, Panel, Series, Style};
use epersist_config::train::{EnvName, TrainConfig};
use epersist_control::analysis::cart::CartParams;
use epersist_control::analysis::closed_loop::{
    ClosedLoop, LoopPoles, Sample, inner_pid_poles, lqr_loop, pid_loop,
};
use epersist_control::analysis::linear::{
    Complex, TransferFunction, eigenvalues, state_space_tf, tf_impulse, unstable,
};
use epersist_control::controllers::{ControlConfig, PAPER_PID, PidConfig, design_lqr};

/// Arguments of `epersist analyze`.
#[derive(Debug, Clone, clap::Args)]
pub struct AnalyzeArgs {
    /// Robot parameters: a robot file (`[sim.robot]`, as `configs/robot.toml` and `sysid` write
    /// it) or the bare keys of `[sim.robot]` (default: Table 1 and the documented assumptions).
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Control file with the PID gains and LQR weights (default: the shipped ones).
    #[arg(long, value_name = "FILE")]
    pub control: Option<PathBuf>,
    /// Print one JSON object on the last line.
    #[arg(long)]
    pub json: bool,
    /// Write step and impulse responses as PNG and SVG into DIR.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
}

/// Transfer functions of one model.
#[derive(Debug, Clone, Serialize)]
pub struct ModelTfs {
    /// Input to pitch.
    pub pitch: TransferFunction,
    /// Input to position (the paper calls it yaw).
    pub position: TransferFunction,
    /// Open-loop poles (of the pitch transfer function's denominator before cancellation).
    pub poles: Vec<Complex>,
    /// The pole in the right half plane: the robot falls.
    pub unstable_pole: Option<Complex>,
}

/// Everything `analyze` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Analysis {
    /// The cart–pendulum parameters the paper's formulas were evaluated with.
    pub cart_params: CartParams,
    /// q = (m1 + m2)(I2 + m2·l²) − (m2·l)².
    pub q: f64,
    /// Eq. 3–4 as printed, with (m2 + m1)·m1·g·l.
    pub paper_printed: ModelTfs,
    /// Eq. 3–4 as derived, with (m1 + m2)·m2·g·l.
    pub paper_derived: ModelTfs,
    /// Our wheeled model's linearisation (input: controller output u ∈ [−1, 1]).
    pub wheeled: ModelTfs,
    /// The wheeled model's state matrix' eigenvalues.
    pub open_loop_poles: Vec<Complex>,
    /// Closed-loop poles per controller.
    pub closed_loop_poles: std::collections::BTreeMap<String, LoopPoles>,
    /// The LQR gain K on `[θ, θ̇, p, ṗ]`.
    pub lqr_gain: [f64; 4],
    /// The LQR design's closed-loop poles on the true state (s = ln z / T).
    pub lqr_design_poles: Vec<Complex>,
}

fn model(pitch: TransferFunction, position: TransferFunction) -> ModelTfs {
    let poles = pitch.poles();
    ModelTfs {
        unstable_pole: unstable(&poles),
        pitch,
        position,
        poles,
    }
}

/// `cfg` with the robot of `path`: a robot file with a `[sim]` table, read as every command
/// that simulates another robot reads it, or a file of bare `[sim.robot]` keys.
fn load_robot(path: &std::path::Path, cfg: TrainConfig) -> anyhow::Result<TrainConfig> {
    let text = epersist_checkpoint::atomic::read_text(path)
        .with_context(|| format!("--params {}", path.display()))?;
    let sectioned = text
        .parse::<toml::Table>()
        .is_ok_and(|t| t.contains_key("sim"));
    if !sectioned {
        let mut cfg = cfg;
        cfg.sim.robot = RobotParams::from_toml(&text, &path.display().to_string())?;
        return Ok(cfg);
    }
    let file = epersist_config::train::robot_file(path)?;
    epersist_config::train::apply_sets(&cfg, &file.sets, &epersist_config::train::ROBOT_KEYS)
        .with_context(|| format!("--params {}", path.display()))
}

/// Runs the analysis (printing it) and writes plots when asked.
pub fn analyze(args: &AnalyzeArgs) -> anyhow::Result<Analysis> {
    let mut cfg = TrainConfig::defaults_for(EnvName::Twsbr);
    if let Some(p) = &args.params {
        cfg = load_robot(p, cfg)?;
    }
    let params = cfg.sim.robot.clone();
    let control = match &args.control {
        Some(p) => ControlConfig::load(p)?,
        None => ControlConfig::default(),
    };
    cfg.validate().context("--params")?;
    let sim = cfg.sim;
    let dt = sim.decision_seconds();

    let cart = CartParams::from_robot(&params);
    let (pp, yp) = cart.transfer_functions(true);
    let (pd, yd) = cart.transfer_functions(false);
    let (a, b) = linearize(&params);
    let am = DMatrix::from_fn(4, 4, |i, j| a[i][j]);
    let bv = DVector::from_row_slice(&b);
    let unit = |k: usize| DVector::from_fn(4, |i, _| if i == k { 1.0 } else { 0.0 });
    let wheeled = model(
        state_space_tf(&am, &bv, &unit(0)),
        state_space_tf(&am, &bv, &unit(2)),
    );
    let open_loop_poles = eigenvalues(&am);

    let lqr = design_lqr(&params, dt, &control.lqr)?;
    let k: [f64; 4] = std::array::from_fn(|j| lqr.k[(0, j)]);
    let mut lqr_design_poles: Vec<Complex> = lqr
        .closed_loop_poles()
        .into_iter()
        .map(|(re, im)| {
            let z = nalgebra::Complex::new(re, im).ln() / f64::from(dt);
            [z.re, z.im]
        })
        .collect();
    lqr_design_poles.sort_by(|x, y| y[0].total_cmp(&x[0]));
    let paper = PidConfig {
        kp: PAPER_PID.kp,
        ki: PAPER_PID.ki,
        kd: PAPER_PID.kd,
        speed: 0.0,
        position: 0.0,
        max_lean_deg: 0.0,
    };
    let loops = [
        ("pid", pid_loop(&a, &b, &control.pid, &params)),
        ("pid:paper", pid_loop(&a, &b, &paper, &params)),
        ("lqr", lqr_loop(&a, &b, k, &params)),
    ];
    let mut closed = std::collections::BTreeMap::new();
    for (name, l) in &loops {
        let inner = match *name {
            "pid" => Some(inner_pid_poles(&a, &b, &control.pid, &params)),
            "pid:paper" => Some(inner_pid_poles(&a, &b, &paper, &params)),
            _ => None,
        };
        closed.insert(name.to_string(), l.poles(inner));
    }
    let analysis = Analysis {
        q: cart.q(),
        cart_params: cart,
        paper_printed: model(pp, yp),
        paper_derived: model(pd, yd),
        wheeled,
        open_loop_poles,
        closed_loop_poles: closed,
        lqr_gain: k,
        lqr_design_poles,
    };
    print(&analysis);
    if let Some(dir) = &args.plot {
        let files = plots(dir, &analysis, &loops, &bv)?;
        println!("plots: {}", files.join(", "));
    }
    if args.json {
        println!("{}", serde_json::to_string(&analysis)?);
    }
    Ok(analysis)
}

fn poly(c: &[f64]) -> String {
    let n = c.len().saturating_sub(1);
    c.iter()
        .enumerate()
        .filter(|(_, v)| **v != 0.0)
        .map(|(i, v)| match n - i {
            0 => format!("{v:+.4e}"),
            1 => format!("{v:+.4e}·s"),
            k => format!("{v:+.4e}·s^{k}"),
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn poles(p: &[Complex]) -> String {
    p.iter()
        .map(|c| {
            if c[1].abs() < 1e-9 {
                format!("{:.4}", c[0])
            } else {
                format!("{:.4}{:+.4}i", c[0], c[1])
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// Prints a model's pitch and position transfer functions, the position one named `position`.
fn print_tfs(m: &ModelTfs, position: &str) {
    let width = position.len();
    for (name, tf) in [("G_pitch(s)", &m.pitch), (position, &m.position)] {
        println!(
            "    {name:<width$} = [{}] / [{}]",
            poly(&tf.num),
            poly(&tf.den)
        );
    }
}

fn print(a: &Analysis) {
    let c = &a.cart_params;
    println!(
        "Paper eq. 1–4 (cart–pendulum): m1 = {:.4} kg (main body), m2 = {:.4} kg (pendulum), l = {:.4} m, I2 = {}, f = {:.4} N·s/m, q = {:.4e}",
        c.m1, c.m2, c.l, c.i2, c.f, a.q
    );
    for (name, m) in [
        ("as printed, (m2+m1)·m1·g·l", &a.paper_printed),
        ("as derived, (m1+m2)·m2·g·l", &a.paper_derived),
    ] {
        println!("  {name}:");
        print_tfs(m, "G_yaw(s)  ");
        println!("    poles: {}", poles(&m.poles));
        if let Some(u) = m.unstable_pole {
            println!(
                "    unstable pole at s = {:.4} (right half plane: it falls, time constant {:.3} s)",
                u[0],
                1.0 / u[0]
            );
        }
    }
    let w = &a.wheeled;
    println!("Wheeled model (motor torque between body and wheels; input u ∈ [−1, 1]):");
    print_tfs(w, "G_position(s)");
    println!("    open-loop poles: {}", poles(&a.open_loop_poles));
    if let Some(u) = unstable(&a.open_loop_poles) {
        println!(
            "    unstable pole at s = {:.4} (right half plane); the pole at 0 is position (an integrator)",
            u[0]
        );
    }
    println!("Closed loops (continuous approximation of the 100 Hz controllers):");
    for (name, l) in &a.closed_loop_poles {
        println!(
            "  {name:<10} pitch loop: {} [{}]",
            poles(&l.pitch_loop),
            if l.pitch_loop_stable {
                "all in the left half plane"
            } else {
                "NOT all in the left half plane"
            }
        );
        if let Some(inner) = &l.inner_pid_only {
            println!("  {:<10} eq. 6 PID alone: {}", "", poles(inner));
        }
        println!(
            "  {:<10} full state: {}{}",
            "",
            poles(&l.full_state),
            if l.integrators_at_zero > 0 {
                format!(
                    " ({} at s = 0: the true position, which no encoder measures)",
                    l.integrators_at_zero
                )
            } else {
                String::new()
            }
        );
    }
    println!(
        "  LQR gain K = [{:.4}, {:.4}, {:.4}, {:.4}] on [θ, θ̇, p, ṗ]; design poles on the true state: {}",
        a.lqr_gain[0],
        a.lqr_gain[1],
        a.lqr_gain[2],
        a.lqr_gain[3],
        poles(&a.lqr_design_poles)
    );
}

fn plots(
    dir: &std::path::Path,
    a: &Analysis,
    loops: &[(&str, ClosedLoop)],
    b: &DVector<f64>,
) -> anyhow::Result<Vec<String>> {
    let names: Vec<String> = [
        "open_loop_impulse",
        "closed_loop_impulse",
        "closed_loop_step",
    ]
    .iter()
    .flat_map(|n| [format!("{n}.png"), format!("{n}.svg")])
    .collect();
    // All refused before any is written.
    plot::check_replaceable(dir, &names)?;
    let mut files = Vec::new();
    let open = Panel {
        title: "Open-loop impulse response of G_pitch (truncated at 1 rad)".into(),
        x_label: "time (s)".into(),
        y_label: "pitch (rad)".into(),
        series: [
            ("eq. 3 as printed", &a.paper_printed.pitch),
            ("eq. 3 as derived", &a.paper_derived.pitch),
            ("wheeled model", &a.wheeled.pitch),
        ]
        .iter()
        .map(|(l, tf)| Series {
            label: l.to_string(),
            points: tf_impulse(tf, 1.0),
            style: Style::Line,
        })
        .collect(),
    };
    files.extend(plot::write(dir, "open_loop_impulse", &[open])?);
    let run = |name: &str, title: &str, x0: &dyn Fn(usize) -> DVector<f64>, bias: f64| {
        let traces: Vec<(String, Vec<Sample>)> = loops
            .iter()
            .map(|(n, l)| (n.to_string(), l.simulate(&x0(l.m.nrows()), bias, 5.0)))
            .collect();
        let panel = |title: String, y: &str, f: fn(&Sample) -> f64| Panel {
            title,
            x_label: "time (s)".into(),
            y_label: y.into(),
            series: traces
                .iter()
                .map(|(n, tr)| Series {
                    label: n.clone(),
                    points: tr.iter().map(|p| (p.0, f(p))).collect(),
                    style: Style::Line,
                })
                .collect(),
        };
        plot::write(
            dir,
            name,
            &[
                panel(format!("{title}: pitch"), "pitch (deg)", |p| p.1),
                panel(format!("{title}: position"), "position (m)", |p| p.2),
            ],
        )
    };
    // Impulse: a unit impulse at the input puts the state at B.
    let impulse = |n: usize| {
        let mut x = DVector::zeros(n);
        for i in 0..4 {
            x[i] = 0.1 * b[i];
        }
        x
    };
    files.extend(run(
        "closed_loop_impulse",
        "Closed loop, impulse of 0.1 at the input",
        &impulse,
        0.0,
    )?);
    files.extend(run(
        "closed_loop_step",
        "Closed loop, 1° step of pitch-sensor bias",
        &|n| DVector::zeros(n),
        1f64.to_radians(),
    )?);
    Ok(files.iter().map(|p| p.display().to_string()).collect())
}
