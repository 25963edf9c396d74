//! The paper's cart–pendulum model (eq. 1–4) evaluated for our robot.

use epersist_firmware::units::STANDARD_GRAVITY;
use epersist_robot::RobotParams;
use serde::Serialize;

use crate::analysis::linear::TransferFunction;

/// The paper's cart–pendulum parameters (eq. 1–2), mapped from the robot's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CartParams {
    /// Cart mass m1: the main body, kg (Table 1: 135 g).
    pub m1: f64,
    /// Pendulum mass m2, kg (Table 1: 60 g).
    pub m2: f64,
    /// Distance to the pendulum's centre of mass l, m (assumption: `pendulum_height`).
    pub l: f64,
    /// Pendulum inertia about its centre of mass I2, kg·m² (0: a point mass, as our model has).
    pub i2: f64,
    /// Cart friction f, N·s/m (assumption: the motors' back-EMF and gear damping seen at the
    /// ground, 2·(k + b)/r²; the paper's "static friction 1.15" is a coefficient, not this).
    pub f: f64,
    /// Gravity, m/s².
    pub g: f64,
}

impl CartParams {
    /// The mapping from robot parameters (documented on each field).
    pub fn from_robot(p: &RobotParams) -> Self {
        let r = f64::from(p.wheel_radius());
        Self {
            m1: f64::from(p.body_mass),
            m2: f64::from(p.pendulum_mass),
            l: f64::from(p.pendulum_height),
            i2: 0.0,
            f: 2.0 * f64::from(p.motor_damping() + p.gear_friction) / (r * r),
            g: f64::from(STANDARD_GRAVITY),
        }
    }

    /// q = (m1 + m2)(I2 + m2·l²) − (m2·l)², which the paper uses without defining.
    pub fn q(&self) -> f64 {
        (self.m1 + self.m2) * (self.i2 + self.m2 * self.l * self.l) - (self.m2 * self.l).powi(2)
    }

    /// Eq. 3 (pitch) and eq. 4 (cart position, the paper's "yaw"); `printed` uses the paper's
    /// (m2 + m1)·m1·g·l, otherwise the derivation's (m1 + m2)·m2·g·l.
    pub fn transfer_functions(&self, printed: bool) -> (TransferFunction, TransferFunction) {
        let Self {
            m1,
            m2,
            l,
            i2,
            f,
            g,
        } = *self;
        let q = self.q();
        let j = i2 + m2 * l * l;
        let stiff = if printed {
            (m2 + m1) * m1 * g * l
        } else {
            (m1 + m2) * m2 * g * l
        };
        let pitch = TransferFunction {
            num: vec![m2 * l / q, 0.0],
            den: vec![1.0, f * j / q, -stiff / q, -f * m2 * g * l / q],
        };
        let yaw = TransferFunction {
            num: vec![j / q, 0.0, -g * m2 * l / q],
            den: vec![1.0, f * j / q, -stiff / q, -f * m2 * g * l / q, 0.0],
        };
        (pitch, yaw)
    }
}
