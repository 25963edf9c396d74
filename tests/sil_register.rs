//! Software in the loop at register level: the firmware's `Robot` reads the simulated MPU6050
//! through its I2C driver over a bus that answers register reads from the simulator, and its
//! L298N driver's PWM outputs are read back into the motor model. The robot stays up for 30 s
//! on 20 fixed seeds from ±10° with PID and with the fixed-point policy, and the safety rules
//! fire when provoked.

mod common;

use std::cell::RefCell;
use std::rc::Rc;

use common::{control_loop_with, sim, start};
use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, Operation};
use embedded_hal::pwm::SetDutyCycle;
use epersist_env::TwsbrEnv;
use epersist_firmware::app::{Robot, TickReport};
use epersist_firmware::l298n::{BrakeBridge, L298n};
use epersist_firmware::mpu6050::{self, Mpu6050, Mpu6050Config, reg};
use epersist_firmware::protocol::Link;
use epersist_firmware::safety::{SafetyState, Trip};
use epersist_firmware::{Direction, DriveMode, Mode, MotorCommand, RawSample};

/// The simulated chip's registers as the bus sees them.
#[derive(Default)]
struct Chip {
    sample: RawSample,
    accel_offsets: [u8; 6],
    fail: bool,
    writes: Vec<Vec<u8>>,
}

#[derive(Clone)]
struct SimI2c(Rc<RefCell<Chip>>);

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
                    reg_ptr = bytes[0];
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

/// A PWM channel whose duty the test reads back.
#[derive(Clone, Default)]
struct SimPwm(Rc<RefCell<u16>>);

impl embedded_hal::pwm::ErrorType for SimPwm {
    type Error = embedded_hal::pwm::ErrorKind;
}

impl SetDutyCycle for SimPwm {
    fn max_duty_cycle(&self) -> u16 {
        1023
    }
    fn set_duty_cycle(&mut self, duty: u16) -> Result<(), Self::Error> {
        *self.0.borrow_mut() = duty;
        Ok(())
    }
}

type Motor = BrakeBridge<SimPwm, SimPwm>;

struct Rig<P: epersist_firmware::PolicyFn> {
    env: TwsbrEnv,
    chip: Rc<RefCell<Chip>>,
    pwm: [SimPwm; 4],
    robot: Robot<SimI2c, Motor, Motor, P>,
    t_us: u32,
    dt_us: u32,
    max_pitch: f32,
}

impl<P: epersist_firmware::PolicyFn> Rig<P> {
    /// The robot at `pitch`, its firmware initialised over the bus, with `policy` in `mode`.
    /// The arming band is widened to 12° so that a start at 10° arms while held (a person holds
    /// it there and lets go).
    fn new(seed: u64, pitch: f32, policy: P, mode: Mode) -> Self {
        let cfg = sim();
        assert_eq!(cfg.drive_mode, DriveMode::Brake);
        let mut env = TwsbrEnv::new(cfg.clone()).unwrap();
        let mut obs = vec![0.0; env.loop_config().observation.len()];
        env.reset_with_pitch(Some(seed), pitch, &mut obs).unwrap();
        let chip = Rc::new(RefCell::new(Chip::default()));
        let mut imu = Mpu6050::new(SimI2c(chip.clone()), mpu6050::ADDRESS);
        imu.init(
            &Mpu6050Config::for_sensing(&env.loop_config().sensing),
            &mut NoDelay,
        )
        .unwrap();
        let pwm: [SimPwm; 4] = Default::default();
        let motors = L298n {
            left: BrakeBridge::new(pwm[0].clone(), pwm[1].clone()).unwrap(),
            right: BrakeBridge::new(pwm[2].clone(), pwm[3].clone()).unwrap(),
        };
        let control = control_loop_with(&env, policy, mode, |c| c.safety.rearm_deg = 12.0);
        let robot = Robot::new(imu, motors, control);
        Self {
            env,
            chip,
            pwm,
            robot,
            t_us: 0,
            dt_us: (cfg.control_dt * 1e6).round() as u32,
            max_pitch: cfg.max_pitch_deg.to_radians(),
        }
    }

    fn battery(&self) -> Option<f32> {
        Some(self.env.episode_params().battery_voltage)
    }

    /// Holds the robot still until the firmware arms; returns the ticks it took.
    fn hold_until_armed(&mut self) -> u32 {
        for k in 0..2000 {
            self.chip.borrow_mut().sample = self.env.held_sample();
            self.t_us += self.dt_us;
            let r = self.robot.tick(self.t_us, self.battery());
            if r.decision.just_armed {
                return k;
            }
        }
        panic!("never armed: {:?}", self.robot.safety_state());
    }

    /// The command the bridge's PWM outputs amount to (left motor; the test drives no turn).
    fn command(&self) -> MotorCommand {
        let d = |p: &SimPwm| f32::from(*p.0.borrow()) / 1023.0;
        let (fwd, rev) = (d(&self.pwm[0]), d(&self.pwm[1]));
        let right = d(&self.pwm[2]) - d(&self.pwm[3]);
        assert!((fwd - rev - right).abs() < 1e-6, "left and right differ");
        if rev > 0.0 {
            MotorCommand {
                duty: rev,
                direction: Direction::Reverse,
            }
        } else {
            MotorCommand {
                duty: fwd,
                direction: Direction::Forward,
            }
        }
    }

    /// One physical tick after the firmware's last one: the bridge's command moves the robot,
    /// the chip samples, the firmware ticks. Returns None once the robot fell.
    fn step(&mut self) -> Option<TickReport> {
        let raw = self.env.tick_command(self.command(), self.command());
        let t = self.env.truth();
        if t.pitch.abs() > self.max_pitch || t.body_on_ground {
            return None;
        }
        self.chip.borrow_mut().sample = raw;
        self.t_us += self.dt_us;
        Some(self.robot.tick(self.t_us, self.battery()))
    }
}

struct NoDelay;
impl embedded_hal::delay::DelayNs for NoDelay {
    fn delay_ns(&mut self, _: u32) {}
}

fn seconds_up<P: epersist_firmware::PolicyFn>(seed: u64, policy: P, mode: Mode) -> f32 {
    // The same 20 episodes as tests/sil.rs.
    let (env_seed, pitch) = start(seed);
    let mut rig = Rig::new(env_seed, pitch, policy, mode);
    rig.hold_until_armed();
    // Keep the link alive with a telemetry request each second, as a phone app would.
    for k in 0..6000u32 {
        if k % 200 == 0 {
            rig.robot.receive(b"TELEM?\n", Link::Wired, |_| {});
        }
        match rig.step() {
            Some(r) => assert_eq!(r.state, SafetyState::Armed, "tick {k}: {r:?}"),
            None => return k as f32 * 0.005,
        }
    }
    30.0
}

#[test]
fn pid_and_the_fixed_point_policy_hold_20_seeds_for_30_s_through_the_drivers() {
    let pid: Vec<f32> = (0..20)
        .map(|s| seconds_up(s, epersist_policy::runner().unwrap(), Mode::Pid))
        .collect();
    let rl: Vec<f32> = (0..20)
        .map(|s| seconds_up(s, epersist_policy::runner().unwrap(), Mode::Policy))
        .collect();
    assert!(pid.iter().all(|t| *t >= 30.0), "PID: {pid:?}");
    assert!(rl.iter().all(|t| *t >= 30.0), "policy: {rl:?}");
}

#[test]
fn init_wrote_the_table_2_offsets_over_the_bus() {
    let rig = Rig::new(1, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    let writes = &rig.chip.borrow().writes;
    assert!(
        writes.contains(&vec![0x06, 0xF9, 0x0C, 0x02, 0xEE, 0x0A, 0x8C]),
        "{writes:?}"
    );
    assert!(writes.contains(&vec![0x13, 0x00, 0xB4, 0x00, 0x4C, 0x00, 0x3D]));
}

#[test]
fn an_imu_error_cuts_the_motors_in_the_same_tick() {
    let mut rig = Rig::new(2, 0.05, epersist_policy::runner().unwrap(), Mode::Pid);
    rig.hold_until_armed();
    for _ in 0..200 {
        rig.step().unwrap();
    }
    rig.chip.borrow_mut().fail = true;
    let r = rig.step().unwrap();
    assert_eq!(r.state, SafetyState::Off(Trip::ImuError));
    assert_eq!((r.left.duty, r.right.duty), (0.0, 0.0));
    assert_eq!(rig.command().duty, 0.0);
}

#[test]
fn a_hard_push_trips_the_tilt_cutoff_and_it_does_not_rearm_lying_down() {
    let mut rig = Rig::new(3, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    rig.hold_until_armed();
    for _ in 0..100 {
        rig.step().unwrap();
    }
    rig.env.push(0.6).unwrap();
    // The simulator's own 30° limit ends `step`; follow the physics further by hand.
    let mut past_cutoff = 0;
    for _ in 0..400 {
        let raw = rig.env.tick_command(rig.command(), rig.command());
        rig.chip.borrow_mut().sample = raw;
        rig.t_us += rig.dt_us;
        let r = rig.robot.tick(rig.t_us, rig.battery());
        if r.attitude.unwrap().pitch.to_degrees().abs() > 45.0 {
            // Motors off in the very tick the firmware's pitch passes 45°, and they stay off.
            assert_eq!(r.state, SafetyState::Off(Trip::Tilt), "{r:?}");
            assert_eq!((r.left.duty, r.right.duty), (0.0, 0.0));
            past_cutoff += 1;
        }
    }
    assert!(past_cutoff > 100, "the push did not knock it over");
    assert_eq!(rig.robot.safety_state(), SafetyState::Off(Trip::Tilt));
    assert_eq!(rig.command().duty, 0.0);
}

#[test]
fn without_commands_the_speed_setpoint_returns_to_zero_and_it_keeps_balancing() {
    let mut rig = Rig::new(4, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    rig.hold_until_armed();
    let mut replies = Vec::new();
    rig.robot
        .receive(b"SPEED 0.1\n", Link::Wired, |r| replies.push(r.to_string()));
    assert_eq!(replies, ["OK SPEED 0.1"]);
    assert_eq!(rig.robot.control().balance().speed_setpoint(), 0.1);
    let timeout = (0..400).position(|_| rig.step().unwrap().decision.link_timeout);
    // The first tick takes the command; 200 quiet ticks (1 s at 200 Hz) later it times out.
    assert_eq!(timeout, Some(200));
    assert_eq!(rig.robot.control().balance().speed_setpoint(), 0.0);
    for _ in 0..400 {
        assert_eq!(rig.step().unwrap().state, SafetyState::Armed);
    }
}

/// Drives `profile` (m/s, 4 s each, as `eval --scenario track` holds them) over the link in
/// `mode`, `SPEED` re-sent every half second as a phone's joystick would; returns the true mean
/// speed of each step and the RMS of true speed − command, both from 1 s after each change.
fn follow_speed_over_the_link(mode: Mode, profile: &[f32]) -> (Vec<f32>, f32) {
    let mut rig = Rig::new(6, 0.0, epersist_policy::runner().unwrap(), mode);
    rig.hold_until_armed();
    let (mut means, mut sq, mut n) = (Vec::new(), 0.0f32, 0u32);
    for v in profile {
        let mut sum = 0.0;
        for k in 0..800u32 {
            if k % 100 == 0 {
                let mut replies = Vec::new();
                let line = format!("SPEED {v}\n");
                rig.robot.receive(line.as_bytes(), Link::Wired, |r| {
                    replies.push(r.to_string())
                });
                assert_eq!(replies, [format!("OK SPEED {v}")]);
            }
            let r = rig
                .step()
                .unwrap_or_else(|| panic!("{mode:?} fell at {v} m/s"));
            assert_eq!(r.state, SafetyState::Armed, "{mode:?} at {v} m/s: {r:?}");
            if k >= 200 {
                let speed = rig.env.truth().speed;
                sum += speed;
                sq += (speed - v).powi(2);
                n += 1;
            }
        }
        means.push(sum / 600.0);
    }
    (means, (sq / n as f32).sqrt())
}

/// The policy follows `eval --scenario track`'s profile (0 → +0.1 → −0.1 → +0.15 → 0 m/s)
/// sent over the link: each step's mean speed within 30 % of the command, the RMS error under
/// 0.03 m/s (measured 0.010; the loop-level SIL test's 20 seeds average 0.012).
/// The cascade, at ±0.05 m/s, goes the commanded way but 2–3× too fast (its encoderless speed
/// estimate under-reads at speed; at ±0.1 m/s it falls: README "PID or RL?").
#[test]
fn both_modes_follow_a_speed_profile_sent_over_the_link() {
    let track = [0.0, 0.1, -0.1, 0.15, 0.0];
    let (m, rms) = follow_speed_over_the_link(Mode::Policy, &track);
    println!("policy: mean speeds {m:?}, RMS error {rms} m/s");
    for (got, want) in m.iter().zip(track) {
        let ok = if want == 0.0 {
            got.abs() < 0.03
        } else {
            (got - want).abs() < 0.3 * want.abs()
        };
        assert!(ok, "policy: mean speeds {m:?} for {track:?} m/s");
    }
    assert!(rms < 0.03, "policy: speed RMS error {rms} m/s, means {m:?}");
    let (m, _) = follow_speed_over_the_link(Mode::Pid, &[0.0, 0.05, -0.05, 0.0]);
    assert!(
        m[0].abs() < 0.02 && m[1] > 0.025 && m[2] < -0.025 && m[3].abs() < 0.03,
        "PID: mean speeds {m:?} for 0, 0.05, -0.05, 0 m/s"
    );
}

#[test]
fn malformed_link_input_gets_an_error_and_changes_nothing() {
    let mut rig = Rig::new(5, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    let before = rig.robot.control().balance().gains();
    let mut replies = Vec::new();
    let long = [b'A'; 100];
    rig.robot.receive(
        b"GAINS 1 2 3\nGAINS 1 2 3 4 99\nSPEED fast\n\xff\xfe\n",
        Link::Wired,
        |r| replies.push(r.to_string()),
    );
    rig.robot
        .receive(&long, Link::Wired, |r| replies.push(r.to_string()));
    rig.robot
        .receive(b"\nGAINS?\n", Link::Wired, |r| replies.push(r.to_string()));
    assert_eq!(replies.len(), 6, "{replies:?}");
    assert!(
        replies[..5].iter().all(|r| r.starts_with("ERR ")),
        "{replies:?}"
    );
    assert!(replies[5].starts_with("OK GAINS"));
    assert_eq!(rig.robot.control().balance().gains(), before);
    assert_eq!(rig.robot.control().balance().speed_setpoint(), 0.0);
}

#[test]
fn item_15_a_pitch_trim_beyond_the_lean_limit_is_refused_not_misreported() {
    let mut rig = Rig::new(5, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    let mut replies = Vec::new();
    rig.robot
        .receive(b"PITCH 9\nPITCH -5.5\n", Link::Wired, |r| {
            replies.push(r.to_string())
        });
    assert!(
        replies[0].starts_with("ERR 7") && replies[0].contains("8.0 degrees"),
        "{replies:?}"
    );
    assert_eq!(replies[1], "OK PITCH -5.5");
}

#[test]
fn an_unpaired_radio_link_may_stop_and_read_but_not_move_or_configure() {
    let mut rig = Rig::new(5, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    let gains = rig.robot.control().balance().gains();
    let radio = Link::Radio { paired: false };
    let mut replies = Vec::new();
    rig.robot.receive(
        b"START\nSPEED 0.05\nTURN 0.1\nPITCH 2\nMODE RL\nGAINS 1 0 0 0 0\n",
        radio,
        |r| replies.push(r.to_string()),
    );
    assert_eq!(replies.len(), 6);
    assert!(
        replies.iter().all(|r| r.starts_with("ERR 8 ")),
        "{replies:?}"
    );
    assert_eq!(rig.robot.control().balance().gains(), gains);
    assert_eq!(rig.robot.control().balance().speed_setpoint(), 0.0);
    assert_eq!(rig.robot.control().turn(), 0.0);
    assert_eq!(rig.robot.control().mode(), Mode::Pid);
    replies.clear();
    rig.robot
        .receive(b"STOP\nPING\nGAINS?\nTELEM?\n", radio, |r| {
            replies.push(r.to_string())
        });
    assert_eq!(replies[0], "OK STOP");
    assert!(
        replies[1..].iter().all(|r| !r.starts_with("ERR")),
        "{replies:?}"
    );
    assert_eq!(rig.robot.safety_state().name(), "STOP");
    // Paired, the same commands work.
    replies.clear();
    rig.robot
        .receive(b"SPEED 0.05\n", Link::Radio { paired: true }, |r| {
            replies.push(r.to_string())
        });
    assert_eq!(replies, ["OK SPEED 0.05"]);
}
