//! CartPole-v1 matches the real gymnasium package step for step (fixture made by
//! `fixtures/make_cartpole_fixture.py`; CI only reads the committed CSV).

use epersist_env::{CartPole, Env};

struct Row {
    episode: u32,
    step: u32,
    action: i32,
    state: [f64; 4],
    reward: f32,
    terminated: bool,
    truncated: bool,
}

fn rows() -> Vec<Row> {
    let text = include_str!("fixtures/cartpole_v1_gymnasium.csv");
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("episode"))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 10, "bad fixture row {l}");
            Row {
                episode: f[0].parse().unwrap(),
                step: f[1].parse().unwrap(),
                action: f[2].parse().unwrap(),
                state: std::array::from_fn(|i| f[3 + i].parse().unwrap()),
                reward: f[7].parse().unwrap(),
                terminated: f[8] == "1",
                truncated: f[9] == "1",
            }
        })
        .collect()
}

#[test]
fn cartpole_matches_gymnasium_step_for_step() {
    let rows = rows();
    assert!(rows.len() > 500, "fixture too short");
    let mut env = CartPole::new();
    let mut obs = [0.0f32; 4];
    let mut checked = 0;
    let mut truncations = 0;
    for row in &rows {
        if row.step == 0 {
            env.set_state(row.state, &mut obs).unwrap();
            continue;
        }
        let s = env.step(&[row.action as f32], &mut obs).unwrap();
        let ours = env.state();
        for i in 0..4 {
            // Same operation order as gymnasium; sin/cos may differ from numpy by an ulp elsewhere.
            let tol = 1e-15 * (1.0 + row.state[i].abs());
            assert!(
                (ours[i] - row.state[i]).abs() <= tol,
                "episode {} step {}: state[{i}] {} vs gymnasium {}",
                row.episode,
                row.step,
                ours[i],
                row.state[i]
            );
            assert_eq!(
                obs[i], row.state[i] as f32,
                "observation is the f32 cast of the state"
            );
        }
        assert_eq!(
            s.reward, row.reward,
            "episode {} step {}",
            row.episode, row.step
        );
        assert_eq!(
            s.terminated, row.terminated,
            "episode {} step {}",
            row.episode, row.step
        );
        assert_eq!(
            s.truncated, row.truncated,
            "episode {} step {}",
            row.episode, row.step
        );
        truncations += usize::from(s.truncated);
        checked += 1;
    }
    assert_eq!(
        truncations, 1,
        "the fixture's long episode ends by truncation at 500"
    );
    assert!(checked > 500);
}
