//! The whole chain from a fresh start: train on the embedded defaults → export to fixed point →
//! the firmware's control loop, built for the host, balances the simulated robot.

mod common;

use common::{control_loop, start};
use epersist_config::train::{EnvName, TrainConfig};
use epersist_env::Env;
use epersist_export::quantize::QFormat;
use epersist_firmware::{Mode, QPolicyRunner, Tick};
use epersist_recipe::training::{RunOptions, train};
use epersist_robot::TwsbrEnv;
use epersist_trainer::cmd::export::export_source;

#[test]
fn train_export_and_run_in_the_firmware_loop() {
    let dir = std::env::temp_dir().join(format!("epersist-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = TrainConfig::defaults_for(EnvName::Twsbr);
    let summary = train(
        &cfg,
        &RunOptions {
            out: Some(dir.clone()),
            quiet: true,
            resume: false,
        },
    )
    .unwrap();
    // Upright to the end of every evaluation episode; a robot standing still earns about 0.9 of
    // the reward's 1 per step (sensor noise and the randomised robots cost pitch, rate and
    // position kernels), one that falls at once about 0.05.
    assert_eq!(summary.final_success_rate, 1.0, "{summary:?}");
    assert!(summary.best_eval_return > 0.8 * f64::from(summary.max_return.unwrap()));
    let (_, q, report) = export_source(&dir.join("best.safetensors"), QFormat::Q15, 5).unwrap();
    assert!(report.check.max_abs_error_frac <= 0.01, "{report:?}");
    q.with_policy(|p| {
        for i in [0, 5, 10, 14, 19] {
            let runner =
                QPolicyRunner::<{ epersist_firmware::loop_config::MAX_OBS }, 128>::new(p).unwrap();
            let mut env = TwsbrEnv::new(cfg.sim.clone()).unwrap();
            let mut obs = vec![0.0; env.observation_space().dim()];
            let (seed, pitch) = start(i);
            env.reset_with_pitch(Some(seed), pitch, &mut obs).unwrap();
            let mut ctl = control_loop(&env, runner, Mode::Policy);
            let mut tick = ctl.tick(&env.held_sample(), None);
            while tick == Tick::Calibrating {
                tick = ctl.tick(&env.held_sample(), None);
            }
            // 10 s at 200 Hz.
            for k in 0..2000 {
                let Tick::Drive { left, right, .. } = tick else {
                    panic!("calibrated loop reported calibrating")
                };
                let raw = env.tick_command(left, right);
                let t = env.truth();
                assert!(
                    t.pitch.abs() < 30f32.to_radians() && !t.body_on_ground,
                    "start {i}: fell after {k} ticks"
                );
                tick = ctl.tick(&raw, None);
            }
        }
    });
    let _ = std::fs::remove_dir_all(&dir);
}
