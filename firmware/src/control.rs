//! The control tick: raw IMU sample → sensing → PID cascade or policy → motor command, at a
//! fixed rate. The same code runs on the chip and, built for the host, in the software-in-the-loop
//! tests against the simulator.
//!
//! The policy decides every `decision_ticks` ticks (as in training) on the observation it was
//! trained on, `[pitch, pitch rate, a₋₁, …, a₋ₖ]`; the PID cascade runs at the same decision
//! rate; between decisions the last output holds.

use crate::actuation::{Actuation, MotorCommand};
use crate::balance::Balance;
use crate::error::ConfigError;
use crate::imu::RawSample;
use crate::qmlp::{QError, QPolicy};
use crate::sensing::{Attitude, Sensing, SensingOutput};

/// Most past actions a policy observation can carry.
pub const MAX_HISTORY: usize = 8;

/// A policy the loop can run: observation → action in [−1, 1].
pub trait PolicyFn {
    /// The action for `obs`, or `None` if the policy cannot act (the loop then outputs 0).
    fn act(&mut self, obs: &[f32]) -> Option<f32>;
}

/// A fixed-point policy with its own buffers (sized by the exported constants).
#[derive(Debug, Clone)]
pub struct QPolicyRunner<'a, const I: usize, const S: usize> {
    policy: &'a QPolicy<'a>,
    input: [i16; I],
    scratch: [i16; S],
}

impl<'a, const I: usize, const S: usize> QPolicyRunner<'a, I, S> {
    /// A runner for `policy`; refuses buffers smaller than it needs or a malformed network.
    pub fn new(policy: &'a QPolicy<'a>) -> Result<Self, QError> {
        policy.mlp.validate()?;
        if I < policy.obs_dim() || S < 2 * policy.mlp.max_width() {
            return Err(QError::Buffer);
        }
        Ok(Self {
            policy,
            input: [0; I],
            scratch: [0; S],
        })
    }
}

impl<const I: usize, const S: usize> PolicyFn for QPolicyRunner<'_, I, S> {
    fn act(&mut self, obs: &[f32]) -> Option<f32> {
        self.policy
            .act(obs, &mut self.input, &mut self.scratch)
            .ok()
    }
}

/// Which controller drives the motors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The PID cascade.
    Pid,
    /// The learned policy.
    Policy,
}

/// What one tick produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Tick {
    /// Zeroing the gyro: motors off, hold the robot still.
    Calibrating,
    /// A command for both motors.
    Drive {
        /// The motor command.
        command: MotorCommand,
        /// The controller output it came from, in [−1, 1].
        output: f32,
        /// The attitude it was computed from.
        attitude: Attitude,
    },
}

/// The loop's state: sensing, both controllers, the action history and the tick counter.
#[derive(Debug, Clone)]
pub struct ControlLoop<P: PolicyFn> {
    sensing: Sensing,
    actuation: Actuation,
    balance: Balance,
    policy: P,
    mode: Mode,
    decision_ticks: u32,
    history: [f32; MAX_HISTORY],
    history_len: usize,
    ticks: u32,
    output: f32,
    attitude: Option<Attitude>,
}

impl<P: PolicyFn> ControlLoop<P> {
    /// A loop deciding every `decision_ticks` ticks with `history_len` past actions in the
    /// policy's observation.
    pub fn new(
        sensing: Sensing,
        actuation: Actuation,
        balance: Balance,
        policy: P,
        decision_ticks: u32,
        history_len: usize,
    ) -> Result<Self, ConfigError> {
        if decision_ticks == 0 {
            return Err(ConfigError::new("control.decision_ticks", "at least 1"));
        }
        if history_len > MAX_HISTORY {
            return Err(ConfigError::new("control.action_history", "at most 8"));
        }
        Ok(Self {
            sensing,
            actuation,
            balance,
            policy,
            mode: Mode::Pid,
            decision_ticks,
            history: [0.0; MAX_HISTORY],
            history_len,
            ticks: 0,
            output: 0.0,
            attitude: None,
        })
    }

    /// The active controller.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Switches controller. Switching to PID presets its integral so that its first output
    /// equals the policy's last one (bumpless).
    pub fn set_mode(&mut self, mode: Mode) {
        if mode == self.mode {
            return;
        }
        if mode == Mode::Pid
            && let Some(a) = self.attitude
        {
            self.balance.take_over(self.output, a.pitch, a.pitch_rate);
        }
        self.mode = mode;
    }

    /// The PID cascade (for gain changes and setpoints).
    pub fn balance_mut(&mut self) -> &mut Balance {
        &mut self.balance
    }

    /// The PID cascade.
    pub fn balance(&self) -> &Balance {
        &self.balance
    }

    /// The actuation mapping (dead zone, drive mode).
    pub fn actuation(&self) -> &Actuation {
        &self.actuation
    }

    /// The sensing pipeline.
    pub fn sensing(&self) -> &Sensing {
        &self.sensing
    }

    /// The last controller output.
    pub fn output(&self) -> f32 {
        self.output
    }

    /// Forgets controller state and action history (e.g. after the motors were cut).
    pub fn reset_controllers(&mut self) {
        self.balance.reset();
        self.history = [0.0; MAX_HISTORY];
        self.ticks = 0;
        self.output = 0.0;
    }

    /// One tick with the sample just read.
    pub fn tick(&mut self, raw: &RawSample) -> Tick {
        let attitude = match self.sensing.update(raw) {
            SensingOutput::Calibrating => return Tick::Calibrating,
            SensingOutput::Attitude(a) => a,
        };
        self.attitude = Some(attitude);
        if self.ticks.is_multiple_of(self.decision_ticks) {
            let u = match self.mode {
                Mode::Pid => self.balance.update(attitude.pitch, attitude.pitch_rate),
                Mode::Policy => {
                    let mut obs = [0.0f32; 2 + MAX_HISTORY];
                    obs[0] = attitude.pitch;
                    obs[1] = attitude.pitch_rate;
                    obs[2..2 + self.history_len].copy_from_slice(&self.history[..self.history_len]);
                    let u = self.policy.act(&obs[..2 + self.history_len]).unwrap_or(0.0);
                    // Keep the cascade's estimator current so a switch back starts from the truth.
                    self.balance.observe(u, attitude.pitch_rate);
                    u
                }
            };
            let u = if u.is_finite() {
                u.clamp(-1.0, 1.0)
            } else {
                0.0
            };
            if self.history_len > 0 {
                self.history.copy_within(0..self.history_len - 1, 1);
                self.history[0] = u;
            }
            self.output = u;
        }
        self.ticks = self.ticks.wrapping_add(1);
        Tick::Drive {
            command: self.actuation.command(self.output),
            output: self.output,
            attitude,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::balance::{BalanceGains, SpeedEstimatorConfig};
    use crate::pid::PidGains;
    use crate::sensing::SensingConfig;

    /// A policy that always answers the same.
    struct Constant(f32);
    impl PolicyFn for Constant {
        fn act(&mut self, _: &[f32]) -> Option<f32> {
            Some(self.0)
        }
    }

    fn control(policy: f32) -> ControlLoop<Constant> {
        let sensing = Sensing::new(SensingConfig {
            zeroing_samples: 10,
            ..SensingConfig::default()
        })
        .unwrap();
        let balance = Balance::new(
            BalanceGains {
                pitch: PidGains {
                    kp: 4.0,
                    ki: 1.0,
                    kd: 0.2,
                },
                speed: 0.9,
                position: 0.0,
                max_lean: 0.14,
            },
            SpeedEstimatorConfig {
                full_speed: 20.0,
                wheel_radius: 0.025,
                time_constant: 0.05,
            },
            0.01,
        )
        .unwrap();
        ControlLoop::new(
            sensing,
            Actuation::default(),
            balance,
            Constant(policy),
            2,
            2,
        )
        .unwrap()
    }

    fn still(pitch: f32) -> RawSample {
        RawSample {
            accel: [
                0,
                (16384.0 * libm::sinf(pitch)) as i16,
                (16384.0 * libm::cosf(pitch)) as i16,
            ],
            gyro: [0; 3],
        }
    }

    #[test]
    fn the_policy_decides_every_decision_ticks_and_holds_between() {
        let mut c = control(0.4);
        c.set_mode(Mode::Policy);
        let mut outputs = [0.0f32; 6];
        let mut k = 0;
        while k < 6 {
            if let Tick::Drive { output, .. } = c.tick(&still(0.05)) {
                outputs[k] = output;
                k += 1;
            }
        }
        assert!(outputs.iter().all(|o| *o == 0.4));
        assert_eq!(c.tick(&still(0.05)), c.tick(&still(0.05)));
    }

    #[test]
    fn switching_from_the_policy_to_pid_is_bumpless() {
        let mut c = control(0.3);
        c.set_mode(Mode::Policy);
        for _ in 0..40 {
            c.tick(&still(0.02));
        }
        assert_eq!(c.output(), 0.3);
        c.set_mode(Mode::Pid);
        let mut first = None;
        while first.is_none() {
            if let Tick::Drive { output, .. } = c.tick(&still(0.02)) {
                first = Some(output);
            }
        }
        let jump = (first.unwrap() - 0.3).abs();
        assert!(jump < 0.02, "output jumped by {jump}");
    }
}
