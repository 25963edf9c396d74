//! The learner's behaviour: it learns CartPole, its checkpoints round-trip, bad ones are refused.

use burn::prelude::*;
use epersist_agent::a2c::{A2c, AgentError};
use epersist_agent::config::A2cConfig;
use epersist_agent::device;
use epersist_checkpoint::Checkpoint;
use epersist_env::{CartPole, Env, VecEnv};

fn cartpole_agent(seed: u64) -> (A2c, VecEnv<CartPole>) {
    let mut envs = VecEnv::from_fn(8, |_| CartPole::new()).unwrap();
    let mut a = A2c::new(A2cConfig::default(), &envs.envs()[0], 8, seed).unwrap();
    a.start(&mut envs, seed).unwrap();
    (a, envs)
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("epersist-agent-test-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

#[test]
fn a_30k_step_cartpole_run_learns() {
    let (mut a, mut envs) = cartpole_agent(0);
    let start = {
        let (mut b, mut e) = cartpole_agent(0);
        b.collect(&mut e).unwrap();
        while b.recent_mean_return().is_none() {
            b.collect(&mut e).unwrap();
        }
        b.recent_mean_return().unwrap()
    };
    while a.steps() < 30_000 {
        a.collect(&mut envs).unwrap();
        a.update().unwrap();
    }
    let last20 = a.recent_mean_return().unwrap();
    assert!(
        last20 >= 100.0,
        "last-20 mean return {last20} after 30k steps (untrained: {start})"
    );
    assert!(
        start < 50.0,
        "an untrained policy should fall quickly, got {start}"
    );
}

#[test]
fn burn_forward_matches_the_f32_rollout_network() {
    let (mut a, mut envs) = cartpole_agent(1);
    for _ in 0..20 {
        a.collect(&mut envs).unwrap();
        a.update().unwrap();
    }
    let m = a.module();
    let obs: Vec<f32> = (0..12).map(|i| (i as f32 * 0.61).sin() * 0.2).collect();
    let x = Tensor::<2>::from_data(TensorData::new(obs.clone(), [3, 4]), &device::cpu());
    let burn_out = m
        .actor
        .forward(x)
        .into_data()
        .try_into_vec::<f32>()
        .unwrap();
    let ck = a.to_checkpoint(
        "cartpole",
        Some(500.0),
        serde_json::Value::Null,
        serde_json::Value::Null,
    );
    let actor = ck.actor().unwrap();
    let mut ours = vec![0.0; 6];
    actor.forward_batch(&obs, &mut ours, &mut Default::default());
    for (b, o) in burn_out.iter().zip(&ours) {
        assert!((b - o).abs() < 1e-5, "burn {burn_out:?} vs f32 {ours:?}");
    }
}

#[test]
fn checkpoint_round_trip_gives_identical_actions_and_optimizer_state() {
    let (mut a, mut envs) = cartpole_agent(2);
    for _ in 0..50 {
        a.collect(&mut envs).unwrap();
        a.update().unwrap();
    }
    let path = tmp("roundtrip.safetensors");
    let ck = a.to_checkpoint(
        "cartpole",
        Some(500.0),
        serde_json::json!({"x": 1}),
        serde_json::Value::Null,
    );
    ck.save(&path).unwrap();
    let loaded = Checkpoint::load(&path).unwrap();
    assert_eq!(loaded, ck);
    let mut b = A2c::from_checkpoint(&loaded, &envs.envs()[0], 8).unwrap();
    assert_eq!(b.params(), a.params());
    assert_eq!(b.optimizer(), a.optimizer());
    assert_eq!(
        (b.steps(), b.updates(), b.episodes()),
        (a.steps(), a.updates(), a.episodes())
    );
    let mut policy = epersist_checkpoint::Policy::from_checkpoint(&loaded).unwrap();
    for i in 0..50 {
        let obs: Vec<f32> = (0..4)
            .map(|j| ((i * 4 + j) as f32 * 0.37).sin() * 0.1)
            .collect();
        let (mut x, mut y, mut z) = ([0.0], [0.0], [0.0]);
        a.act_deterministic(&obs, &mut x);
        b.act_deterministic(&obs, &mut y);
        policy.act(&obs, &mut z);
        assert_eq!((x, x), (y, z));
    }
    // Training continues identically from the restored learner (generator, optimizer state and
    // counters all carried over), given identical environments.
    for learner in [&mut a, &mut b] {
        let mut fresh = VecEnv::from_fn(8, |_| CartPole::new()).unwrap();
        learner.start(&mut fresh, 99).unwrap();
        for _ in 0..10 {
            learner.collect(&mut fresh).unwrap();
            learner.update().unwrap();
        }
    }
    assert_eq!(a.params(), b.params());
    assert_eq!(a.optimizer(), b.optimizer());
}

#[test]
fn truncated_or_corrupt_checkpoints_are_refused_naming_the_file() {
    let (a, _) = cartpole_agent(3);
    let path = tmp("good.safetensors");
    a.to_checkpoint(
        "cartpole",
        Some(500.0),
        serde_json::Value::Null,
        serde_json::Value::Null,
    )
    .save(&path)
    .unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("truncated.safetensors", bytes[..bytes.len() / 2].to_vec()),
        ("header-only.safetensors", bytes[..6].to_vec()),
        (
            "garbage.safetensors",
            b"definitely not a checkpoint at all".to_vec(),
        ),
        ("empty.safetensors", Vec::new()),
    ];
    for (name, data) in cases {
        let p = tmp(name);
        std::fs::write(&p, data).unwrap();
        let err = Checkpoint::load(&p).unwrap_err().to_string();
        assert!(err.contains(name), "error does not name the file: {err}");
    }
    let missing = tmp("missing.safetensors");
    let err = Checkpoint::load(&missing).unwrap_err().to_string();
    assert!(err.contains("missing.safetensors"), "{err}");
}

#[test]
fn nan_weights_in_a_checkpoint_are_refused() {
    let (a, _) = cartpole_agent(4);
    let mut ck = a.to_checkpoint(
        "cartpole",
        Some(500.0),
        serde_json::Value::Null,
        serde_json::Value::Null,
    );
    ck.tensors.get_mut("actor.1.weight").unwrap().data[7] = f32::NAN;
    let p = tmp("nan.safetensors");
    std::fs::write(&p, ck.to_bytes().unwrap()).unwrap();
    let err = Checkpoint::load(&p).unwrap_err().to_string();
    assert!(
        err.contains("actor.1.weight") && err.contains("non-finite"),
        "{err}"
    );
}

#[test]
fn a_checkpoint_for_another_environment_is_refused() {
    let (a, _) = cartpole_agent(5);
    let mut ck = a.to_checkpoint(
        "cartpole",
        Some(500.0),
        serde_json::Value::Null,
        serde_json::Value::Null,
    );
    ck.meta.env.action = epersist_checkpoint::ActionSpec::Discrete { n: 3 };
    let err = A2c::from_checkpoint(&ck, &CartPole::new(), 8)
        .err()
        .unwrap();
    assert!(matches!(err, AgentError::Unsupported(_)), "{err}");
}

#[test]
fn a_nan_in_the_parameters_stops_the_update_and_keeps_the_parameters() {
    let (mut a, mut envs) = cartpole_agent(6);
    a.collect(&mut envs).unwrap();
    a.update().unwrap();
    a.params_mut().get_mut("critic.0.weight").unwrap()[0] = f32::NAN;
    let before = a.params().clone();
    a.collect(&mut envs).unwrap();
    let err = a.update().unwrap_err();
    assert!(
        matches!(
            err,
            AgentError::NonFinite {
                update: 2,
                last_good: 1,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("update 2"), "{err}");
    assert_eq!(a.params().values.len(), before.values.len());
    assert_eq!(a.updates(), 1);
    let _ = CartPole::new().observation_space();
}

/// A critic wider than the actor (the actor is what ships): both are built, trained and stored
/// with their own widths, and restored from the checkpoint.
#[test]
fn a_critic_wider_than_the_actor_trains_and_round_trips() {
    let mut envs = VecEnv::from_fn(8, |_| CartPole::new()).unwrap();
    let config = A2cConfig {
        hidden: vec![8],
        critic_hidden: vec![32, 16],
        ..A2cConfig::default()
    };
    let mut a = A2c::new(config, &envs.envs()[0], 8, 5).unwrap();
    a.start(&mut envs, 5).unwrap();
    for _ in 0..20 {
        a.collect(&mut envs).unwrap();
        a.update().unwrap();
    }
    let ck = a.to_checkpoint(
        "cartpole",
        Some(500.0),
        serde_json::json!({}),
        serde_json::Value::Null,
    );
    assert_eq!(ck.meta.network.actor_hidden, vec![8]);
    assert_eq!(ck.meta.network.critic_hidden, vec![32, 16]);
    assert!(
        ck.tensors.contains_key("critic.2.weight") && !ck.tensors.contains_key("actor.2.weight")
    );
    let b = A2c::from_checkpoint(&ck, &envs.envs()[0], 8).unwrap();
    assert_eq!(b.params(), a.params());
}

/// Without orthogonal initialisation the weights still come from the run's seed (they
/// once came from Burn's unseeded generator, and a seed did not fix the run).
#[test]
fn default_init_is_seeded_and_inside_pytorchs_bounds() {
    let config = A2cConfig {
        ortho_init: false,
        ..A2cConfig::default()
    };
    let make = |seed| {
        let env = epersist_env::Pendulum::new();
        A2c::new(config.clone(), &env, 2, seed)
            .unwrap()
            .params()
            .clone()
    };
    let (a, b, c) = (make(1), make(1), make(2));
    assert_eq!(a.values, b.values, "the same seed, the same weights");
    assert_ne!(a.values, c.values);
    for slot in a.slots.iter().filter(|s| s.name.contains(".weight")) {
        let bound = 1.0 / (slot.shape[0] as f32).sqrt();
        let v = &a.values[slot.range()];
        assert!(v.iter().all(|x| x.abs() <= bound), "{}", slot.name);
        let spread = v.iter().map(|x| x.abs()).fold(0.0, f32::max);
        assert!(
            spread > 0.9 * bound,
            "{}: uniform up to the bound",
            slot.name
        );
    }
}
