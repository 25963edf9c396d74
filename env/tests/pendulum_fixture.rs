//! Pendulum-v1 matches the real gymnasium package step for step: states, rewards, the torque
//! clip and the 200-step truncation (fixture made by `fixtures/make_pendulum_fixture.py`; CI only
//! reads the committed CSV).

use epersist_env::{Env, Pendulum};

#[test]
fn pendulum_matches_gymnasium_step_for_step() {
    let text = include_str!("fixtures/pendulum_v1_gymnasium.csv");
    let mut env = Pendulum::new();
    let mut obs = [0.0f32; 3];
    let (mut checked, mut truncations) = (0, 0);
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("episode"))
    {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f.len(), 7, "bad fixture row {line}");
        let state: [f64; 2] = [f[3].parse().unwrap(), f[4].parse().unwrap()];
        if f[1] == "0" {
            env.set_state(state, &mut obs).unwrap();
            continue;
        }
        let torque: f32 = f[2].parse().unwrap();
        let step = env.step(&[torque], &mut obs).unwrap();
        let ours = env.state();
        for i in 0..2 {
            // Same operation order as gymnasium; sin may differ from numpy's by an ulp.
            let tol = 1e-12 * (1.0 + state[i].abs());
            assert!(
                (ours[i] - state[i]).abs() <= tol,
                "{line}: state[{i}] {} vs gymnasium {}",
                ours[i],
                state[i]
            );
        }
        let reward: f64 = f[5].parse().unwrap();
        assert!(
            (f64::from(step.reward) - reward).abs() <= 1e-6 * (1.0 + reward.abs()),
            "{line}: reward {} vs {reward}",
            step.reward
        );
        assert_eq!(obs[0], state[0].cos() as f32);
        assert_eq!(obs[2], state[1] as f32);
        assert!(!step.terminated);
        assert_eq!(step.truncated, f[6] == "1", "{line}");
        truncations += usize::from(step.truncated);
        checked += 1;
    }
    assert_eq!((checked, truncations), (600, 3));
}
