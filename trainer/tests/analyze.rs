//! `epersist analyze`: the paper's transfer functions by hand, the unstable open loop, stable
//! closed loops, the JSON line and the plots.

use epersist_control::analysis::cart::CartParams;
use epersist_control::analysis::linear::all_stable;
use epersist_trainer::cmd::analyze::{AnalyzeArgs, analyze};

mod common;
use common::Scratch;

#[test]
fn eq3_and_eq4_coefficients_match_a_hand_calculation() {
    // m1 = 1, m2 = 0.5, l = 0.5, I2 = 0.1, f = 0.2, g = 10:
    // q = 1.5·(0.1 + 0.125) − 0.25² = 0.275, I2 + m2·l² = 0.225.
    let c = CartParams {
        m1: 1.0,
        m2: 0.5,
        l: 0.5,
        i2: 0.1,
        f: 0.2,
        g: 10.0,
    };
    assert!((c.q() - 0.275).abs() < 1e-12);
    let close = |a: &[f64], b: &[f64]| {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9)
    };
    let (pitch, yaw) = c.transfer_functions(false);
    assert!(close(&pitch.num, &[0.25 / 0.275, 0.0]), "{pitch:?}");
    // Derived: (m1 + m2)·m2·g·l = 3.75; printed: (m2 + m1)·m1·g·l = 7.5; f·m2·g·l = 0.5.
    let den = [1.0, 0.2 * 0.225 / 0.275, -3.75 / 0.275, -0.5 / 0.275];
    assert!(close(&pitch.den, &den), "{pitch:?}");
    assert!(
        close(&yaw.num, &[0.225 / 0.275, 0.0, -2.5 / 0.275]),
        "{yaw:?}"
    );
    let (printed, _) = c.transfer_functions(true);
    assert!((printed.den[2] + 7.5 / 0.275).abs() < 1e-9);
}

#[test]
fn analyze_names_the_unstable_pole_and_the_shipped_loops_are_stable() {
    let dir = Scratch::unmade("analyze", "plots");
    let a = analyze(&AnalyzeArgs {
        params: None,
        control: None,
        json: true,
        plot: Some(dir.to_path_buf()),
    })
    .unwrap();
    // The upright robot falls: one open-loop pole in the right half plane, in every model.
    for m in [&a.paper_printed, &a.paper_derived, &a.wheeled] {
        let u = m.unstable_pole.expect("an unstable pole");
        assert!(u[0] > 1.0, "{u:?}");
    }
    assert_eq!(a.open_loop_poles.iter().filter(|p| p[0] > 1e-9).count(), 1);
    for name in ["pid", "lqr"] {
        let l = &a.closed_loop_poles[name];
        assert!(l.pitch_loop_stable, "{name}: {:?}", l.pitch_loop);
        assert!(all_stable(&l.pitch_loop));
        // Position is an integrator no encoder closes: exactly one pole at s = 0.
        assert_eq!(l.integrators_at_zero, 1, "{name}: {:?}", l.full_state);
    }
    assert!(all_stable(&a.lqr_design_poles));
    let v = serde_json::to_value(&a).unwrap();
    for k in [
        "open_loop_poles",
        "closed_loop_poles",
        "paper_printed",
        "paper_derived",
    ] {
        assert!(v.get(k).is_some(), "JSON lacks {k}");
    }
    assert!(v["closed_loop_poles"]["pid"]["pitch_loop"][0].is_array());
    for f in [
        "open_loop_impulse.png",
        "closed_loop_impulse.svg",
        "closed_loop_step.png",
    ] {
        assert!(std::fs::metadata(dir.join(f)).unwrap().len() > 1000, "{f}");
    }
}

#[test]
fn a_bad_params_file_is_refused_naming_it() {
    let e = format!(
        "{:#}",
        analyze(&AnalyzeArgs {
            params: Some("/nonexistent/robot.toml".into()),
            control: None,
            json: false,
            plot: None,
        })
        .unwrap_err()
    );
    assert!(e.contains("/nonexistent/robot.toml"), "{e}");
}

#[test]
fn params_takes_the_robot_file_other_commands_take_and_the_bare_keys() {
    let dir = Scratch::new("analyze", "params");
    let run = |params: Option<std::path::PathBuf>| {
        analyze(&AnalyzeArgs {
            params,
            control: None,
            json: false,
            plot: None,
        })
    };
    let poles = |a: &epersist_trainer::cmd::analyze::Analysis| a.open_loop_poles.clone();
    let defaults = run(None).unwrap();
    // The shipped robot file, as `train --config` and `sysid` use it, is the defaults.
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/robot.toml");
    assert_eq!(poles(&run(Some(shipped)).unwrap()), poles(&defaults));
    // A heavier battery, in either shape: the same analysis, and not the defaults'.
    let sectioned = dir.join("sectioned.toml");
    std::fs::write(&sectioned, "[sim.robot]\npendulum_mass = 0.12\n").unwrap();
    let bare = dir.join("bare.toml");
    std::fs::write(&bare, "pendulum_mass = 0.12\n").unwrap();
    let (s, b) = (run(Some(sectioned)).unwrap(), run(Some(bare)).unwrap());
    assert_eq!(poles(&s), poles(&b));
    assert_ne!(poles(&s), poles(&defaults));
    // A value out of range in a robot file is refused naming the file and the key.
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[sim.robot]\npendulum_mass = -1.0\n").unwrap();
    let e = format!("{:#}", run(Some(bad.clone())).unwrap_err());
    assert!(
        e.contains(bad.to_str().unwrap()) && e.contains("pendulum_mass"),
        "{e}"
    );
}
