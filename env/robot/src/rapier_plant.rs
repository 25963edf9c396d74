//! The rapier3d robot: ground, a chassis carrying the pendulum mass, two wheels on revolute
//! joints driven by force-based velocity motors.
//!
//! World axes: Z up, X along the axle (the chip's X), forward is −Y (the way a positive pitch
//! leans: a right-handed rotation about +X tips +Z towards −Y) at reset. The wheels are driven
//! separately, so a turn command yaws the robot; the truth is then taken along its heading (the
//! horizontal direction perpendicular to the axle): pitch in the body frame, forward speed along
//! the heading, position as the distance travelled along it. Wheels collide as spheres of the
//! wheel radius (point contact, as a thin tyre gives, and far cheaper than cylinder contact); their
//! mass properties are set explicitly as discs plus the reflected rotor inertia.

use rapier3d::prelude::*;

use crate::motor::MotorDrive;
use crate::params::RobotParams;
use crate::plant::{Plant, PlantState};

/// Physics settings, chosen with the accuracy check in the tests (pitch within 0.5° RMS of a
/// 1 ms, high-iteration reference over a 5 s trajectory).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicsSettings {
    /// Physics sub-steps per control period.
    pub substeps: u32,
    /// Solver iterations per sub-step.
    pub solver_iterations: u32,
    /// Internal PGS iterations per solver iteration.
    pub pgs_iterations: u32,
}

impl PhysicsSettings {
    /// The 1 ms physics (5 sub-steps, 8 solver iterations) the defaults are checked against
    /// (within 0.5° RMS of pitch): the simulator's closest stand-in for a real robot, which is
    /// what `capture --sim` records.
    pub const REFERENCE: Self = Self {
        substeps: 5,
        solver_iterations: 8,
        pgs_iterations: 1,
    };
}

impl Default for PhysicsSettings {
    fn default() -> Self {
        Self {
            substeps: 1,
            solver_iterations: 1,
            pgs_iterations: 1,
        }
    }
}

#[derive(Clone)]
struct Sets {
    bodies: RigidBodySet,
    colliders: ColliderSet,
    joints: ImpulseJointSet,
    multibody: MultibodyJointSet,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    soft: SoftBodySet,
    ccd: CCDSolver,
}

#[derive(Clone, Copy)]
struct Handles {
    chassis: RigidBodyHandle,
    wheels: [RigidBodyHandle; 2],
    wheel_colliders: [ColliderHandle; 2],
    joints: [ImpulseJointHandle; 2],
    chassis_collider: ColliderHandle,
    ground_collider: ColliderHandle,
}

/// The rapier3d plant.
pub struct RapierPlant {
    settings: PhysicsSettings,
    params: Option<RobotParams>,
    template: Option<(Sets, Handles)>,
    sets: Option<(Sets, Handles)>,
    pipeline: PhysicsPipeline,
    integration: IntegrationParameters,
    imu_local: Vector,
    com_local: Vector,
    /// Signed distance travelled along the heading since reset, m.
    travel: f32,
}

/// The chassis' collision groups: everything but the wheels ([`WHEEL_GROUPS`]).
///
/// The wheel joints already disable chassis–wheel contacts, but only in the narrow phase, which
/// then looks the pair's joints up on each step the pair exists (the body box reaches into the
/// wheels' bounding boxes). Excluding the pair by groups drops it in the broad phase instead;
/// nothing the solver sees changes.
const CHASSIS_GROUPS: InteractionGroups = InteractionGroups::new(
    Group::GROUP_2,
    Group::ALL.difference(Group::GROUP_3),
    InteractionTestMode::And,
);

/// The wheels' collision groups: everything but the chassis ([`CHASSIS_GROUPS`]).
const WHEEL_GROUPS: InteractionGroups = InteractionGroups::new(
    Group::GROUP_3,
    Group::ALL.difference(Group::GROUP_2),
    InteractionTestMode::And,
);

/// The robot's horizontal forward direction for a body axle direction `axle` (world): the axle
/// flattened and turned a quarter about the vertical, `axle × Z` (−Y at reset).
fn heading(axle: Vector) -> Vector {
    let flat = Vector::new(axle.x, axle.y, 0.0).normalize_or_zero();
    flat.cross(Vector::Z)
}

/// The chassis' heading ([`heading`] of its axle).
fn chassis_heading(sets: &Sets, h: &Handles) -> Vector {
    heading(*sets.bodies[h.chassis].rotation() * Vector::X)
}

/// The axle midpoint in [`PlantState::world_xy`]'s frame. The midpoint starts at the world's
/// origin facing −Y, so x (the heading at reset) is −Y and y (its left) is +X.
fn axle_xy(sets: &Sets, h: &Handles) -> [f32; 2] {
    let mid =
        (sets.bodies[h.wheels[0]].translation() + sets.bodies[h.wheels[1]].translation()) / 2.0;
    [-mid.y, mid.x]
}

/// The axle midpoint's speed along `forward`, m/s.
fn forward_speed(sets: &Sets, h: &Handles, forward: Vector) -> f32 {
    let vmid = (sets.bodies[h.wheels[0]].linvel() + sets.bodies[h.wheels[1]].linvel()) * 0.5;
    vmid.dot(forward)
}

/// The chassis (body + pendulum) mass properties, CoM above the axle.
fn chassis_mass_properties(p: &RobotParams) -> MassProperties {
    let [ix, iy, iz] = p.chassis_inertia();
    MassProperties::new(
        Vector::new(0.0, 0.0, p.chassis_com_height()),
        p.chassis_mass(),
        Vector::new(ix, iy, iz),
    )
}

/// One wheel's mass properties: a disc plus the reflected rotor about the axle.
fn wheel_mass_properties(p: &RobotParams) -> MassProperties {
    let r = p.wheel_radius();
    let i_diam = 0.25 * p.wheel_mass * r * r;
    MassProperties::new(
        Vector::ZERO,
        p.wheel_mass,
        Vector::new(p.wheel_axle_inertia(), i_diam, i_diam),
    )
}

/// True when two parameter sets give the same shapes and joint positions, so a template world
/// can be reused with new masses and friction.
fn same_geometry(a: &RobotParams, b: &RobotParams) -> bool {
    (
        a.wheel_diameter,
        a.wheel_spacing,
        a.body_width,
        a.body_depth,
        a.body_height,
    ) == (
        b.wheel_diameter,
        b.wheel_spacing,
        b.body_width,
        b.body_depth,
        b.body_height,
    )
}

impl Clone for RapierPlant {
    fn clone(&self) -> Self {
        // The pipeline holds only scratch buffers; a fresh one steps identically.
        Self {
            settings: self.settings,
            params: self.params.clone(),
            template: self.template.clone(),
            sets: self.sets.clone(),
            pipeline: PhysicsPipeline::new(),
            integration: self.integration,
            imu_local: self.imu_local,
            com_local: self.com_local,
            travel: self.travel,
        }
    }
}

impl RapierPlant {
    /// A plant with the given physics settings (built on the first reset).
    pub fn new(settings: PhysicsSettings) -> Self {
        Self {
            settings,
            params: None,
            template: None,
            sets: None,
            pipeline: PhysicsPipeline::new(),
            integration: IntegrationParameters::default(),
            imu_local: Vector::ZERO,
            com_local: Vector::ZERO,
            travel: 0.0,
        }
    }

    /// The physics settings.
    pub fn settings(&self) -> PhysicsSettings {
        self.settings
    }

    fn build(p: &RobotParams) -> (Sets, Handles) {
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let mut joints = ImpulseJointSet::new();
        let r = p.wheel_radius();
        // A collider without a body is fixed in the world, as a fixed body's would be, but no
        // stage of rapier's step visits a body for it (0.6 % of a step, the same results).
        let ground_collider = colliders.insert(
            ColliderBuilder::cuboid(100.0, 100.0, 0.05)
                .translation(Vector::new(0.0, 0.0, -0.05))
                .friction(p.friction)
                .friction_combine_rule(CoefficientCombineRule::Min),
        );
        let chassis = bodies.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(0.0, 0.0, r))
                .can_sleep(false)
                .additional_mass_properties(chassis_mass_properties(p)),
        );
        // The body box starts 1 cm below the axle, so it reaches the ground before the robot
        // lies flat.
        let chassis_collider = colliders.insert_with_parent(
            ColliderBuilder::cuboid(p.body_width / 2.0, p.body_depth / 2.0, p.body_height / 2.0)
                .translation(Vector::new(0.0, 0.0, p.body_height / 2.0 - 0.01))
                .density(0.0)
                .friction(0.5)
                .collision_groups(CHASSIS_GROUPS),
            chassis,
            &mut bodies,
        );
        let mut wheels = [chassis; 2];
        let mut wheel_colliders = [chassis_collider; 2];
        let mut jh = [ImpulseJointHandle::invalid(); 2];
        for (k, side) in [-1.0f32, 1.0].into_iter().enumerate() {
            let x = side * p.wheel_spacing / 2.0;
            let w = bodies.insert(
                RigidBodyBuilder::dynamic()
                    .translation(Vector::new(x, 0.0, r))
                    .can_sleep(false)
                    .additional_mass_properties(wheel_mass_properties(p)),
            );
            wheel_colliders[k] = colliders.insert_with_parent(
                ColliderBuilder::ball(r)
                    .collision_groups(WHEEL_GROUPS)
                    .density(0.0)
                    .friction(p.friction)
                    .friction_combine_rule(CoefficientCombineRule::Min),
                w,
                &mut bodies,
            );
            let joint = RevoluteJointBuilder::new(Vector::X)
                .local_anchor1(Vector::new(x, 0.0, 0.0))
                .local_anchor2(Vector::ZERO)
                .contacts_enabled(false)
                .motor_model(MotorModel::ForceBased)
                .motor_velocity(0.0, 0.0)
                .motor_max_force(1e3);
            jh[k] = joints.insert(chassis, w, joint, true);
            wheels[k] = w;
        }
        let sets = Sets {
            bodies,
            colliders,
            joints,
            multibody: MultibodyJointSet::new(),
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::new(),
            narrow_phase: NarrowPhase::new(),
            soft: SoftBodySet::new(),
            ccd: CCDSolver::new(),
        };
        (
            sets,
            Handles {
                chassis,
                wheels,
                wheel_colliders,
                joints: jh,
                chassis_collider,
                ground_collider,
            },
        )
    }
}

impl Plant for RapierPlant {
    const NAME: &'static str = "twsbr";
    const TURNS: bool = true;
    fn reset(&mut self, params: &RobotParams, pitch: f32) {
        let geometry_changed = self
            .params
            .as_ref()
            .is_none_or(|old| !same_geometry(old, params));
        if geometry_changed || self.template.is_none() {
            self.template = Some(Self::build(params));
        }
        self.params = Some(params.clone());
        self.imu_local = Vector::new(0.0, 0.0, params.imu_height);
        self.com_local = Vector::new(0.0, 0.0, params.chassis_com_height());
        let Some(template) = &self.template else {
            return;
        };
        // Reset in place: the template's sets (≈1 µs to clone), then this episode's masses and
        // friction, which domain randomisation changes without touching the geometry.
        let (mut sets, h) = template.clone();
        if let Some(c) = sets.bodies.get_mut(h.chassis) {
            c.set_additional_mass_properties(chassis_mass_properties(params), true);
        }
        for w in h.wheels {
            if let Some(b) = sets.bodies.get_mut(w) {
                b.set_additional_mass_properties(wheel_mass_properties(params), true);
            }
        }
        for c in [
            h.ground_collider,
            h.wheel_colliders[0],
            h.wheel_colliders[1],
        ] {
            if let Some(c) = sets.colliders.get_mut(c) {
                c.set_friction(params.friction);
            }
        }
        let r = params.wheel_radius();
        let rot = Rotation::from_rotation_x(pitch);
        if let Some(c) = sets.bodies.get_mut(h.chassis) {
            c.set_position(Pose::from_parts(Vector::new(0.0, 0.0, r), rot), true);
        }
        for (k, side) in [-1.0f32, 1.0].into_iter().enumerate() {
            if let Some(w) = sets.bodies.get_mut(h.wheels[k]) {
                w.set_position(
                    Pose::from_parts(Vector::new(side * params.wheel_spacing / 2.0, 0.0, r), rot),
                    true,
                );
            }
        }
        self.travel = 0.0;
        self.sets = Some((sets, h));
    }

    fn set_drives(&mut self, left: MotorDrive, right: MotorDrive) {
        let Some((sets, h)) = &mut self.sets else {
            return;
        };
        // The wheel built at −X (`joints[0]`) is on the robot's right: it faces −Y with +Z up,
        // so its left is +X.
        for (jh, d) in h.joints.iter().zip([right, left]) {
            // No wake-up: the bodies never sleep (`can_sleep(false)`), and asking for one costs
            // four hash-set inserts a tick and their processing in the next step.
            if let Some(j) = sets.joints.get_mut(*jh, false)
                && let Some(rev) = j.data.as_revolute_mut()
            {
                rev.set_motor_velocity(d.target, d.factor);
            }
        }
    }

    fn step(&mut self, dt: f32) {
        let Some((sets, h)) = &mut self.sets else {
            return;
        };
        let h = *h;
        let n = self.settings.substeps.max(1);
        self.integration.dt = dt / n as f32;
        self.integration.num_solver_iterations = self.settings.solver_iterations.max(1) as usize;
        self.integration.num_internal_pgs_iterations = self.settings.pgs_iterations.max(1) as usize;
        // Centimetre-scale robot: rapier's tolerances scale with the length unit.
        self.integration.length_unit = 0.05;
        // No body here moves far in a 5 ms step (the wheels roll on a plane), so continuous
        // collision detection only costs time: 6 % of a step.
        self.integration.max_ccd_substeps = 0;
        let gravity = Vector::new(0.0, 0.0, -epersist_firmware::units::STANDARD_GRAVITY);
        for _ in 0..n {
            self.pipeline.step(
                gravity,
                &self.integration,
                &mut sets.islands,
                &mut sets.broad_phase,
                &mut sets.narrow_phase,
                &mut sets.bodies,
                &mut sets.colliders,
                &mut sets.joints,
                &mut sets.multibody,
                &mut sets.soft,
                &mut sets.ccd,
                &(),
                &(),
            );
            self.travel += forward_speed(sets, &h, chassis_heading(sets, &h)) * self.integration.dt;
        }
    }

    fn push(&mut self, impulse: f32) {
        let Some((sets, h)) = &mut self.sets else {
            return;
        };
        // Forward is the heading (world −Y until the robot turns).
        let forward = chassis_heading(sets, h);
        if let Some(c) = sets.bodies.get_mut(h.chassis) {
            c.apply_impulse(forward * impulse, true);
        }
    }

    fn state(&self) -> PlantState {
        let Some((sets, h)) = &self.sets else {
            return PlantState::default();
        };
        let c = &sets.bodies[h.chassis];
        let q = *c.rotation();
        let inv = q.inverse();
        let zb = q * Vector::Z;
        let xb = q * Vector::X;
        let omega = c.angvel();
        let omega_body = inv * omega;
        let arm = q * (self.imu_local - self.com_local);
        let v_imu = c.linvel() + omega.cross(arm);
        // Row i of Rᵀ is body axis i expressed in the world.
        let rows = [xb, q * Vector::Y, zb];
        let wheel_speed = h
            .wheels
            .iter()
            .map(|w| (sets.bodies[*w].angvel() - omega).dot(xb))
            .sum::<f32>()
            / 2.0;
        let forward = heading(xb);
        let on_ground = sets
            .narrow_phase
            .contact_pair(h.chassis_collider, h.ground_collider)
            .is_some_and(|p| p.has_any_active_contact());
        PlantState {
            pitch: zb.dot(forward).atan2(zb.z),
            pitch_rate: omega_body.x,
            omega_body: omega_body.to_array(),
            imu_velocity: v_imu.to_array(),
            world_to_body: rows.map(|r| r.to_array()),
            wheel_speed,
            position: self.travel,
            speed: forward_speed(sets, h, forward),
            yaw: xb.y.atan2(xb.x),
            world_xy: axle_xy(sets, h),
            body_on_ground: on_ground,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chassis_and_wheels_never_make_a_contact_pair_as_the_robot_drives_and_falls() {
        let mut plant = RapierPlant::new(PhysicsSettings::default());
        plant.reset(&RobotParams::default(), 0.05);
        let drive = MotorDrive {
            target: 5.0,
            factor: 0.01,
        };
        let mut touched = 0;
        for _ in 0..400 {
            plant.set_drives(drive, drive);
            plant.step(0.005);
            let Some((sets, h)) = &plant.sets else {
                panic!("reset builds the world");
            };
            for w in h.wheel_colliders {
                assert!(
                    sets.narrow_phase
                        .contact_pair(h.chassis_collider, w)
                        .is_none()
                );
                touched += usize::from(
                    sets.narrow_phase
                        .contact_pair(h.ground_collider, w)
                        .is_some_and(|p| p.has_any_active_contact()),
                );
            }
        }
        assert!(touched > 400, "the wheels stayed on the ground: {touched}");
    }

    #[test]
    fn the_pose_starts_at_the_origin_runs_along_the_heading_and_stays_put_in_a_spin() {
        let drive = |target| MotorDrive {
            target,
            factor: 0.01,
        };
        let mut plant = RapierPlant::new(PhysicsSettings::default());
        plant.reset(&RobotParams::default(), 0.0);
        let s = plant.state();
        assert!(
            s.world_xy.iter().all(|v| v.abs() < 1e-6) && s.yaw.abs() < 1e-6,
            "{s:?}"
        );
        // Both wheels forward for 0.2 s (before the body tips far): along x, the distance
        // travelled.
        for _ in 0..40 {
            plant.set_drives(drive(5.0), drive(5.0));
            plant.step(0.005);
        }
        let s = plant.state();
        assert!(s.position.abs() > 0.005, "it moved: {s:?}");
        assert!((s.world_xy[0] - s.position).abs() < 1e-3, "{s:?}");
        assert!(s.world_xy[1].abs() < 1e-3 && s.yaw.abs() < 0.01, "{s:?}");
        // The wheels opposed: the robot turns on the spot.
        plant.reset(&RobotParams::default(), 0.0);
        for _ in 0..40 {
            plant.set_drives(drive(5.0), drive(-5.0));
            plant.step(0.005);
        }
        let s = plant.state();
        assert!(s.yaw.abs() > 0.05, "it turned: {s:?}");
        assert!(s.world_xy.iter().all(|v| v.abs() < 5e-3), "{s:?}");
    }
}
