//! `eval --episodes-csv` and `compare`: a real difference between controllers is found, the
//! same controller against itself is alike everywhere, and tables of other episodes, other
//! scenarios or broken files are refused.

use std::path::Path;

use epersist_evaluation::envs::Scenario;
use epersist_trainer::cmd::compare::{CompareArgs, Unit, Verdict, compare};
use epersist_trainer::cmd::eval::{EvalArgs, eval};

mod common;
use common::Scratch;

/// This test's scratch directory: an empty directory, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::new("compare", name)
}

fn args(a: &Path, b: &Path) -> CompareArgs {
    CompareArgs {
        a: a.to_path_buf(),
        b: b.to_path_buf(),
        alpha: 0.05,
        rounds: 2000,
        seed: 0,
        json: false,
    }
}

/// The shipped PID on `episodes` episodes of the nominal robot, or with `sets` applied.
fn table(path: &Path, episodes: u32, sets: &[&str], scenario: Option<Scenario>) -> f64 {
    let report = eval(&EvalArgs {
        episodes,
        scenario,
        sets: sets.iter().map(|s| s.to_string()).collect(),
        episodes_csv: Some(path.to_path_buf()),
        ..EvalArgs::new(&["pid"])
    })
    .unwrap();
    report.controllers[0].metrics.oscillations
}

#[test]
fn a_slower_loop_is_found_worse_and_a_controller_is_alike_to_itself() {
    let d = tmp("latency");
    let (nominal, slow) = (d.join("nominal.csv"), d.join("slow.csv"));
    // Four ticks of latency put the shipped gains in a limit cycle (the guide's sysid chapter, "Fit the simulator
    // to your robot").
    let osc_nominal = table(&nominal, 10, &[], None);
    let osc_slow = table(&slow, 10, &["sim.latency_ticks=4"], None);
    assert!(osc_slow > 5.0 * osc_nominal, "{osc_slow} vs {osc_nominal}");
    let r = compare(&args(&nominal, &slow)).unwrap();
    assert_eq!(r.unit, Unit::Episode);
    let osc = r
        .measures
        .iter()
        .find(|m| m.measure == "oscillations")
        .unwrap();
    // The table's means are eval's.
    assert!((osc.a - osc_nominal).abs() < 1e-9 && (osc.b - osc_slow).abs() < 1e-9);
    // Ten paired episodes: all 1,024 sign assignments counted.
    assert!(osc.exact && osc.p_better < 0.01, "{osc:?}");
    assert_eq!(osc.verdict, Verdict::Better);
    let back = compare(&args(&slow, &nominal)).unwrap();
    assert!(back.with(Verdict::Worse).contains(&"oscillations"));
    let same = compare(&args(&nominal, &nominal)).unwrap();
    assert!(
        same.measures.iter().all(|m| m.verdict == Verdict::Alike),
        "{same:?}"
    );
}

#[test]
fn tables_of_other_episodes_or_scenarios_and_broken_files_are_refused() {
    let d = tmp("refusals");
    let (four, five, push) = (d.join("4.csv"), d.join("5.csv"), d.join("push.csv"));
    table(&four, 4, &[], None);
    table(&five, 5, &[], None);
    table(&push, 4, &[], Some(Scenario::Push));
    let err = |a: &Path, b: &Path| format!("{:#}", compare(&args(a, b)).unwrap_err());
    let e = err(&four, &five);
    assert!(e.contains("other episodes") && e.contains("5.csv"), "{e}");
    let e = err(&four, &push);
    assert!(
        e.contains("scenario `reset`") && e.contains("`push`"),
        "{e}"
    );
    let cut = d.join("cut.csv");
    let text = std::fs::read_to_string(&four).unwrap();
    std::fs::write(&cut, &text[..text.len() - 30]).unwrap();
    let e = err(&four, &cut);
    assert!(e.contains("cut.csv") && e.contains("line 5"), "{e}");
    let e = err(&four, &d.join("missing.csv"));
    assert!(e.contains("missing.csv"), "{e}");
    let e = format!(
        "{:#}",
        compare(&CompareArgs {
            alpha: 0.7,
            ..args(&four, &four)
        })
        .unwrap_err()
    );
    assert!(e.contains("--alpha"), "{e}");
    // eval will not write both tables into one file.
    let one = d.join("one.csv");
    let e = format!(
        "{:#}",
        eval(&EvalArgs {
            episodes: 1,
            csv: Some(one.clone()),
            episodes_csv: Some(one.clone()),
            ..EvalArgs::new(&["pid"])
        })
        .unwrap_err()
    );
    assert!(e.contains("--csv and --episodes-csv"), "{e}");
    assert!(!one.exists());
    // Nor when the two spell one file differently.
    let e = format!(
        "{:#}",
        eval(&EvalArgs {
            episodes: 1,
            csv: Some(d.join(".").join("one.csv")),
            episodes_csv: Some(one.clone()),
            ..EvalArgs::new(&["pid"])
        })
        .unwrap_err()
    );
    assert!(e.contains("--csv and --episodes-csv"), "{e}");
    // A controller twice would merge its episodes in the table.
    let e = format!(
        "{:#}",
        eval(&EvalArgs {
            episodes: 1,
            episodes_csv: Some(d.join("twice.csv")),
            ..EvalArgs::new(&["pid", "pid"])
        })
        .unwrap_err()
    );
    assert!(e.contains("`pid` is listed twice"), "{e}");
}

#[test]
fn the_command_line_reports_verdicts_what_it_left_out_and_where_no_verdict_is_possible() {
    let d = tmp("cli");
    let (nominal, slow) = (d.join("nominal.csv"), d.join("slow.csv"));
    let run = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_epersist"))
            .args(args)
            .output()
            .unwrap();
        let text =
            String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
        (o.status.success(), text)
    };
    // The shipped PID on `episodes` episodes with this latency, its episodes into `path`.
    let table_of = |path: &Path, episodes: &str, latency: &str| {
        let (ok, out) = run(&[
            "eval",
            "--controller",
            "pid",
            "--episodes",
            episodes,
            "--set",
            &format!("sim.latency_ticks={latency}"),
            "--episodes-csv",
            path.to_str().unwrap(),
        ]);
        assert!(ok && out.contains("episodes CSV:"), "{out}");
    };
    table_of(&nominal, "10", "0");
    table_of(&slow, "10", "4");
    let (a, b) = (nominal.to_str().unwrap(), slow.to_str().unwrap());
    let (ok, out) = run(&["compare", a, b]);
    assert!(ok, "{out}");
    assert!(
        out.contains("(1 controller)") && out.contains("paired"),
        "{out}"
    );
    assert!(out.contains("or only falls): speed_rms_error_mps"), "{out}");
    assert!(
        out.contains("A is worse on no measure") && out.contains("oscillations"),
        "{out}"
    );
    let (ok, out) = run(&["compare", b, a, "--json"]);
    assert!(ok, "{out}");
    assert!(
        out.contains("A is worse on") && out.contains("A WORSE"),
        "{out}"
    );
    assert!(
        out.lines()
            .last()
            .unwrap()
            .starts_with("{\"scenario\":\"reset\""),
        "{out}"
    );
    // Four paired episodes allow no p under 5 % (1/16 at best): said, not hidden.
    let (few_a, few_b) = (d.join("few-a.csv"), d.join("few-b.csv"));
    table_of(&few_a, "4", "0");
    table_of(&few_b, "4", "4");
    let (ok, out) = run(&["compare", few_a.to_str().unwrap(), few_b.to_str().unwrap()]);
    assert!(ok, "{out}");
    assert!(out.contains("warning: too few values"), "{out}");
    let (ok, out) = run(&["compare", a, d.join("nothing.csv").to_str().unwrap()]);
    assert!(!ok && out.contains("nothing.csv"), "{out}");
}

#[test]
fn a_table_with_its_rows_in_another_order_compares_as_the_same_episodes() {
    let d = tmp("shuffled");
    let a = d.join("a.csv");
    table(&a, 6, &[], None);
    let text = std::fs::read_to_string(&a).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    // The header stays first; the rows are reversed.
    lines[1..].reverse();
    let b = d.join("b.csv");
    std::fs::write(&b, lines.join("\n") + "\n").unwrap();
    let report = compare(&args(&a, &b)).unwrap();
    assert!(
        report.measures.iter().all(|m| m.verdict == Verdict::Alike),
        "a shuffled copy differs: {:?}",
        report.measures
    );
}

#[test]
fn a_long_compare_says_on_stderr_that_it_takes_a_while() {
    let d = tmp("long");
    let small = d.join("small.csv");
    table(&small, 4, &[], None);
    let text = std::fs::read_to_string(&small).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    let rows: Vec<&str> = lines.collect();
    // 1,000 episodes a side: the measured rows repeated under new seeds.
    let mut big = format!("{header}\n");
    for i in 0..1000 {
        let f: Vec<&str> = rows[i % rows.len()].split(',').collect();
        big.push_str(&format!(
            "{},{},{},{}\n",
            f[0],
            f[1],
            2_000_000 + i,
            f[3..].join(",")
        ));
    }
    let (a, b) = (d.join("a.csv"), d.join("b.csv"));
    std::fs::write(&a, &big).unwrap();
    std::fs::write(&b, &big).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_epersist"))
        .args(["compare", "--rounds", "2000"])
        .arg(&a)
        .arg(&b)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("2000 episodes") && err.contains("takes a while"),
        "{err}"
    );
}
