//! One loop from simulator to chip. A policy trained with non-default drive mode, filter α and
//! dead-zone compensation is exported; the control loop built from the exported source's own
//! `LOOP` with its q15 policy is fed the raw IMU samples the training environment produced while
//! the same q15 policy drove it: its observations and duties are bit-identical over the whole
//! episode, so the chip runs exactly the loop the policy was trained in.

use epersist_config::train::{self as config, EnvName};
use epersist_env::Env;
use epersist_export::embed::loop_from_source;
use epersist_export::quantize::QFormat;
use epersist_firmware::{ControlLoop, DriveMode, Mode, PolicyFn, QPolicyRunner, Steering, Tick};
use epersist_recipe::training::{RunOptions, train};
use epersist_robot::Recording;
use epersist_robot::RobotEnvConfig;
use epersist_robot::TwsbrEnv;
use epersist_trainer::cmd::export::export_source;

/// A policy that remembers every observation it was asked about.
struct Recorder<P> {
    inner: P,
    seen: Vec<Vec<f32>>,
}

impl<P: PolicyFn> PolicyFn for Recorder<P> {
    fn act(&mut self, obs: &[f32]) -> Option<f32> {
        self.seen.push(obs.to_vec());
        self.inner.act(obs)
    }
}

#[test]
fn the_exported_loop_reproduces_the_training_loop_bit_for_bit() {
    let dir = std::env::temp_dir().join(format!("epersist-contract-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let sets: Vec<String> = [
        "sim.drive_mode=\"coast\"",
        "sim.filter_alpha=0.95",
        "sim.dead_zone_compensation=0.12",
        "steps=20000",
        "eval.interval_steps=20000",
        "eval.episodes=2",
    ]
    .map(String::from)
    .to_vec();
    let cfg = config::resolve(None, &sets, None, EnvName::Twsbr).unwrap();
    train(
        &cfg,
        &RunOptions {
            out: Some(dir.clone()),
            quiet: true,
            resume: false,
        },
    )
    .unwrap();
    let (source, q, report) =
        export_source(&dir.join("latest.safetensors"), QFormat::Q15, 2).unwrap();
    let contract = loop_from_source(&source).unwrap();
    assert_eq!(Some(contract), report.loop_config);
    assert_eq!(contract.actuation.drive_mode(), DriveMode::Coast);
    assert_eq!(contract.sensing.alpha, 0.95);
    assert_eq!(contract.actuation.dead_zone(), 0.12);

    let sim: RobotEnvConfig = cfg.sim.clone();
    q.with_policy(|p| {
        // The training environment, driven by the q15 policy, recording what its loop sensed.
        let mut env = TwsbrEnv::new(sim.clone()).unwrap();
        assert_eq!(env.loop_config(), &contract);
        let mut runner =
            QPolicyRunner::<{ epersist_firmware::loop_config::MAX_OBS }, 128>::new(p).unwrap();
        let mut obs = vec![0.0; env.observation_space().dim()];
        env.record();
        env.reset(Some(31), &mut obs).unwrap();
        let mut env_obs = Vec::new();
        loop {
            env_obs.push(obs.clone());
            let a = runner.act(&obs).unwrap();
            let s = env.step(&[a], &mut obs).unwrap();
            if s.done() {
                break;
            }
        }
        let Recording {
            raw,
            commands,
            setpoints,
        } = env.take_recording().unwrap();
        assert!(
            setpoints
                .iter()
                .any(|s| *s != (0.0, Steering::YawRate(0.0))),
            "the training episode drew no commands"
        );

        // The chip's loop, from the exported LOOP, on the same samples.
        let policy = Recorder {
            inner: QPolicyRunner::<{ epersist_firmware::loop_config::MAX_OBS }, 128>::new(p)
                .unwrap(),
            seen: Vec::new(),
        };
        let mut chip = ControlLoop::from_config(&contract, policy).unwrap();
        chip.set_mode(Mode::Policy);
        let mut duties = Vec::new();
        let every = contract.decision_ticks as usize;
        for r in &raw {
            // The commands the link would have given before each decision.
            if duties.len() % every == 0
                && let Some(&(speed, steering)) = setpoints.get(duties.len() / every)
            {
                chip.balance_mut().set_speed_setpoint(speed);
                chip.steer(steering);
            }
            if let Tick::Drive { left, right, .. } = chip.tick(r, None) {
                duties.push((left, right));
            }
        }
        // The last sample is the next decision's, after the episode ended.
        duties.pop();
        let mut seen = std::mem::take(&mut chip.policy_mut().seen);
        seen.pop();
        assert!(
            env_obs.len() > 10,
            "the episode lasted {} decisions",
            env_obs.len()
        );
        assert_eq!(seen.len(), env_obs.len());
        for (k, (a, b)) in seen.iter().zip(&env_obs).enumerate() {
            let same = a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "decision {k}: chip saw {a:?}, training saw {b:?}");
        }
        assert_eq!(duties.len(), commands.len());
        for (k, (a, b)) in duties.iter().zip(&commands).enumerate() {
            let same = a.0.signed_duty().to_bits() == b.0.signed_duty().to_bits()
                && a.1.signed_duty().to_bits() == b.1.signed_duty().to_bits();
            assert!(same, "tick {k}: chip {a:?}, training {b:?}");
        }
    });
    let _ = std::fs::remove_dir_all(&dir);
}
