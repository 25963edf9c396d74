//! What a robot simulator must provide: the truth the IMU, the reward and the tests read.

use crate::motor::MotorDrive;
use crate::params::RobotParams;

/// The robot's true state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantState {
    /// Body pitch, rad: a right-handed rotation about the axle (+X); positive leans forward.
    pub pitch: f32,
    /// Body pitch rate, rad/s.
    pub pitch_rate: f32,
    /// Body angular velocity in the body's (= the chip's) axes, rad/s.
    pub omega_body: [f32; 3],
    /// Velocity of the IMU's mounting point in the world, m/s.
    pub imu_velocity: [f32; 3],
    /// Rows of the body→world rotation's transpose: `world_to_body[i]·v` is body component `i`.
    pub world_to_body: [[f32; 3]; 3],
    /// Mean wheel speed relative to the body, rad/s (what wheel encoders would read).
    pub wheel_speed: f32,
    /// Forward travel of the axle midpoint since reset, m (forward = where positive pitch leans).
    pub position: f32,
    /// Forward speed of the axle midpoint, m/s.
    pub speed: f32,
    /// Heading change since reset, rad, counterclockwise seen from above, in (−π, π].
    pub yaw: f32,
    /// The axle midpoint on the ground since reset, m: `[x, y]` with x along the heading at
    /// reset and y to its left, so the heading points along `(cos yaw, sin yaw)` (the frame a
    /// path is given in).
    pub world_xy: [f32; 2],
    /// The body touches the ground.
    pub body_on_ground: bool,
}

impl PlantState {
    /// Where this state is seen from `origin`'s place and heading (x ahead of it, y to its
    /// left): the ground position, m, and the heading change, rad in [−π, π). A path's
    /// waypoints are in the frame of the state it started from.
    pub fn seen_from(&self, origin: &PlantState) -> ([f32; 2], f32) {
        let (s, c) = origin.yaw.sin_cos();
        let (dx, dy) = (
            self.world_xy[0] - origin.world_xy[0],
            self.world_xy[1] - origin.world_xy[1],
        );
        let heading = epersist_firmware::units::wrap_angle(self.yaw - origin.yaw);
        ([c * dx + s * dy, -s * dx + c * dy], heading)
    }
}

/// A simulator of the robot's mechanics.
pub trait Plant: Send {
    /// The environment's name with this plant, as checkpoints record it (`twsbr`, `wheeled`).
    const NAME: &'static str;
    /// Whether the robot can turn (its heading change `yaw` moves): a plant that cannot is given
    /// no turn commands, which its gyro would never see done.
    const TURNS: bool;
    /// Rebuilds or resets the robot standing on its wheels at rest, tilted by `pitch` radians.
    fn reset(&mut self, params: &RobotParams, pitch: f32);
    /// Sets both wheel motors for the next control period.
    fn set_drives(&mut self, left: MotorDrive, right: MotorDrive);
    /// Advances one control period of `dt` seconds.
    fn step(&mut self, dt: f32);
    /// The current true state.
    fn state(&self) -> PlantState;
    /// Applies a horizontal impulse (N·s, positive forward) at the chassis' centre of mass: a
    /// push, for disturbance-rejection scenarios.
    fn push(&mut self, impulse: f32);
}

/// `world_to_body` for a rotation of `pitch` about X.
pub(crate) fn pitch_rotation_rows(pitch: f32) -> [[f32; 3]; 3] {
    let (s, c) = pitch.sin_cos();
    // R = Rx(pitch); rows of Rᵀ.
    [[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]]
}
