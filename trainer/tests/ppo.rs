//! `train --algo ppo`: its configuration is validated by key, its runs resume bit for bit, and a
//! run keeps its learner.

use epersist_config::train::{self as config, Algo, EnvName, TrainConfig};
use epersist_recipe::training::{RunOptions, train};

mod common;
use common::Scratch;

/// This test's scratch directory: a fresh path, not created, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::unmade("ppo", name)
}

fn opts(dir: &std::path::Path, resume: bool) -> RunOptions {
    RunOptions {
        out: Some(dir.to_path_buf()),
        quiet: true,
        resume,
    }
}

/// The configuration `train --algo ppo --env ENV` resolves with `sets`.
fn resolve(env: EnvName, sets: &[&str]) -> Result<TrainConfig, config::ConfigError> {
    let mut all = vec!["algo=ppo".to_string()];
    all.extend(sets.iter().map(|s| s.to_string()));
    config::resolve(None, &all, Some(env), EnvName::Twsbr)
}

#[test]
fn algo_ppo_picks_ppos_settings_and_writes_them_back_as_given() {
    let c = resolve(
        EnvName::Cartpole,
        &["agent.n_epochs=7", "agent.target_kl=0.02"],
    )
    .unwrap();
    assert_eq!(c.agent.algo(), Algo::Ppo);
    let ppo = c.agent.ppo().unwrap();
    // rl-zoo's CartPole recipe, with what was set.
    assert_eq!((ppo.n_steps, ppo.batch_size, ppo.n_epochs), (32, 256, 7));
    assert_eq!(ppo.target_kl, Some(0.02));
    let text = c.to_toml();
    assert!(text.contains("algo = \"ppo\""), "{text}");
    let back: TrainConfig = toml::from_str(&text).unwrap();
    assert_eq!(back, c);
    // An A2C configuration does not write `algo`: it is what it was before PPO existed.
    let a2c = config::resolve(None, &[], Some(EnvName::Cartpole), EnvName::Twsbr).unwrap();
    assert!(!a2c.to_toml().contains("algo"));
}

#[test]
fn bad_ppo_settings_are_refused_naming_the_key() {
    for (set, key) in [
        ("agent.clip_range=-0.1", "agent.clip_range"),
        ("agent.clip_range=nan", "agent.clip_range"),
        ("agent.batch_size=0", "agent.batch_size"),
        ("agent.batch_size=4096", "agent.batch_size"),
        ("agent.n_epochs=0", "agent.n_epochs"),
        ("agent.target_kl=-1", "agent.target_kl"),
        ("agent.clip_range_vf=0", "agent.clip_range_vf"),
        ("agent.learning_rate=inf", "agent.learning_rate"),
        ("agent.batch_size=\"many\"", "agent.batch_size"),
        // A2C's CAPS weights are not PPO settings.
        ("agent.smooth_temporal=0.1", "smooth_temporal"),
        ("algo=sac", "algo"),
    ] {
        let e = resolve(EnvName::Cartpole, &[set]).unwrap_err().to_string();
        assert!(e.contains(key), "--set {set}: {e}");
    }
    // PPO's own keys are not A2C settings.
    let e = config::resolve(
        None,
        &["agent.n_epochs=3".into()],
        Some(EnvName::Cartpole),
        EnvName::Twsbr,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("agent.n_epochs"), "{e}");
}

/// A short PPO run on the robot: two rollouts of 16 × 32 steps between evaluations.
fn short_robot() -> TrainConfig {
    let mut c = resolve(
        EnvName::Twsbr,
        &[
            "agent.n_steps=32",
            "agent.batch_size=128",
            "agent.n_epochs=3",
            "steps=4096",
            "eval.interval_steps=2048",
            "eval.episodes=2",
            // The first part of the interrupted run has a smaller budget; linear schedules
            // would decay over it instead.
            "agent.lr_schedule=\"constant\"",
            "agent.clip_schedule=\"constant\"",
        ],
    )
    .unwrap();
    c.seed = 3;
    c
}

#[test]
fn a_resumed_ppo_run_matches_an_uninterrupted_one() {
    let whole = short_robot();
    let a = tmp("resume-a");
    train(&whole, &opts(&a, false)).unwrap();
    let b = tmp("resume-b");
    let mut first = whole.clone();
    first.steps = 2048;
    train(&first, &opts(&b, false)).unwrap();
    let s = train(&whole, &opts(&b, true)).unwrap();
    assert_eq!(s.steps, 4096);
    let ca = epersist_checkpoint::Checkpoint::load(&a.join("latest.safetensors")).unwrap();
    let cb = epersist_checkpoint::Checkpoint::load(&b.join("latest.safetensors")).unwrap();
    assert_eq!(ca.meta.learner.as_ref().unwrap().kind, "ppo");
    assert_eq!(
        (ca.meta.steps, ca.meta.updates, ca.meta.episodes),
        (cb.meta.steps, cb.meta.updates, cb.meta.episodes)
    );
    assert_eq!(
        ca.tensors, cb.tensors,
        "parameters, normaliser and optimizer state differ"
    );
    assert_eq!(ca.meta.state, cb.meta.state);
    // SB3's PPO tags in the TensorBoard log.
    let mut log = Vec::new();
    for entry in std::fs::read_dir(a.join("tb")).unwrap() {
        log.extend(std::fs::read(entry.unwrap().path()).unwrap());
    }
    let text = String::from_utf8_lossy(&log);
    for tag in [
        "train/clip_fraction",
        "train/approx_kl",
        "train/clip_range",
        "train/policy_gradient_loss",
        "train/entropy_loss",
        "train/loss",
        "train/value_loss",
    ] {
        assert!(text.contains(tag), "no {tag} in the TensorBoard log");
    }
}

#[test]
fn a_run_keeps_its_learner_on_resume_and_each_learner_refuses_the_others_checkpoint() {
    let dir = tmp("keeps-learner");
    let mut ppo = short_robot();
    ppo.steps = 2048;
    train(&ppo, &opts(&dir, false)).unwrap();
    // Resuming it as an A2C run is refused, naming both learners.
    let mut a2c = TrainConfig::defaults_for(EnvName::Twsbr);
    a2c.steps = 8192;
    let e = format!("{:#}", train(&a2c, &opts(&dir, true)).unwrap_err());
    assert!(e.contains("ppo") && e.contains("a2c"), "{e}");
    // The library refuses it too: A2C does not load a PPO checkpoint, nor PPO an A2C one.
    let latest = dir.join("latest.safetensors");
    let env = epersist_robot::TwsbrEnv::new(ppo.sim.clone()).unwrap();
    let e = epersist_agent::a2c::A2c::load(&latest, &env, 4)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("ppo"), "{e}");
    let reference = common::reference();
    let e = epersist_agent::ppo::Ppo::load(&reference, &env, 4)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("a2c") && e.contains("PPO"), "{e}");
}
