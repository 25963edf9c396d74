//! LQR on the wheeled model's linearisation: the Riccati equation holds, the loop is stable, and
//! the gain balances the rapier robot (state from the simulator's truth; the encoderless state
//! estimate comes with the controller work).

use epersist_control::lqr::Lqr;
use epersist_env::Env;
use epersist_robot::imu::ImuParams;
use epersist_robot::wheeled::linearize;
use epersist_robot::{RobotEnvConfig, RobotParams, TwsbrEnv};
use nalgebra::DMatrix;

fn design() -> Lqr {
    let (a, b) = linearize(&RobotParams::default());
    let a = DMatrix::from_fn(4, 4, |i, j| a[i][j]);
    let b = DMatrix::from_fn(4, 1, |i, _| b[i]);
    // State [θ, θ̇, p, ṗ]: pitch matters most, position drift least.
    let q = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![100.0, 1.0, 10.0, 1.0]));
    let r = DMatrix::from_element(1, 1, 1.0);
    Lqr::design(&a, &b, &q, &r, 0.01).unwrap()
}

#[test]
fn the_riccati_solution_satisfies_its_equation_and_the_loop_is_stable() {
    let l = design();
    let q = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![100.0, 1.0, 10.0, 1.0]));
    let r = DMatrix::from_element(1, 1, 1.0);
    let (a, b, p) = (&l.ad, &l.bd, &l.p);
    let s = &r + b.transpose() * p * b;
    let rhs = &q + a.transpose() * p * a
        - a.transpose() * p * b * s.try_inverse().unwrap() * b.transpose() * p * a;
    let residual = (&rhs - p).abs().max() / p.abs().max();
    assert!(residual < 1e-6, "DARE residual {residual}");
    for (re, im) in l.closed_loop_poles() {
        let m = (re * re + im * im).sqrt();
        assert!(
            m < 1.0,
            "closed-loop pole {re}+{im}i outside the unit circle"
        );
    }
    // Open loop: the upright robot has a pole outside the unit circle (it falls).
    let open = l.ad.complex_eigenvalues();
    assert!(
        open.iter().any(|c| c.norm() > 1.0),
        "no unstable open-loop pole: {open:?}"
    );
}

#[test]
fn lqr_on_the_true_state_holds_the_rapier_robot_from_10_degrees() {
    let l = design();
    let cfg = RobotEnvConfig {
        imu: ImuParams {
            noise: false,
            ..ImuParams::default()
        },
        ..RobotEnvConfig::default()
    };
    let mut env = TwsbrEnv::new(cfg).unwrap();
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset_with_pitch(Some(0), 10f32.to_radians(), &mut obs)
        .unwrap();
    for k in 0..1000 {
        let t = env.truth();
        let x = [t.pitch, t.pitch_rate, t.position, t.speed].map(f64::from);
        let u = -(0..4).map(|j| l.k[(0, j)] * x[j]).sum::<f64>();
        let s = env.step(&[u as f32], &mut obs).unwrap();
        assert!(
            !s.terminated,
            "fell after {k} decisions at pitch {}°",
            t.pitch.to_degrees()
        );
    }
    assert!(env.truth().pitch.abs().to_degrees() < 1.0);
}

#[test]
fn the_robot_design_stands_without_a_position_or_speed_weight_and_with_a_tiny_pitch_weight() {
    use epersist_control::controllers::{LqrConfig, design_lqr};
    let dt = RobotEnvConfig::default().decision_seconds();
    let robot = RobotParams::default();
    // A zero position weight leaves position an undamped integrator: a pole on the circle,
    // within rounding, which the design's stability check lets through.
    for q in [
        [100.0, 1.0, 0.0, 11.0],
        [100.0, 1.0, 0.0, 0.0],
        [1e-300, 0.0, 0.0, 0.0],
    ] {
        let l = design_lqr(&robot, dt, &LqrConfig { q, r: 1.0 })
            .unwrap_or_else(|e| panic!("q {q:?}: {e}"));
        // The pitch mode, unstable open loop, is inside the circle.
        let inside = l.pole_moduli().iter().filter(|&&m| m < 0.9999).count();
        assert!(inside >= 2, "q {q:?}: {:?}", l.closed_loop_poles());
    }
}
