//! Failures a user can cause, each refused with a message naming it (never a panic, a hang or a
//! lost file), and the sweep of the validation table over every numeric key of the defaults.

use std::path::{Path, PathBuf};

use clap::Parser;
use epersist_checkpoint::{ActionSpec, Checkpoint};
use epersist_config::ranges;
use epersist_config::train::{self as config, EnvName, TrainConfig};
use epersist_control::controllers::ControlConfig;
use epersist_export::quantize::QFormat;
use epersist_recipe::training::{RunOptions, train};
use epersist_robot::{RobotEnvConfig, TwsbrEnv};
use epersist_trainer::cmd::eval::{EvalArgs, eval};
use epersist_trainer::cmd::export::{ExportArgs, export};
use serde_json::Value;

mod common;
use common::{Scratch, reference};

/// This test's scratch directory: a fresh path, not created, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::unmade("rel", name)
}

fn opts(dir: &Path, resume: bool) -> RunOptions {
    RunOptions {
        out: Some(dir.to_path_buf()),
        quiet: true,
        resume,
    }
}

fn resolve(sets: &[&str]) -> Result<TrainConfig, String> {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    config::resolve(None, &sets, None, EnvName::Twsbr).map_err(|e| e.to_string())
}

/// Every file of `dir` with its bytes.
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.clone(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// A finished short CartPole run in `dir` (two periodic checkpoints).
fn short_run(dir: &Path) -> TrainConfig {
    let mut c = TrainConfig::defaults_for(EnvName::Cartpole);
    c.steps = 4_000;
    c.eval.interval_steps = 2_000;
    c.eval.episodes = 2;
    train(&c, &opts(dir, false)).unwrap();
    c
}

#[test]
fn a_gyro_too_noisy_for_zeroing_is_refused_and_never_hangs() {
    for v in ["0.3", "-1", "inf", "1e30"] {
        let e = resolve(&[&format!("sim.imu.gyro_noise_density={v}")]).unwrap_err();
        assert!(e.contains("gyro_noise_density"), "{v}: {e}");
    }
    // Built directly, the environment checks the same table: nothing reaches its reset's
    // zeroing with a gyro it cannot zero.
    let mut sim = RobotEnvConfig::default();
    sim.imu.gyro_noise_density = 0.3;
    let Err(e) = TwsbrEnv::new(sim) else {
        panic!("a gyro noise of 0.3 °/s/√Hz was accepted");
    };
    assert_eq!(e.key, "sim.imu.gyro_noise_density", "{e}");
    assert!(e.to_string().contains("[0, 0.1]"), "{e}");
}

#[test]
fn non_finite_or_negative_imu_settings_are_refused() {
    for set in [
        "sim.imu.accel_noise_density=nan",
        "sim.imu.gyro_residual_std=-0.1",
        "sim.imu.gyro_bias_walk=inf",
        "sim.imu.accel_residual_std=nan",
    ] {
        let key = set.split('=').next().unwrap();
        let e = resolve(&[set]).unwrap_err();
        assert!(e.contains(key), "{set}: {e}");
    }
}

#[test]
fn absurd_finite_values_are_refused() {
    let e = resolve(&["sim.robot.body_mass=1e30"]).unwrap_err();
    assert!(e.contains("sim.robot.body_mass") && e.contains("kg"), "{e}");
    let mut args = EvalArgs::new(&["pid"]);
    args.duration = Some(1e30);
    args.episodes = 1;
    let e = format!("{:#}", eval(&args).unwrap_err());
    assert!(e.contains("episode_seconds"), "{e}");
    let dir = tmp("absurd-values");
    std::fs::create_dir_all(&dir).unwrap();
    let params = dir.join("robot.toml");
    std::fs::write(&params, "body_mass = 1e30\n").unwrap();
    let a = epersist_trainer::cmd::analyze::AnalyzeArgs {
        params: Some(params),
        control: None,
        json: false,
        plot: None,
    };
    let e = format!(
        "{:#}",
        epersist_trainer::cmd::analyze::analyze(&a).unwrap_err()
    );
    assert!(e.contains("body_mass"), "{e}");
}

#[test]
fn set_env_chooses_the_environment_or_is_refused() {
    let e = resolve(&["env=bogus"]).unwrap_err();
    assert!(e.contains("env") && e.contains("bogus"), "{e}");
    let c = resolve(&["env=cartpole"]).unwrap();
    assert_eq!(c.env, EnvName::Cartpole);
    assert_eq!(c, TrainConfig::defaults_for(EnvName::Cartpole));
    let sets = vec!["env=cartpole".to_string()];
    let e = config::resolve(None, &sets, Some(EnvName::Twsbr), EnvName::Twsbr).unwrap_err();
    assert!(e.to_string().contains("disagree"), "{e}");
}

#[test]
fn negative_pid_gains_in_a_control_file_are_refused() {
    let dir = tmp("negative-gains");
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("control.toml");
    std::fs::write(&f, "[pid]\nkp = -4.0\n").unwrap();
    let e = format!("{:#}", ControlConfig::load(&f).unwrap_err());
    assert!(e.contains("pid.kp"), "{e}");
}

#[test]
fn bench_threads_are_bounded() {
    let r = epersist_trainer::cli::Cli::try_parse_from([
        "epersist",
        "bench",
        "env",
        "--threads",
        "100000",
    ]);
    let e = r.unwrap_err().to_string();
    assert!(e.contains("--threads") && e.contains("1024"), "{e}");
}

#[test]
fn bench_env_holds_the_robot_with_the_pid_and_refuses_it_for_cartpole() {
    use epersist_trainer::cmd::bench::{BenchController, BenchEnvArgs, env};
    let args = |e| BenchEnvArgs {
        env: e,
        envs: 1,
        seconds: 0.05,
        threads: Some(1),
        steps_per_join: 1,
        controller: BenchController::Pid,
    };
    env(&args(EnvName::Twsbr)).unwrap();
    let e = format!("{:#}", env(&args(EnvName::Cartpole)).unwrap_err());
    assert!(e.contains("--controller pid") && e.contains("robot"), "{e}");
}

#[test]
fn bench_env_refuses_a_fork_join_that_would_far_outlast_its_seconds() {
    use epersist_trainer::cmd::bench::{BenchController, BenchEnvArgs, env};
    let args = |envs, steps_per_join| BenchEnvArgs {
        env: EnvName::Twsbr,
        envs,
        seconds: 0.01,
        threads: Some(1),
        steps_per_join,
        controller: BenchController::Random,
    };
    // 2,048 robots × 4,096 steps: about a minute a join at ≈ 170,000 steps/s.
    let e = format!("{:#}", env(&args(2048, 4096)).unwrap_err());
    assert!(
        e.contains("fork-join") && e.contains("--steps-per-join") && e.contains("--seconds"),
        "{e}"
    );
    env(&args(8, 16)).unwrap();
}

#[test]
fn a_refused_resume_writes_nothing() {
    let dir = tmp("refused-resume");
    let cfg = short_run(&dir);
    let before = snapshot(&dir);
    let mut bigger = cfg.clone();
    bigger.steps = 8_000;
    bigger.agent.a2c_mut().unwrap().hidden = vec![8];
    assert!(train(&bigger, &opts(&dir, true)).is_err());
    assert_eq!(
        snapshot(&dir),
        before,
        "a refused resume changed the run directory"
    );
}

#[test]
fn a_budget_below_the_steps_done_is_refused() {
    let dir = tmp("budget-below");
    let mut cfg = short_run(&dir);
    let before = snapshot(&dir);
    cfg.steps = 1_000;
    let e = format!("{:#}", train(&cfg, &opts(&dir, true)).unwrap_err());
    assert!(
        e.contains("4000 steps") && e.contains("steps = 1000"),
        "{e}"
    );
    assert_eq!(snapshot(&dir), before);
}

#[test]
fn a_changed_network_is_refused_on_resume() {
    let dir = tmp("changed-network");
    let mut cfg = short_run(&dir);
    cfg.steps = 8_000;
    cfg.agent.a2c_mut().unwrap().hidden = vec![32, 32];
    let e = format!("{:#}", train(&cfg, &opts(&dir, true)).unwrap_err());
    assert!(e.contains("agent.hidden") && e.contains("[32, 32]"), "{e}");
    let ck = Checkpoint::load(&dir.join("latest.safetensors")).unwrap();
    assert_eq!(ck.meta.network.actor_hidden, vec![64, 64]);
    let written = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(written.contains("hidden = [\n    64,\n    64,\n]") || written.contains("[64, 64]"));
}

#[test]
fn a_used_run_directory_is_never_overwritten() {
    let dir = tmp("used-dir");
    let cfg = short_run(&dir);
    std::fs::remove_file(dir.join("latest.safetensors")).unwrap();
    std::fs::write(dir.join("notes.txt"), "mine").unwrap();
    let before = snapshot(&dir);
    let e = format!("{:#}", train(&cfg, &opts(&dir, false)).unwrap_err());
    assert!(e.contains("not empty"), "{e}");
    assert_eq!(
        snapshot(&dir),
        before,
        "a new run wrote into a used directory"
    );
    // An empty directory is fine.
    let empty = tmp("used-dir-empty");
    std::fs::create_dir_all(&empty).unwrap();
    let mut c = cfg.clone();
    c.steps = 500;
    c.eval.interval_steps = 500;
    train(&c, &opts(&empty, false)).unwrap();
}

use epersist_recipe::run_lock::RunLock as RunLockProbe;

#[test]
fn a_run_directory_another_process_trains_in_is_refused() {
    let dir = tmp("locked-dir");
    let mut cfg = short_run(&dir);
    let before = snapshot(&dir);
    // Another process's lock (the lock is per open file, so a second one in this process
    // conflicts the same way).
    let held = epersist_recipe::run_lock::RunLock::acquire(&dir).unwrap();
    cfg.steps = 6_000;
    let e = format!("{:#}", train(&cfg, &opts(&dir, true)).unwrap_err());
    assert!(e.contains("another epersist process is training"), "{e}");
    assert_eq!(snapshot(&dir), before, "a refused resume changed the run");
    // A new run into an empty directory that is locked is refused too.
    let empty = tmp("locked-dir-empty");
    std::fs::create_dir_all(&empty).unwrap();
    let other = epersist_recipe::run_lock::RunLock::acquire(&empty).unwrap();
    let e = format!("{:#}", train(&cfg, &opts(&empty, false)).unwrap_err());
    assert!(e.contains("another epersist process is training"), "{e}");
    // Once let go (a finished or killed process), the resume goes ahead; the lock file left
    // behind does not make a directory count as used.
    drop((held, other));
    train(&cfg, &opts(&dir, true)).unwrap();
    // The lock is held for the whole run: taken while a run is under way, it is refused.
    let busy = tmp("locked-dir-busy");
    let mut long = cfg.clone();
    long.steps = 100_000;
    long.target_return = None;
    let run = {
        let (long, busy) = (long.clone(), busy.to_path_buf());
        std::thread::spawn(move || train(&long, &opts(&busy, false)))
    };
    let started = std::time::Instant::now();
    while !busy.join("config.toml").exists() {
        assert!(started.elapsed().as_secs() < 60, "the run never started");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let e = format!("{:#}", RunLockProbe::acquire(&busy).unwrap_err());
    assert!(e.contains("another epersist process is training"), "{e}");
    run.join().unwrap().unwrap();
    let mut c = cfg.clone();
    c.steps = 500;
    c.eval.interval_steps = 500;
    train(&c, &opts(&empty, false)).unwrap();
}

#[test]
fn partial_writes_of_a_killed_run_are_removed_on_resume() {
    let dir = tmp("partial-writes");
    let mut cfg = short_run(&dir);
    let partial = dir.join(".latest.safetensors.tmp-4242");
    std::fs::write(&partial, b"half a checkpoint").unwrap();
    cfg.steps = 6_000;
    train(&cfg, &opts(&dir, true)).unwrap();
    assert!(!partial.exists());
}

/// The reference checkpoint with its action bounds replaced.
fn with_bounds(dir: &Path, name: &str, low: Vec<f32>, high: Vec<f32>) -> PathBuf {
    let mut ck = Checkpoint::load(&reference()).unwrap();
    ck.meta.env.action = ActionSpec::Box { low, high };
    let p = dir.join(name);
    // Written raw: `save` would refuse nothing, the reader is what is tested.
    std::fs::write(&p, ck.to_bytes().unwrap()).unwrap();
    p
}

#[test]
fn crossed_or_empty_action_bounds_are_refused_by_eval_and_export() {
    let dir = tmp("crossed-bounds");
    std::fs::create_dir_all(&dir).unwrap();
    for (name, low, high) in [
        ("crossed.safetensors", vec![1.0], vec![-1.0]),
        ("empty.safetensors", vec![], vec![]),
    ] {
        let p = with_bounds(&dir, name, low, high);
        let e = format!("{:#}", Checkpoint::load(&p).unwrap_err());
        assert!(e.contains(name) && e.contains("action"), "{e}");
        let mut args = EvalArgs::new(&[p.to_str().unwrap()]);
        args.episodes = 1;
        assert!(eval(&args).is_err());
    }
}

#[test]
fn infinite_bounds_and_exports_above_the_error_target_are_refused() {
    let dir = tmp("infinite-bounds");
    std::fs::create_dir_all(&dir).unwrap();
    // Bounds of ±1e39 (beyond f32: they read as infinite), written as a careless tool would,
    // in format 2 (a format 3 file so patched fails its integrity check first; see
    // export/checkpoint/tests/integrity.rs).
    let p = with_bounds(
        &dir,
        "inf.safetensors",
        vec![-1_000_000.0],
        vec![1_000_000.0],
    );
    let mut v2 = Checkpoint::load(&p).unwrap();
    v2.meta.format_version = 2;
    v2.meta.learner = None;
    v2.meta.planned_steps = None;
    std::fs::write(&p, v2.to_bytes().unwrap()).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let patched = bytes_replace(&bytes, b"-1000000.0", b"-1e39     ");
    let patched = bytes_replace(&patched, b"1000000.0", b"1e39     ");
    assert_ne!(patched, bytes, "bounds not found in the header");
    std::fs::write(&p, patched).unwrap();
    let e = format!("{:#}", Checkpoint::load(&p).unwrap_err());
    assert!(e.contains("inf.safetensors") && e.contains("finite"), "{e}");
    // One huge weight: the export's error is far above the target, nothing is written.
    let mut ck = Checkpoint::load(&reference()).unwrap();
    ck.tensors.get_mut("actor.0.weight").unwrap().data[0] = 3e38;
    let big = dir.join("big.safetensors");
    std::fs::write(&big, ck.to_bytes().unwrap()).unwrap();
    let out = dir.join("big.q15.rs");
    let args = ExportArgs {
        checkpoint: big,
        format: QFormat::Q15,
        out: Some(out.clone()),
        report: false,
        episodes: 2,
    };
    let e = format!("{:#}", export(&args).unwrap_err());
    assert!(e.contains("target") && e.contains("nothing written"), "{e}");
    assert!(!out.exists());
}

/// `haystack` with every `from` replaced by `to` (same length).
fn bytes_replace(haystack: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
    assert_eq!(from.len(), to.len());
    let mut out = haystack.to_vec();
    let mut i = 0;
    while i + from.len() <= out.len() {
        if &out[i..i + from.len()] == from {
            out[i..i + from.len()].copy_from_slice(to);
            i += from.len();
        } else {
            i += 1;
        }
    }
    out
}

/// Dotted keys of every number in `v`.
fn numeric_keys(v: &Value, prefix: &str, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            for (k, c) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                numeric_keys(c, &key, out);
            }
        }
        Value::Array(a) if a.iter().any(Value::is_number) => out.push(prefix.to_string()),
        Value::Number(_) => out.push(prefix.to_string()),
        _ => {}
    }
}

#[test]
fn the_validation_table_covers_every_numeric_key_and_refuses_out_of_range_values_by_name() {
    // Keys come from the serialised defaults, so a key added later is swept too.
    let mut keys = Vec::new();
    for env in [EnvName::Twsbr, EnvName::Cartpole] {
        numeric_keys(
            &serde_json::to_value(TrainConfig::defaults_for(env)).unwrap(),
            "",
            &mut keys,
        );
    }
    numeric_keys(
        &serde_json::to_value(ControlConfig::default()).unwrap(),
        "",
        &mut keys,
    );
    keys.sort();
    keys.dedup();
    assert!(keys.len() > 70, "only {} keys found", keys.len());
    let missing: Vec<&String> = keys.iter().filter(|k| ranges::rule(k).is_none()).collect();
    assert!(missing.is_empty(), "keys without a range: {missing:?}");
    let mut checked = 0;
    for key in keys
        .iter()
        .filter(|k| !k.starts_with("pid.") && !k.starts_with("lqr."))
    {
        let rule = ranges::rule(key).unwrap();
        let is_array = key == "agent.hidden";
        for (text, v) in [
            ("nan", f64::NAN),
            ("inf", f64::INFINITY),
            ("-inf", f64::NEG_INFINITY),
            ("-1", -1.0),
            ("0", 0.0),
            ("1e30", 1e30),
        ] {
            let value = if is_array {
                format!("[{text}]")
            } else {
                text.to_string()
            };
            let r = resolve(&[&format!("{key}={value}")]);
            let admitted =
                v.is_finite() && v <= rule.hi && (v > rule.lo || (!rule.open_lo && v == rule.lo));
            match r {
                Ok(_) => assert!(admitted, "`{key}={value}` was accepted outside {rule:?}"),
                Err(e) => {
                    // In range but refused by a rule relating keys (e.g. start < max pitch) is
                    // fine; a refusal must name the key (its last part, for a parse error).
                    let last = key.rsplit('.').next().unwrap();
                    assert!(
                        e.contains(last),
                        "`{key}={value}` refused without naming it: {e}"
                    );
                }
            }
            checked += 1;
        }
    }
    // The control file's keys, through its loader.
    let dir = tmp("sweep");
    std::fs::create_dir_all(&dir).unwrap();
    for key in keys
        .iter()
        .filter(|k| k.starts_with("pid.") || k.starts_with("lqr."))
    {
        let (section, name) = key.split_once('.').unwrap();
        let is_array = key == "lqr.q";
        for text in ["nan", "inf", "-1", "1e30"] {
            let value = if is_array {
                format!("[{text}, 1, 1, 1]")
            } else {
                text.to_string()
            };
            let f = dir.join("c.toml");
            std::fs::write(&f, format!("[{section}]\n{name} = {value}\n")).unwrap();
            let e = format!("{:#}", ControlConfig::load(&f).unwrap_err());
            assert!(e.contains(name), "{key}={value}: {e}");
            checked += 1;
        }
    }
    assert!(checked > 400);
}

// Regression tests of what a hostile-user probe of this session's build found.

#[test]
fn probe_a_device_or_directory_is_refused_instead_of_read_for_ever() {
    let e = format!(
        "{:#}",
        Checkpoint::load(Path::new("/dev/zero")).unwrap_err()
    );
    assert!(
        e.contains("/dev/zero") && e.contains("not a regular file"),
        "{e}"
    );
    let args = ExportArgs {
        checkpoint: PathBuf::from("/dev/zero"),
        format: QFormat::Q15,
        out: Some(tmp("probe-dev").join("x.rs")),
        report: false,
        episodes: 1,
    };
    assert!(export(&args).is_err());
    let e = config::resolve(Some(Path::new("/dev/zero")), &[], None, EnvName::Twsbr).unwrap_err();
    assert!(e.to_string().contains("/dev/zero"), "{e}");
}

#[test]
fn probe_a_missing_checkpoint_is_named_with_its_reason_once() {
    // The CLI prints the whole chain (`{:#}`): the I/O reason must appear once, not twice.
    let e = format!(
        "{:#}",
        anyhow::Error::from(
            Checkpoint::load(Path::new("/nonexistent-epersist.safetensors")).unwrap_err()
        )
    );
    assert!(
        e.contains("cannot read /nonexistent-epersist.safetensors"),
        "{e}"
    );
    assert_eq!(e.matches("No such file").count(), 1, "{e}");
}

#[test]
fn probe_degenerate_masses_rollouts_and_networks_are_refused() {
    for (set, key) in [
        ("sim.robot.pendulum_mass=0", "pendulum_mass"),
        ("sim.robot.body_mass=1e-9", "body_mass"),
        ("agent.n_steps=4096", "agent.n_steps"),
        ("agent.hidden=[8,8,8,8,8,8,8,8,8]", "agent.hidden"),
        ("sim.robot.body_mass=NaN", "sim.robot.body_mass"),
    ] {
        let mut sets = vec![set];
        if set.starts_with("agent.n_steps") {
            sets.push("envs=4096");
        }
        let e = resolve(&sets).unwrap_err();
        assert!(e.contains(key), "{set}: {e}");
    }
    // A budget smaller than one rollout would train more than asked.
    let e = resolve(&["agent.n_steps=1000", "envs=64", "steps=2000"]).unwrap_err();
    assert!(e.contains("steps") && e.contains("rollout"), "{e}");
    assert!(resolve(&["eval.episodes=2\nsim.robot.body_mass=50"]).is_err());
}

#[test]
fn probe_the_adam_optimizer_can_be_chosen_from_a_file_or_a_set() {
    let c = resolve(&["agent.optimizer.kind=\"adam\""]).unwrap();
    assert!(matches!(
        c.agent.a2c().unwrap().optimizer,
        epersist_agent::optim::OptimizerConfig::Adam { .. }
    ));
    let dir = tmp("probe-adam");
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("a.toml");
    std::fs::write(&f, "[agent.optimizer]\nkind = \"adam\"\nbeta1 = 0.8\n").unwrap();
    let c = config::resolve(Some(&f), &[], None, EnvName::Twsbr).unwrap();
    assert!(matches!(
        c.agent.a2c().unwrap().optimizer,
        epersist_agent::optim::OptimizerConfig::Adam { beta1, .. } if beta1 == 0.8
    ));
}

#[test]
fn probe_outputs_never_overwrite_the_inputs() {
    let dir = tmp("probe-out");
    std::fs::create_dir_all(&dir).unwrap();
    let ck = dir.join("g.safetensors");
    std::fs::copy(reference(), &ck).unwrap();
    let before = std::fs::read(&ck).unwrap();
    let args = ExportArgs {
        checkpoint: ck.clone(),
        format: QFormat::Q15,
        out: Some(ck.clone()),
        report: false,
        episodes: 1,
    };
    assert!(format!("{:#}", export(&args).unwrap_err()).contains("overwritten"));
    let mut e = EvalArgs::new(&[ck.to_str().unwrap()]);
    e.csv = Some(ck.clone());
    e.episodes = 1;
    assert!(format!("{:#}", eval(&e).unwrap_err()).contains("overwritten"));
    assert_eq!(std::fs::read(&ck).unwrap(), before);
}

#[test]
fn probe_outputs_replace_only_their_own_earlier_files() {
    let dir = tmp("probe-own");
    std::fs::create_dir_all(&dir).unwrap();
    let ck = dir.join("g.safetensors");
    std::fs::copy(reference(), &ck).unwrap();
    // Another run's files where an output is asked for.
    let other = dir.join("other.safetensors");
    std::fs::copy(reference(), &other).unwrap();
    let summary = dir.join("summary.json");
    std::fs::write(&summary, "{\"steps\": 4000}\n").unwrap();
    let kept = [
        (other.clone(), std::fs::read(&other).unwrap()),
        (summary.clone(), std::fs::read(&summary).unwrap()),
    ];
    let export_to = |out: &Path| {
        export(&ExportArgs {
            checkpoint: ck.clone(),
            format: QFormat::Q15,
            out: Some(out.to_path_buf()),
            report: false,
            episodes: 10,
        })
    };
    let eval_to = |csv: Option<&Path>, episodes_csv: Option<&Path>| {
        let mut e = EvalArgs::new(&["pid"]);
        e.csv = csv.map(Path::to_path_buf);
        e.episodes_csv = episodes_csv.map(Path::to_path_buf);
        e.episodes = 1;
        eval(&e)
    };
    for (p, _) in &kept {
        let e = format!("{:#}", export_to(p).unwrap_err());
        assert!(
            e.contains("is not a policy source written by epersist export"),
            "{e}"
        );
        for e in [eval_to(Some(p), None), eval_to(None, Some(p))] {
            let e = format!("{:#}", e.unwrap_err());
            assert!(e.contains("replaces only its own earlier output"), "{e}");
        }
    }
    for (p, bytes) in &kept {
        assert_eq!(&std::fs::read(p).unwrap(), bytes, "{} changed", p.display());
    }
    // Each command's own earlier output is replaced, as re-running it asks.
    let (rs, csv, table) = (dir.join("p.rs"), dir.join("m.csv"), dir.join("e.csv"));
    for _ in 0..2 {
        export_to(&rs).unwrap();
        eval_to(Some(&csv), Some(&table)).unwrap();
    }
    assert!(
        std::fs::read_to_string(&rs)
            .unwrap()
            .starts_with("// @generated")
    );
    // A table of one kind is not the other's earlier output.
    let e = format!("{:#}", eval_to(Some(&table), None).unwrap_err());
    assert!(e.contains("is not a metrics table"), "{e}");
    let e = format!("{:#}", eval_to(None, Some(&csv)).unwrap_err());
    assert!(e.contains("is not a per-episode table"), "{e}");
    let e = format!("{:#}", export_to(&dir).unwrap_err());
    assert!(e.contains("names a directory"), "{e}");
}

#[cfg(unix)]
#[test]
fn probe_outputs_through_links_pipes_and_edited_tables() {
    let dir = tmp("probe-links");
    std::fs::create_dir_all(&dir).unwrap();
    let eval_csv = |csv: &Path| {
        let mut e = EvalArgs::new(&["pid"]);
        e.csv = Some(csv.to_path_buf());
        e.episodes = 1;
        eval(&e)
    };
    // A link to an earlier table: the table it names is replaced, the link kept.
    let table = dir.join("m.csv");
    eval_csv(&table).unwrap();
    let link = dir.join("latest.csv");
    std::os::unix::fs::symlink(&table, &link).unwrap();
    std::fs::write(&table, "controller,success_rate,old columns\n").unwrap();
    eval_csv(&link).unwrap();
    assert!(link.symlink_metadata().unwrap().file_type().is_symlink());
    let text = std::fs::read_to_string(&table).unwrap();
    assert!(
        text.starts_with("controller,success_rate,settled_rate"),
        "{text}"
    );
    // A table a spreadsheet saved with a byte-order mark is still the command's own.
    std::fs::write(&table, format!("\u{feff}{text}")).unwrap();
    eval_csv(&table).unwrap();
    // A dangling link, a pipe, a file named as a directory: refused, before the work.
    let dangling = dir.join("dangling.csv");
    std::os::unix::fs::symlink(dir.join("nothing"), &dangling).unwrap();
    let e = format!("{:#}", eval_csv(&dangling).unwrap_err());
    assert!(e.contains("symbolic link to nothing"), "{e}");
    let fifo = dir.join("fifo.csv");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    let e = format!("{:#}", eval_csv(&fifo).unwrap_err());
    assert!(e.contains("not a regular file"), "{e}");
    let slash = PathBuf::from(format!("{}/", table.display()));
    let e = format!("{:#}", eval_csv(&slash).unwrap_err());
    assert!(e.contains("names a directory"), "{e}");
    // --csv naming one of --plot's files.
    let mut e = EvalArgs::new(&["pid"]);
    e.plot = Some(dir.join("plots"));
    e.csv = Some(dir.join("plots/fig6.csv"));
    e.episodes = 1;
    let e = format!("{:#}", eval(&e).unwrap_err());
    assert!(e.contains("one of --plot's files (fig6.csv)"), "{e}");
}

#[test]
fn probe_a_resume_that_would_do_nothing_or_change_the_run_is_refused() {
    let dir = tmp("probe-resume");
    let cfg = short_run(&dir);
    let before = snapshot(&dir);
    // Nothing left to do.
    let e = format!("{:#}", train(&cfg, &opts(&dir, true)).unwrap_err());
    assert!(e.contains("budget"), "{e}");
    // Another environment, another normalisation.
    let mut other = TrainConfig::defaults_for(EnvName::Twsbr);
    other.steps = 8_000;
    assert!(train(&other, &opts(&dir, true)).is_err());
    let mut c = cfg.clone();
    c.steps = 8_000;
    let a2c = c.agent.a2c_mut().unwrap();
    a2c.normalize_obs = !a2c.normalize_obs;
    let e = format!("{:#}", train(&c, &opts(&dir, true)).unwrap_err());
    assert!(e.contains("normalize_obs"), "{e}");
    assert_eq!(snapshot(&dir), before);
}

#[test]
fn probe_a_resume_that_would_change_the_firmware_loop_is_refused() {
    // A checkpoint carries the loop it was trained in; half a run on one loop and half on
    // another (e.g. `--set sim.dead_zone_compensation=…` on a resume) is neither.
    let dir = tmp("probe-resume-loop");
    let mut c = TrainConfig::defaults_for(EnvName::Twsbr);
    c.steps = 2_000;
    c.eval.interval_steps = 1_000;
    c.eval.episodes = 1;
    train(&c, &opts(&dir, false)).unwrap();
    let before = snapshot(&dir);
    let mut other = c.clone();
    other.steps = 4_000;
    other.sim.dead_zone_compensation = 0.1;
    let e = format!("{:#}", train(&other, &opts(&dir, true)).unwrap_err());
    assert!(e.contains("keeps its loop"), "{e}");
    assert_eq!(snapshot(&dir), before);
    let mut same = c.clone();
    same.steps = 4_000;
    train(&same, &opts(&dir, true)).unwrap();
}

#[test]
fn probe_lqr_weights_of_the_wrong_length_or_without_a_pitch_weight_are_refused() {
    let dir = tmp("probe-lqr");
    std::fs::create_dir_all(&dir).unwrap();
    for q in ["[1.0, 1.0, 1.0, 1.0, 5.0]", "[0.0, 0.0, 0.0, 0.0]"] {
        let f = dir.join("c.toml");
        std::fs::write(&f, format!("[lqr]\nq = {q}\n")).unwrap();
        let e = format!("{:#}", ControlConfig::load(&f).unwrap_err());
        assert!(e.contains("lqr.q"), "{q}: {e}");
    }
}

#[test]
fn probe_a_flag_and_a_set_of_the_same_key_are_refused() {
    let args = epersist_trainer::cli::Cli::try_parse_from([
        "epersist",
        "train",
        "--steps",
        "2000",
        "--set",
        "steps=-5",
        "--quiet",
        "--out",
        "/nonexistent-epersist-probe",
    ])
    .unwrap();
    let e = format!("{:#}", epersist_trainer::cli::run(args).unwrap_err());
    assert!(e.contains("given both"), "{e}");
    assert!(
        epersist_trainer::cli::Cli::try_parse_from([
            "epersist",
            "train",
            "--seed",
            "9223372036854775808"
        ])
        .is_err()
    );
}

#[test]
fn a_run_stopped_before_its_first_checkpoint_says_what_to_do() {
    let dir = tmp("before-first");
    std::fs::create_dir_all(dir.join("tb")).unwrap();
    std::fs::write(
        dir.join("config.toml"),
        TrainConfig::defaults_for(EnvName::Cartpole).to_toml(),
    )
    .unwrap();
    let cfg = TrainConfig::defaults_for(EnvName::Cartpole);
    for resume in [false, true] {
        let e = format!("{:#}", train(&cfg, &opts(&dir, resume)).unwrap_err());
        assert!(
            e.contains("before its first checkpoint") && e.contains("remove the directory"),
            "resume {resume}: {e}"
        );
    }
}

#[test]
fn a_controller_that_is_not_a_regular_file_is_named_so() {
    for path in ["/dev/zero", "/tmp"] {
        let e = format!("{:#}", eval(&EvalArgs::new(&[path])).unwrap_err());
        assert!(
            e.contains("not a regular file") && !e.contains("no such file"),
            "{path}: {e}"
        );
    }
}

#[test]
fn outputs_with_the_longest_legal_name_are_written_and_longer_ones_refused_first() {
    let dir = tmp("long-names");
    std::fs::create_dir_all(&dir).unwrap();
    let legal = dir.join(format!("{}.csv", "m".repeat(250)));
    let mut e = EvalArgs::new(&["pid"]);
    e.episodes = 1;
    e.csv = Some(legal.clone());
    eval(&e).unwrap();
    assert!(legal.is_file());
    let too_long = dir.join(format!("{}.csv", "m".repeat(260)));
    e.csv = Some(too_long);
    let t = std::time::Instant::now();
    let err = format!("{:#}", eval(&e).unwrap_err());
    assert!(err.contains("--csv") && err.contains("255"), "{err}");
    assert!(!err.contains("--out"), "names another flag: {err}");
    // Refused before the episodes ran.
    assert!(t.elapsed() < std::time::Duration::from_secs(2));
}
#[test]
fn plots_replace_only_their_own_earlier_files() {
    use epersist_trainer::cmd::analyze::{AnalyzeArgs, analyze};
    let dir = tmp("plots-own");
    std::fs::create_dir_all(&dir).unwrap();
    // The user's own figure of the same name.
    let foreign = dir.join("fig6.png");
    std::fs::write(&foreign, b"the user's figure").unwrap();
    let mut e = EvalArgs::new(&["pid"]);
    e.episodes = 1;
    e.plot = Some(dir.to_path_buf());
    let err = format!("{:#}", eval(&e).unwrap_err());
    assert!(
        err.contains("fig6.png") && err.contains("did not write"),
        "{err}"
    );
    assert_eq!(std::fs::read(&foreign).unwrap(), b"the user's figure");
    // Into a fresh directory, and again over its own files.
    std::fs::remove_file(&foreign).unwrap();
    eval(&e).unwrap();
    eval(&e).unwrap();
    assert!(dir.join("fig6.png").is_file() && dir.join("fig6.csv").is_file());
    // analyze's files likewise.
    let analyze_dir = tmp("plots-own-analyze");
    std::fs::create_dir_all(&analyze_dir).unwrap();
    std::fs::write(analyze_dir.join("closed_loop_step.svg"), b"mine").unwrap();
    let args = AnalyzeArgs {
        params: None,
        control: None,
        json: false,
        plot: Some(analyze_dir.to_path_buf()),
    };
    let err = format!("{:#}", analyze(&args).unwrap_err());
    assert!(err.contains("closed_loop_step.svg"), "{err}");
    // Nothing of analyze's was written beside the refused file.
    assert!(!analyze_dir.join("open_loop_impulse.png").exists());
    assert_eq!(
        std::fs::read(analyze_dir.join("closed_loop_step.svg")).unwrap(),
        b"mine"
    );
}

/// The reference checkpoint with one edit that keeps its length: a bit of an actor weight
/// flipped, the activation renamed, or an action bound changed.
fn corrupted(edit: &str) -> Vec<u8> {
    let mut bytes = std::fs::read(reference()).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let replace = |bytes: &mut Vec<u8>, from: &str, to: &str| {
        assert_eq!(from.len(), to.len());
        let head = &bytes[8..8 + n];
        let at = head
            .windows(from.len())
            .position(|w| w == from.as_bytes())
            .unwrap_or_else(|| panic!("`{from}` is not in the header"));
        bytes[8 + at..8 + at + to.len()].copy_from_slice(to.as_bytes());
    };
    match edit {
        "weight" => {
            let start = header["actor.0.weight"]["data_offsets"][0]
                .as_u64()
                .unwrap() as usize;
            bytes[8 + n + start + 5] ^= 0x10;
        }
        // The metadata is a JSON string inside the header: its quotes are escaped there.
        "activation" => replace(&mut bytes, r#"\"tanh\""#, r#"\"relu\""#),
        "bound" => replace(&mut bytes, r#"low\":[-1.0]"#, r#"low\":[-9.0]"#),
        _ => unreachable!(),
    }
    bytes
}

#[test]
fn a_corrupted_checkpoint_is_refused_by_every_reader_naming_the_file() {
    let dir = tmp("corrupt");
    std::fs::create_dir_all(&dir).unwrap();
    for edit in ["weight", "activation", "bound"] {
        let bad = dir.join(format!("{edit}.safetensors"));
        std::fs::write(&bad, corrupted(edit)).unwrap();
        let named = |who: &str, e: String| {
            assert!(
                e.contains(&*bad.to_string_lossy()) && e.contains("integrity"),
                "{who}, {edit}: {e}"
            );
        };
        // eval, export, the firmware build's embedding, and resume.
        named(
            "eval",
            format!(
                "{:#}",
                eval(&EvalArgs::new(&[bad.to_str().unwrap()])).unwrap_err()
            ),
        );
        let args = ExportArgs {
            checkpoint: bad.clone(),
            format: QFormat::Q15,
            out: Some(dir.join(format!("{edit}.rs"))),
            report: false,
            episodes: 2,
        };
        named("export", format!("{:#}", export(&args).unwrap_err()));
        assert!(!dir.join(format!("{edit}.rs")).exists());
        named(
            "EPERSIST_POLICY",
            epersist_export::embed::embed_source(&bad)
                .unwrap_err()
                .to_string(),
        );
        let run = dir.join(format!("run-{edit}"));
        std::fs::create_dir_all(&run).unwrap();
        std::fs::copy(&bad, run.join("latest.safetensors")).unwrap();
        let cfg = TrainConfig::defaults_for(EnvName::Twsbr);
        std::fs::write(run.join("config.toml"), cfg.to_toml()).unwrap();
        let e = format!("{:#}", train(&cfg, &opts(&run, true)).unwrap_err());
        assert!(e.contains("integrity"), "resume, {edit}: {e}");
    }
}

#[test]
fn an_exported_source_with_a_changed_array_is_refused_by_the_firmware_build() {
    let dir = tmp("corrupt-source");
    std::fs::create_dir_all(&dir).unwrap();
    let good = Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware/policy/reference.q15.rs");
    let text = std::fs::read_to_string(&good).unwrap();
    // One weight's digit changed, deep in an array.
    let at = text.rfind("W0: [").unwrap() + 40;
    let digit = text[at..].find(|c: char| c.is_ascii_digit()).unwrap() + at;
    let mut bad = text.into_bytes();
    bad[digit] = if bad[digit] == b'1' { b'2' } else { b'1' };
    let path = dir.join("edited.rs");
    std::fs::write(&path, &bad).unwrap();
    let e = epersist_export::embed::embed_source(&path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("edited.rs") && e.contains("hash"), "{e}");
}
