//! The reduced-order model: a wheeled inverted pendulum (body pitch θ, wheel angle φ), not the
//! paper's cart.
//!
//! The paper's eq. 1–2 are the textbook cart–pendulum (a force on a cart, φ measured from the
//! hanging position). A two-wheeled robot is driven differently: the motors put a torque τ
//! *between* the body and the wheels, the wheels roll, and the wheels' and rotors' inertia count.
//! With M the wheels' mass, I_w their axle inertia (rotor reflected), m the chassis mass, l its
//! CoM height above the axle, I_b its pitch inertia about the CoM and r the wheel radius
//! (rolling without slip, forward position p = r·φ):
//!
//! ```text
//! [(M+m)r² + I_w]·φ̈ + m·r·l·cosθ·θ̈ − m·r·l·sinθ·θ̇² = τ
//! m·r·l·cosθ·φ̈ + (m·l² + I_b)·θ̈ − m·g·l·sinθ        = −τ
//! ```
//!
//! with `τ = Σ_motors k·(ω_t − (φ̇ − θ̇))` from [`crate::motor`], integrated with RK4.

use epersist_firmware::units::STANDARD_GRAVITY;

use crate::motor::MotorDrive;
use crate::params::RobotParams;
use crate::plant::{Plant, PlantState, pitch_rotation_rows};

/// Lumped constants of the wheeled pendulum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheeledConstants {
    /// Both wheels' mass, kg.
    pub wheel_mass: f32,
    /// Both wheels' axle inertia with reflected rotors, kg·m².
    pub wheel_inertia: f32,
    /// Chassis mass, kg.
    pub body_mass: f32,
    /// Chassis CoM height above the axle, m.
    pub com_height: f32,
    /// Chassis pitch inertia about its CoM, kg·m².
    pub body_inertia: f32,
    /// Wheel radius, m.
    pub radius: f32,
}

impl WheeledConstants {
    /// The constants of `p`.
    pub fn new(p: &RobotParams) -> Self {
        Self {
            wheel_mass: 2.0 * p.wheel_mass,
            wheel_inertia: 2.0 * p.wheel_axle_inertia(),
            body_mass: p.chassis_mass(),
            com_height: p.chassis_com_height(),
            body_inertia: p.chassis_inertia()[0],
            radius: p.wheel_radius(),
        }
    }

    /// The mass matrix `[[a11, a12], [a12, a22]]` of `(φ, θ)` at pitch `theta`.
    fn mass_matrix(&self, theta: f64) -> (f64, f64, f64) {
        let (m_w, i_w, m, l, i_b, r) = (
            f64::from(self.wheel_mass),
            f64::from(self.wheel_inertia),
            f64::from(self.body_mass),
            f64::from(self.com_height),
            f64::from(self.body_inertia),
            f64::from(self.radius),
        );
        (
            (m_w + m) * r * r + i_w,
            m * r * l * theta.cos(),
            m * l * l + i_b,
        )
    }

    /// Accelerations `(θ̈, φ̈)` at state `[θ, θ̇, φ, φ̇]` with total motor torque `tau`.
    pub fn accelerations(&self, x: [f64; 4], tau: f64) -> (f64, f64) {
        let (m, l, r) = (
            f64::from(self.body_mass),
            f64::from(self.com_height),
            f64::from(self.radius),
        );
        let g = f64::from(STANDARD_GRAVITY);
        let s = x[0].sin();
        let (a11, a12, a22) = self.mass_matrix(x[0]);
        let b1 = tau + m * r * l * s * x[1] * x[1];
        let b2 = -tau + m * g * l * s;
        let det = a11 * a22 - a12 * a12;
        let phi_dd = (b1 * a22 - a12 * b2) / det;
        let theta_dd = (a11 * b2 - a12 * b1) / det;
        (theta_dd, phi_dd)
    }
}

/// The wheeled-pendulum plant, integrated with RK4 over `substeps` per control period.
#[derive(Debug, Clone)]
pub struct WheeledPlant {
    substeps: u32,
    k: Option<WheeledConstants>,
    imu_height: f32,
    body_height: f32,
    body_depth: f32,
    /// `[θ, θ̇, φ, φ̇]`.
    x: [f64; 4],
    drives: [MotorDrive; 2],
}

impl WheeledPlant {
    /// A plant with `substeps` RK4 steps per control period.
    pub fn new(substeps: u32) -> Self {
        Self {
            substeps: substeps.max(1),
            k: None,
            imu_height: 0.0,
            body_height: 0.0,
            body_depth: 0.0,
            x: [0.0; 4],
            drives: [MotorDrive::default(); 2],
        }
    }

    /// The state `[θ, θ̇, φ, φ̇]`.
    pub fn x(&self) -> [f64; 4] {
        self.x
    }

    /// Puts the robot, after [`Plant::reset`], at `pitch` (rad) turning at `pitch_rate` (rad/s)
    /// with its wheels rolling at `wheel_rate` (rad/s about the axle, ground frame, positive
    /// forward), travel zero: the start of a system-identification shooting segment.
    pub fn set_motion(&mut self, pitch: f32, pitch_rate: f32, wheel_rate: f32) {
        self.x = [
            f64::from(pitch),
            f64::from(pitch_rate),
            0.0,
            f64::from(wheel_rate),
        ];
    }

    fn deriv(&self, k: &WheeledConstants, x: [f64; 4]) -> [f64; 4] {
        let rel = (x[3] - x[1]) as f32;
        let tau: f32 = self.drives.iter().map(|d| d.torque(rel)).sum();
        let (tdd, pdd) = k.accelerations(x, f64::from(tau));
        [x[1], tdd, x[3], pdd]
    }
}

impl Plant for WheeledPlant {
    const NAME: &'static str = "wheeled";
    // A planar model: the heading is fixed.
    const TURNS: bool = false;
    fn reset(&mut self, params: &RobotParams, pitch: f32) {
        self.k = Some(WheeledConstants::new(params));
        self.imu_height = params.imu_height;
        self.body_height = params.body_height;
        self.body_depth = params.body_depth;
        self.x = [f64::from(pitch), 0.0, 0.0, 0.0];
        self.drives = [MotorDrive::default(); 2];
    }

    fn set_drives(&mut self, left: MotorDrive, right: MotorDrive) {
        self.drives = [left, right];
    }

    fn step(&mut self, dt: f32) {
        let Some(k) = self.k else { return };
        let h = f64::from(dt) / f64::from(self.substeps);
        for _ in 0..self.substeps {
            let x = self.x;
            let add = |a: [f64; 4], b: [f64; 4], s: f64| std::array::from_fn(|i| a[i] + s * b[i]);
            let k1 = self.deriv(&k, x);
            let k2 = self.deriv(&k, add(x, k1, h / 2.0));
            let k3 = self.deriv(&k, add(x, k2, h / 2.0));
            let k4 = self.deriv(&k, add(x, k3, h));
            self.x = std::array::from_fn(|i| {
                x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            });
        }
    }

    fn push(&mut self, impulse: f32) {
        let Some(k) = self.k else { return };
        // The CoM's forward position is r·φ + l·sinθ, so the impulse J acts on (φ, θ) through
        // the Jacobian (r, l·cosθ): Δq̇ = M⁻¹·(r, l·cosθ)ᵀ·J with M the mass matrix.
        let (l, r) = (f64::from(k.com_height), f64::from(k.radius));
        let c = self.x[0].cos();
        let (a11, a12, a22) = k.mass_matrix(self.x[0]);
        let det = a11 * a22 - a12 * a12;
        let (g_phi, g_theta) = (r * f64::from(impulse), l * c * f64::from(impulse));
        self.x[3] += (a22 * g_phi - a12 * g_theta) / det;
        self.x[1] += (a11 * g_theta - a12 * g_phi) / det;
    }

    fn state(&self) -> PlantState {
        let Some(k) = self.k else {
            return PlantState::default();
        };
        let [th, thd, phi, phid] = self.x.map(|v| v as f32);
        let speed = k.radius * phid;
        let (s, c) = th.sin_cos();
        // IMU point at height h on the body: forward velocity ṗ + h·cosθ·θ̇, vertical −h·sinθ·θ̇;
        // forward is world −Y.
        let h = self.imu_height;
        let v_fwd = speed + h * c * thd;
        let v_up = -h * s * thd;
        // Body corners (front/back, bottom 1 cm below the axle and top) against the ground.
        let on_ground = [
            (-1.0f32, -0.01f32),
            (1.0, -0.01),
            (-1.0, self.body_height - 0.01),
            (1.0, self.body_height - 0.01),
        ]
        .iter()
        .any(|(side, z)| k.radius + z * c - side * self.body_depth / 2.0 * s < 0.0);
        PlantState {
            pitch: th,
            pitch_rate: thd,
            omega_body: [thd, 0.0, 0.0],
            imu_velocity: [0.0, -v_fwd, v_up],
            world_to_body: pitch_rotation_rows(th),
            wheel_speed: phid - thd,
            position: k.radius * phi,
            speed,
            yaw: 0.0,
            // The reduced model drives straight along its heading.
            world_xy: [k.radius * phi, 0.0],
            body_on_ground: on_ground,
        }
    }
}

/// The linearisation at upright, `ẋ = A·x + B·u`, state `[θ, θ̇, p, ṗ]` (p forward position),
/// input `u` ∈ [−1, 1] the controller output after dead-zone compensation in brake mode
/// (terminal voltage u·V_s on both motors), by central differences of the nonlinear model.
pub fn linearize(p: &RobotParams) -> ([[f64; 4]; 4], [f64; 4]) {
    let k = WheeledConstants::new(p);
    let r = f64::from(k.radius);
    let d = f64::from(2.0 * (p.motor_damping() + p.gear_friction));
    let stall_per_u = f64::from(
        2.0 * p.motor_damping() * p.motor_no_load_speed * p.motor_supply_voltage()
            / p.motor_nominal_voltage,
    );
    // Full state in (θ, θ̇, p, ṗ) → accelerations of θ and p.
    let f = |x: [f64; 4], u: f64| -> (f64, f64) {
        let phid = x[3] / r;
        let tau = stall_per_u * u - d * (phid - x[1]);
        let (tdd, pdd) = k.accelerations([x[0], x[1], x[2] / r, phid], tau);
        (tdd, pdd * r)
    };
    let eps = 1e-6;
    let mut a = [[0.0; 4]; 4];
    a[0][1] = 1.0;
    a[2][3] = 1.0;
    for j in 0..4 {
        let mut xp = [0.0; 4];
        let mut xm = [0.0; 4];
        xp[j] = eps;
        xm[j] = -eps;
        let (tp, pp) = f(xp, 0.0);
        let (tm, pm) = f(xm, 0.0);
        a[1][j] = (tp - tm) / (2.0 * eps);
        a[3][j] = (pp - pm) / (2.0 * eps);
    }
    let (tp, pp) = f([0.0; 4], eps);
    let (tm, pm) = f([0.0; 4], -eps);
    let b = [0.0, (tp - tm) / (2.0 * eps), 0.0, (pp - pm) / (2.0 * eps)];
    (a, b)
}
