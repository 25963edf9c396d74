//! The shipped PID gains, kept here once: the trainer writes them into every policy's
//! [`crate::LoopConfig`], so the board runs them from the exported `LOOP` (a workspace test
//! checks them against `configs/control.toml`).

use crate::balance::BalanceGains;
use crate::pid::PidGains;

/// The PID cascade `epersist tune-pid --seed 0` found on the simulator as first built (the
/// guide's control chapter: today's seed 0 finds gains that hold the same episodes alike).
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
