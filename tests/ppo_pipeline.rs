//! PPO through the whole pipeline, as A2C goes: the robot's PPO recipe (`epersist train --algo
//! ppo`) trains a policy that `eval` scores, `export` ships with its check passed, the firmware
//! build (`EPERSIST_POLICY`) embeds, and `epersist-serve --policy` takes as a checkpoint or as
//! the exported source. The exported source, read back without rebuilding the firmware, keeps
//! the robot up through the firmware's drivers in the register-level software-in-the-loop.
mod common;

use common::start;
use epersist_config::train::{Algo, EnvName, TrainConfig};
use epersist_export::quantize::QFormat;
use epersist_firmware::Mode;
use epersist_firmware::protocol::Link;
use epersist_recipe::training::{RunOptions, train};
use epersist_sim_board::SimRobot;
use epersist_trainer::cmd::eval::{EvalArgs, eval};
use epersist_trainer::cmd::export::export_source;

/// Seconds the robot stays up from start `i` (of the SIL's 20) under `policy`, up to 30 s.
fn seconds_up<P: epersist_firmware::PolicyFn>(
    sim: &epersist_robot::RobotEnvConfig,
    i: u64,
    policy: P,
) -> f32 {
    let (seed, pitch) = start(i);
    // The arming band widened to 12° so that a start at 10° arms while held.
    let mut rig = SimRobot::new(sim, seed, pitch, policy, Mode::Policy, |c| {
        c.safety.rearm_deg = 12.0
    })
    .unwrap();
    assert!(
        rig.hold_until_armed(2000).is_some(),
        "start {i}: never armed"
    );
    let limit = sim.max_pitch_deg.to_radians();
    for k in 0..6000u32 {
        if k % 200 == 0 {
            // The link kept alive, as the phone app does.
            rig.robot_mut().receive(b"TELEM?\n", Link::Wired, |_| {});
        }
        rig.step();
        let t = rig.env().truth();
        if t.pitch.abs() > limit || t.body_on_ground {
            return k as f32 * 0.005;
        }
    }
    30.0
}

#[test]
fn a_ppo_robot_policy_is_evaluated_exported_served_and_balances_in_the_sil_from_its_export() {
    let dir = std::env::temp_dir().join(format!("epersist-ppo-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = TrainConfig::defaults_for_algo(EnvName::Twsbr, Algo::Ppo);
    let opts = RunOptions {
        out: Some(dir.clone()),
        quiet: true,
        resume: false,
    };
    train(&cfg, &opts).unwrap();
    let best = dir.join("best.safetensors");
    let ck = epersist_checkpoint::Checkpoint::load(&best).unwrap();
    let learner = ck
        .meta
        .learner
        .as_ref()
        .expect("the checkpoint records its learner");
    assert_eq!(learner.kind, "ppo");
    assert_eq!(
        learner.config,
        serde_json::to_value(cfg.agent.ppo().unwrap()).unwrap()
    );

    // `eval` takes it as it takes an A2C checkpoint.
    let report = eval(&EvalArgs {
        episodes: 20,
        ..EvalArgs::new(&[best.to_str().unwrap()])
    })
    .unwrap();
    assert_eq!(
        report.controllers[0].success_rate, 1.0,
        "{:?}",
        report.controllers[0]
    );

    // Exported with its check, then served as a checkpoint and as the exported source.
    let (source, _, _) = export_source(&best, QFormat::Q15, 4).unwrap();
    assert!(source.contains("// Export check: passed"));
    let exported = dir.join("ppo.q15.rs");
    std::fs::write(&exported, &source).unwrap();
    // What the firmware build does with `EPERSIST_POLICY=ppo.q15.rs`.
    let embedded = epersist_export::embed::embed_source(&exported).unwrap();
    assert!(embedded.contains("epersist_firmware::q_policy!"));
    epersist_serve::policy::setup(Some(&best), &[]).unwrap();

    // The register-level SIL from the exported source, read back as the server reads it.
    let up: Vec<f32> = (0..20)
        .map(|i| {
            let setup = epersist_serve::policy::setup(Some(&exported), &[]).unwrap();
            seconds_up(&cfg.sim, i, setup.policy)
        })
        .collect();
    assert!(up.iter().all(|t| *t >= 30.0), "seconds up: {up:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
