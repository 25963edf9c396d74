//! The configuration: shipped files equal the defaults, bad input is refused naming the key.

use epersist_config::train::{EnvName, TrainConfig, resolve};
use std::path::Path;

fn file(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join("configs")
        .join(name)
}

#[test]
fn shipped_configs_are_exactly_the_defaults() {
    let twsbr = resolve(Some(&file("twsbr.toml")), &[], None, EnvName::Cartpole).unwrap();
    assert_eq!(twsbr, TrainConfig::defaults_for(EnvName::Twsbr));
    let cartpole = resolve(Some(&file("cartpole.toml")), &[], None, EnvName::Twsbr).unwrap();
    assert_eq!(cartpole, TrainConfig::defaults_for(EnvName::Cartpole));
    let pendulum = resolve(Some(&file("pendulum.toml")), &[], None, EnvName::Twsbr).unwrap();
    assert_eq!(pendulum, TrainConfig::defaults_for(EnvName::Pendulum));
}

#[test]
fn set_overrides_reach_the_config() {
    let sets = [
        "agent.learning_rate=3e-4".to_string(),
        "sim.robot.body_mass=0.2".into(),
        "envs=4".into(),
        "agent.activation=relu".into(),
    ];
    let c = resolve(None, &sets, Some(EnvName::Twsbr), EnvName::Twsbr).unwrap();
    assert_eq!(c.agent.a2c().unwrap().learning_rate, 3e-4);
    assert_eq!(c.sim.robot.body_mass, 0.2);
    assert_eq!(c.envs, 4);
    assert_eq!(
        c.agent.a2c().unwrap().activation,
        epersist_checkpoint::Activation::Relu
    );
}

fn err(sets: &[&str]) -> String {
    err_in(None, sets)
}

/// The error of resolving `file` (if any) with `sets` on the robot.
fn err_in(file: Option<&std::path::Path>, sets: &[&str]) -> String {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    resolve(file, &sets, Some(EnvName::Twsbr), EnvName::Twsbr)
        .unwrap_err()
        .to_string()
}

#[test]
fn gsde_settings_that_cannot_work_are_refused_by_name() {
    let e = err(&["agent.use_sde=true", "agent.sde_sample_freq=-5"]);
    assert!(e.contains("`agent.sde_sample_freq`"), "{e}");
    let sets = ["agent.use_sde=true".to_string()];
    let e = resolve(None, &sets, Some(EnvName::Cartpole), EnvName::Twsbr)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("`agent.use_sde`") && e.contains("discrete"),
        "{e}"
    );
    // On a continuous environment it resolves.
    resolve(None, &sets, Some(EnvName::Wheeled), EnvName::Twsbr).unwrap();
}

#[test]
fn robot_settings_asked_for_a_gymnasium_environment_are_refused_by_name() {
    for env in [EnvName::Cartpole, EnvName::Pendulum] {
        let sets = ["sim.robot.body_mass=0.2".to_string()];
        let e = resolve(None, &sets, Some(env), EnvName::Twsbr)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`sim.robot.body_mass`") && e.contains("simulates no robot"),
            "{e}"
        );
    }
    // The robot environments take them.
    let sets = ["sim.robot.body_mass=0.2".to_string()];
    let c = resolve(None, &sets, Some(EnvName::Wheeled), EnvName::Twsbr).unwrap();
    assert_eq!(c.sim.robot.body_mass, 0.2);
}

#[test]
fn unknown_keys_wrong_types_and_bad_values_are_refused_by_name() {
    let e = err(&["agent.learnig_rate=0.1"]);
    assert!(e.contains("`agent.learnig_rate`"), "{e}");
    let e = err(&["sim.robot.wheel_diamter=0.05"]);
    assert!(e.contains("`sim.robot.wheel_diamter`"), "{e}");
    // A wrong type is named by its full key, not by a line of the merged document.
    let e = err(&["agent.n_steps=\"five\""]);
    assert!(e.contains("`agent.n_steps`") && !e.contains("line"), "{e}");
    let robot = epersist_config::train::apply_sets(
        &epersist_config::train::TrainConfig::defaults_for(EnvName::Twsbr),
        &["sim.robot.body_mass=\"x\"".to_string()],
        &["sim.robot."],
    )
    .unwrap_err()
    .to_string();
    assert!(
        robot.contains("`sim.robot.body_mass`") && !robot.contains("line"),
        "{robot}"
    );
    // A wrong type that came from the file is the file's, not the `--set` beside it.
    let dir = std::env::temp_dir().join(format!("epersist-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("typo.toml");
    std::fs::write(&file, "[agent]\nn_steps = \"five\"\n").unwrap();
    let e = err_in(Some(&file), &["agent.gamma=0.9"]);
    assert!(
        e.contains("typo.toml")
            && e.contains("`agent.n_steps`")
            && !e.contains("agent.gamma")
            && !e.contains("line"),
        "{e}"
    );
    // A bad optimizer kind is named, not the first key beside it.
    let e = err_in(Some(&file), &["agent.optimizer.kind=sgd"]);
    assert!(
        e.contains("`agent.optimizer.kind`") && e.contains("sgd"),
        "{e}"
    );
    // A table where a number belongs is named by its key and file, not blamed on a --set.
    std::fs::write(&file, "[sim]\nepisode_seconds = {}\n").unwrap();
    let e = err_in(Some(&file), &["agent.gamma=0.9"]);
    assert!(
        e.contains("typo.toml") && e.contains("`sim.episode_seconds`") && !e.contains("gamma"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    let e = err(&["agent.gamma=1.5"]);
    assert!(e.contains("agent.gamma"), "{e}");
    let e = err(&["sim.robot.wheel_diameter=-1"]);
    assert!(e.contains("sim.robot.wheel_diameter"), "{e}");
    let e = err(&["envs=0"]);
    assert!(e.contains("envs"), "{e}");
    let e = err(&["no-equals-sign"]);
    assert!(e.contains("no-equals-sign"), "{e}");
}

#[test]
fn a_missing_or_broken_config_file_is_named() {
    let missing = Path::new("/nonexistent/epersist.toml");
    let e = resolve(Some(missing), &[], None, EnvName::Twsbr)
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/epersist.toml"), "{e}");
    let dir = std::env::temp_dir().join(format!("epersist-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "steps = [unclosed").unwrap();
    let e = resolve(Some(&bad), &[], None, EnvName::Twsbr)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.toml"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_shipped_robot_file_writes_out_every_parameter_at_its_default() {
    let c = resolve(Some(&file("robot.toml")), &[], None, EnvName::Twsbr).unwrap();
    assert_eq!(c, TrainConfig::defaults_for(EnvName::Twsbr));
    // Every key of [sim.robot] and [sim.imu] is there (a missing one would default silently).
    let text = std::fs::read_to_string(file("robot.toml")).unwrap();
    let t: toml::Table = toml::from_str(&text).unwrap();
    let keys = |t: &toml::Table| t.keys().cloned().collect::<std::collections::BTreeSet<_>>();
    let sim = t["sim"].as_table().unwrap();
    for (section, want) in [
        ("robot", toml::Table::try_from(&c.sim.robot).unwrap()),
        ("imu", toml::Table::try_from(&c.sim.imu).unwrap()),
    ] {
        assert_eq!(
            keys(sim[section].as_table().unwrap()),
            keys(&want),
            "[sim.{section}]"
        );
    }
    assert_eq!(
        t.keys().collect::<Vec<_>>(),
        ["sim"],
        "only the robot and its IMU"
    );
}

#[test]
fn a_turn_limit_is_a_yaw_rate_unless_the_draws_are_differentials() {
    // A yaw rate of 0.8 rad/s is within TURN's limit; as a raw differential it would take more
    // duty than the loop's largest, 0.3.
    let sets = ["sim.commands.max_turn=0.8".to_string()];
    resolve(None, &sets, Some(EnvName::Twsbr), EnvName::Twsbr).unwrap();
    let e = err(&[
        "sim.commands.max_turn=0.8",
        "sim.commands.differential_turn=true",
    ]);
    assert!(
        e.contains("sim.commands.max_turn") && e.contains("0.3"),
        "{e}"
    );
    let e = err(&["sim.commands.max_turn=1.5"]);
    assert!(e.contains("sim.commands.max_turn"), "{e}");
}
