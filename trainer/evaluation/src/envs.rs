//! The one place a configured environment name becomes an environment type.

use epersist_env::{CartPole, Env, EnvError, Pendulum};
use epersist_firmware::{BalanceGains, LoopConfig, Mode};
use epersist_robot::Plant;
use epersist_robot::{RobotEnv, RobotEnvConfig, TwsbrEnv, WheeledEnv};

use epersist_config::train::EnvName;

/// How an evaluation episode starts and what disturbs it (`eval --scenario`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Scenario {
    /// Start at rest, tilted uniformly within ±10° (the seed draws the tilt).
    Tilt10,
    /// Start at rest, tilted exactly +10° (forward): the paper's Fig. 6 situation.
    Lean10,
    /// Start within ±1° of upright, then at 2 s a push of 0.04 N·s at the chassis' centre of
    /// mass, its direction drawn from the seed.
    Push,
    /// As `push`, with 0.08 N·s.
    Push08,
    /// Start within ±1° of upright and follow a speed command: 0 → +0.1 → −0.1 → +0.15 → 0 m/s,
    /// 4 s each (episodes last at least 20 s); `speed_rms_error_mps` compares the true forward
    /// speed with it from 1 s after each step.
    Track,
    /// Start within ±1° of upright and follow a 1 m square, turning left at each corner, with
    /// the firmware's path follower at 0.1 m/s, as `WP` and `PATH START` on the link do
    /// (episodes last at least 90 s); the path metrics measure it.
    Square,
    /// As `square`, a figure-eight of two 0.5 m circles, left loop first (at least 120 s).
    Eight,
}

impl Scenario {
    /// When the disturbance happens, s (metrics count from here).
    pub fn disturbance_time(self) -> f32 {
        match self {
            Self::Tilt10 | Self::Lean10 | Self::Track | Self::Square | Self::Eight => 0.0,
            Self::Push | Self::Push08 => 2.0,
        }
    }

    /// Why an episode of `seconds` cannot show this scenario, if it ends before the disturbance.
    pub fn ends_too_soon(self, seconds: f32) -> Option<String> {
        let at = self.disturbance_time();
        (at > 0.0 && seconds <= at)
            .then(|| format!("the push comes {at} s into the episode, which lasts {seconds} s"))
    }

    /// The push impulse, N·s, for the push scenarios.
    pub fn push_impulse(self) -> Option<f32> {
        match self {
            Self::Push => Some(Self::PUSH_IMPULSE),
            Self::Push08 => Some(2.0 * Self::PUSH_IMPULSE),
            _ => None,
        }
    }

    /// The speed command at time `t` s (0 outside `track`), m/s.
    pub fn speed_command(self, t: f32) -> f32 {
        if self != Self::Track {
            return 0.0;
        }
        let step = (t / Self::TRACK_STEP_S).floor();
        match step as i32 {
            1 => 0.1,
            2 => -0.1,
            3 => 0.15,
            _ => 0.0,
        }
    }

    /// Whether the scenario follows a path (its follower sets the speed command).
    pub fn is_path(self) -> bool {
        matches!(self, Self::Square | Self::Eight)
    }

    /// The path the scenario follows, for the path scenarios.
    pub fn path(self) -> Option<epersist_firmware::Path> {
        match self {
            Self::Square => Some(crate::paths::square()),
            Self::Eight => Some(crate::paths::figure_eight()),
            _ => None,
        }
    }

    /// The shortest episode that shows the scenario, s (`track` and the paths; else none).
    pub fn min_seconds(self) -> Option<f32> {
        match self {
            Self::Track => Some(Self::TRACK_SECONDS),
            // The square takes about 46 s at the follower's 0.1 m/s, slowing at its corners, and
            // the eight's 6.3 m about 65 s: twice that leaves room for a slow controller.
            Self::Square => Some(90.0),
            Self::Eight => Some(120.0),
            _ => None,
        }
    }

    /// Seconds each command of `track` is held.
    pub const TRACK_STEP_S: f32 = 4.0;
    /// Seconds `track` lasts.
    pub const TRACK_SECONDS: f32 = 20.0;

    /// The name as written on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Tilt10 => "tilt10",
            Self::Lean10 => "lean10",
            Self::Push => "push",
            Self::Push08 => "push08",
            Self::Track => "track",
            Self::Square => "square",
            Self::Eight => "eight",
        }
    }

    /// The push impulse, N·s (before its direction is drawn).
    pub const PUSH_IMPULSE: f32 = 0.04;
}

/// A path scenario's robot at one moment ([`SimEnv::on_path`]), in the waypoints' frame (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OnPath {
    /// The true ground position.
    pub truth: [f32; 2],
    /// The firmware loop's dead-reckoned position.
    pub estimate: [f32; 2],
    /// The follower reached the last waypoint.
    pub done: bool,
}

/// An environment `train` and `eval` can run: an [`Env`] plus what evaluation measures.
pub trait SimEnv: Env + Clone {
    /// Seconds per step.
    fn step_seconds(&self) -> f32;
    /// The true pitch (pole angle) in radians and position in metres, for metrics and plots.
    fn sample(&self) -> (f32, f32);
    /// Starts an episode of `scenario` (None: the environment's own start distribution).
    fn begin(
        &mut self,
        seed: u64,
        scenario: Option<Scenario>,
        obs: &mut [f32],
    ) -> anyhow::Result<()>;
    /// Applies the scenario's disturbance due after `step` steps, if any.
    fn disturb(&mut self, seed: u64, scenario: Option<Scenario>, step: u32)
    -> Result<(), EnvError>;
    /// The robot configuration, for controllers that need the robot model.
    fn robot(&self) -> Option<&RobotEnvConfig>;
    /// The loop contract of a robot environment (what a policy trained here runs in on the chip).
    fn loop_config(&self) -> Option<LoopConfig> {
        None
    }
    /// The firmware loop's encoderless speed (m/s) and position (m) estimates as tracking errors
    /// (minus the speed command and the setpoint it integrates), robot envs only.
    fn estimate(&self) -> Option<[f32; 2]> {
        None
    }
    /// The controller output the last step applied (robot envs: the firmware loop's).
    fn applied(&self) -> Option<f32> {
        None
    }
    /// The left and the right motor's signed duties the last step applied, after dead-zone
    /// compensation (robot envs).
    fn applied_duty(&self) -> Option<[f32; 2]> {
        None
    }
    /// The true forward speed, m/s (robot envs).
    fn true_speed(&self) -> Option<f32> {
        None
    }
    /// Where a path scenario's robot is, in the waypoints' frame: the truth, the firmware
    /// loop's estimate, and whether the follower reached the end (None without a path).
    fn on_path(&self) -> Option<OnPath> {
        None
    }
    /// Gives the firmware loop a forward speed command, m/s (robot envs; others ignore it).
    fn set_speed_command(&mut self, _speed: f32) {}
    /// Hands every decision to the firmware loop's own PID cascade with `gains` (the action
    /// passed to `step` is then ignored); robot envs only.
    fn use_cascade(&mut self, _gains: BalanceGains) -> anyhow::Result<()> {
        anyhow::bail!("the PID cascade controls the robot environments (twsbr, wheeled) only")
    }
}

/// [`SimEnv::begin`] of an environment without the robot's scenarios (`name` in the error):
/// its own seeded reset, or a refusal of the scenario asked for.
fn reset_without_scenario<E: Env>(
    env: &mut E,
    name: &str,
    seed: u64,
    scenario: Option<Scenario>,
    obs: &mut [f32],
) -> anyhow::Result<()> {
    if let Some(s) = scenario {
        anyhow::bail!(
            "scenario `{}` needs a robot environment (twsbr, wheeled), not {name}",
            s.name()
        );
    }
    Ok(env.reset(Some(seed), obs)?)
}

impl SimEnv for Pendulum {
    fn step_seconds(&self) -> f32 {
        0.05
    }
    fn sample(&self) -> (f32, f32) {
        // The angle from upright; a pendulum has no position.
        (self.state()[0] as f32, 0.0)
    }
    fn begin(
        &mut self,
        seed: u64,
        scenario: Option<Scenario>,
        obs: &mut [f32],
    ) -> anyhow::Result<()> {
        reset_without_scenario(self, "pendulum", seed, scenario, obs)
    }
    fn disturb(&mut self, _: u64, _: Option<Scenario>, _: u32) -> Result<(), EnvError> {
        Ok(())
    }
    fn robot(&self) -> Option<&RobotEnvConfig> {
        None
    }
}

impl SimEnv for CartPole {
    fn step_seconds(&self) -> f32 {
        0.02
    }
    fn sample(&self) -> (f32, f32) {
        let s = self.state();
        (s[2] as f32, s[0] as f32)
    }
    fn begin(
        &mut self,
        seed: u64,
        scenario: Option<Scenario>,
        obs: &mut [f32],
    ) -> anyhow::Result<()> {
        reset_without_scenario(self, "cartpole", seed, scenario, obs)
    }
    fn disturb(&mut self, _: u64, _: Option<Scenario>, _: u32) -> Result<(), EnvError> {
        Ok(())
    }
    fn robot(&self) -> Option<&RobotEnvConfig> {
        None
    }
}

impl<P: Plant + Clone> SimEnv for RobotEnv<P> {
    fn step_seconds(&self) -> f32 {
        self.config().decision_seconds()
    }
    fn sample(&self) -> (f32, f32) {
        let t = self.truth();
        (t.pitch, t.position)
    }
    fn begin(
        &mut self,
        seed: u64,
        scenario: Option<Scenario>,
        obs: &mut [f32],
    ) -> anyhow::Result<()> {
        // Evaluation commands come from the scenario only (none: held at zero).
        self.set_own_draws(false);
        // The start tilt comes from its own stream so that every scenario sees the same robot,
        // sensor and latency draws for a seed.
        if let Some(s) = scenario.filter(|s| s.is_path() && !P::TURNS) {
            anyhow::bail!(
                "scenario `{}`: the {} model cannot turn, so it cannot follow a path; the path scenarios need twsbr",
                s.name(),
                P::NAME
            );
        }
        // A scenario lasts as long as it needs (training's evaluation runs `track` on its 10 s
        // episodes; `eval` lengthens them itself).
        let configured = self.config().episode_seconds;
        self.set_episode_seconds(
            scenario
                .and_then(Scenario::min_seconds)
                .map_or(configured, |s| s.max(configured)),
        );
        let u = unit_from_seed(seed);
        let pitch = match scenario {
            None => return Ok(self.reset(Some(seed), obs)?),
            Some(Scenario::Tilt10) => (2.0 * u - 1.0) * 10f32.to_radians(),
            Some(Scenario::Lean10) => 10f32.to_radians(),
            Some(
                Scenario::Push
                | Scenario::Push08
                | Scenario::Track
                | Scenario::Square
                | Scenario::Eight,
            ) => (2.0 * u - 1.0) * 1f32.to_radians(),
        };
        self.reset_with_pitch(Some(seed), pitch, obs)?;
        if let Some(path) = scenario.and_then(Scenario::path) {
            self.start_path(path);
        }
        Ok(())
    }
    fn disturb(
        &mut self,
        seed: u64,
        scenario: Option<Scenario>,
        step: u32,
    ) -> Result<(), EnvError> {
        let Some(s) = scenario else {
            return Ok(());
        };
        if let Some(impulse) = s.push_impulse() {
            let at = (s.disturbance_time() / self.step_seconds()).round() as u32;
            if step == at {
                let sign = if unit_from_seed(seed ^ 0x9E37_79B9) < 0.5 {
                    -1.0
                } else {
                    1.0
                };
                self.push(sign * impulse)?;
            }
        }
        // A path's follower sets the speed itself.
        if !s.is_path() {
            let command = s.speed_command(step as f32 * self.step_seconds());
            self.set_speed_command(command);
        }
        Ok(())
    }
    fn robot(&self) -> Option<&RobotEnvConfig> {
        Some(self.config())
    }
    fn loop_config(&self) -> Option<LoopConfig> {
        Some(*RobotEnv::loop_config(self))
    }
    fn estimate(&self) -> Option<[f32; 2]> {
        Some(self.control().balance().tracking_errors())
    }
    fn applied(&self) -> Option<f32> {
        Some(self.control().output())
    }
    fn applied_duty(&self) -> Option<[f32; 2]> {
        let (left, right) = self.control().commands(None);
        Some([left.signed_duty(), right.signed_duty()])
    }
    fn true_speed(&self) -> Option<f32> {
        Some(self.truth().speed)
    }
    fn on_path(&self) -> Option<OnPath> {
        let (truth, _) = self.truth_on_path()?;
        let pose = self.control().pose();
        Some(OnPath {
            truth,
            estimate: [pose.x, pose.y],
            done: self.path_run().state() == epersist_firmware::PathState::Done,
        })
    }
    fn set_speed_command(&mut self, speed: f32) {
        self.set_speed_setpoint(speed);
    }
    fn use_cascade(&mut self, gains: BalanceGains) -> anyhow::Result<()> {
        self.set_gains(gains)?;
        self.set_mode(Mode::Pid);
        Ok(())
    }
}

/// A number in [0, 1) from a seed (splitmix64), independent of the environment's own stream.
fn unit_from_seed(seed: u64) -> f32 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 40) as f32 / (1u64 << 24) as f32
}

/// Work that runs on whichever environment a configuration names, built by `make`.
pub trait WithEnv {
    /// What the work produces.
    type Output;
    /// Runs the work on environments from `make`.
    fn run<E: SimEnv, F: Fn() -> E + Sync>(self, make: F) -> anyhow::Result<Self::Output>;
}

/// Builds the environment `env` (robot envs from `sim`, checked) and runs `work` on it.
pub fn with_env<W: WithEnv>(
    env: EnvName,
    sim: &RobotEnvConfig,
    work: W,
) -> anyhow::Result<W::Output> {
    with_env_loop(env, sim, None, work)
}

/// [`with_env`] with robot environments run by the firmware loop `contract` instead of the
/// one `sim` derives (the simulated robot differs from the one the loop was made for).
pub fn with_env_loop<W: WithEnv>(
    env: EnvName,
    sim: &RobotEnvConfig,
    contract: Option<LoopConfig>,
    work: W,
) -> anyhow::Result<W::Output> {
    match (env, contract) {
        (EnvName::Cartpole, _) => work.run(CartPole::new),
        (EnvName::Pendulum, _) => work.run(Pendulum::new),
        (EnvName::Twsbr, None) => {
            let proto = TwsbrEnv::new(sim.clone())?;
            work.run(|| proto.clone())
        }
        (EnvName::Twsbr, Some(c)) => {
            let proto = TwsbrEnv::with_loop(sim.clone(), c)?;
            work.run(|| proto.clone())
        }
        (EnvName::Wheeled, None) => {
            let proto = WheeledEnv::new_wheeled(sim.clone())?;
            work.run(|| proto.clone())
        }
        (EnvName::Wheeled, Some(c)) => {
            let proto = WheeledEnv::new_wheeled_with_loop(sim.clone(), c)?;
            work.run(|| proto.clone())
        }
    }
}
