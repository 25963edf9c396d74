//! The control tick: raw IMU sample → sensing → PID cascade or policy → motor command, at a
//! fixed rate. The same code runs on the chip and, built for the host, in the software-in-the-loop
//! tests against the simulator.
//!
//! Everything it runs by is one [`LoopConfig`]. The policy decides every `decision_ticks` ticks
//! (as in training) on the observation it was trained on (the config's feature list); the PID
//! cascade runs at the same decision rate; between decisions the last output holds.

use crate::actuation::MotorCommand;
use crate::balance::Balance;
use crate::error::ConfigError;
use crate::excitation::Excitation;
use crate::imu::RawSample;
use crate::loop_config::{Feature, LoopConfig, MAX_HISTORY, MAX_OBS};
use crate::pose::Pose;
use crate::qmlp::{QError, QPolicy};
use crate::safety::compensate;
use crate::sensing::{Attitude, Sensing, SensingOutput};
use crate::yaw_rate::{self, YawRateHold};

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
    /// The learned policy (or, in the simulator, an action given to [`ControlLoop::decide`]).
    Policy,
}

/// What one tick produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Tick {
    /// Zeroing the gyro: motors off, hold the robot still.
    Calibrating,
    /// Zeroing gave up (too noisy, or never still): motors off until recalibrated.
    ZeroingFailed,
    /// A command for each motor.
    Drive {
        /// Left motor: output + turn, through the reversal band, battery compensation and the
        /// dead-zone mapping.
        left: MotorCommand,
        /// Right motor: output − turn, likewise.
        right: MotorCommand,
        /// The controller output they came from, in [−1, 1].
        output: f32,
        /// The attitude it was computed from.
        attitude: Attitude,
    },
}

/// What [`ControlLoop::sense`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sensed {
    /// Still zeroing the gyro.
    Calibrating,
    /// Zeroing gave up ([`SensingOutput::ZeroingFailed`]).
    ZeroingFailed,
    /// Between decisions: the last output holds.
    Hold(Attitude),
    /// A decision is due: read [`ControlLoop::observation`], then [`ControlLoop::decide`].
    Decide(Attitude),
}

/// What the loop's differential output (added to the left motor, taken from the right one)
/// follows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Steering {
    /// A yaw rate, rad/s counterclockwise (`TURN` on the link), held by a PI on the gyro's yaw
    /// rate ([`crate::yaw_rate`]) in both modes.
    YawRate(f32),
    /// A raw differential, as policies trained before the loop held yaw were
    /// (`sim.commands.differential_turn`).
    Differential(f32),
}

/// The loop's state: sensing, the PID cascade with its speed estimator, the policy, the action
/// history, turn and the tick counter.
///
/// A tick is three steps, which the chip runs as one [`Self::tick`] and the simulator runs one by
/// one so that the action can come from outside (the policy being trained): [`Self::sense`] the
/// raw sample; at a decision, [`Self::decide`] an output (the chip's own controller in
/// `tick`); then [`Self::commands`] for the motors.
#[derive(Debug, Clone)]
pub struct ControlLoop<P: PolicyFn> {
    config: LoopConfig,
    sensing: Sensing,
    balance: Balance,
    policy: P,
    mode: Mode,
    history: [f32; MAX_HISTORY],
    history_len: usize,
    ticks: u32,
    output: f32,
    turn: f32,
    /// Each motor's mixed output (left `output + turn`, right `output − turn`) through the
    /// reversal band, kept so that the band rests a motor the turn alone would reverse.
    wheels: [f32; 2],
    steering: Steering,
    hold: YawRateHold,
    attitude: Option<Attitude>,
    excitation: Excitation,
    pose: Pose,
}

impl<P: PolicyFn> ControlLoop<P> {
    /// The loop `config` describes, with `policy` for [`Mode::Policy`]; refuses an unusable
    /// configuration, naming the field. Starts in [`Mode::Pid`], zeroing the gyro.
    pub fn from_config(config: &LoopConfig, policy: P) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self {
            config: *config,
            sensing: Sensing::new(config.sensing)?,
            balance: Balance::new(config.gains, config.estimator, config.decision_dt())?,
            policy,
            mode: Mode::Pid,
            history: [0.0; MAX_HISTORY],
            history_len: config.observation.history(),
            ticks: 0,
            output: 0.0,
            turn: 0.0,
            wheels: [0.0; 2],
            steering: Steering::YawRate(0.0),
            hold: YawRateHold::default(),
            attitude: None,
            excitation: Excitation::off(),
            pose: Pose::default(),
        })
    }

    /// The configuration the loop was built from.
    pub fn config(&self) -> &LoopConfig {
        &self.config
    }

    /// The active controller.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Switches controller. Switching to PID presets its integral so that its first output
    /// equals the policy's last one (bumpless). A running excitation ends.
    pub fn set_mode(&mut self, mode: Mode) {
        if mode == self.mode {
            return;
        }
        self.excitation.stop();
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

    /// The policy (e.g. to inspect or swap its state).
    pub fn policy_mut(&mut self) -> &mut P {
        &mut self.policy
    }

    /// The sensing pipeline.
    pub fn sensing(&self) -> &Sensing {
        &self.sensing
    }

    /// The last attitude, once calibrated.
    pub fn attitude(&self) -> Option<Attitude> {
        self.attitude
    }

    /// The last controller output.
    pub fn output(&self) -> f32 {
        self.output
    }

    /// The differential command added to the left motor and taken from the right one (the
    /// yaw-rate hold's output, or what [`Self::set_turn`] set).
    pub fn turn(&self) -> f32 {
        self.turn
    }

    /// What the differential output follows.
    pub fn steering(&self) -> Steering {
        self.steering
    }

    /// Sets what the differential output follows from the next decision on: a yaw rate within
    /// ±[`yaw_rate::MAX_RATE`], or a raw differential within [−1, 1] (clamped); non-finite
    /// values are ignored.
    pub fn steer(&mut self, steering: Steering) {
        match steering {
            Steering::YawRate(r) if r.is_finite() => {
                if matches!(self.steering, Steering::Differential(_)) {
                    self.hold.reset();
                }
                self.steering = Steering::YawRate(r.clamp(-yaw_rate::MAX_RATE, yaw_rate::MAX_RATE));
            }
            Steering::Differential(d) if d.is_finite() => {
                self.turn = d.clamp(-1.0, 1.0);
                self.steering = Steering::Differential(self.turn);
                self.mix();
            }
            _ => {}
        }
    }

    /// Holds yaw rate `rate` (rad/s, counterclockwise; `TURN` on the link) in both modes:
    /// [`Steering::YawRate`]. Holding 0, the loop's start, keeps the heading whatever the
    /// motors' mismatch.
    pub fn set_yaw_rate(&mut self, rate: f32) {
        self.steer(Steering::YawRate(rate));
    }

    /// A raw differential output instead of a held yaw rate: [`Steering::Differential`].
    pub fn set_turn(&mut self, turn: f32) {
        self.steer(Steering::Differential(turn));
    }

    /// Starts `excitation` on the PID cascade's output (the caller checks the safety rules and
    /// the protocol's bounds); refused in [`Mode::Policy`], whose observation it would corrupt.
    pub fn excite(&mut self, excitation: Excitation) -> Result<(), ConfigError> {
        if self.mode != Mode::Pid {
            return Err(ConfigError::new(
                "excitation",
                "the PID cascade balancing (MODE PID)",
            ));
        }
        self.excitation = excitation;
        Ok(())
    }

    /// The excitation (running or not; its last value).
    pub fn excitation(&self) -> &Excitation {
        &self.excitation
    }

    /// Ends a running excitation.
    pub fn stop_excitation(&mut self) {
        self.excitation.stop();
    }

    /// Forgets controller state and action history (e.g. after the motors were cut); a running
    /// excitation ends.
    pub fn reset_controllers(&mut self) {
        self.excitation.stop();
        self.balance.reset();
        if let Steering::YawRate(_) = self.steering {
            self.hold.reset();
            self.turn = 0.0;
        }
        self.history = [0.0; MAX_HISTORY];
        self.ticks = 0;
        self.output = 0.0;
        self.wheels = [0.0; 2];
        self.mix();
    }

    /// Starts over: controllers reset, the gyro zeroed again and the pose back at the origin.
    pub fn recalibrate(&mut self) {
        self.reset_controllers();
        self.sensing.recalibrate();
        self.attitude = None;
        self.pose = Pose::default();
    }

    /// Where the robot has gone since the gyro was zeroed (or [`Self::reset_pose`]), by dead
    /// reckoning from the yaw rate and the speed estimate ([`crate::pose`]).
    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// Takes the robot's place and heading now as the pose's origin.
    pub fn reset_pose(&mut self) {
        self.pose = Pose::default();
    }

    /// Step 1 of a tick: processes the sample just read and says whether a decision is due.
    #[inline]
    pub fn sense(&mut self, raw: &RawSample) -> Sensed {
        let attitude = match self.sensing.update(raw) {
            SensingOutput::Calibrating => return Sensed::Calibrating,
            SensingOutput::ZeroingFailed => return Sensed::ZeroingFailed,
            SensingOutput::Attitude(a) => a,
        };
        self.attitude = Some(attitude);
        let speed = self.balance.estimator().speed();
        self.pose
            .advance(attitude.yaw_rate, speed, self.config.sensing.dt);
        let decide = self.ticks.is_multiple_of(self.config.decision_ticks);
        self.ticks = self.ticks.wrapping_add(1);
        if decide {
            Sensed::Decide(attitude)
        } else {
            Sensed::Hold(attitude)
        }
    }

    /// The observation at this decision, in the layout of [`LoopConfig::observation`], into
    /// `obs` (at least that long); returns how many values it wrote. All zeros before the
    /// first attitude.
    pub fn observation(&self, obs: &mut [f32]) -> usize {
        let a = self.attitude.unwrap_or_default();
        let est = self.balance.estimator();
        let features = self.config.observation.features();
        for (o, f) in obs.iter_mut().zip(features) {
            *o = match *f {
                Feature::Pitch => a.pitch,
                Feature::PitchRate => a.pitch_rate,
                Feature::PastAction(k) => self.history[usize::from(k)],
                Feature::EstimatedSpeed => est.speed(),
                Feature::PositionError => self.balance.tracking_errors()[1],
                Feature::SpeedCommand => self.balance.speed_setpoint(),
            };
        }
        features.len().min(obs.len())
    }

    /// Step 2, at a decision: takes `u` as the output (clamped to [−1, 1]; non-finite gives 0;
    /// through the loop's reversal band, [`crate::Actuation::settle`]), keeps the cascade's estimator current so a switch to PID starts from the truth, and
    /// shifts the action history.
    pub fn decide(&mut self, u: f32) {
        let u = if u.is_finite() {
            u.clamp(-1.0, 1.0)
        } else {
            0.0
        };
        let u = self.config.actuation.settle(self.output, u);
        let rate = self.attitude.map_or(0.0, |a| a.pitch_rate);
        self.balance.observe(u, rate);
        self.record(u);
    }

    /// Takes `u` as the decision's output and, holding a yaw rate, decides the differential
    /// too: both hold until the next decision, and a command given before a decision counts at
    /// it, on the chip as in the simulator.
    fn record(&mut self, u: f32) {
        if self.history_len > 0 {
            self.history.copy_within(0..self.history_len - 1, 1);
            self.history[0] = u;
        }
        self.output = u;
        if let Steering::YawRate(wanted) = self.steering {
            let measured = self.attitude.map_or(0.0, |a| a.yaw_rate);
            self.turn = self
                .hold
                .update(wanted, measured, self.config.decision_dt());
        }
        self.mix();
    }

    /// Mixes the output and the turn into each motor's output, each through the reversal band
    /// from its own last value: at u = 0 a yaw-rate hold's small corrections would otherwise
    /// reverse one motor or the other at every decision, at a duty jump of twice the dead zone.
    fn mix(&mut self) {
        let act = self.config.actuation;
        let [left, right] = self.wheels;
        self.wheels = [
            act.settle(left, self.output + self.turn),
            act.settle(right, self.output - self.turn),
        ];
    }

    /// Step 2 as the chip does it: the active controller (cascade or policy) decides.
    pub fn decide_own(&mut self) {
        let attitude = self.attitude.unwrap_or_default();
        match self.mode {
            Mode::Pid => {
                let e = self.excitation.next_value();
                let (act, previous) = (self.config.actuation, self.output);
                let u = self
                    .balance
                    .update_shaped(attitude.pitch, attitude.pitch_rate, e, |u| {
                        act.settle(previous, u)
                    });
                let u = if u.is_finite() {
                    u.clamp(-1.0, 1.0)
                } else {
                    0.0
                };
                self.record(u);
            }
            Mode::Policy => {
                let mut obs = [0.0f32; MAX_OBS];
                let n = self.observation(&mut obs);
                let u = self.policy.act(&obs[..n]).unwrap_or(0.0);
                self.decide(u);
            }
        }
    }

    /// Step 3: the motor commands for the held output, with turn mixing (left `u + turn`, right
    /// `u − turn`, each through the reversal band) and battery compensation at `battery_v`
    /// (none: no compensation).
    pub fn commands(&self, battery_v: Option<f32>) -> (MotorCommand, MotorCommand) {
        let v = self.config.nominal_battery_v;
        let act = &self.config.actuation;
        let side = |x: f32| {
            let d = compensate(x.abs(), v, battery_v);
            act.command(d.copysign(x))
        };
        (side(self.wheels[0]), side(self.wheels[1]))
    }

    /// One tick with the sample just read and the battery voltage, if one is wired.
    pub fn tick(&mut self, raw: &RawSample, battery_v: Option<f32>) -> Tick {
        let attitude = match self.sense(raw) {
            Sensed::Calibrating => return Tick::Calibrating,
            Sensed::ZeroingFailed => return Tick::ZeroingFailed,
            Sensed::Hold(a) => a,
            Sensed::Decide(a) => {
                self.decide_own();
                a
            }
        };
        let (left, right) = self.commands(battery_v);
        Tick::Drive {
            left,
            right,
            output: self.output,
            attitude,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loop_config::tests::config;

    /// A policy that always answers the same.
    struct Constant(f32);
    impl PolicyFn for Constant {
        fn act(&mut self, _: &[f32]) -> Option<f32> {
            Some(self.0)
        }
    }

    fn control(policy: f32) -> ControlLoop<Constant> {
        ControlLoop::from_config(&config(2), Constant(policy)).unwrap()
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

    /// A loop in policy mode with reversal band `band`, past its gyro zeroing.
    fn banded(band: f32) -> ControlLoop<Constant> {
        let mut cfg = config(1);
        cfg.actuation = cfg.actuation.with_reversal_band(band).unwrap();
        let mut c = ControlLoop::from_config(&cfg, Constant(0.0)).unwrap();
        c.set_mode(Mode::Policy);
        while !matches!(c.sense(&still(0.0)), Sensed::Decide(_) | Sensed::Hold(_)) {}
        c
    }

    #[test]
    fn a_reversal_band_rests_the_motors_for_small_outputs_of_the_other_sign() {
        let mut c = banded(0.1);
        // Driving forward, a small backward output rests instead of reversing; a large one
        // reverses; from rest, a small one stays at rest.
        for (u, applied) in [
            (0.3, 0.3),
            (-0.05, 0.0),
            (0.05, 0.0),
            (-0.2, -0.2),
            (0.02, 0.0),
        ] {
            c.decide(u);
            assert_eq!(c.output(), applied, "decided {u}");
        }
        assert_eq!(c.commands(None).0, MotorCommand::OFF);
    }

    #[test]
    fn a_reversal_band_rests_a_motor_the_turn_alone_would_reverse() {
        let mut c = banded(0.1);
        let signed = |c: &ControlLoop<Constant>| {
            let (l, r) = c.commands(None);
            (l.signed_duty(), r.signed_duty())
        };
        // At rest a small differential of either sign starts neither motor.
        for t in [0.03, -0.03, 0.05] {
            c.set_turn(t);
            c.decide(0.0);
            assert_eq!(signed(&c), (0.0, 0.0), "turn {t}");
        }
        // Driving forward, a turn larger than the output rests the inner motor instead of
        // reversing it; a turn past the band reverses it, and it then keeps turning backward
        // for any differential that does not ask it forward.
        c.set_turn(0.0);
        c.decide(0.3);
        c.set_turn(-0.35);
        c.decide(0.3);
        let (l, r) = signed(&c);
        assert_eq!(l, 0.0);
        assert!(r > 0.0);
        c.set_turn(-0.45);
        c.decide(0.3);
        assert!(signed(&c).0 < 0.0);
        c.set_turn(-0.31);
        c.decide(0.3);
        assert!(signed(&c).0 < 0.0);
        // Without a band both motors follow the mix exactly.
        let mut plain = banded(0.0);
        plain.set_turn(0.03);
        plain.decide(0.0);
        let (l, r) = signed(&plain);
        assert!(l > 0.0 && r < 0.0);
    }

    #[test]
    fn the_policy_decides_every_decision_ticks_and_holds_between() {
        let mut c = control(0.4);
        c.set_mode(Mode::Policy);
        let mut outputs = [0.0f32; 6];
        let mut k = 0;
        while k < 6 {
            if let Tick::Drive { output, .. } = c.tick(&still(0.05), None) {
                outputs[k] = output;
                k += 1;
            }
        }
        assert!(outputs.iter().all(|o| *o == 0.4));
        assert_eq!(c.tick(&still(0.05), None), c.tick(&still(0.05), None));
    }

    #[test]
    fn switching_from_the_policy_to_pid_is_bumpless() {
        let mut c = control(0.3);
        c.set_mode(Mode::Policy);
        for _ in 0..40 {
            c.tick(&still(0.02), None);
        }
        assert_eq!(c.output(), 0.3);
        c.set_mode(Mode::Pid);
        let mut first = None;
        while first.is_none() {
            if let Tick::Drive { output, .. } = c.tick(&still(0.02), None) {
                first = Some(output);
            }
        }
        let jump = (first.unwrap() - 0.3).abs();
        assert!(jump < 0.02, "output jumped by {jump}");
    }

    /// A still chip with a gyro bias (zeroing must remove it).
    fn biased_still() -> RawSample {
        RawSample {
            accel: [0, 800, 16000],
            gyro: [3, -2, 1],
        }
    }

    #[test]
    fn sense_decide_commands_is_the_tick_with_the_action_from_outside() {
        let mut chip = control(0.37);
        let mut sim = control(0.0);
        chip.set_mode(Mode::Policy);
        sim.set_mode(Mode::Policy);
        let (mut a, mut b) = ([0.0f32; MAX_OBS], [0.0f32; MAX_OBS]);
        for _ in 0..60 {
            let t = chip.tick(&biased_still(), Some(7.0));
            let s = sim.sense(&biased_still());
            if let Sensed::Decide(_) = s {
                assert_eq!(sim.observation(&mut b), 4);
                sim.decide(0.37);
            }
            match t {
                Tick::Calibrating => assert_eq!(s, Sensed::Calibrating),
                Tick::ZeroingFailed => assert_eq!(s, Sensed::ZeroingFailed),
                Tick::Drive { left, right, .. } => {
                    assert_eq!((left, right), sim.commands(Some(7.0)));
                    chip.observation(&mut a);
                    sim.observation(&mut b);
                    assert_eq!(a, b);
                }
            }
        }
        assert_eq!(b[2], 0.37);
    }

    #[test]
    fn turn_is_mixed_differentially_and_the_battery_compensated() {
        let mut c = ControlLoop::from_config(&config(0), Constant(0.0)).unwrap();
        c.set_mode(Mode::Policy);
        while !matches!(c.sense(&biased_still()), Sensed::Decide(_)) {}
        c.decide(0.5);
        c.set_turn(0.1);
        let (l, r) = c.commands(None);
        assert!(l.signed_duty() > r.signed_duty());
        let (l2, _) = c.commands(Some(6.0));
        assert!(l2.duty > l.duty, "a sagging battery gets more duty");
        c.set_turn(f32::NAN);
        assert_eq!(c.turn(), 0.1);
    }
}
