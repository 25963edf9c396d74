//! The shipped settings the chip boots with, kept here once so the board glue and the simulator
//! agree (a workspace test checks them against `configs/control.toml` and the Table 1 robot).

use crate::balance::{BalanceGains, SpeedEstimatorConfig};
use crate::pid::PidGains;

/// The PID cascade `epersist tune-pid --seed 0` found (README, "Classical control").
pub const SHIPPED_GAINS: BalanceGains = BalanceGains {
    pitch: PidGains {
        kp: 4.138_475_4,
        ki: 0.061_370_16,
        kd: 0.218_919_16,
    },
    speed: 0.936_442_6,
    position: 0.000_198_657_06,
    // 8°.
    max_lean: 0.139_626_34,
};

/// The encoderless speed estimate for the Table 1 robot with the documented motor assumptions
/// (`epersist_env::robot::motor::speed_estimator_config` of the default parameters).
pub const TABLE1_ESTIMATOR: SpeedEstimatorConfig = SpeedEstimatorConfig {
    full_speed: 17.911_703,
    wheel_radius: 0.025,
    time_constant: 0.055_380_74,
};
