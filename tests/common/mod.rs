//! What both software-in-the-loop tests set up: the reference policy's environment and the
//! firmware control loop configured for it.
// Each test crate that includes this module uses a different part of it.
#![allow(dead_code)]

use std::path::PathBuf;

use epersist_checkpoint::Checkpoint;
use epersist_config::train::TrainConfig;
use epersist_firmware::{ControlLoop, LoopConfig, Mode, PolicyFn};
use epersist_robot::{RobotEnvConfig, TwsbrEnv};

/// The committed reference checkpoint.
pub fn reference() -> Checkpoint {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("firmware/policy/reference.safetensors");
    Checkpoint::load(&p).unwrap()
}

/// The simulation the reference policy was trained in (randomised robots, IMU noise).
pub fn sim() -> RobotEnvConfig {
    let cfg: TrainConfig = serde_json::from_value(reference().meta.config).unwrap();
    cfg.sim
}

/// The 20 starts of both tests: seed `9000 + i`, tilt spread evenly over ±10°.
pub fn start(i: u64) -> (u64, f32) {
    (9_000 + i, (-10.0 + 20.0 * i as f32 / 19.0).to_radians())
}

/// The firmware's control loop for `env`, built from the environment's own loop contract (the
/// one a policy trained there exports), with `policy`, in `mode`.
pub fn control_loop<P: PolicyFn>(env: &TwsbrEnv, policy: P, mode: Mode) -> ControlLoop<P> {
    control_loop_with(env, policy, mode, |_| {})
}

/// [`control_loop`] with the contract changed by `edit` first (e.g. a wider arming band).
pub fn control_loop_with<P: PolicyFn>(
    env: &TwsbrEnv,
    policy: P,
    mode: Mode,
    edit: impl FnOnce(&mut LoopConfig),
) -> ControlLoop<P> {
    let mut contract = *env.loop_config();
    edit(&mut contract);
    let mut ctl = ControlLoop::from_config(&contract, policy).unwrap();
    ctl.set_mode(mode);
    ctl
}

/// A true trajectory's cross-track error against a path given in the frame the robot had at
/// its start (the truth then): RMS and largest, m.
pub struct CrossTrack {
    error: epersist_evaluation::paths::CrossTrack,
    start: epersist_robot::PlantState,
}

impl CrossTrack {
    /// Measures against `path` from the robot's truth `start`.
    pub fn new(path: epersist_firmware::Path, start: &epersist_robot::PlantState) -> Self {
        Self {
            error: epersist_evaluation::paths::CrossTrack::new(path),
            start: *start,
        }
    }

    /// Adds the robot's truth now.
    pub fn add(&mut self, t: &epersist_robot::PlantState) {
        self.error.add(t.seen_from(&self.start).0);
    }

    /// RMS of the error so far, m.
    pub fn rms(&self) -> f64 {
        self.error.rms()
    }

    /// The largest error so far, m.
    pub fn worst(&self) -> f64 {
        self.error.worst()
    }
}
