//! The simulated robot board: the firmware's whole `Robot` (the MPU6050 driver over a simulated
//! I2C bus, the L298N driver on simulated PWM channels, safety, the command link, the control
//! loop) on the rapier robot. The register-level software-in-the-loop test, `epersist-serve`
//! and a simulated capture all run this one composition, so what they exercise is what the
//! board runs.

use std::cell::RefCell;
use std::rc::Rc;

use anyhow::{Context, bail};
use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, Operation};
use embedded_hal::pwm::SetDutyCycle;
use epersist_firmware::app::{Robot, TickReport};
use epersist_firmware::l298n::{BrakeBridge, L298n};
use epersist_firmware::mpu6050::{self, Mpu6050, Mpu6050Config, reg};
use epersist_firmware::{
    ControlLoop, Direction, DriveMode, LoopConfig, Mode, MotorCommand, PolicyFn, RawSample,
};
use epersist_robot::{RobotEnvConfig, TwsbrEnv};

/// The simulated MPU6050's registers as the bus sees them.
#[derive(Debug, Default)]
pub struct SimChip {
    /// The sample the data registers hold.
    pub sample: RawSample,
    /// The accelerometer offset registers.
    pub accel_offsets: [u8; 6],
    /// When set, every transaction fails (a loose wire).
    pub fail: bool,
    /// Every register write (register address first), in order.
    pub writes: Vec<Vec<u8>>,
}

/// An I2C bus with the simulated MPU6050 on it.
#[derive(Debug, Clone)]
pub struct SimI2c(Rc<RefCell<SimChip>>);

impl ErrorType for SimI2c {
    type Error = ErrorKind;
}

impl I2c for SimI2c {
    fn transaction(&mut self, address: u8, ops: &mut [Operation<'_>]) -> Result<(), ErrorKind> {
        let mut chip = self.0.borrow_mut();
        if chip.fail || address != mpu6050::ADDRESS {
            return Err(ErrorKind::Other);
        }
        let mut reg_ptr = 0u8;
        for op in ops {
            match op {
                Operation::Write(bytes) => {
                    let Some(&first) = bytes.first() else {
                        continue;
                    };
                    reg_ptr = first;
                    if bytes.len() > 1 {
                        chip.writes.push(bytes.to_vec());
                    }
                }
                Operation::Read(buf) => {
                    let data: Vec<u8> = match reg_ptr {
                        reg::WHO_AM_I => vec![0x68],
                        reg::XA_OFFS_H => chip.accel_offsets.to_vec(),
                        reg::ACCEL_XOUT_H => mpu6050::data_bytes(&chip.sample).to_vec(),
                        _ => vec![0; buf.len()],
                    };
                    let n = buf.len().min(data.len());
                    buf[..n].copy_from_slice(&data[..n]);
                }
            }
        }
        Ok(())
    }
}

/// A PWM channel whose duty the simulator reads back (10-bit, as the board's LEDC runs it).
#[derive(Debug, Clone, Default)]
pub struct SimPwm(Rc<RefCell<u16>>);

impl SimPwm {
    const MAX: u16 = 1023;

    /// The duty as a fraction of full scale.
    pub fn fraction(&self) -> f32 {
        f32::from(*self.0.borrow()) / f32::from(Self::MAX)
    }
}

impl embedded_hal::pwm::ErrorType for SimPwm {
    type Error = embedded_hal::pwm::ErrorKind;
}

impl SetDutyCycle for SimPwm {
    fn max_duty_cycle(&self) -> u16 {
        Self::MAX
    }
    fn set_duty_cycle(&mut self, duty: u16) -> Result<(), Self::Error> {
        *self.0.borrow_mut() = duty;
        Ok(())
    }
}

/// One side's H-bridge on two simulated PWM channels (brake mode, as the default wiring).
pub type SimBridge = BrakeBridge<SimPwm, SimPwm>;

/// The firmware's `Robot` as it runs on the simulated board.
pub type SimFirmware<P> = Robot<SimI2c, SimBridge, SimBridge, P>;

struct NoDelay;
impl embedded_hal::delay::DelayNs for NoDelay {
    fn delay_ns(&mut self, _: u32) {}
}

/// The firmware on the rapier robot, ticked at the control rate on the simulation's clock.
pub struct SimRobot<P: PolicyFn> {
    env: TwsbrEnv,
    chip: Rc<RefCell<SimChip>>,
    pwm: [SimPwm; 4],
    robot: SimFirmware<P>,
    t_us: u32,
    dt_us: u32,
}

impl<P: PolicyFn> SimRobot<P> {
    /// The robot of `cfg` (episode `seed`, tilted `pitch` radians), its firmware initialised over
    /// the bus, running `policy` in `mode`; `edit` may change the loop contract first (e.g. a
    /// wider arming band). Refuses a coast-mode configuration: the simulated board is wired for
    /// brake mode.
    pub fn new(
        cfg: &RobotEnvConfig,
        seed: u64,
        pitch: f32,
        policy: P,
        mode: Mode,
        edit: impl FnOnce(&mut LoopConfig),
    ) -> anyhow::Result<Self> {
        if cfg.drive_mode != DriveMode::Brake {
            bail!("the simulated board is wired for brake mode (sim.drive_mode = \"brake\")");
        }
        let mut env = TwsbrEnv::new(cfg.clone()).context("building the simulated robot")?;
        let mut obs = vec![0.0; env.loop_config().observation.len()];
        env.reset_with_pitch(Some(seed), pitch, &mut obs)
            .context("placing the simulated robot")?;
        let chip = Rc::new(RefCell::new(SimChip::default()));
        let mut imu = Mpu6050::new(SimI2c(chip.clone()), mpu6050::ADDRESS);
        imu.init(
            &Mpu6050Config::for_sensing(&env.loop_config().sensing),
            &mut NoDelay,
        )
        .map_err(|e| anyhow::anyhow!("initialising the simulated MPU6050: {e:?}"))?;
        let pwm: [SimPwm; 4] = Default::default();
        let bridge = |a: &SimPwm, b: &SimPwm| {
            BrakeBridge::new(a.clone(), b.clone())
                .map_err(|e| anyhow::anyhow!("the simulated bridge: {e:?}"))
        };
        let motors = L298n {
            left: bridge(&pwm[0], &pwm[1])?,
            right: bridge(&pwm[2], &pwm[3])?,
        };
        let mut contract = *env.loop_config();
        edit(&mut contract);
        let mut control = ControlLoop::from_config(&contract, policy)
            .map_err(|e| anyhow::anyhow!("the loop contract: {e}"))?;
        control.set_mode(mode);
        let dt_us = (cfg.control_dt * 1e6).round() as u32;
        Ok(Self {
            env,
            chip,
            pwm,
            robot: Robot::new(imu, motors, control),
            t_us: 0,
            dt_us,
        })
    }

    /// The firmware.
    pub fn robot(&self) -> &SimFirmware<P> {
        &self.robot
    }

    /// The firmware, e.g. to feed it link bytes.
    pub fn robot_mut(&mut self) -> &mut SimFirmware<P> {
        &mut self.robot
    }

    /// The simulated robot (its true state, pushes).
    pub fn env(&self) -> &TwsbrEnv {
        &self.env
    }

    /// The simulated robot, mutably.
    pub fn env_mut(&mut self) -> &mut TwsbrEnv {
        &mut self.env
    }

    /// The simulated MPU6050's registers (failure injection, the writes the driver made).
    pub fn chip(&self) -> std::cell::RefMut<'_, SimChip> {
        self.chip.borrow_mut()
    }

    /// The firmware's clock, in microseconds.
    pub fn time_us(&self) -> u32 {
        self.t_us
    }

    /// The control period, in microseconds.
    pub fn tick_us(&self) -> u32 {
        self.dt_us
    }

    /// This episode's battery voltage, as the board's ADC would read it.
    pub fn battery(&self) -> Option<f32> {
        Some(self.env.episode_params().battery_voltage)
    }

    /// What the bridge's PWM outputs amount to, left and right.
    pub fn commands(&self) -> (MotorCommand, MotorCommand) {
        let side = |fwd: &SimPwm, rev: &SimPwm| {
            let (f, r) = (fwd.fraction(), rev.fraction());
            if r > 0.0 {
                MotorCommand {
                    duty: r,
                    direction: Direction::Reverse,
                }
            } else {
                MotorCommand {
                    duty: f,
                    direction: Direction::Forward,
                }
            }
        };
        (
            side(&self.pwm[0], &self.pwm[1]),
            side(&self.pwm[2], &self.pwm[3]),
        )
    }

    /// One tick with the robot held still by hand (the motors' commands are not applied).
    pub fn hold(&mut self) -> TickReport {
        self.chip.borrow_mut().sample = self.env.held_sample();
        self.firmware_tick()
    }

    /// Holds the robot still until the firmware arms, at most `max_ticks`; the index (from 0)
    /// of the tick it armed in.
    pub fn hold_until_armed(&mut self, max_ticks: u32) -> Option<u32> {
        (0..max_ticks).find(|_| self.hold().decision.just_armed)
    }

    /// One physical tick after the firmware's last one: the bridge's commands move the robot,
    /// the chip samples, the firmware ticks. The physics follows the robot wherever it goes
    /// (lying on the ground included).
    pub fn step(&mut self) -> TickReport {
        let (left, right) = self.commands();
        let raw = self.env.tick_command(left, right);
        self.chip.borrow_mut().sample = raw;
        self.firmware_tick()
    }

    fn firmware_tick(&mut self) -> TickReport {
        self.t_us = self.t_us.wrapping_add(self.dt_us);
        let battery = self.battery();
        self.robot.tick(self.t_us, battery)
    }
}
