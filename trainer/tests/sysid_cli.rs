//! The system-identification loop as a user runs it, through the `epersist` binary: capture the
//! simulated robot, fit it, replay the log on the fit; and every mistake a user can make on the
//! way refused with the reason, nothing saved overwritten.

use std::path::Path;
use std::process::{Command, Output};

mod common;
use common::Scratch;

/// This test's scratch directory: an empty directory, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::new("sysid", name)
}

fn epersist(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_epersist"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> String {
    let o = epersist(args);
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{args:?}: {out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// `eval`'s error for one episode of the PID on the robot file `robot`.
fn eval_config_fails(robot: &Path) -> String {
    fails(&[
        "eval",
        "--controller",
        "pid",
        "--episodes",
        "1",
        "--config",
        s(robot),
    ])
}

fn fails(args: &[&str]) -> String {
    let o = epersist(args);
    assert!(!o.status.success(), "{args:?} succeeded");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A 2048-step training run into `out` with `extra` arguments: a checkpoint made for a given
/// robot and loop, not a policy that balances.
fn quick_train(out: &Path, extra: &[&str]) {
    let mut a = vec![
        "train",
        "--steps",
        "2048",
        "--set",
        "eval.episodes=2",
        "--out",
        s(out),
    ];
    a.extend(extra);
    ok(&a);
}

/// The smallest `tune-pid` search: one episode, one random candidate beside the start.
const QUICK_TUNE: [&str; 6] = ["--episodes", "1", "--random", "1", "--local", "0"];

/// The `pid` row of an `eval` table, its values (the name column is as wide as the longest
/// name of that table).
fn pid_row(out: &str) -> String {
    out.lines()
        .find(|l| l.starts_with("pid "))
        .unwrap_or_else(|| panic!("no pid row: {out}"))
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

/// The replay's RMS from its report line.
fn rms(out: &str) -> f64 {
    let at = out.find("pitch RMS ").unwrap() + "pitch RMS ".len();
    out[at..].split('°').next().unwrap().parse().unwrap()
}

#[test]
fn capture_sysid_and_replay_close_the_loop_and_keep_what_was_saved() {
    let d = tmp("loop");
    let (log, robot) = (d.join("log.csv"), d.join("my-robot.toml"));
    let sets = [
        "--set",
        "sim.robot.motor_stall_torque=0.06",
        "--set",
        "sim.robot.motor_dead_zone=0.3",
        "--set",
        "sim.latency_ticks=1",
    ];
    let mut capture = vec!["capture", "--sim", "--seconds", "20", "--out", s(&log)];
    capture.extend(sets);
    let out = ok(&capture);
    assert!(out.contains("0 lost (tick gaps), 0 garbled lines"), "{out}");
    // A directory the fit cannot be written to is found before the fit.
    let e = fails(&["sysid", s(&log), "--out", "/proc/epersist-no.toml"]);
    assert!(e.contains("--out: /proc cannot be written"), "{e}");
    let out = ok(&["sysid", s(&log), "--out", s(&robot)]);
    assert!(out.contains("latency: 1 ticks"), "{out}");
    assert!(
        out.contains("not fitted:") && out.contains("gear_friction"),
        "{out}"
    );
    let text = std::fs::read_to_string(&robot).unwrap();
    assert!(text.contains("latency_ticks = 1"), "{text}");
    assert!(text.contains("motor_dead_zone = 0.3"), "{text}");
    // The loop `train` and `tune-pid` build on the file compensates the dead zone fitted, not
    // the defaults' 0.2 (`eval --config` below reads past it: the loop is the controllers').
    let t: toml::Table = text.parse().unwrap();
    let dz = t["sim"]["robot"]["motor_dead_zone"].as_float().unwrap();
    assert_eq!(t["sim"]["dead_zone_compensation"].as_float(), Some(dz));
    let cfg = epersist_config::train::resolve(
        Some(&robot),
        &[],
        None,
        epersist_config::train::EnvName::Twsbr,
    )
    .unwrap();
    let contract =
        epersist_robot::loop_config(&cfg.sim, epersist_firmware::defaults::SHIPPED_GAINS).unwrap();
    assert_eq!(contract.actuation.dead_zone(), dz as f32);
    // Evaluated on the fitted robot without a checkpoint made on it, the PID runs on the
    // defaults' loop, and eval says so.
    let out = ok(&[
        "eval",
        "--config",
        s(&robot),
        "--controller",
        "pid",
        "--episodes",
        "1",
    ]);
    assert!(
        out.contains("compensating a dead zone of 0.3") && out.contains("which compensates 0.2"),
        "{out}"
    );
    // Gains tuned on the fit record its loop, and eval says when they run on another.
    let pid = d.join("pid.toml");
    let tuned = ok(&[
        &["tune-pid", "--config", s(&robot)],
        &QUICK_TUNE[..],
        &["--out", s(&pid)],
    ]
    .concat());
    assert!(tuned.contains("of each of tilt10 ("), "{tuned}");
    let reference = common::reference();
    let out = ok(&[
        "eval",
        "--controller",
        s(&reference),
        "--controller",
        "pid",
        "--control",
        s(&pid),
        "--episodes",
        "1",
    ]);
    assert!(
        out.contains("PID gains were tuned on a loop compensating a dead zone of 0.3"),
        "{out}"
    );
    // Without a checkpoint they run on the loop they were tuned on: the loop a policy trained
    // on the same file brings (the same episodes give the same PID row), and no note.
    let run = d.join("fitted-run");
    quick_train(&run, &["--config", s(&robot)]);
    let eval_pid = |first: Option<&Path>| {
        let mut a = vec!["eval", "--config", s(&robot), "--episodes", "2"];
        if let Some(c) = first {
            a.extend(["--controller", s(c)]);
        }
        a.extend(["--controller", "pid", "--control", s(&pid)]);
        ok(&a)
    };
    let alone = eval_pid(None);
    assert!(!alone.contains("note:"), "{alone}");
    // An LQR beside that PID shares its loop, and is told so.
    let out = ok(&[
        "eval",
        "--config",
        s(&robot),
        "--episodes",
        "1",
        "--controller",
        "pid",
        "--controller",
        "lqr",
        "--control",
        s(&pid),
    ]);
    assert!(out.contains("note: `lqr` runs on the loop"), "{out}");
    let with_policy = eval_pid(Some(&run.join("best.safetensors")));
    assert_eq!(
        pid_row(&alone),
        pid_row(&with_policy),
        "{alone}\n{with_policy}"
    );
    // The robot file is what `eval --config` and `tune-pid --config` take; replayed on it, the
    // log is predicted better than on the defaults.
    let before = rms(&ok(&[
        "eval",
        "--replay",
        s(&log),
        "--plot",
        s(&d.join("a")),
    ]));
    let after = rms(&ok(&[
        "eval",
        "--replay",
        s(&log),
        "--config",
        s(&robot),
        "--plot",
        s(&d.join("b")),
    ]));
    assert!(after < 0.5 * before, "replay RMS {before}° → {after}°");
    assert!(d.join("b/replay.png").is_file() && d.join("b/replay.svg").is_file());
    // A window of the log is plotted on its own, the whole log's RMS still printed beside it.
    let out = ok(&[
        "eval",
        "--replay",
        s(&log),
        "--config",
        s(&robot),
        "--from",
        "5",
        "--to",
        "7.5",
        "--plot",
        s(&d.join("c")),
    ]);
    assert_eq!(rms(&out), after, "{out}");
    assert!(out.contains("from 5 s to 7.5 s, plotted"), "{out}");
    let svg = std::fs::read_to_string(d.join("c/replay.svg")).unwrap();
    let whole = std::fs::read_to_string(d.join("b/replay.svg")).unwrap();
    assert!(
        svg.len() < whole.len() / 2,
        "the window's plot is not smaller than the whole log's"
    );
    let e = fails(&[
        "eval",
        "--replay",
        s(&log),
        "--from",
        "5.0001",
        "--to",
        "5.0002",
    ]);
    assert!(e.contains("holds no predicted tick"), "{e}");
    for (from, to) in [("7", "5"), ("-1", "5"), ("25", "30"), ("NaN", "5")] {
        let (from_arg, to_arg) = (format!("--from={from}"), format!("--to={to}"));
        let e = fails(&["eval", "--replay", s(&log), &from_arg, &to_arg]);
        assert!(
            e.contains("is not a window of the log"),
            "{from}..{to}: {e}"
        );
    }
    // Without --to the window ends at the log's end, printed as its length is.
    let e = fails(&["eval", "--replay", s(&log), "--from", "100"]);
    assert!(e.contains("--to (the end, "), "{e}");
    let e = fails(&["eval", "--controller", "pid", "--from", "1"]);
    assert!(e.contains("--replay"), "{e}");
    // Nothing saved is overwritten.
    let e = fails(&["sysid", s(&log), "--out", s(&robot)]);
    assert!(e.contains("does not overwrite"), "{e}");
    assert_eq!(std::fs::read_to_string(&robot).unwrap(), text);
    let e = fails(&["capture", "--sim", "--seconds", "20", "--out", s(&log)]);
    assert!(e.contains("does not overwrite"), "{e}");
}

#[test]
fn bad_ports_files_and_flags_are_refused_with_the_reason() {
    let d = tmp("bad");
    let out = d.join("x.csv");
    let e = fails(&[
        "capture",
        "--port",
        "/dev/epersist-no-such-port",
        "--out",
        s(&out),
    ]);
    assert!(e.contains("--port /dev/epersist-no-such-port"), "{e}");
    // Not a typewriter: a device that is no terminal, and a directory, say what they are.
    let e = fails(&["capture", "--port", "/dev/null", "--out", s(&out)]);
    assert!(
        e.contains("no terminal") && !e.contains("typewriter"),
        "{e}"
    );
    let e = fails(&["capture", "--port", "/tmp", "--out", s(&out)]);
    assert!(e.contains("not a serial device"), "{e}");
    let e = fails(&[
        "capture",
        "--sim",
        "--sim-speed",
        "1e-300",
        "--out",
        s(&out),
    ]);
    assert!(e.contains("--sim-speed 1e-300"), "{e}");
    let e = fails(&[
        "capture",
        "--port",
        "/dev/null",
        "--set",
        "sim.robot.body_mass=0.2",
        "--out",
        s(&out),
    ]);
    assert!(e.contains("use them with --sim"), "{e}");
    let e = fails(&["capture", "--sim", "--set", "agent.lr=1", "--out", s(&out)]);
    assert!(e.contains("capture --sim takes sim.robot.*"), "{e}");
    // A noise-free IMU is refused at once: held still it repeats one sample, which the
    // firmware takes for a frozen sensor, so the robot would never arm (a 30 s wait).
    let started = std::time::Instant::now();
    let e = fails(&[
        "capture",
        "--sim",
        "--set",
        "sim.imu.noise=false",
        "--out",
        s(&out),
    ]);
    assert!(e.contains("sim.imu.noise = true"), "{e}");
    assert!(
        started.elapsed().as_secs() < 10,
        "refused before waiting to arm"
    );
    assert!(!out.exists());
    let e = fails(&["capture", "--sim", "--seconds", "0", "--out", s(&out)]);
    assert!(e.contains("--seconds 0 is not in (0, 300]"), "{e}");
    // A directory the log cannot be written to is found before the robot moves.
    let e = fails(&["capture", "--sim", "--out", "/proc/epersist-no-log.csv"]);
    assert!(e.contains("/proc cannot be written"), "{e}");
    // So is tune-pid's, before the search (which would be lost).
    let e = fails(&["tune-pid", "--out", "/proc/epersist-no.toml"]);
    assert!(e.contains("--out: /proc cannot be written"), "{e}");
    // What evaluates controllers is refused by a replay rather than ignored.
    for flag in [
        &["--json"][..],
        &["--csv", "x.csv"],
        &["--scenario", "push"],
    ] {
        let mut a = vec!["eval", "--replay", "log.csv"];
        a.extend_from_slice(flag);
        let e = fails(&a);
        assert!(e.contains("--replay replays a log"), "{a:?}: {e}");
    }
    // tune-pid tunes the environment its configuration names, and refuses one without a robot.
    let cartpole = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/cartpole.toml");
    let e = fails(&[
        "tune-pid",
        "--config",
        s(&cartpole),
        "--out",
        s(&d.join("tp.toml")),
    ]);
    assert!(e.contains("tune-pid needs a robot environment"), "{e}");
    // Gains that keep the robot up nowhere are not saved as a control file.
    let tp = d.join("weak.toml");
    let e = fails(&[
        "tune-pid",
        "--set",
        "sim.robot.motor_stall_torque=0.004",
        "--episodes",
        "2",
        "--random",
        "1",
        "--local",
        "0",
        "--out",
        s(&tp),
    ]);
    assert!(e.contains("no candidate kept the robot up"), "{e}");
    assert!(!tp.exists());
    // A push after the episode's end is refused, not scored as if it came.
    let e = fails(&[
        "eval",
        "--controller",
        "pid",
        "--scenario",
        "push",
        "--duration",
        "1",
    ]);
    assert!(e.contains("the push comes 2 s into the episode"), "{e}");
    let e = fails(&[
        "tune-pid",
        "--scenario",
        "push",
        "--set",
        "sim.episode_seconds=1",
        "--out",
        s(&d.join("tp.toml")),
    ]);
    assert!(e.contains("the push comes 2 s into the episode"), "{e}");
    assert!(!out.exists(), "a failed capture wrote {}", out.display());
    // A log that is not one, garbled, or cut off.
    let robot = d.join("r.toml");
    std::fs::write(&out, "hello\n").unwrap();
    let e = fails(&["sysid", s(&out), "--out", s(&robot)]);
    assert!(e.contains("x.csv:1: not an epersist capture"), "{e}");
    let header = epersist_sysid::log::HEADER;
    std::fs::write(
        &out,
        format!("# epersist capture tick_hz=200\n{header}\n0,1,2,3,4,5,6,7,8,9,10,11,12,13\n0,2,2"),
    )
    .unwrap();
    let e = fails(&["sysid", s(&out), "--out", s(&robot)]);
    assert!(
        e.contains("x.csv:3: duty_left 10 is outside [−1, 1]"),
        "{e}"
    );
    std::fs::write(
        &out,
        format!(
            "# epersist capture tick_hz=200\n{header}\n0,1,2,3,4,5,6,7,1,1,0.1,0.1,0.1,7\n0,2,2"
        ),
    )
    .unwrap();
    let e = fails(&["sysid", s(&out), "--out", s(&robot)]);
    assert!(e.contains("x.csv:4: the last line is cut off"), "{e}");
    let e = fails(&["sysid", "/dev/zero", "--out", s(&robot)]);
    assert!(e.contains("/dev/zero"), "{e}");
    let e = fails(&["sysid", s(&out), "--fit", "mass", "--out", s(&robot)]);
    assert!(e.contains("`mass` is not a fitted parameter"), "{e}");
    assert!(!robot.exists());
    // A training configuration is not a robot file.
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/twsbr.toml");
    let e = eval_config_fails(&cfg);
    assert!(e.contains("is used as a robot file"), "{e}");
    // The loop's compensation in a robot file is passed over by eval, but not unchecked.
    let bad = d.join("bad-compensation.toml");
    for (value, expected) in [
        ("1.5", "sim.dead_zone_compensation"),
        ("\"0.3\"", "expected f32"),
    ] {
        std::fs::write(&bad, format!("[sim]\ndead_zone_compensation = {value}\n")).unwrap();
        let e = eval_config_fails(&bad);
        assert!(
            e.contains("sim.dead_zone_compensation") && e.contains(expected),
            "{value}: {e}"
        );
    }
}

#[test]
fn a_robot_file_is_one_robot_whichever_checkpoint_comes_first() {
    // A partial robot file leaves its other keys at the defaults, as `train --config` reads it,
    // not at the values of the robot the first checkpoint was trained on: a policy trained on a
    // robot with twenty times the gyro noise and a tick more latency (its loop the defaults')
    // does not bring them into the evaluation beside it.
    let d = tmp("robot-file");
    let run = d.join("noisy");
    quick_train(
        &run,
        &[
            "--set",
            "sim.imu.gyro_noise_density=0.1",
            "--set",
            "sim.latency_ticks=1",
        ],
    );
    let robot = d.join("robot.toml");
    std::fs::write(&robot, "[sim.robot]\nmotor_dead_zone = 0.25\n").unwrap();
    let noisy = run.join("best.safetensors");
    let eval = |extra: &[&str]| {
        let mut a = vec!["eval", "--episodes", "3", "--controller", s(&noisy)];
        a.extend(extra);
        a.extend(["--controller", "pid"]);
        pid_row(&ok(&a))
    };
    let on_file = eval(&["--config", s(&robot)]);
    let alone = pid_row(&ok(&[
        "eval",
        "--episodes",
        "3",
        "--config",
        s(&robot),
        "--controller",
        "pid",
    ]));
    assert_eq!(on_file, alone);
    // A `--set` alone changes the robot the checkpoint was made for, noise included.
    let set = eval(&["--set", "sim.robot.motor_dead_zone=0.25"]);
    assert_ne!(set, alone);
}

#[test]
fn checkpoints_made_for_different_loop_contracts_are_not_evaluated_on_one() {
    // A policy trained on another robot has that robot's speed estimator in its loop contract;
    // run on the first checkpoint's contract it would be judged on a loop it never saw.
    let d = tmp("contracts");
    let run = d.join("other");
    quick_train(&run, &["--set", "sim.robot.motor_no_load_speed=25"]);
    let reference = common::reference();
    let other = run.join("best.safetensors");
    let e = fails(&[
        "eval",
        "--episodes",
        "1",
        "--controller",
        s(&reference),
        "--controller",
        s(&other),
    ]);
    assert!(e.contains("was made for another loop contract"), "{e}");
    // Each on its own, on the same robot, is fine.
    ok(&[
        "eval",
        "--episodes",
        "1",
        "--controller",
        s(&other),
        "--set",
        "sim.robot.motor_dead_zone=0.3",
    ]);
}

#[test]
fn outputs_robot_files_and_tuned_loops_are_refused_by_name_before_the_work() {
    let d = tmp("refusals");
    // An --out naming a directory, or a dangling link, is refused before the search (the
    // final write would refuse it only after the whole search).
    let tune = |out: &str| fails(&[&["tune-pid"], &QUICK_TUNE[..], &["--out", out]].concat());
    let dir_out = format!("{}/new/", s(&d));
    let e = tune(&dir_out);
    assert!(e.contains("names a directory"), "{e}");
    assert!(!d.join("new").exists(), "nothing made for a refused --out");
    let link = d.join("dangling.toml");
    std::os::unix::fs::symlink(d.join("nowhere"), &link).unwrap();
    let e = tune(s(&link));
    assert!(e.contains("exists"), "{e}");
    assert!(!d.join("nowhere").exists());
    // A robot file's out-of-range value is named with the file; the same value from --set is
    // not blamed on it.
    let robot_file = |name: &str, text: &str| {
        let f = d.join(name);
        std::fs::write(&f, text).unwrap();
        f
    };
    let eval_on = |file: &Path, extra: &[&str]| {
        let mut a = vec![
            "eval",
            "--episodes",
            "1",
            "--controller",
            "pid",
            "--config",
            s(file),
        ];
        a.extend(extra);
        epersist(&a)
    };
    let err = |o: Output| {
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(!e.contains("panicked"), "{e}");
        e
    };
    let neg = robot_file("neg.toml", "[sim.robot]\nbody_mass = -1\n");
    let e = err(eval_on(&neg, &[]));
    assert!(
        e.contains("neg.toml") && e.contains("sim.robot.body_mass"),
        "{e}"
    );
    // So does a replay on it (refused before the log is read).
    let e = err(epersist(&[
        "eval",
        "--replay",
        "no-log.csv",
        "--config",
        s(&neg),
    ]));
    assert!(
        e.contains("neg.toml") && e.contains("sim.robot.body_mass"),
        "{e}"
    );
    let fine = robot_file("fine.toml", "[sim.robot]\nmotor_dead_zone = 0.25\n");
    let e = err(eval_on(&fine, &["--set", "sim.robot.body_mass=-1"]));
    assert!(
        e.contains("sim.robot.body_mass") && !e.contains("fine.toml"),
        "{e}"
    );
    // `[[sim.robot]]` (an array of tables) is named for what it is.
    let e = err(eval_on(
        &robot_file("arr.toml", "[[sim.robot]]\nbody_mass = 0.2\n"),
        &[],
    ));
    assert!(
        e.contains("must be one table, [sim.robot]") && e.contains("an array"),
        "{e}"
    );
    // The loop's compensation has one limit, the firmware's: 0.95 runs, above it is refused.
    let dz = |v: &str| {
        robot_file(
            &format!("dz{v}.toml"),
            &format!("[sim]\ndead_zone_compensation = {v}\n"),
        )
    };
    assert!(eval_on(&dz("0.95"), &[]).status.success());
    assert!(err(eval_on(&dz("0.951"), &[])).contains("[0, 0.95]"));
    // A tuned loop's estimator with a key no estimator has is refused, not ignored; one out of
    // range names its value and the range.
    let control = d.join("control.toml");
    let shipped = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/control.toml"),
    )
    .unwrap();
    let eval_estimator = |estimator: &str| {
        std::fs::write(
            &control,
            format!(
                "{shipped}\n[tuned_on]\ndead_zone_compensation = 0.2\n\n[tuned_on.estimator]\n{estimator}"
            ),
        )
        .unwrap();
        fails(&[
            "eval",
            "--episodes",
            "1",
            "--controller",
            "pid",
            "--control",
            s(&control),
        ])
    };
    let e =
        eval_estimator("full_speed = 17.9\nwheel_radius = 0.025\ntime_constant = 0.06\nbar = 2\n");
    assert!(e.contains("bar"), "{e}");
    let e = eval_estimator("full_speed = 1e30\nwheel_radius = 0.025\ntime_constant = 0.06\n");
    assert!(
        e.contains("full_speed 1e30") && e.contains("[0.001, 1e6] rad/s"),
        "{e}"
    );
}
