//! `tradeoff`: the shipped PID cascade, smooth because it barely reverses, shows its price in
//! push recovery beside LQR; the plot is written, and tables in the wrong order are refused.

use std::path::Path;

use epersist_evaluation::envs::Scenario;
use epersist_trainer::cmd::eval::{EvalArgs, eval};
use epersist_trainer::cmd::tradeoff::{TradeoffArgs, tradeoff};

mod common;
use common::Scratch;

/// This test's scratch directory: an empty directory, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::new("tradeoff", name)
}

fn table(path: &Path, scenario: Scenario) {
    eval(&EvalArgs {
        episodes: 12,
        scenario: Some(scenario),
        episodes_csv: Some(path.to_path_buf()),
        ..EvalArgs::new(&["pid", "lqr"])
    })
    .unwrap();
}

#[test]
fn the_shipped_pid_is_smoother_than_lqr_and_recovers_from_fewer_pushes() {
    let d = tmp("pid-lqr");
    let (tilt, push) = (d.join("tilt10.csv"), d.join("push08.csv"));
    table(&tilt, Scenario::Tilt10);
    table(&push, Scenario::Push08);
    let args = TradeoffArgs {
        tables: vec![tilt.clone(), push.clone()],
        label: vec!["today's loop".into()],
        plot: Some(d.join("plot")),
        json: false,
    };
    let r = tradeoff(&args).unwrap();
    let [pid, lqr] = [&r.points[0], &r.points[1]];
    assert_eq!(
        (pid.controller.as_str(), lqr.controller.as_str()),
        ("pid", "lqr")
    );
    assert!(
        pid.duty_smoothness < 0.5 * lqr.duty_smoothness,
        "{pid:?} {lqr:?}"
    );
    assert!(pid.reversals_per_s < lqr.reversals_per_s, "{pid:?} {lqr:?}");
    assert!(
        pid.push_recovery_rate < lqr.push_recovery_rate,
        "{pid:?} {lqr:?}"
    );
    assert_eq!(lqr.upright_rate, 1.0);
    for f in ["tradeoff.png", "tradeoff.svg"] {
        assert!(
            std::fs::metadata(d.join("plot").join(f)).unwrap().len() > 1000,
            "{f}"
        );
    }
    // The same tables swapped, an odd count, or labels that do not match the pairs: refused.
    let swapped = TradeoffArgs {
        tables: vec![push.clone(), tilt.clone()],
        plot: None,
        ..args.clone()
    };
    let e = format!("{:#}", tradeoff(&swapped).unwrap_err());
    assert!(
        e.contains("push08.csv") && e.contains("without pushes"),
        "{e}"
    );
    let odd = TradeoffArgs {
        tables: vec![tilt.clone(), push.clone(), tilt.clone()],
        plot: None,
        ..args.clone()
    };
    assert!(format!("{:#}", tradeoff(&odd).unwrap_err()).contains("in pairs"));
    let labels = TradeoffArgs {
        label: vec!["a".into(), "b".into()],
        plot: None,
        ..args
    };
    assert!(format!("{:#}", tradeoff(&labels).unwrap_err()).contains("--label"));
}
