//! Software in the loop at register level: the firmware's `Robot` reads the simulated MPU6050
//! through its I2C driver over a bus that answers register reads from the simulator, and its
//! L298N driver's PWM outputs are read back into the motor model. The robot stays up for 30 s
//! on 20 fixed seeds from ±10° with PID and with the fixed-point policy, and the safety rules
//! fire when provoked.

mod common;

use common::{CrossTrack, sim, start};
use epersist_evaluation::paths::square;
use epersist_firmware::app::TickReport;
use epersist_firmware::protocol::Link;
use epersist_firmware::safety::{SafetyState, Trip};
use epersist_firmware::units::wrap_angle;
use epersist_firmware::{Mode, MotorCommand, PolicyFn, Steering};
use epersist_robot::RobotEnvConfig;
use epersist_sim_board::SimRobot;

/// The simulated board (`epersist_sim_board`) with the reference's environment, the
/// arming band widened to 12° so that a start at 10° arms while held (a person holds it there
/// and lets go).
struct Rig<P: PolicyFn> {
    sim: SimRobot<P>,
    max_pitch: f32,
}

impl<P: PolicyFn> Rig<P> {
    fn new(seed: u64, pitch: f32, policy: P, mode: Mode) -> Self {
        let cfg = sim();
        let sim = SimRobot::new(&cfg, seed, pitch, policy, mode, |c| {
            c.safety.rearm_deg = 12.0
        })
        .unwrap();
        Self {
            sim,
            max_pitch: cfg.max_pitch_deg.to_radians(),
        }
    }

    fn hold_until_armed(&mut self) -> u32 {
        match self.sim.hold_until_armed(2000) {
            Some(k) => k,
            None => panic!("never armed: {:?}", self.sim.robot().safety_state()),
        }
    }

    /// The left motor's command (the tests drive no turn, so both sides agree).
    fn command(&self) -> MotorCommand {
        let (l, r) = self.sim.commands();
        assert!(
            (l.signed_duty() - r.signed_duty()).abs() < 1e-6,
            "left and right differ"
        );
        l
    }

    /// One tick; None once the robot fell past the simulator's limit or onto its body.
    fn step(&mut self) -> Option<TickReport> {
        let r = self.sim.step();
        let t = self.sim.env().truth();
        (t.pitch.abs() <= self.max_pitch && !t.body_on_ground).then_some(r)
    }
}

fn seconds_up<P: PolicyFn>(seed: u64, policy: P, mode: Mode) -> f32 {
    // The same 20 episodes as tests/sil.rs.
    let (env_seed, pitch) = start(seed);
    let mut rig = Rig::new(env_seed, pitch, policy, mode);
    rig.hold_until_armed();
    // Keep the link alive with a telemetry request each second, as a phone app would.
    for k in 0..6000u32 {
        if k % 200 == 0 {
            rig.sim
                .robot_mut()
                .receive(b"TELEM?\n", Link::Wired, |_| {});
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
    let writes = &rig.sim.chip().writes;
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
    rig.sim.chip().fail = true;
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
    rig.sim.env_mut().push(0.6).unwrap();
    // The simulator's own 30° limit ends `step`; follow the physics further by hand.
    let mut past_cutoff = 0;
    for _ in 0..400 {
        let r = rig.sim.step();
        if r.attitude.unwrap().pitch.to_degrees().abs() > 45.0 {
            // Motors off in the very tick the firmware's pitch passes 45°, and they stay off.
            assert_eq!(r.state, SafetyState::Off(Trip::Tilt), "{r:?}");
            assert_eq!((r.left.duty, r.right.duty), (0.0, 0.0));
            past_cutoff += 1;
        }
    }
    assert!(past_cutoff > 100, "the push did not knock it over");
    assert_eq!(rig.sim.robot().safety_state(), SafetyState::Off(Trip::Tilt));
    assert_eq!(rig.command().duty, 0.0);
}

#[test]
fn without_commands_the_speed_setpoint_returns_to_zero_and_it_keeps_balancing() {
    let mut rig = Rig::new(4, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    rig.hold_until_armed();
    // A speed the cascade follows: at 0.1 m/s its encoderless estimate lets it fall.
    let mut replies = Vec::new();
    rig.sim
        .robot_mut()
        .receive(b"SPEED 0.05\n", Link::Wired, |r| {
            replies.push(r.to_string())
        });
    assert_eq!(replies, ["OK SPEED 0.05"]);
    assert_eq!(rig.sim.robot().control().balance().speed_setpoint(), 0.05);
    let timeout = (0..400).position(|_| rig.step().unwrap().decision.link_timeout);
    // The first tick takes the command; 200 quiet ticks (1 s at 200 Hz) later it times out.
    assert_eq!(timeout, Some(200));
    assert_eq!(rig.sim.robot().control().balance().speed_setpoint(), 0.0);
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
                rig.sim
                    .robot_mut()
                    .receive(line.as_bytes(), Link::Wired, |r| {
                        replies.push(r.to_string())
                    });
                assert_eq!(replies, [format!("OK SPEED {v}")]);
            }
            let r = rig
                .step()
                .unwrap_or_else(|| panic!("{mode:?} fell at {v} m/s"));
            assert_eq!(r.state, SafetyState::Armed, "{mode:?} at {v} m/s: {r:?}");
            if k >= 200 {
                let speed = rig.sim.env().truth().speed;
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
/// estimate under-reads at speed; at ±0.1 m/s it falls: docs/results/2026-12-24-pid-vs-rl.md).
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
    let before = rig.sim.robot().control().balance().gains();
    let mut replies = Vec::new();
    let long = [b'A'; 100];
    rig.sim.robot_mut().receive(
        b"GAINS 1 2 3\nGAINS 1 2 3 4 99\nSPEED fast\n\xff\xfe\n",
        Link::Wired,
        |r| replies.push(r.to_string()),
    );
    rig.sim
        .robot_mut()
        .receive(&long, Link::Wired, |r| replies.push(r.to_string()));
    rig.sim
        .robot_mut()
        .receive(b"\nGAINS?\n", Link::Wired, |r| replies.push(r.to_string()));
    assert_eq!(replies.len(), 6, "{replies:?}");
    assert!(
        replies[..5].iter().all(|r| r.starts_with("ERR ")),
        "{replies:?}"
    );
    assert!(replies[5].starts_with("OK GAINS"));
    assert_eq!(rig.sim.robot().control().balance().gains(), before);
    assert_eq!(rig.sim.robot().control().balance().speed_setpoint(), 0.0);
}

#[test]
fn a_pitch_trim_beyond_the_lean_limit_is_refused_not_misreported() {
    let mut rig = Rig::new(5, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    let mut replies = Vec::new();
    rig.sim
        .robot_mut()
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
    let gains = rig.sim.robot().control().balance().gains();
    let radio = Link::Radio { paired: false };
    let mut replies = Vec::new();
    rig.sim.robot_mut().receive(
        b"START\nSPEED 0.05\nTURN 0.1\nPITCH 2\nMODE RL\nGAINS 1 0 0 0 0\n",
        radio,
        |r| replies.push(r.to_string()),
    );
    assert_eq!(replies.len(), 6);
    assert!(
        replies.iter().all(|r| r.starts_with("ERR 8 ")),
        "{replies:?}"
    );
    assert_eq!(rig.sim.robot().control().balance().gains(), gains);
    assert_eq!(rig.sim.robot().control().balance().speed_setpoint(), 0.0);
    assert_eq!(rig.sim.robot().control().steering(), Steering::YawRate(0.0));
    assert_eq!(rig.sim.robot().control().mode(), Mode::Pid);
    replies.clear();
    rig.sim
        .robot_mut()
        .receive(b"STOP\nPING\nGAINS?\nTELEM?\n", radio, |r| {
            replies.push(r.to_string())
        });
    assert_eq!(replies[0], "OK STOP");
    assert!(
        replies[1..].iter().all(|r| !r.starts_with("ERR")),
        "{replies:?}"
    );
    assert_eq!(rig.sim.robot().safety_state().name(), "STOP");
    // Paired, the same commands work.
    replies.clear();
    rig.sim
        .robot_mut()
        .receive(b"SPEED 0.05\n", Link::Radio { paired: true }, |r| {
            replies.push(r.to_string())
        });
    assert_eq!(replies, ["OK SPEED 0.05"]);
}

#[test]
fn each_link_has_its_own_telemetry_rate_and_a_radio_cannot_silence_the_cable() {
    use epersist_firmware::protocol::Channel;
    let mut rig = Rig::new(5, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    let radio = Link::Radio { paired: false };
    // Frames each channel sends over one simulated second (200 ticks).
    let second = |rig: &mut Rig<_>| {
        let mut n = [0; 2];
        for _ in 0..200 {
            rig.sim.step();
            for c in Channel::ALL {
                if rig.sim.robot_mut().telemetry_due(c).is_some() {
                    n[c.index()] += 1;
                }
            }
        }
        n
    };
    assert_eq!(second(&mut rig), [0, 0], "a link starts without a stream");
    assert_eq!(rig.send("TELEM 50", Link::Wired), "OK TELEM 50");
    assert_eq!(rig.send("TELEM 10", radio), "OK TELEM 10");
    assert_eq!(second(&mut rig), [50, 10]);
    // An unpaired phone's TELEM 0 stops its own stream only.
    assert_eq!(rig.send("TELEM 0", radio), "OK TELEM 0");
    assert_eq!(second(&mut rig), [50, 0]);
    // A BLE client that leaves takes its stream with it; the next starts without one.
    assert_eq!(rig.send("TELEM 25", radio), "OK TELEM 25");
    rig.sim.robot_mut().link_closed(Channel::Radio);
    assert_eq!(second(&mut rig), [50, 0]);
}

impl<P: PolicyFn> Rig<P> {
    /// Sends `line` over `link`; the one reply.
    fn send(&mut self, line: &str, link: Link) -> String {
        let mut replies = Vec::new();
        self.sim
            .robot_mut()
            .receive(format!("{line}\n").as_bytes(), link, |r| {
                replies.push(r.to_string())
            });
        assert_eq!(replies.len(), 1, "{line}: {replies:?}");
        replies.pop().unwrap()
    }
}

#[test]
fn the_log_frames_every_tick_and_the_excitation_runs_only_while_the_safety_rules_allow() {
    use epersist_firmware::protocol::LogFrame;
    let mut rig = Rig::new(7, 0.0, epersist_policy::runner().unwrap(), Mode::Pid);
    // Refused before arming, over radio, and in policy mode.
    assert!(
        rig.send("EXCITE 0.2 5 1", Link::Wired)
            .starts_with("ERR 9 ")
    );
    assert!(
        rig.send("LOG 1", Link::Radio { paired: true })
            .starts_with("ERR 9 ")
    );
    assert_eq!(rig.send("LOG 1", Link::Wired), "OK LOG 1");
    rig.hold_until_armed();
    assert_eq!(rig.send("MODE RL", Link::Wired), "OK MODE RL");
    assert!(
        rig.send("EXCITE 0.2 5 1", Link::Wired)
            .starts_with("ERR 9 ")
    );
    assert_eq!(rig.send("MODE PID", Link::Wired), "OK MODE PID");
    assert_eq!(
        rig.send("EXCITE 0.2 0.5 1", Link::Wired),
        "OK EXCITE 0.2 0.5 1"
    );
    // Every tick one frame, ticks consecutive; the excitation is ±0.2 for 0.5 s (100 ticks),
    // the robot stays up, and the duties carry it.
    let mut frames = Vec::new();
    for _ in 0..300 {
        assert_eq!(rig.step().unwrap().state, SafetyState::Armed);
        let f = rig.sim.robot().log_due().unwrap();
        let mut s = String::new();
        f.write(&mut s).unwrap();
        assert_eq!(LogFrame::parse(&s).unwrap().tick, f.tick);
        frames.push(f);
    }
    assert!(frames.windows(2).all(|w| w[1].tick == w[0].tick + 1));
    let excited = frames.iter().filter(|f| f.excitation != 0.0).count();
    assert!((98..=102).contains(&excited), "{excited} ticks excited");
    assert!(frames[..excited].iter().all(|f| f.excitation.abs() == 0.2));
    assert!(frames.iter().any(|f| f.excitation > 0.0) && frames.iter().any(|f| f.excitation < 0.0));
    // The raw accelerometer is logged: 1 g up once the excitation ended (±2 g: 16,384 per g).
    let az = frames[200..]
        .iter()
        .map(|f| f32::from(f.raw.accel[2]))
        .sum::<f32>()
        / 100.0;
    assert!((az - 16384.0).abs() < 1000.0, "mean raw accel z {az}");
    // STOP ends it; so does a silent link (1 s), while balancing goes on.
    rig.send("EXCITE 0.2 10 2", Link::Wired);
    rig.step();
    assert!(rig.sim.robot().control().excitation().is_active());
    rig.send("STOP", Link::Wired);
    assert!(!rig.sim.robot().control().excitation().is_active());
    rig.send("START", Link::Wired);
    rig.hold_until_armed();
    rig.send("EXCITE 0.2 10 3", Link::Wired);
    let ended = (0..400).position(|_| {
        rig.step();
        !rig.sim.robot().control().excitation().is_active()
    });
    assert_eq!(ended, Some(200), "the excitation outlived a silent link");
    // Only the link that started it keeps it alive: an unpaired radio client's PINGs keep the
    // robot's link awake (balancing goes on) but not the wired client's excitation.
    rig.send("EXCITE 0.2 10 4", Link::Wired);
    let ended = (0..400).position(|k| {
        if k % 20 == 0 {
            assert_eq!(rig.send("PING", Link::Radio { paired: false }), "OK PONG");
        }
        rig.step();
        !rig.sim.robot().control().excitation().is_active()
    });
    assert_eq!(
        ended,
        Some(200),
        "another link's commands kept the excitation alive"
    );
    // The wired client's own PINGs do.
    rig.send("EXCITE 0.2 2 5", Link::Wired);
    for k in 0..380 {
        if k % 50 == 0 {
            rig.send("PING", Link::Wired);
        }
        rig.step();
    }
    assert!(rig.sim.robot().control().excitation().is_active());
    for _ in 0..200 {
        assert_eq!(rig.step().unwrap().state, SafetyState::Armed);
    }
    assert_eq!(rig.send("LOG 0", Link::Wired), "OK LOG 0");
    assert!(rig.sim.robot().log_due().is_none());
}

/// The simulated board running the embedded reference policy in policy mode on `cfg`'s robot
/// (seed `seed`), standing upright, not yet armed.
fn policy_board(cfg: &RobotEnvConfig, seed: u64) -> SimRobot<epersist_policy::Runner> {
    SimRobot::new(
        cfg,
        seed,
        0.0,
        epersist_policy::runner().unwrap(),
        Mode::Policy,
        |_| {},
    )
    .unwrap()
}

/// The reference's robot without randomisation (the nominal robot, IMU noise on).
fn nominal() -> RobotEnvConfig {
    let mut cfg = sim();
    cfg.randomize.enabled = false;
    cfg
}

/// What a 30 s drive at `SPEED 0.1` with no turn did: the true heading change and the loop's
/// own (degrees), and where the robot went against where its loop thinks it went (m, from the
/// start).
#[derive(Debug)]
struct Drive {
    turned_deg: f32,
    loop_turned_deg: f32,
    went: [f32; 2],
    loop_went: [f32; 2],
}

/// The reference policy's robot, seed `seed` of the reference's randomised robots with
/// `mismatch` between its motors, driving `SPEED 0.1` with no turn for 30 s over the link.
fn drive_straight(seed: u64, mismatch: f32) -> Drive {
    let mut cfg = sim();
    cfg.randomize.motor_mismatch = mismatch;
    let mut rig = policy_board(&cfg, seed);
    rig.hold_until_armed(2000).expect("arms");
    let start = rig.env().truth();
    let loop_start = rig.robot().control().pose();
    let mut turned = 0.0f32;
    let mut last = start.yaw;
    for k in 0..6000u32 {
        if k % 100 == 0 {
            rig.robot_mut().receive(b"SPEED 0.1\n", Link::Wired, |_| {});
        }
        rig.step();
        let t = rig.env().truth();
        assert!(!t.body_on_ground, "seed {seed} fell at tick {k}");
        // Unwrapped: the truth's yaw is in (−π, π].
        let d = t.yaw - last;
        turned += wrap_angle(d);
        last = t.yaw;
    }
    let (end, loop_end) = (rig.env().truth(), rig.robot().control().pose());
    Drive {
        turned_deg: turned.to_degrees(),
        loop_turned_deg: (loop_end.heading - loop_start.heading).to_degrees(),
        went: [
            end.world_xy[0] - start.world_xy[0],
            end.world_xy[1] - start.world_xy[1],
        ],
        loop_went: [loop_end.x - loop_start.x, loop_end.y - loop_start.y],
    }
}

/// The heading change over 30 s at 0.1 m/s of the reference policy's robot `seed` with
/// `mismatch` between its motors, without the yaw-rate loop: the simulated robot's own loop
/// (the firmware's `ControlLoop`) driving a raw differential of 0, as the loop did before it
/// held yaw.
fn drive_straight_without_the_yaw_loop(seed: u64, mismatch: f32) -> f32 {
    let mut cfg = sim();
    cfg.randomize.motor_mismatch = mismatch;
    cfg.episode_seconds = 31.0;
    let mut env = epersist_robot::TwsbrEnv::new(cfg).unwrap();
    env.set_own_draws(false);
    let mut obs = vec![0.0; env.loop_config().observation.len()];
    env.reset_with_pitch(Some(seed), 0.0, &mut obs).unwrap();
    env.set_mode(Mode::Policy);
    env.set_turn(0.0);
    env.set_speed_setpoint(0.1);
    let mut policy = epersist_policy::runner().unwrap();
    let (mut turned, mut last) = (0.0f32, env.truth().yaw);
    let decisions = (30.0 / env.config().decision_seconds()).round() as u32;
    for k in 0..decisions {
        let a = policy.act(&obs).unwrap();
        let s = epersist_env::Env::step(&mut env, &[a], &mut obs).unwrap();
        assert!(!s.terminated, "seed {seed} fell at decision {k}");
        let d = env.truth().yaw - last;
        turned += wrap_angle(d);
        last = env.truth().yaw;
    }
    turned.to_degrees()
}

/// Two motors never match: with the left and right drawn apart (`randomize.motor_mismatch`), a
/// robot told to drive straight turns without a heading loop, as a real one does, and keeps its
/// heading within 5° in 30 s with the loop's yaw-rate hold (`TURN 0`, the loop's start). The
/// loop's dead-reckoned heading follows the true one, and its position the true one up to the
/// speed estimate's error.
#[test]
fn mismatched_motors_turn_a_robot_without_the_yaw_loop_and_not_with_it() {
    let before: Vec<f32> = (0..5)
        .map(|s| drive_straight_without_the_yaw_loop(9_100 + s, 0.05))
        .collect();
    let matched: Vec<Drive> = (0..5).map(|s| drive_straight(9_100 + s, 0.0)).collect();
    let mismatched: Vec<Drive> = (0..5).map(|s| drive_straight(9_100 + s, 0.05)).collect();
    println!("without the yaw loop, 5 % mismatch: {before:?}°");
    for d in matched.iter().chain(&mismatched) {
        println!("{d:?}");
        assert!(
            (d.loop_turned_deg - d.turned_deg).abs() < 2.0,
            "the loop's heading is off: {d:?}"
        );
        // The position inherits the encoderless speed estimate's error, which scales the
        // distance (measured: within 17 % of it).
        let off = (d.loop_went[0] - d.went[0]).hypot(d.loop_went[1] - d.went[1]);
        let distance = d.went[0].hypot(d.went[1]);
        assert!(off < 0.25 * distance, "the loop's position is off: {d:?}");
        assert!(d.turned_deg.abs() <= 5.0, "the heading was not held: {d:?}");
    }
    let mut turned: Vec<f32> = before.iter().map(|d| d.abs()).collect();
    turned.sort_by(f32::total_cmp);
    assert!(turned[2] > 10.0, "5 % mismatch, no yaw loop: {before:?}");
}

/// Sends `line` over the wired link; the reply.
fn send<P: PolicyFn>(rig: &mut SimRobot<P>, line: &str) -> String {
    let mut reply = String::new();
    rig.robot_mut()
        .receive(format!("{line}\n").as_bytes(), Link::Wired, |r| {
            reply = r.to_string()
        });
    reply
}

/// The 1 m square of the path issue, sent over the link and followed on the nominal robot (IMU
/// noise on, no randomisation) by the reference policy: the robot completes it upright, and its
/// true trajectory stays near the square (the bounds for the robot whose loop model
/// matches it: RMS ≤ 0.10 m, maximum ≤ 0.25 m).
#[test]
fn a_square_sent_over_the_link_is_driven_to_its_end_near_the_path() {
    let mut rig = policy_board(&nominal(), 9_200);
    rig.hold_until_armed(2000).expect("arms");
    for (x, y) in [(0, 0), (1, 0), (1, 1), (0, 1), (0, 0)] {
        assert_eq!(
            send(&mut rig, &format!("WP {x} {y}")),
            format!("OK WP {x} {y}")
        );
    }
    assert_eq!(send(&mut rig, "PATH START"), "OK PATH START");
    let mut error = CrossTrack::new(square(), &rig.env().truth());
    let mut done_at = None;
    for k in 0..24_000u32 {
        if k % 200 == 0 {
            // The link kept alive, as the web remote does while a path runs.
            assert!(send(&mut rig, "PATH?").starts_with("OK PATH"));
        }
        rig.step();
        let t = rig.env().truth();
        assert!(!t.body_on_ground, "fell at tick {k}");
        error.add(&t);
        if !rig.robot().following() {
            done_at = Some(k as f32 * 0.005);
            break;
        }
    }
    let (rms, worst) = (error.rms(), error.worst());
    let status = send(&mut rig, "PATH?");
    println!(
        "square: done after {done_at:?} s, true cross-track RMS {rms} m, max {worst} m; {status}"
    );
    assert!(status.starts_with("OK PATH done 5 "), "{status}");
    assert!(done_at.is_some(), "not completed in 120 s");
    assert!(rms <= 0.10 && worst <= 0.25, "RMS {rms} m, max {worst} m");
}

/// `TURN` is a yaw rate the loop holds: `TURN 0.5` turns the robot left (counterclockwise seen
/// from above) at 0.5 rad/s once the hold has settled, in the simulator as on the robot, and
/// the loop's dead-reckoned heading sees the turn.
#[test]
fn turn_holds_a_counterclockwise_yaw_rate_and_the_loop_sees_it() {
    let mut rig = policy_board(&nominal(), 9_200);
    rig.hold_until_armed(2000).expect("arms");
    let (yaw0, heading0) = (rig.env().truth().yaw, rig.robot().control().pose().heading);
    assert_eq!(send(&mut rig, "TURN 0.5"), "OK TURN 0.5");
    // Two seconds to settle, then one measured (the truth's yaw unwrapped, so in (−π, π]).
    let mut yaws = Vec::new();
    for k in 0..600 {
        if k % 100 == 0 {
            assert_eq!(send(&mut rig, "TURN 0.5"), "OK TURN 0.5");
        }
        rig.step();
        yaws.push(rig.env().truth().yaw);
    }
    let mut turned = 0.0f32;
    for w in yaws[399..].windows(2) {
        let d = w[1] - w[0];
        turned += wrap_angle(d);
    }
    // Over the last second.
    let rate = turned;
    assert!((0.4..0.6).contains(&rate), "turned at {rate} rad/s");
    let all = yaws.last().unwrap() - yaw0;
    let seen = rig.robot().control().pose().heading - heading0;
    assert!(
        wrap_angle(seen - all).abs() < 0.05,
        "the loop saw {seen} rad of {all}"
    );
}

/// A path is refused where it cannot run and stops with the link's dead-man: `PATH START`
/// without waypoints or before the motors run, a 33rd waypoint, and a running path on a link
/// silent for the command timeout (1 s) all leave the robot standing.
#[test]
fn a_path_is_refused_where_it_cannot_run_and_stops_when_the_link_goes_silent() {
    let mut rig = policy_board(&nominal(), 9_201);
    assert!(send(&mut rig, "PATH START").starts_with("ERR 9 no waypoints"));
    for k in 0..32 {
        assert!(send(&mut rig, &format!("WP {} 0", k as f32 * 0.05)).starts_with("OK WP"));
    }
    assert!(send(&mut rig, "WP 0 0").starts_with("ERR 9 the path holds 32"));
    assert!(send(&mut rig, "PATH START").starts_with("ERR 9 a path needs the motors running"));
    assert_eq!(send(&mut rig, "PATH CLEAR"), "OK PATH CLEAR");
    rig.hold_until_armed(2000).expect("arms");
    for w in ["WP 0 0", "WP 2 0"] {
        assert!(send(&mut rig, w).starts_with("OK WP"));
    }
    assert_eq!(send(&mut rig, "PATH START"), "OK PATH START");
    // Nothing more is sent: within the timeout and a tick the path has stopped.
    let mut stopped_at = None;
    for k in 0..400u32 {
        rig.step();
        if !rig.robot().following() {
            stopped_at = Some(k);
            break;
        }
    }
    let k = stopped_at.expect("the path kept running on a silent link");
    assert!((190..=210).contains(&k), "stopped after {k} ticks");
    assert!(send(&mut rig, "PATH?").starts_with("OK PATH idle 2 "));
}
