//! The predictor a fit scores: the simulator's reduced-order robot (the wheeled pendulum with the
//! very motor model of training, `epersist_robot::{wheeled, motor}`, one RK4 step per
//! control tick where the wheeled env takes four: with four, three logs of the synthetic robot
//! fitted the same values to four digits in three times the time) driven by the logged duties
//! over short horizons.
//!
//! The robot is open-loop unstable (its pitch doubles in about 60 ms), so replaying a whole log
//! open loop diverges whatever the parameters. Multiple shooting instead: the log is cut into
//! segments of [`HORIZON`] ticks; each starts from the measured state (the pitch reconstructed
//! from the logged raw samples, corrected by the fitted pitch offset, and the logged gyro rate)
//! and the unmeasured one — the wheel
//! speed, which no encoder measures — a free variable of each segment, eliminated by a
//! Gauss–Newton step from the previous segment's end (carrying the model's own wheel speed over
//! instead biased the fitted no-load speed 6–9 % high in the synthetic test: an open-loop speed
//! drifts). The residual, each tick: the predicted gyro rate and forward and up accelerometer
//! axes, through the chip's low-pass filter, minus the logged ones (the accelerometer's weighted
//! by `ACCEL_WEIGHT` and without their segment mean).
//!
//! The model is the wheeled pendulum rather than the rapier robot: restarting rapier at each
//! segment rebuilds its contacts, and at the true parameters its residual was 4× the wheeled
//! model's on the same log; the two models agree to within the robot issue's accuracy check, and
//! the fitted values recover the rapier robot's (the synthetic test).
//!
//! The firmware's own filtered pitch is not a good enough start: its complementary filter trusts
//! the accelerometer with a 0.25 s time constant, and while the excitation shakes the robot the
//! accelerometer reads the robot's acceleration as tilt (in the synthetic test that error biased
//! the fitted CoM height by 40 %). Offline there is no need to be causal: the pitch is the
//! integrated gyro rate plus the accelerometer pitch's difference from it, smoothed forwards and
//! backwards over [`PITCH_SMOOTHING_S`], over which the robot's mean acceleration is nil.

use epersist_firmware::units::STANDARD_GRAVITY;
use epersist_firmware::{Direction, DriveMode, ImuScale, LoopConfig, MotorCommand};
use epersist_robot::RobotParams;
use epersist_robot::imu::dlpf_blend;
use epersist_robot::motor::MotorModel;
use epersist_robot::plant::Plant;
use epersist_robot::wheeled::WheeledPlant;
use rayon::prelude::*;

use super::log::CaptureLog;

/// Ticks per shooting segment (120 ms at 200 Hz, about two doublings of the unstable mode: long
/// enough for the motors' effect to show through the wheels' lag — the reflected rotor gives
/// them a ≈ 25 ms time constant, and over 60 ms segments each segment's unmeasured start speed
/// absorbed enough of it to fit the no-load speed 3.9 % high on the defaults' own robot (0.6 %
/// at 120 ms; 7.1 % / 2.6 % on a dead-zone-0.05 robot) —, short enough that a near-right model
/// stays near: 50 ticks diverged.
pub const HORIZON: usize = 24;

/// Time constant of the offline pitch reconstruction's low-pass, s.
pub const PITCH_SMOOTHING_S: f64 = 2.0;

/// Residuals per tick: the gyro rate and the forward and up accelerometer axes.
pub const PER_TICK: usize = 3;

/// Weight of an accelerometer residual (m/s²) against a rate residual (rad/s). The rate alone
/// leaves a ridge: CoM height, stall torque and no-load speed all 19 % high fitted one synthetic
/// log as well as the truth, since they change the pitch dynamics nearly alike; the
/// accelerometer sees the wheels' acceleration, which the torque drives directly.
const ACCEL_WEIGHT: f64 = 0.05;

/// Segments per parallel chunk.
const CHUNK: usize = 50;

/// The nudge of a segment's start wheel speed that measures the residuals' slope in it, rad/s.
const WHEEL_NUDGE: f64 = 1.0;

/// Largest command latency a fit tries, ticks (`sysid --max-latency`).
pub const MAX_LATENCY: u32 = 20;

/// Pitch beyond which a row counts as fallen, degrees (the simulator's default episode limit).
pub const FALLEN_DEG: f32 = epersist_robot::config::DEFAULT_MAX_PITCH_DEG;

/// What a fit varies: the robot's parameters, the command latency and the pitch offset.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    /// The simulated robot.
    pub params: RobotParams,
    /// Control ticks between a command and the motors acting on it (`sim.latency_ticks`).
    pub latency: u32,
    /// Logged pitch minus true pitch, rad: the accelerometer's bias along the pitch axis and the
    /// mounting, indistinguishable from a sloped floor.
    pub pitch_offset: f32,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    pitch: f64,
    rate: f64,
    /// Accelerometer, forward and up axes, m/s² (the chip's axes, as the simulator's are).
    accel: [f64; 2],
    left: MotorCommand,
    right: MotorCommand,
    /// The tick before this one is in the log.
    follows: bool,
}

fn command(signed: f32) -> MotorCommand {
    MotorCommand {
        duty: signed.abs(),
        direction: if signed < 0.0 {
            Direction::Reverse
        } else {
            Direction::Forward
        },
    }
}

fn axis_index(a: epersist_firmware::Axis) -> usize {
    match a {
        epersist_firmware::Axis::X => 0,
        epersist_firmware::Axis::Y => 1,
        epersist_firmware::Axis::Z => 2,
    }
}

/// The pitch at each row, rad: integrated gyro rate plus the zero-phase low-passed difference of
/// the accelerometer pitch (the firmware's own conversion of the raw counts) from it.
/// `accel_pitch` is each row's accelerometer pitch, rad; `dt` the control period, s.
fn reconstruct_pitch(log: &CaptureLog, accel_pitch: &[f64], dt: f32) -> Vec<f64> {
    let dt = f64::from(dt);
    let mut integral = 0.0;
    let mut prev: Option<(u32, f64)> = None;
    let mut gyro = Vec::with_capacity(log.rows.len());
    let mut diff = Vec::with_capacity(log.rows.len());
    for (r, &accel) in log.rows.iter().zip(accel_pitch) {
        let f = &r.frame;
        let rate = f64::from(f.rate_dps.to_radians());
        if let Some((tick, last)) = prev {
            let ticks = f64::from(f.tick.wrapping_sub(tick));
            integral += 0.5 * (rate + last) * dt * ticks;
        }
        prev = Some((f.tick, rate));
        gyro.push(integral);
        diff.push(accel - integral);
    }
    let a = (-dt / PITCH_SMOOTHING_S).exp();
    lowpass(diff.iter_mut(), a);
    lowpass(diff.iter_mut().rev(), a);
    gyro.iter().zip(diff).map(|(g, d)| g + d).collect()
}

/// A first-order low-pass with pole `a` over `values` in the order given, in place (started at
/// the first value).
fn lowpass<'a>(values: impl Iterator<Item = &'a mut f64>, a: f64) {
    let mut y: Option<f64> = None;
    for v in values {
        let next = y.map_or(*v, |prev| a * prev + (1.0 - a) * *v);
        y = Some(next);
        *v = next;
    }
}

/// The logged run, cut into shooting segments, ready to score models on.
#[derive(Debug, Clone)]
pub struct Predictor {
    samples: Vec<Sample>,
    /// First sample of each segment; a segment covers `start..=start + HORIZON`.
    starts: Vec<usize>,
    /// Each sample's tick.
    ticks: Vec<u32>,
    dt: f32,
    gyro_blend: f64,
    accel_blend: f64,
    forward: usize,
    up: usize,
    drive_mode: DriveMode,
    battery_v: f32,
}

impl Predictor {
    /// Segments of `log` where the robot was up and every tick was received; the tick period,
    /// the IMU's ranges, mounting and low-pass bandwidth and the drive mode come from the loop
    /// `contract`. `battery_v` is used where the log has none.
    pub fn new(log: &CaptureLog, contract: &LoopConfig, battery_v: f32) -> Self {
        let sensing = &contract.sensing;
        let drive_mode = contract.actuation.drive_mode();
        let dt = sensing.dt;
        let mut prev_tick = None;
        let scale = ImuScale::new(sensing.accel_range, sensing.gyro_range);
        let mut accel_pitch = Vec::with_capacity(log.rows.len());
        let mut samples: Vec<Sample> = log
            .rows
            .iter()
            .map(|r| {
                let f = &r.frame;
                let follows = prev_tick.is_some_and(|t: u32| f.tick == t.wrapping_add(1));
                prev_tick = Some(f.tick);
                let si = scale.to_si(&f.raw);
                accel_pitch.push(f64::from(sensing.axes.accel_pitch(&si)));
                Sample {
                    pitch: 0.0,
                    rate: f64::from(f.rate_dps.to_radians()),
                    accel: [
                        f64::from(si.accel[axis_index(sensing.axes.forward)]),
                        f64::from(si.accel[axis_index(sensing.axes.up)]),
                    ],
                    left: command(f.duty_left),
                    right: command(f.duty_right),
                    follows,
                }
            })
            .collect();
        for (s, p) in samples
            .iter_mut()
            .zip(reconstruct_pitch(log, &accel_pitch, dt))
        {
            s.pitch = p;
        }
        let logged: Vec<f32> = log.rows.iter().filter_map(|r| r.frame.battery_v).collect();
        let battery_v = if logged.is_empty() {
            battery_v
        } else {
            logged.iter().sum::<f32>() / logged.len() as f32
        };
        let mut starts = Vec::new();
        let mut k = 0;
        let fallen = f64::from(FALLEN_DEG.to_radians());
        while k + HORIZON < samples.len() {
            let window = &samples[k..=k + HORIZON];
            // The duties a latency reaches back to must be the right ticks' too.
            let back = &samples[k.saturating_sub(MAX_LATENCY as usize)..=k];
            let ok = window[1..].iter().all(|s| s.follows)
                && back[1..].iter().all(|s| s.follows)
                && window.iter().all(|s| s.pitch.abs() < fallen);
            if ok {
                starts.push(k);
                k += HORIZON;
            } else {
                k += 1;
            }
        }
        Self {
            ticks: log.rows.iter().map(|r| r.frame.tick).collect(),
            samples,
            starts,
            dt,
            gyro_blend: f64::from(dlpf_blend(sensing.dlpf.gyro_hz(), dt)),
            accel_blend: f64::from(dlpf_blend(sensing.dlpf.accel_hz(), dt)),
            forward: axis_index(sensing.axes.forward),
            up: axis_index(sensing.axes.up),
            drive_mode,
            battery_v,
        }
    }

    /// Number of segments.
    pub fn segments(&self) -> usize {
        self.starts.len()
    }

    /// Residuals of segments `segs` (each [`HORIZON`] long, in order), rad/s, appended to `out`.
    /// A model the plant cannot run (invalid parameters) gives `None`.
    pub fn residuals(
        &self,
        model: &Model,
        segs: std::ops::Range<usize>,
        out: &mut Vec<f64>,
    ) -> Option<()> {
        // Chunks of segments in parallel: each segment's wheel speed is solved for anyway; only
        // the first segment of a chunk starts its Gauss–Newton step from 0 instead of the
        // previous segment's end (the chunks are fixed, so every model is scored alike).
        let chunks: Vec<std::ops::Range<usize>> = segs
            .clone()
            .step_by(CHUNK)
            .map(|a| a..(a + CHUNK).min(segs.end))
            .collect();
        let parts: Vec<Option<Vec<f64>>> = chunks
            .into_par_iter()
            .map(|c| {
                let mut r = Vec::with_capacity(c.len() * HORIZON * PER_TICK);
                self.residuals_on(model, c, &mut r).map(|()| r)
            })
            .collect();
        for p in parts {
            out.extend(p?);
        }
        Some(())
    }

    fn residuals_on(
        &self,
        model: &Model,
        segs: std::ops::Range<usize>,
        out: &mut Vec<f64>,
    ) -> Option<()> {
        let mut run = Run::new(self, model)?;
        for &k in &self.starts[segs] {
            let (_, end) = run.segment(k, out);
            run.carried = Some((k + HORIZON, end));
        }
        Some(())
    }

    /// The log replayed on `model` segment by segment: each segment's prediction from its
    /// measured start, as `(s since the log's start, pitch reconstructed from the log °,
    /// predicted pitch °)` at every predicted tick of every segment (the start itself, equal by
    /// construction, left out; `None` between segments), for `eval --replay`.
    pub fn replay(&self, model: &Model) -> Option<Vec<Option<(f64, f64, f64)>>> {
        let mut run = Run::new(self, model)?;
        let mut points = Vec::new();
        let mut scratch = Vec::new();
        let offset = f64::from(model.pitch_offset);
        for &k in &self.starts {
            scratch.clear();
            let (wheel, end) = run.segment(k, &mut scratch);
            run.carried = Some((k + HORIZON, end));
            let mut pitch = Vec::with_capacity(HORIZON);
            scratch.clear();
            self.shoot(
                &mut run.plant,
                &run.motor,
                model,
                k,
                wheel,
                &mut scratch,
                Some(&mut pitch),
            );
            let t = |i: usize| f64::from(self.ticks[i] - self.ticks[0]) * f64::from(self.dt);
            points.push(None);
            for (j, p) in pitch.iter().enumerate() {
                let i = k + j + 1;
                points.push(Some((
                    t(i),
                    self.samples[i].pitch.to_degrees(),
                    (p + offset).to_degrees(),
                )));
            }
        }
        Some(points)
    }

    /// Predicts segment `k` from wheel speed `wheel` (rad/s, ground frame), pushing its
    /// residuals (and, if asked, the true pitch after each tick); returns the wheel speed at its
    /// end.
    #[allow(clippy::too_many_arguments)]
    fn shoot(
        &self,
        plant: &mut WheeledPlant,
        motor: &MotorModel,
        model: &Model,
        k: usize,
        wheel: f64,
        out: &mut Vec<f64>,
        mut pitch: Option<&mut Vec<f64>>,
    ) -> f64 {
        let s0 = &self.samples[k];
        let offset = f64::from(model.pitch_offset);
        let lat = model.latency as usize;
        plant.set_motion((s0.pitch - offset) as f32, s0.rate as f32, wheel as f32);
        let mut lp = s0.rate;
        let mut lp_acc = s0.accel;
        let mut v_prev = plant.state().imu_velocity;
        let dt = f64::from(self.dt);
        let first = out.len();
        for j in 0..HORIZON {
            let cmd = k + j;
            let (l, r) = if cmd >= lat {
                let s = &self.samples[cmd - lat];
                (s.left, s.right)
            } else {
                (MotorCommand::OFF, MotorCommand::OFF)
            };
            plant.set_drives(
                motor.drive(l, self.drive_mode),
                motor.drive(r, self.drive_mode),
            );
            plant.step(self.dt);
            let st = plant.state();
            if let Some(p) = pitch.as_deref_mut() {
                p.push(f64::from(st.pitch));
            }
            lp += self.gyro_blend * (f64::from(st.pitch_rate) - lp);
            let logged = &self.samples[k + j + 1];
            out.push(lp - logged.rate);
            // Specific force at the IMU (its acceleration minus gravity) in the chip's axes.
            let v = st.imu_velocity;
            let f_world: [f64; 3] = std::array::from_fn(|i| {
                f64::from(v[i] - v_prev[i]) / dt
                    + if i == 2 {
                        f64::from(STANDARD_GRAVITY)
                    } else {
                        0.0
                    }
            });
            v_prev = v;
            for (n, axis) in [self.forward, self.up].into_iter().enumerate() {
                let row = st.world_to_body[axis];
                let f: f64 = (0..3).map(|i| f64::from(row[i]) * f_world[i]).sum();
                lp_acc[n] += self.accel_blend * (f - lp_acc[n]);
                out.push(ACCEL_WEIGHT * (lp_acc[n] - logged.accel[n]));
            }
        }
        // The accelerometer's residual bias (and the floor's slope) are constant over a segment
        // and not in the model: only the accelerometer's changes count.
        for n in 1..PER_TICK {
            let seg = &mut out[first..];
            let mean = seg.iter().skip(n).step_by(PER_TICK).sum::<f64>() / HORIZON as f64;
            seg.iter_mut()
                .skip(n)
                .step_by(PER_TICK)
                .for_each(|e| *e -= mean);
        }
        let st = plant.state();
        f64::from(st.wheel_speed + st.pitch_rate)
    }

    /// RMS of the rate residual alone over segments `segs`, rad/s (what the report calls the
    /// prediction error).
    pub fn rate_rms(&self, model: &Model, segs: std::ops::Range<usize>) -> f64 {
        let mut r = Vec::new();
        match self.residuals(model, segs, &mut r) {
            Some(()) if !r.is_empty() => {
                let rate: Vec<f64> = r.iter().step_by(PER_TICK).copied().collect();
                (rate.iter().map(|e| e * e).sum::<f64>() / rate.len() as f64).sqrt()
            }
            _ => f64::INFINITY,
        }
    }

    /// The control period, s.
    pub fn dt(&self) -> f32 {
        self.dt
    }

    /// Mean squared residual (rate in rad/s, accelerometer weighted) over segments `segs`; an
    /// unrunnable model costs infinity.
    pub fn cost(&self, model: &Model, segs: std::ops::Range<usize>) -> f64 {
        let mut r = Vec::with_capacity(segs.len() * HORIZON * PER_TICK);
        match self.residuals(model, segs, &mut r) {
            Some(()) if !r.is_empty() => r.iter().map(|e| e * e).sum::<f64>() / r.len() as f64,
            _ => f64::INFINITY,
        }
    }
}

/// One pass of a model over the log's segments: the plant, its motors, and the wheel speed
/// carried from one segment to the next as the next one's starting guess.
struct Run<'a> {
    predictor: &'a Predictor,
    model: &'a Model,
    plant: WheeledPlant,
    motor: MotorModel,
    max_wheel: f64,
    carried: Option<(usize, f64)>,
    base: Vec<f64>,
    nudged: Vec<f64>,
}

impl<'a> Run<'a> {
    /// A pass of `model`; `None` if its parameters are not a robot.
    fn new(predictor: &'a Predictor, model: &'a Model) -> Option<Self> {
        let mut p = model.params.clone();
        p.battery_voltage = predictor.battery_v;
        p.validate().ok()?;
        let motor = MotorModel::new(&p);
        let mut plant = WheeledPlant::new(1);
        plant.reset(&p, 0.0);
        Some(Self {
            predictor,
            model,
            plant,
            max_wheel: f64::from(motor.full_speed()) * 2.0,
            motor,
            carried: None,
            base: Vec::with_capacity(HORIZON * PER_TICK),
            nudged: Vec::with_capacity(HORIZON * PER_TICK),
        })
    }

    /// Segment `k`'s residuals, appended to `out`, with its start wheel speed eliminated by one
    /// Gauss–Newton step (the residuals are close to linear in it over a segment); returns that
    /// wheel speed and the one at the segment's end.
    fn segment(&mut self, k: usize, out: &mut Vec<f64>) -> (f64, f64) {
        let pr = self.predictor;
        let guess = match self.carried {
            Some((end, w)) if end == k => w,
            _ => 0.0,
        };
        self.base.clear();
        self.nudged.clear();
        let mut other = self.plant.clone();
        let end0 = pr.shoot(
            &mut self.plant,
            &self.motor,
            self.model,
            k,
            guess,
            &mut self.base,
            None,
        );
        let end1 = pr.shoot(
            &mut other,
            &self.motor,
            self.model,
            k,
            guess + WHEEL_NUDGE,
            &mut self.nudged,
            None,
        );
        let (mut num, mut den) = (0.0, 0.0);
        for (b, n) in self.base.iter().zip(&self.nudged) {
            let d = (n - b) / WHEEL_NUDGE;
            num += d * b;
            den += d * d;
        }
        let step = if den > 0.0 { -num / den } else { 0.0 };
        let step = if step.is_finite() {
            step.clamp(-self.max_wheel, self.max_wheel)
        } else {
            0.0
        };
        for (b, n) in self.base.iter().zip(&self.nudged) {
            let e = b + (n - b) / WHEEL_NUDGE * step;
            out.push(if e.is_finite() { e } else { 1e3 });
        }
        let w = end0 + (end1 - end0) / WHEEL_NUDGE * step;
        let end = if w.is_finite() {
            w.clamp(-self.max_wheel, self.max_wheel)
        } else {
            0.0
        };
        (guess + step, end)
    }
}
