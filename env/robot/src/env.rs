//! The robot as an [`Env`]: plant + motors + MPU6050 model, stepped by the firmware's own
//! [`ControlLoop`] with the action supplied from outside.

use std::collections::VecDeque;

use epersist_firmware::units::{STANDARD_GRAVITY, deg_to_rad};
use epersist_firmware::{
    Attitude, BalanceGains, ControlLoop, Feature, LoopConfig, Mode, MotorCommand, PolicyFn,
    RawSample, Sensed, Sensing, Steering,
};
use rand::RngExt;

use crate::config::{EnvConfigError, RobotEnvConfig};
use crate::imu::ImuModel;
use crate::loop_config::loop_config;
use crate::motor::MotorModel;
use crate::params::RobotParams;
use crate::plant::{Plant, PlantState};
use crate::rapier_plant::RapierPlant;
use crate::wheeled::WheeledPlant;
use epersist_env::EnvError;
use epersist_env::rng::{EnvRng, rng_from_seed};
use epersist_env::space::{BoxSpace, Space};
use epersist_env::{Env, Step, check_obs, check_shapes};

/// The rapier3d robot environment.
pub type TwsbrEnv = RobotEnv<RapierPlant>;
/// The wheeled-pendulum (reduced model) environment.
pub type WheeledEnv = RobotEnv<WheeledPlant>;

/// What the environment's firmware loop was fed and commanded, tick by tick (for tests that
/// replay it on another loop, e.g. the chip's).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recording {
    /// Every raw sample the loop sensed, gyro zeroing included, in order.
    pub raw: Vec<RawSample>,
    /// The (left, right) motor commands of every driving tick, in order, before latency.
    pub commands: Vec<(MotorCommand, MotorCommand)>,
    /// The speed and steering commands in effect at each decision, in order (what `SPEED` and
    /// `TURN` would have set on the chip).
    pub setpoints: Vec<(f32, Steering)>,
}

/// A piecewise-constant command: its value and the decision at which the next one is drawn.
#[derive(Debug, Clone, Copy, Default)]
struct Schedule {
    value: f32,
    until: u32,
}

/// The environment's firmware loop never runs a policy of its own: actions come from outside.
#[derive(Debug, Clone, Copy)]
pub struct External;

impl PolicyFn for External {
    fn act(&mut self, _: &[f32]) -> Option<f32> {
        None
    }
}

/// A self-balancing robot environment over any [`Plant`].
///
/// Every control tick runs the firmware's [`ControlLoop`] (built from [`loop_config`] of the
/// configuration): the simulated MPU6050's raw counts go through its sensing, the action is its
/// decision at the decision ticks (with history, clamping and the speed estimator as on the
/// chip), and its motor commands — turn mixing and the dead-zone mapping included — drive the
/// motor model. Observation: the loop's, in the layout of [`LoopConfig::observation`] (by
/// default pitch, rate, estimated speed and position error, speed command, then the past
/// actions), + `[wheel speed·r, position]` with simulated encoders
/// (sim only; the exporter refuses such a policy). Action: one value in [−1, 1]. Reward: see
/// [`crate::config::RewardConfig`]; at most 1 per decision. With `sim.commands` enabled each
/// episode follows drawn speed and turn commands ([`crate::config::CommandConfig`]), given to
/// the loop as the link would (`SPEED`, `TURN`).
#[derive(Clone)]
pub struct RobotEnv<P: Plant> {
    config: RobotEnvConfig,
    plant: P,
    rng: EnvRng,
    control: ControlLoop<External>,
    /// A desired path the firmware's follower drives ([`RobotEnv::start_path`]).
    path: epersist_firmware::PathRun,
    /// The truth's ground position and heading when the path started: its waypoints' frame.
    path_origin: Option<PlantState>,
    raw: RawSample,
    /// The left and the right wheel's motor.
    motors: [MotorModel; 2],
    imu: ImuModel,
    params: RobotParams,
    latency: usize,
    queue: VecDeque<(MotorCommand, MotorCommand)>,
    recording: Option<Recording>,
    prev_imu_velocity: [f32; 3],
    truth: PlantState,
    decisions: u32,
    max_decisions: u32,
    own_draws: bool,
    speed_command: Schedule,
    turn_command: Schedule,
    needs_reset: bool,
    obs_space: BoxSpace,
    action_space: Space,
}

impl RobotEnv<RapierPlant> {
    /// The rapier3d robot with `config`.
    pub fn new(config: RobotEnvConfig) -> Result<Self, EnvConfigError> {
        let plant = RapierPlant::new(config.physics);
        Self::with_plant(config, plant)
    }

    /// The rapier3d robot `config` describes, run by the firmware loop `contract` (e.g. one
    /// derived for the robot a user believes they have, while `config` is the robot they have).
    pub fn with_loop(config: RobotEnvConfig, contract: LoopConfig) -> Result<Self, EnvConfigError> {
        config.validate()?;
        let plant = RapierPlant::new(config.physics);
        Self::with_plant_and_loop(config, plant, contract)
    }
}

impl RobotEnv<WheeledPlant> {
    /// The wheeled-pendulum model with `config` (RK4 sub-steps from `physics.substeps`, at least 4).
    pub fn new_wheeled(config: RobotEnvConfig) -> Result<Self, EnvConfigError> {
        let plant = WheeledPlant::new(config.physics.substeps.max(4));
        Self::with_plant(config, plant)
    }

    /// The wheeled model `config` describes, run by the firmware loop `contract`.
    pub fn new_wheeled_with_loop(
        config: RobotEnvConfig,
        contract: LoopConfig,
    ) -> Result<Self, EnvConfigError> {
        config.validate()?;
        let plant = WheeledPlant::new(config.physics.substeps.max(4));
        Self::with_plant_and_loop(config, plant, contract)
    }
}

impl<P: Plant> RobotEnv<P> {
    /// An environment over `plant`, refusing an unusable configuration.
    pub fn with_plant(config: RobotEnvConfig, plant: P) -> Result<Self, EnvConfigError> {
        config.validate()?;
        let contract = loop_config(&config, epersist_firmware::defaults::SHIPPED_GAINS)?;
        Self::with_plant_and_loop(config, plant, contract)
    }

    /// An environment over `plant` whose firmware loop is `contract` (checked config).
    fn with_plant_and_loop(
        config: RobotEnvConfig,
        plant: P,
        contract: LoopConfig,
    ) -> Result<Self, EnvConfigError> {
        let mut control =
            ControlLoop::from_config(&contract, External).map_err(|e| EnvConfigError {
                key: "sim".into(),
                reason: e.to_string(),
            })?;
        control.set_mode(Mode::Policy);
        let max = deg_to_rad(config.max_pitch_deg);
        let (mut low, mut high) = (Vec::new(), Vec::new());
        for f in contract.observation.features() {
            let b = match f {
                Feature::Pitch => max,
                Feature::PitchRate => 20.0,
                Feature::PastAction(_) => 1.0,
                Feature::EstimatedSpeed => 5.0,
                Feature::PositionError => f32::INFINITY,
                Feature::SpeedCommand => epersist_firmware::protocol::limits::SPEED,
            };
            low.push(-b);
            high.push(b);
        }
        if config.encoders {
            low.extend([-5.0, -f32::INFINITY]);
            high.extend([5.0, f32::INFINITY]);
        }
        let obs_space = BoxSpace::new(low, high).ok_or_else(|| EnvConfigError {
            key: "sim".into(),
            reason: "observation bounds".into(),
        })?;
        let imu = ImuModel::new(config.imu.clone(), &contract.sensing);
        Ok(Self {
            motors: [
                MotorModel::new(&config.robot),
                MotorModel::new(&config.robot),
            ],
            params: config.robot.clone(),
            latency: config.latency_ticks as usize,
            queue: VecDeque::new(),
            recording: None,
            raw: RawSample::default(),
            prev_imu_velocity: [0.0; 3],
            truth: PlantState::default(),
            decisions: 0,
            max_decisions: config.decisions_per_episode(),
            own_draws: true,
            speed_command: Schedule::default(),
            turn_command: Schedule::default(),
            needs_reset: true,
            action_space: Space::Box(BoxSpace::uniform(1, -1.0, 1.0)),
            obs_space,
            imu,
            control,
            path: epersist_firmware::PathRun::default(),
            path_origin: None,
            rng: rng_from_seed(0),
            plant,
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RobotEnvConfig {
        &self.config
    }

    /// The robot parameters of the current episode (randomised when randomisation is on).
    pub fn episode_params(&self) -> &RobotParams {
        &self.params
    }

    /// The simulator's true state after the last step (for rewards, tests and drift reports).
    pub fn truth(&self) -> PlantState {
        self.truth
    }

    /// What the firmware's sensing computed last.
    pub fn attitude(&self) -> Attitude {
        self.control.attitude().unwrap_or_default()
    }

    /// Starts recording what the firmware loop senses and commands (replacing any recording).
    pub fn record(&mut self) {
        self.recording = Some(Recording::default());
    }

    /// The recording so far, ending it.
    pub fn take_recording(&mut self) -> Option<Recording> {
        self.recording.take()
    }

    fn sense(&mut self) -> Sensed {
        if let Some(r) = &mut self.recording {
            r.raw.push(self.raw);
        }
        self.control.sense(&self.raw)
    }

    /// The loop contract this environment runs (what an exported policy's board runs).
    pub fn loop_config(&self) -> &LoopConfig {
        self.control.config()
    }

    /// The firmware loop the environment steps (its estimator, setpoints, mode).
    pub fn control(&self) -> &ControlLoop<External> {
        &self.control
    }

    /// Follows `path` from where the robot stands (its place and heading now become the
    /// waypoints' origin), with the firmware's follower and yaw-rate hold as the board runs
    /// them for `PATH START`; the episode's reset ends it.
    pub fn start_path(&mut self, path: epersist_firmware::Path) {
        // The path is the episode's command now: the environment's own draws stop.
        self.own_draws = false;
        *self.path.path_mut() = path;
        self.path.start(&mut self.control);
        self.path_origin = Some(self.truth);
    }

    /// The truth's ground position (m) and heading (rad, counterclockwise) in the frame of the
    /// path's waypoints (where the robot stood and pointed at [`Self::start_path`]: x ahead, y
    /// left), which the loop's own pose estimates; None before a path started.
    pub fn truth_on_path(&self) -> Option<([f32; 2], f32)> {
        Some(self.truth.seen_from(self.path_origin.as_ref()?))
    }

    /// The path being driven, its state and progress.
    pub fn path_run(&self) -> &epersist_firmware::PathRun {
        &self.path
    }

    /// Who decides at each decision: [`Mode::Policy`] (default) takes `step`'s action,
    /// [`Mode::Pid`] runs the firmware's own cascade and ignores it.
    pub fn set_mode(&mut self, mode: Mode) {
        self.control.set_mode(mode);
    }

    /// The forward speed command the firmware loop follows (`SPEED` on the chip), m/s.
    pub fn set_speed_setpoint(&mut self, speed: f32) {
        self.control.balance_mut().set_speed_setpoint(speed);
    }

    /// The yaw rate the firmware loop holds, rad/s counterclockwise (`TURN` on the chip).
    pub fn set_yaw_rate(&mut self, rate: f32) {
        self.control.set_yaw_rate(rate);
    }

    /// A raw differential output instead of a held yaw rate ([`ControlLoop::set_turn`]).
    pub fn set_turn(&mut self, turn: f32) {
        self.control.set_turn(turn);
    }

    /// Ends episodes after `seconds` (at least one decision) instead of the configuration's
    /// `episode_seconds`: how an evaluation runs a scenario that lasts longer than training's
    /// episodes.
    pub fn set_episode_seconds(&mut self, seconds: f32) {
        self.max_decisions = self.config.decisions_in(seconds).max(1);
    }

    /// Whether episodes draw their own disturbances: speed and turn commands (with
    /// `sim.commands.enabled`) and random pushes (with randomisation on and a push rate), as in
    /// training (the default). Evaluation turns it off and disturbs through its scenario. Pushes
    /// and command draws stop at once; commands already given stay until the next reset.
    pub fn set_own_draws(&mut self, on: bool) {
        self.own_draws = on;
    }

    /// A random push before the next decision, at `randomize.push_rate_hz` (training only:
    /// evaluation draws no commands and no pushes, its scenario disturbs it).
    fn maybe_push(&mut self) {
        let z = &self.config.randomize;
        if !(z.enabled && self.own_draws && z.push_rate_hz > 0.0 && z.push_impulse > 0.0) {
            return;
        }
        let p = z.push_rate_hz * self.config.decision_seconds();
        let max = z.push_impulse;
        if self.rng.random::<f32>() < p {
            let impulse = self.rng.random_range(-max..=max);
            self.plant.push(impulse);
            self.truth = self.plant.state();
        }
    }

    /// Draws the next command of each schedule that is due, at decision `self.decisions`.
    fn advance_commands(&mut self) {
        if !(self.own_draws && self.config.commands.enabled) {
            return;
        }
        let c = self.config.commands.clone();
        let per_s = 1.0 / self.config.decision_seconds();
        let now = self.decisions;
        let rng = &mut self.rng;
        let mut draw = |s: &mut Schedule, max: f32| {
            if now < s.until {
                return None;
            }
            let hold = rng.random_range(c.hold_min_s..=c.hold_max_s);
            s.until = now + ((hold * per_s).round() as u32).max(1);
            s.value = if max > 0.0 && rng.random::<f32>() >= c.zero_probability {
                rng.random_range(-max..=max)
            } else {
                0.0
            };
            Some(s.value)
        };
        if let Some(v) = draw(&mut self.speed_command, c.max_speed) {
            self.control.balance_mut().set_speed_setpoint(v);
        }
        if let Some(t) = draw(&mut self.turn_command, c.max_turn) {
            if c.differential_turn {
                // As policies were trained before the loop held yaw: the raw differential, its
                // sign reversed because the plant then drove the left command to the right
                // wheel, so that such a training turns as it did then, bit for bit.
                self.control.set_turn(-t);
            } else if P::TURNS {
                self.control.set_yaw_rate(t);
            }
        }
    }

    /// No turn: holding yaw rate 0, as the chip starts; with `commands.differential_turn`, a
    /// differential of 0, as the loop was before it held yaw. That holds for evaluation too
    /// (training's own evaluations pick its `best` checkpoint, which must come out as it did), so
    /// a policy trained so is evaluated on the loop it was trained on, not on today's chip; the
    /// path scenarios hold yaw rates whatever the setting.
    fn stop_turning(&mut self) {
        if self.config.commands.differential_turn {
            self.control.set_turn(0.0);
        } else {
            self.control.set_yaw_rate(0.0);
        }
    }

    /// Gains of the firmware's cascade ([`Mode::Pid`]); refuses unusable gains.
    pub fn set_gains(&mut self, gains: BalanceGains) -> Result<(), EnvConfigError> {
        self.control
            .balance_mut()
            .set_gains(gains)
            .map_err(|e| EnvConfigError {
                key: "gains".into(),
                reason: e.to_string(),
            })
    }

    /// Pushes the robot: a horizontal impulse in N·s at the chassis' centre of mass, positive
    /// forward, before the next step. Refuses a non-finite impulse.
    pub fn push(&mut self, impulse: f32) -> Result<(), EnvError> {
        if !impulse.is_finite() {
            return Err(EnvError::InvalidAction {
                index: 0,
                value: impulse,
                reason: "a push impulse must be a finite number",
            });
        }
        self.plant.push(impulse);
        self.truth = self.plant.state();
        Ok(())
    }

    /// The firmware's sensing pipeline (for tests that inspect zeroing).
    pub fn sensing(&self) -> &Sensing {
        self.control.sensing()
    }

    /// Draws this episode's robot, motor, sensor and latency (identity without randomisation).
    fn draw_episode(&mut self) {
        let z = self.config.randomize.clone();
        let mut p = self.config.robot.clone();
        let mut imu_params = self.config.imu.clone();
        self.latency = self.config.latency_ticks as usize;
        if z.enabled {
            let rng = &mut self.rng;
            let mut spread = |s: f32| {
                if s > 0.0 {
                    1.0 + rng.random_range(-s..=s)
                } else {
                    1.0
                }
            };
            p.body_mass *= spread(z.mass);
            p.pendulum_mass *= spread(z.mass);
            p.wheel_mass *= spread(z.mass);
            p.body_com_height *= spread(z.com_height);
            p.pendulum_height *= spread(z.com_height);
            p.friction *= spread(z.friction);
            p.motor_stall_torque *= spread(z.motor);
            p.motor_no_load_speed *= spread(z.motor);
            p.battery_voltage *= spread(z.motor);
            imu_params.gyro_noise_density *= spread(z.imu_noise);
            imu_params.accel_noise_density *= spread(z.imu_noise);
            if z.dead_zone > 0.0 {
                p.motor_dead_zone = (p.motor_dead_zone
                    + self.rng.random_range(-z.dead_zone..=z.dead_zone))
                .clamp(0.0, 0.9);
            }
            self.latency += self.rng.random_range(0..=z.latency_ticks) as usize;
        }
        let mut sides = [p.clone(), p.clone()];
        if z.enabled && z.motor_mismatch > 0.0 {
            for side in &mut sides {
                for v in [&mut side.motor_stall_torque, &mut side.motor_no_load_speed] {
                    *v *= 1.0 + self.rng.random_range(-z.motor_mismatch..=z.motor_mismatch);
                }
            }
        }
        self.motors = sides.map(|side| MotorModel::new(&side));
        self.imu = ImuModel::new(imu_params, &self.control.config().sensing);
        self.params = p;
    }

    /// Starts an episode at a given pitch (radians) instead of a random one; `seed` as in `reset`.
    pub fn reset_with_pitch(
        &mut self,
        seed: Option<u64>,
        pitch: f32,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        check_obs(&self.obs_space, obs)?;
        if let Some(s) = seed {
            self.rng = rng_from_seed(s);
        }
        self.draw_episode();
        self.imu.draw_unit(&mut self.rng);
        self.plant.reset(&self.params, pitch);
        self.truth = self.plant.state();
        // Start-up: the robot is held still at its start pitch while the firmware zeroes the gyro;
        // the first sample after zeroing is the first decision's.
        self.control.recalibrate();
        self.control.balance_mut().set_speed_setpoint(0.0);
        self.stop_turning();
        let rest = self.rest_specific_force();
        loop {
            self.raw = self.imu.sample(rest, [0.0; 3], &mut self.rng);
            match self.sense() {
                Sensed::Calibrating => {}
                Sensed::ZeroingFailed => {
                    self.needs_reset = true;
                    return Err(EnvError::ZeroingFailed {
                        restarts: self.control.config().sensing.zeroing_max_restarts,
                    });
                }
                Sensed::Hold(_) | Sensed::Decide(_) => break,
            }
        }
        self.prev_imu_velocity = self.truth.imu_velocity;
        self.queue.clear();
        let off = (MotorCommand::OFF, MotorCommand::OFF);
        self.queue.extend(std::iter::repeat_n(off, self.latency));
        self.decisions = 0;
        self.needs_reset = false;
        self.path = epersist_firmware::PathRun::default();
        self.path_origin = None;
        self.speed_command = Schedule::default();
        self.turn_command = Schedule::default();
        self.advance_commands();
        self.write_obs(obs);
        Ok(())
    }

    /// The specific force a still robot's IMU reads, in its axes.
    fn rest_specific_force(&self) -> [f32; 3] {
        let up = [0.0, 0.0, STANDARD_GRAVITY];
        self.truth
            .world_to_body
            .map(|row| row.iter().zip(up).map(|(r, u)| r * u).sum())
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let k = self.control.observation(obs);
        if self.config.encoders {
            obs[k] = self.truth.wheel_speed * self.params.wheel_radius();
            obs[k + 1] = self.truth.position;
        }
    }

    /// A raw sample of the robot held still where it stands (what the chip reads while it is
    /// held for gyro zeroing), without advancing time.
    pub fn held_sample(&mut self) -> RawSample {
        let rest = self.rest_specific_force();
        self.imu.sample(rest, [0.0; 3], &mut self.rng)
    }

    /// One control tick driven by the left and right motor commands as the chip's PWM and
    /// direction pins would set them (after the configured latency): motors → physics →
    /// MPU6050 model. Returns the raw counts the chip's data registers hold afterwards; for
    /// software-in-the-loop runs, which run their own firmware loop on them and read termination
    /// from [`Self::truth`].
    pub fn tick_command(&mut self, left: MotorCommand, right: MotorCommand) -> RawSample {
        self.queue.push_back((left, right));
        let (left, right) = self.queue.pop_front().unwrap_or((left, right));
        let mode = self.control.config().actuation.drive_mode();
        let l = self.motors[0].drive(left, mode);
        let r = self.motors[1].drive(right, mode);
        self.plant.set_drives(l, r);
        let dt = self.config.control_dt;
        self.plant.step(dt);
        self.truth = self.plant.state();
        let v = self.truth.imu_velocity;
        // Specific force = acceleration of the mounting point − gravity, in the chip's axes; the
        // finite difference over the tick includes the lever-arm terms α×r and ω×(ω×r).
        let f_world: [f32; 3] = std::array::from_fn(|i| {
            (v[i] - self.prev_imu_velocity[i]) / dt + if i == 2 { STANDARD_GRAVITY } else { 0.0 }
        });
        self.prev_imu_velocity = v;
        let f_body = self
            .truth
            .world_to_body
            .map(|row| row.iter().zip(f_world).map(|(r, f)| r * f).sum());
        self.imu
            .sample(f_body, self.truth.omega_body, &mut self.rng)
    }
}

impl<P: Plant> Env for RobotEnv<P> {
    fn name(&self) -> &str {
        P::NAME
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }

    fn action_space(&self) -> &Space {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        if let Some(s) = seed {
            self.rng = rng_from_seed(s);
        }
        let max = deg_to_rad(self.config.start_pitch_deg);
        let pitch = if max > 0.0 {
            self.rng.random_range(-max..=max)
        } else {
            0.0
        };
        self.reset_with_pitch(None, pitch, obs)
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        check_shapes(&self.action_space, &self.obs_space, action, obs)?;
        if self.needs_reset {
            return Err(EnvError::NeedsReset);
        }
        let a = action[0];
        if !a.is_finite() {
            return Err(EnvError::InvalidAction {
                index: 0,
                value: a,
                reason: "must be a finite number",
            });
        }
        // The decision for the sample sensed at the end of the previous step (or the reset).
        let prev = self.control.output();
        let speed_command = self.control.balance().speed_setpoint();
        if let Some(r) = &mut self.recording {
            r.setpoints.push((speed_command, self.control.steering()));
        }
        match self.control.mode() {
            Mode::Policy => self.control.decide(a),
            Mode::Pid => self.control.decide_own(),
        }
        let u = self.control.output();
        for k in 0..self.config.decision_ticks {
            if k > 0 {
                self.sense();
            }
            // As the board's tick: sense, decide, then a running path sets this tick's speed
            // setpoint and turn, then the motor commands.
            self.path.tick(&mut self.control);
            let (left, right) = self.control.commands(None);
            if let Some(r) = &mut self.recording {
                r.commands.push((left, right));
            }
            self.raw = self.tick_command(left, right);
        }
        // The next decision's sample.
        self.sense();
        self.decisions += 1;
        let t = self.truth;
        let max = deg_to_rad(self.config.max_pitch_deg);
        let terminated = t.pitch.abs() > max || t.body_on_ground || !t.pitch.is_finite();
        let truncated = !terminated && self.decisions >= self.max_decisions;
        let w = &self.config.reward;
        let reward = if terminated {
            0.0
        } else {
            let position_error = t.position - self.control.balance().position_setpoint();
            w.reward(
                t.pitch,
                t.pitch_rate,
                t.speed - speed_command,
                position_error,
                u,
                u - prev,
            )
        };
        self.needs_reset = terminated || truncated;
        // The commands of the next decision, which its observation shows.
        self.advance_commands();
        if !self.needs_reset {
            self.maybe_push();
        }
        self.write_obs(obs);
        Ok(Step {
            reward,
            terminated,
            truncated,
        })
    }

    fn max_episode_return(&self) -> Option<f32> {
        Some(self.max_decisions as f32)
    }

    fn position(&self) -> Option<f32> {
        Some(self.truth.position)
    }

    fn step_cost_hint_ns(&self) -> u32 {
        5_000 * self.config.decision_ticks
    }
}
